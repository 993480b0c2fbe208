#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The real `damwatch run` binary, stopped with SIGTERM while it works through a batch of
//! epochs, then restarted: no epoch, alert or email is lost or repeated. Also: SIGHUP neither
//! stops it nor reloads anything.
//!
//! Eight epochs of a wall; field 001_002 is moved 20 mm outward in the odd epochs and is back in
//! the even ones. With an `offset above 0.01 m` rule (persistence 1) each compared epoch k = 1..7
//! is one notified transition (odd: firing, even: resolved), so one email per compared epoch:
//! 7 emails, 7 outbox rows, 7 notified transitions, 8 epochs.

use crate::daemon_support;

use std::collections::BTreeSet;
use std::time::Duration;

use daemon_support::{
    Site, SiteConfig, SmtpServer, drop_epoch, header, moved_rule, plain_smtp, wall,
};

/// Epochs in the batch (the first is the reference).
const EPOCHS: u32 = 8;
/// Offset of the moving field in the odd epochs, metres. The rule's limit is 10 mm; a 2 m field
/// with ~1600 points at 1 mm noise has an offset σ of about 0.001 / √1600 = 0.025 mm, so both
/// 20 mm (fires) and 0 mm (resolves) are hundreds of σ from the limit.
const MOVE_M: f64 = 0.020;

#[test]
fn sigterm_mid_batch_then_restart_loses_and_repeats_nothing() {
    let test = "sigterm_mid_batch_then_restart_loses_and_repeats_nothing";
    let Some(server) = SmtpServer::start(test, "plain", None) else {
        return;
    };
    let epoch = |k: u32| {
        let d = if k % 2 == 1 { MOVE_M } else { 0.0 };
        wall(k, &[("001_002", d)])
    };
    let Some(site) = Site::new(test, &epoch(0)) else {
        return;
    };
    let mut files = vec![site.first.clone()];
    for k in 1..EPOCHS {
        files.push(drop_epoch(&site.drop, &epoch(k)));
    }
    let cfg = site.write_config(&SiteConfig {
        smtp: Some(plain_smtp(server.port, "5s", "100ms", "500ms")),
        rules: moved_rule(None),
        ..SiteConfig::default()
    });
    let db = &site.db;
    let accepted = || site.accepted();

    // First run: SIGTERM as soon as the first epoch is committed, with the rest of the batch
    // still waiting (all eight were ready at once, so they are one batch).
    let mut d = site.start(&cfg);
    d.wait_for(Duration::from_secs(120), "no epoch", || accepted() >= 1);
    d.stop_ok();
    let first_run = accepted();
    println!("first run: {first_run} of {EPOCHS} epochs committed before the stop");
    assert!(
        first_run < i64::from(EPOCHS),
        "the whole batch ({first_run} epochs) was processed before SIGTERM took effect: the \
         test did not stop it mid-batch; log:\n{}",
        d.log_text()
    );
    // Nothing half-written: every stored epoch has its complete set of field results (5 × 3).
    let per_epoch = db.rows(
        "SELECT e.id, COUNT(f.id) FROM epochs e LEFT JOIN field_results f ON f.epoch_id = e.id \
         GROUP BY e.id",
    );
    assert!(per_epoch.iter().all(|r| r[1] == "15"), "{per_epoch:?}");

    // Second run: SIGHUP first (logged, ignored), then it finishes the batch.
    let mut d = site.start(&cfg);
    // The signal handlers are installed before start-up; wait for it anyway, so SIGHUP lands
    // in the running loop (the second "damwatch running" of the appended log).
    d.wait_for(Duration::from_secs(20), "no second start-up", || {
        d.log_text().matches("damwatch running").count() == 2
    });
    d.signal("HUP");
    d.wait_for(Duration::from_secs(10), "no SIGHUP line", || {
        d.log_text().contains("SIGHUP")
    });
    assert!(d.running(), "SIGHUP stopped the daemon");
    d.wait_for(Duration::from_secs(180), "batch not finished", || {
        accepted() == i64::from(EPOCHS)
            && db.count("SELECT COUNT(*) FROM outbox WHERE status = 'sent'") >= 7
    });
    // A few retry periods (500 ms) and rescans (1 s) more: nothing further may happen.
    std::thread::sleep(Duration::from_secs(2));
    d.stop_ok();

    // Epochs: one per file and per content hash, all accepted.
    let epochs = db.rows("SELECT sha256, file_path, status FROM epochs ORDER BY id");
    assert_eq!(epochs.len(), EPOCHS as usize, "{epochs:?}");
    let hashes: BTreeSet<&str> = epochs.iter().map(|r| r[0].as_str()).collect();
    let paths: BTreeSet<&str> = epochs.iter().map(|r| r[1].as_str()).collect();
    assert_eq!(hashes.len(), EPOCHS as usize);
    assert_eq!(paths.len(), EPOCHS as usize);
    for f in &files {
        assert!(paths.contains(f.display().to_string().as_str()), "{f:?}");
    }
    assert!(epochs.iter().all(|r| r[2] == "accepted"), "{epochs:?}");
    // Alerts: one notified transition per compared epoch, alternating firing / resolved.
    let notified = db.rows(
        "SELECT e.file_path, t.transition_json FROM alert_transitions t \
         JOIN epochs e ON e.id = t.epoch_id WHERE t.notify ORDER BY e.acquired_at",
    );
    assert_eq!(notified.len(), 7, "{notified:?}");
    for (k, r) in notified.iter().enumerate() {
        let want = if k % 2 == 0 {
            "\"firing\""
        } else {
            "\"resolved\""
        };
        assert!(r[1].contains(want), "transition {k}: {}", r[1]);
    }
    // Outbox: one row per compared epoch, unique Message-IDs, all sent.
    let outbox = db.rows("SELECT message_id, status, epoch_id FROM outbox ORDER BY id");
    assert_eq!(outbox.len(), 7, "{outbox:?}");
    let ids: BTreeSet<&str> = outbox.iter().map(|r| r[0].as_str()).collect();
    assert_eq!(ids.len(), 7, "{outbox:?}");
    let epoch_ids: BTreeSet<&str> = outbox.iter().map(|r| r[2].as_str()).collect();
    assert_eq!(epoch_ids.len(), 7, "one email per epoch: {outbox:?}");
    assert!(outbox.iter().all(|r| r[1] == "sent"), "{outbox:?}");
    // The SMTP server got each of them exactly once.
    let got: Vec<String> = server
        .messages()
        .iter()
        .map(|(raw, _)| header(raw, "Message-ID"))
        .collect();
    assert_eq!(got.len(), 7, "{got:?}");
    let got_set: BTreeSet<&str> = got.iter().map(String::as_str).collect();
    assert_eq!(got_set, ids, "received Message-IDs differ from the outbox");
}

/// SIGTERM while one large epoch is being processed: the daemon does not wait for it. It exits
/// (successfully) within 10 s of the signal, the epoch is either committed whole or not at
/// all, and after a restart it is stored exactly once.
#[test]
fn sigterm_during_a_large_epoch_stops_at_once_and_loses_nothing() {
    let test = "sigterm_during_a_large_epoch_stops_at_once_and_loses_nothing";
    // 40 m × 30 m at 3 cm: 1.3 M points, 300 fields. Reading and fitting them takes far longer
    // than the milliseconds between the "processing" log line and the signal.
    let big = damwatch::simulate::SimSpec {
        size_m: [40.0, 30.0],
        spacing_m: 0.03,
        ..wall(0, &[])
    };
    let Some(site) = Site::new(test, &big) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig::default());
    let mut d = site.start(&cfg);
    let log = d.log.clone();
    d.wait_for(Duration::from_secs(120), "processing never started", || {
        std::fs::read_to_string(&log)
            .unwrap_or_default()
            .contains("processing")
    });
    let t = std::time::Instant::now();
    let st = d.stop(Duration::from_secs(10));
    let stop_s = t.elapsed().as_secs_f64();
    assert!(st.success(), "{st:?}");
    let first_run = site.accepted();
    println!("stopped {stop_s:.2} s after SIGTERM; committed before the stop: {first_run}");
    // Abandoned, not finished: the signal came milliseconds after processing began, and the
    // processing of this epoch takes hundreds of milliseconds even on a fast machine (printed
    // below). A daemon that waited for the epoch would have committed it.
    assert_eq!(
        first_run, 0,
        "the epoch in hand was finished instead of abandoned"
    );
    assert!(site.first.is_file(), "the file stays in the drop folder");
    // Restart: processed (or recognised) once, never twice.
    let started = std::time::Instant::now();
    let mut d = site.start(&cfg);
    d.wait_for(
        Duration::from_secs(120),
        "the epoch was not stored after the restart",
        || site.accepted() == 1,
    );
    let full_s = started.elapsed().as_secs_f64();
    d.stop_ok();
    assert_eq!(site.accepted(), 1);
    println!("a whole run with this epoch took {full_s:.2} s");
}
