#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `damwatch demo` end to end: the real binary in a temporary folder, then what it left behind
//! (quarantined file, alert emails, accepted epochs), and the folder-safety rules of a re-run.

use std::path::Path;

use assert_cmd::Command;
use damwatch::demo::{CORRUPT_NAME, DIR_NAME, MARKER, SLOPE, WALL, WALL_TILT_FIELD, corrupt_name};
use mailparse::MailHeaderMap;

fn demo(dir: &Path) -> assert_cmd::assert::Assert {
    Command::cargo_bin("damwatch")
        .unwrap()
        .current_dir(dir)
        .env_remove("DAMWATCH_CONFIG")
        .arg("demo")
        .timeout(std::time::Duration::from_secs(120))
        .assert()
}

/// Subject and all text parts of an .eml file.
fn mail_text(raw: &[u8]) -> (String, String) {
    let m = mailparse::parse_mail(raw).unwrap();
    let subject = m.headers.get_first_value("Subject").unwrap_or_default();
    let body = std::iter::once(&m)
        .chain(m.subparts.iter())
        .chain(m.subparts.iter().flat_map(|p| p.subparts.iter()))
        .filter_map(|p| p.get_body().ok())
        .collect::<Vec<_>>()
        .join("\n");
    (subject, body)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_demo_runs_the_daemon_over_a_year_and_leaves_alerts_and_a_quarantined_file() {
    let tmp = tempfile::tempdir().unwrap();
    let out = demo(tmp.path()).success();
    assert_eq!(corrupt_name(12), CORRUPT_NAME);
    let stdout = String::from_utf8_lossy(&out.get_output().stdout).into_owned();
    let root = tmp.path().join(DIR_NAME);
    assert!(root.join(MARKER).is_file());

    // The truncated file went to the slope's quarantine with a reason.
    let note = root
        .join("drop")
        .join(SLOPE)
        .join("quarantine")
        .join(format!("{CORRUPT_NAME}.error.txt"));
    let reason = std::fs::read_to_string(&note)
        .unwrap_or_else(|e| panic!("{}: {e}\n{stdout}", note.display()));
    assert!(!reason.trim().is_empty());

    // Alert emails for the wall: at least one, and each about the tilting field (the seasonal
    // swing of ±1.5 mm is under every limit, so no other wall field may fire).
    // One heartbeat per structure (the first goes out at the start; the next is a week away).
    let mut wall_mails = Vec::new();
    let mut heartbeats = Vec::new();
    for e in std::fs::read_dir(root.join("outbox")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "eml") {
            let (subject, body) = mail_text(&std::fs::read(&p).unwrap());
            if subject.starts_with("[HEARTBEAT]") {
                heartbeats.push(subject);
            } else if subject.contains(WALL) {
                wall_mails.push((subject, body));
            }
        }
    }
    heartbeats.sort();
    assert_eq!(heartbeats.len(), 2, "{heartbeats:?}");
    assert!(
        heartbeats[0].contains(WALL) && heartbeats[1].contains(SLOPE),
        "{heartbeats:?}"
    );
    assert!(!wall_mails.is_empty(), "no wall email\n{stdout}");
    for (subject, body) in &wall_mails {
        assert!(body.contains(WALL_TILT_FIELD), "{subject}\n{body}");
    }

    // Twelve monthly wall epochs, all accepted.
    let db = root.join("damwatch.db");
    let pool = sqlx::SqlitePool::connect_with(
        sqlx::sqlite::SqliteConnectOptions::new()
            .filename(&db)
            .read_only(true),
    )
    .await
    .unwrap();
    let n: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM epochs e JOIN structures s ON s.id = e.structure_id \
         WHERE s.name = ? AND e.status = 'accepted'",
    )
    .bind(WALL)
    .fetch_one(&pool)
    .await
    .unwrap();
    assert_eq!(n, 12, "{stdout}");
    pool.close().await;
    assert!(stdout.contains("Latest report of"), "{stdout}");
    assert!(stdout.contains(WALL_TILT_FIELD), "{stdout}");
}

#[test]
fn a_rerun_replaces_its_own_folder_but_refuses_a_foreign_one() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join(DIR_NAME);
    // Someone else's folder of that name: left alone.
    std::fs::create_dir_all(&root).unwrap();
    std::fs::write(root.join("precious.txt"), "keep me").unwrap();
    let out = demo(tmp.path()).failure();
    let stderr = String::from_utf8_lossy(&out.get_output().stderr).into_owned();
    assert!(stderr.contains(MARKER), "{stderr}");
    assert!(root.join("precious.txt").is_file());
    assert!(!root.join("damwatch.toml").exists());

    // With the marker it is the demo's own: deleted and made again (a stray file disappears).
    std::fs::write(root.join(MARKER), "").unwrap();
    demo(tmp.path()).success();
    assert!(!root.join("precious.txt").exists());
    assert!(root.join("damwatch.toml").is_file());
}

#[test]
fn a_daemon_that_does_not_finish_in_time_fails_the_demo_saying_what_is_missing() {
    let tmp = tempfile::tempdir().unwrap();
    // A zero timeout gives up at the first look, before the 200 ms settle time can have let
    // the daemon take any file.
    let out = Command::cargo_bin("damwatch")
        .unwrap()
        .current_dir(tmp.path())
        .args(["demo", "--epochs", "3", "--small", "--timeout-s", "0"])
        .timeout(std::time::Duration::from_secs(120))
        .assert()
        .failure();
    let stderr = String::from_utf8_lossy(&out.get_output().stderr).into_owned();
    assert!(stderr.contains("did not finish within 0 s"), "{stderr}");
    assert!(stderr.contains("not processed"), "{stderr}");
}
