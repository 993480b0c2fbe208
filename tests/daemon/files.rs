#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The real daemon (`damwatch::daemon::run`) on a temp drop folder with a real SQLite file and
//! the file transport: corrupt files are quarantined with their reason, recorded as failed
//! epochs and reported by one email; the same content is processed once; files dropped while
//! the daemon was stopped are processed at start; a file copied slowly is taken once, complete.

use crate::daemon_support;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use daemon_support::{
    FILE_SMTP, InProcess, SiteConfig, drop_epoch, eml_files, header, plain, query_rows, run_until,
    wall,
};
use damwatch::config::Config;

struct Site {
    _dir: tempfile::TempDir,
    root: PathBuf,
    drop: PathBuf,
    outbox: PathBuf,
    config: Config,
}

fn site() -> Site {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let drop = root.join("drop");
    std::fs::create_dir_all(&drop).unwrap();
    let cfg_path = SiteConfig {
        settle: "200ms",
        smtp: Some(format!(
            "{FILE_SMTP}[smtp.retry]\ninitial = \"100ms\"\nmax = \"1s\"\n"
        )),
        field_size_m: 1.0,
        ..SiteConfig::default()
    }
    .write(&root);
    let config = Config::load(&cfg_path).unwrap();
    Site {
        outbox: root.join("outbox"),
        root,
        drop,
        config,
        _dir: dir,
    }
}

fn count(dir: &Path, suffix: &str) -> usize {
    std::fs::read_dir(dir)
        .map(|r| {
            r.filter_map(Result::ok)
                .filter(|e| e.file_name().to_string_lossy().ends_with(suffix))
                .count()
        })
        .unwrap_or(0)
}

async fn epochs(db: &Path) -> Vec<(String, String, i64)> {
    query_rows(
        db,
        "SELECT file_path, status, size_bytes FROM epochs ORDER BY id",
    )
    .await
}

const CORRUPT: &[u8] = b"LASF this is not a point cloud at all";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_corrupt_file_is_quarantined_reported_once_and_not_taken_twice() {
    let s = site();
    std::fs::write(s.drop.join("2026-12-01T08-00.las"), CORRUPT).unwrap();
    let q = s.drop.join("quarantine");
    let outbox = s.outbox.clone();
    let held = run_until(&s.config, Duration::from_secs(20), || {
        std::future::ready(count(&q, ".error.txt") == 1 && count(&outbox, ".eml") == 1)
    })
    .await;
    assert!(held, "no quarantine + email within 20 s");
    let note = std::fs::read_to_string(q.join("2026-12-01T08-00.las.error.txt")).unwrap();
    assert!(!note.trim().is_empty(), "the error note says why");
    assert!(!s.drop.join("2026-12-01T08-00.las").exists());
    let e = epochs(&s.root.join("damwatch.db")).await;
    assert_eq!(e.len(), 1, "{e:?}");
    assert_eq!(e[0].1, "failed");
    // The email names the structure and the failure.
    let subject = header(&eml_files(&s.outbox)[0], "Subject");
    assert!(subject.contains("wall"), "{subject}");

    // The same content again (another name): the hash says it is known; nothing new is
    // recorded or sent, and the copy is quarantined as its epoch was, its note naming it.
    std::fs::write(s.drop.join("copy.las"), CORRUPT).unwrap();
    let drop = s.drop.clone();
    let held = run_until(&s.config, Duration::from_secs(20), || {
        std::future::ready(!drop.join("copy.las").exists())
    })
    .await;
    assert!(held, "the copy was not filed away within 20 s");
    let note = std::fs::read_to_string(q.join("copy.las.error.txt")).unwrap();
    assert!(note.contains("the same content as epoch "), "{note}");
    assert_eq!(std::fs::read(q.join("copy.las")).unwrap(), CORRUPT);
    assert_eq!(epochs(&s.root.join("damwatch.db")).await.len(), 1);
    assert_eq!(
        count(&s.outbox, ".eml"),
        1,
        "one email per epoch, not per drop"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn files_dropped_while_stopped_are_taken_at_start_and_slow_copies_once_complete() {
    let s = site();
    // Dropped before the daemon starts.
    std::fs::write(s.drop.join("early.las"), b"LASF early, also broken").unwrap();
    let daemon = InProcess::start(&s.config);
    // A slow copy: 5 pieces, 120 ms apart (each pause shorter than settle = 200 ms, so a
    // settle check alone must keep waiting; the whole copy takes ~600 ms, 3 settle periods).
    let slow = s.drop.join("slow.xyz");
    let mut total = 0usize;
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&slow).unwrap();
        for i in 0..5 {
            let piece = format!("{i} {i} {i}\n").repeat(200);
            f.write_all(piece.as_bytes()).unwrap();
            f.flush().unwrap();
            total += piece.len();
            tokio::time::sleep(Duration::from_millis(120)).await;
        }
    }
    let db = s.root.join("damwatch.db");
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(20) {
        if epochs(&db).await.len() >= 2 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Give a late, second take of the slow file a chance to show up.
    tokio::time::sleep(Duration::from_millis(600)).await;
    let rows = epochs(&db).await;
    daemon.stop().await;
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert!(rows.iter().any(|r| r.0.ends_with("early.las")), "{rows:?}");
    let slow_rows: Vec<_> = rows.iter().filter(|r| r.0.ends_with("slow.xyz")).collect();
    assert_eq!(slow_rows.len(), 1, "taken once: {rows:?}");
    assert_eq!(slow_rows[0].2 as usize, total, "taken only when complete");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_dated_in_the_future_is_failed_and_taken_once_its_time_is_corrected() {
    let s = site();
    // A scanner whose clock is decades ahead: the time in the file and in its name.
    let mut spec = wall(0, &[]);
    spec.acquired_at = "2099-01-01T08:00:00Z".parse().unwrap();
    let path = drop_epoch(&s.drop, &spec);
    let name = path.file_name().unwrap().to_string_lossy().into_owned();
    let q = s.drop.join("quarantine");
    let outbox = s.outbox.clone();
    let held = run_until(&s.config, Duration::from_secs(30), || {
        std::future::ready(count(&q, ".error.txt") == 1 && count(&outbox, ".eml") == 1)
    })
    .await;
    assert!(held, "no quarantine + email within 30 s");
    let note = std::fs::read_to_string(q.join(format!("{name}.error.txt"))).unwrap();
    assert!(
        note.contains("the acquisition time 2099-01-01 08:00 UTC (from the file's own time stamp)")
            && note.contains("after now")
            && note.contains("acquired_at"),
        "{note}"
    );
    let db = s.root.join("damwatch.db");
    let rows: Vec<(String, String)> =
        query_rows(&db, "SELECT status, sha256 FROM epochs ORDER BY id").await;
    assert_eq!(rows.len(), 1, "{rows:?}");
    assert_eq!(rows[0].0, "failed");
    assert!(rows[0].1.starts_with("future:"), "{rows:?}");
    let mail = plain(&eml_files(&s.outbox)[0]);
    assert!(mail.contains("after now"), "{mail}");

    // Moved back with a sidecar that gives the right time: a new epoch, accepted (here the
    // reference), with the sidecar's time; not a duplicate of the failure.
    std::fs::write(
        s.drop.join(format!("{name}.json")),
        r#"{"acquired_at": "2026-01-02T08:00:00Z"}"#,
    )
    .unwrap();
    std::fs::rename(q.join(&name), &path).unwrap();
    let db2 = db.clone();
    let held = run_until(&s.config, Duration::from_secs(30), || {
        let db = db2.clone();
        async move {
            let r: Vec<(String,)> =
                query_rows(&db, "SELECT status FROM epochs WHERE status = 'accepted'").await;
            r.len() == 1
        }
    })
    .await;
    assert!(held, "the corrected scan was not accepted within 30 s");
    let rows: Vec<(String, String, String)> = query_rows(
        &db,
        "SELECT status, acquired_at, acquired_at_source FROM epochs ORDER BY id",
    )
    .await;
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert_eq!(
        rows[1],
        (
            "accepted".to_string(),
            "2026-01-02T08:00:00.000Z".to_string(),
            "sidecar".to_string()
        )
    );
}
