#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Six simulated epochs of a wall, one field tilting steadily, through the real daemon: the
//! warning fires at its configured persistence, then escalates to an alarm, one email each.
//! Needs the LAS reader; until it lands the test prints that it skipped and why.

use crate::daemon_support;

use std::time::{Duration, Instant};

use daemon_support::{InProcess, SiteConfig, las_works, png_parts, wall_with};
use damwatch::config::Config;
use damwatch::simulate::{FieldDeformation, SimFormat, SimSpec, write_epoch};
use mailparse::MailHeaderMap;

/// Tilt of the moving field in epoch k, gon: 0.05·k. With the rules below (warning above
/// 0.12 gon for 2 epochs, alarm above 0.22 gon) epoch 3 (0.15) is pending, epoch 4 (0.20)
/// fires the warning, epoch 5 (0.25) escalates to the alarm. The nearest limit is 0.03 gon
/// away; a 2 m field at 5 cm spacing has ~1600 points, and with 1 mm noise the fitted normal's
/// angle has σ ≈ 0.001 m / (√1600 · 0.577 m) = 4.3e-5 rad ≈ 0.003 gon, so 0.03 gon is ~10σ.
const STEP_GON: f64 = 0.05;

fn spec(k: u32) -> SimSpec {
    let tilted = FieldDeformation {
        tilt_u_gon: STEP_GON * f64::from(k),
        ..FieldDeformation::default()
    };
    wall_with(
        k,
        10 + u64::from(k),
        [("001_002".to_string(), tilted)].into(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tilting_field_fires_at_its_persistence_then_escalates() {
    let dir = tempfile::tempdir().unwrap();
    let drop = dir.path().join("drop");
    std::fs::create_dir_all(&drop).unwrap();
    // Written while the daemon is stopped, named by acquisition time (the processing order).
    for k in 0..6u32 {
        let name = format!("{}.las", spec(k).acquired_at.format("%Y-%m-%dT%H-%M"));
        write_epoch(&spec(k), &drop.join(name), SimFormat::Las).unwrap();
    }
    let test = "a_tilting_field_fires_at_its_persistence_then_escalates";
    if !las_works(test, &drop.join("2026-01-01T08-00.las")) {
        return;
    }
    let rule = |name: &str, level: &str, above: f64, extra: &str| {
        format!(
            "[[structure.rule]]\nname = \"{name}\"\nmetric = \"angle\"\nlevel = \"{level}\"\n\
             above = {above:?}\n{extra}"
        )
    };
    let cfg_path = SiteConfig {
        settle: "200ms",
        alarm_recipients: true,
        rules: rule("tilt-warning", "warning", 0.12, "persistence = 2\n")
            + &rule("tilt-alarm", "alarm", 0.22, ""),
        ..SiteConfig::default()
    }
    .write(dir.path());
    let config = Config::load(&cfg_path).unwrap();
    let outbox = dir.path().join("outbox");
    let db = dir.path().join("damwatch.db");
    let daemon = InProcess::start(&config);
    let start = Instant::now();
    let accepted = || async {
        let Ok(pool) =
            sqlx::SqlitePool::connect(&format!("sqlite://{}?mode=ro", db.display())).await
        else {
            return 0;
        };
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM epochs WHERE status = 'accepted'")
            .fetch_one(&pool)
            .await
            .unwrap_or(0);
        pool.close().await;
        n
    };
    while start.elapsed() < Duration::from_secs(120) && accepted().await < 6 {
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // The notifier runs on its own; give it a moment after the last commit.
    tokio::time::sleep(Duration::from_secs(1)).await;
    daemon.stop().await;
    assert_eq!(accepted().await, 6);

    let mut mails: Vec<(String, String, Vec<u8>)> = std::fs::read_dir(&outbox)
        .unwrap()
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().ends_with(".eml"))
        .map(|e| {
            let raw = std::fs::read(e.path()).unwrap();
            let m = mailparse::parse_mail(&raw).unwrap();
            let subject = m.headers.get_first_value("Subject").unwrap_or_default();
            let to = m.headers.get_first_value("To").unwrap_or_default();
            (subject, to, raw)
        })
        .collect();
    mails.sort();
    assert_eq!(
        mails.len(),
        2,
        "subjects: {:?}",
        mails.iter().map(|m| &m.0).collect::<Vec<_>>()
    );
    let alarm = mails
        .iter()
        .find(|m| m.1.contains("safety@"))
        .expect("an alarm email");
    let warning = mails
        .iter()
        .find(|m| !m.1.contains("safety@"))
        .expect("a warning email");
    let body = |raw: &[u8]| {
        let m = mailparse::parse_mail(raw).unwrap();
        m.subparts
            .iter()
            .flat_map(|p| std::iter::once(p).chain(p.subparts.iter()))
            .filter_map(|p| p.get_body().ok())
            .collect::<Vec<_>>()
            .join("\n")
    };
    let (wb, ab) = (body(&warning.2), body(&alarm.2));
    assert!(wb.contains("001_002"), "{wb}");
    assert!(ab.contains("001_002"), "{ab}");
    assert!(
        ab.contains("escalated"),
        "the alarm email reports an escalation: {ab}"
    );
    assert!(!wb.contains("escalated"), "{wb}");
    // The alarm email's row for the field shows the epoch-5 angle, 0.25 gon (±0.01 gon:
    // ~3σ of the fit above, plus the 4-decimal rounding of the table).
    let row = ab
        .lines()
        .find(|l| l.contains("001_002") && l.contains("escalated"))
        .unwrap_or_else(|| panic!("no table row for 001_002: {ab}"));
    let nums: Vec<f64> = row
        .split(|c: char| c.is_whitespace() || c == '|')
        .filter_map(|w| w.parse::<f64>().ok())
        .collect();
    assert!(
        nums.iter().any(|v| (v - 0.25).abs() < 0.01),
        "no angle near 0.25 gon in {row:?}"
    );
    // Both pictures travel inline (the change-N raster and the trend plot of the worst
    // fields) and decode as PNGs.
    for (what, raw) in [("warning", &warning.2), ("alarm", &alarm.2)] {
        let images = png_parts(raw);
        assert_eq!(
            images.len(),
            2,
            "the {what} email has {} PNGs",
            images.len()
        );
        for img in &images {
            let mut reader = png::Decoder::new(std::io::Cursor::new(img))
                .read_info()
                .unwrap();
            let (w, h) = (reader.info().width, reader.info().height);
            assert!(w > 0 && h > 0);
            // Decoding every pixel (not only the header) proves the image data is whole.
            let mut buf = vec![0; reader.output_buffer_size()];
            reader.next_frame(&mut buf).unwrap();
            // Not a blank canvas: a plot or raster has more than one colour.
            assert!(buf.iter().any(|&b| b != buf[0]), "a blank {what} picture");
        }
        let html = body(raw);
        assert!(
            !html.contains("Not available"),
            "the {what} email says a picture is missing: {html}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn after_a_corrupt_file_the_next_good_epoch_is_processed_normally() {
    let dir = tempfile::tempdir().unwrap();
    let drop = dir.path().join("drop");
    std::fs::create_dir_all(&drop).unwrap();
    let good = drop.join("2026-01-08T08-00.las");
    write_epoch(&spec(0), &good, SimFormat::Las).unwrap();
    if !las_works(
        "after_a_corrupt_file_the_next_good_epoch_is_processed_normally",
        &good,
    ) {
        return;
    }
    // Older by name, so it is taken first: a truncated copy of a real file.
    let bytes = std::fs::read(&good).unwrap();
    std::fs::write(drop.join("2026-01-01T08-00.las"), &bytes[..bytes.len() / 3]).unwrap();
    // No [smtp]: the failure is recorded, not emailed.
    let cfg_path = SiteConfig {
        settle: "200ms",
        rescan_every: None,
        smtp: None,
        ..SiteConfig::default()
    }
    .write(dir.path());
    let config = Config::load(&cfg_path).unwrap();
    let db = dir.path().join("damwatch.db");
    let daemon = InProcess::start(&config);
    let statuses = || async {
        let Ok(pool) =
            sqlx::SqlitePool::connect(&format!("sqlite://{}?mode=ro", db.display())).await
        else {
            return Vec::new();
        };
        let v: Vec<(String, String)> =
            sqlx::query_as("SELECT file_path, status FROM epochs ORDER BY id")
                .fetch_all(&pool)
                .await
                .unwrap_or_default();
        pool.close().await;
        v
    };
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(60) && statuses().await.len() < 2 {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    daemon.stop().await;
    let s = statuses().await;
    assert_eq!(s.len(), 2, "{s:?}");
    assert!(
        s[0].0.ends_with("2026-01-01T08-00.las") && s[0].1 == "failed",
        "{s:?}"
    );
    assert!(
        s[1].0.ends_with("2026-01-08T08-00.las") && s[1].1 == "accepted",
        "{s:?}"
    );
    let note =
        std::fs::read_to_string(drop.join("quarantine/2026-01-01T08-00.las.error.txt")).unwrap();
    assert!(!note.trim().is_empty());
    assert!(good.exists(), "on_done = keep leaves the good file");
    // The failure raised the system alert (recorded; no [smtp] here, so not emailed).
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}?mode=ro", db.display()))
        .await
        .unwrap();
    let n: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM alert_transitions WHERE transition_json LIKE '%system:epoch_failed%'",
    )
    .fetch_one(&pool)
    .await
    .unwrap();
    assert_eq!(n, 1);
}
