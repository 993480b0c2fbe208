#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `heartbeat_every` through the real `damwatch run` binary: a heartbeat email at start, then
//! one every interval (not one per check), saying what the store holds; and a restart does not
//! repeat one that is not due. Emails go through the file transport (the delivery path is the
//! one every alert email takes, tested over SMTP in `daemon_smtp`).

use crate::daemon_support;

use std::time::Duration;

use daemon_support::{Site, SiteConfig, eml_files, header, plain, wall};

/// `heartbeat_every` of the cadence test, seconds. The daemon checks every tenth of it.
const EVERY_S: u64 = 2;

fn heartbeats(outbox: &std::path::Path) -> Vec<Vec<u8>> {
    eml_files(outbox)
        .into_iter()
        .filter(|m| header(m, "Subject").starts_with("[HEARTBEAT]"))
        .collect()
}

#[test]
fn a_heartbeat_at_start_then_one_every_interval_with_what_the_store_holds() {
    let test = "a_heartbeat_at_start_then_one_every_interval_with_what_the_store_holds";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let structure = format!("heartbeat_every = \"{EVERY_S}s\"\n");
    let cfg = site.write_config(&SiteConfig {
        structure: &structure,
        ..SiteConfig::default()
    });
    let (outbox, db) = (&site.outbox, &site.db);
    let mut d = site.start(&cfg);
    d.wait_for(
        Duration::from_secs(60),
        "the first epoch was not accepted",
        || site.accepted() == 1,
    );
    // A heartbeat queued after the epoch was accepted reports it.
    d.wait_for(
        Duration::from_secs(60),
        "no heartbeat reporting the accepted epoch",
        || {
            heartbeats(outbox)
                .iter()
                .any(|m| plain(m).contains("Last accepted epoch: acquired"))
        },
    );
    d.stop_ok();

    let mails = heartbeats(outbox);
    assert!(mails.len() >= 2, "{} heartbeats", mails.len());
    let first = mails
        .iter()
        .find(|m| header(m, "Message-ID") == "<damwatch.wall.heartbeat.0@dam.example.org>")
        .unwrap_or_else(|| panic!("no first heartbeat"));
    assert_eq!(
        header(first, "Subject"),
        "[HEARTBEAT] wall: monitoring running, no alert firing"
    );
    assert!(plain(first).contains("first heartbeat"), "{}", plain(first));
    assert!(plain(first).contains(&format!("comes every {EVERY_S}s")));
    // The daemon's own state, from its recorded run.
    assert!(
        plain(first).contains("Daemon: running since ")
            && plain(first).contains("No run stopped uncleanly since the last heartbeat."),
        "{}",
        plain(first)
    );
    assert_eq!(header(first, "To"), "eng@dam.example.org");

    // One per interval, not one per check (the checks run every 200 ms), on a fixed schedule:
    // heartbeat i fills slot k_i (it is queued at first + k_i × interval or later), each slot at
    // most once, and the structure records the last slot exactly, not the time it happened to
    // be queued. (A slow machine may skip a slot; it never fills one twice.)
    let times: Vec<chrono::DateTime<chrono::Utc>> = db
        .rows(
            "SELECT created_at FROM outbox WHERE message_id LIKE '<damwatch.wall.heartbeat.%' \
             ORDER BY id",
        )
        .iter()
        .map(|r| r[0].parse().unwrap())
        .collect();
    assert_eq!(times.len(), mails.len());
    let every = chrono::TimeDelta::seconds(EVERY_S as i64);
    let slots: Vec<i64> = times
        .iter()
        .map(|t| (*t - times[0]).num_milliseconds() / every.num_milliseconds())
        .collect();
    assert!(
        slots.windows(2).all(|w| w[1] > w[0]),
        "slots {slots:?} of {times:?}"
    );
    let last: chrono::DateTime<chrono::Utc> = db
        .rows("SELECT heartbeat_at FROM structures WHERE name = 'wall'")[0][0]
        .parse()
        .unwrap();
    let last_slot = slots[slots.len() - 1];
    assert_eq!(
        last,
        times[0] + every * i32::try_from(last_slot).unwrap(),
        "{times:?}"
    );

    // `status` shows it, delivered (the file transport wrote it).
    let out = std::process::Command::new(daemon_support::bin())
        .arg("--config")
        .arg(&cfg)
        .arg("status")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    let line = text
        .lines()
        .find(|l| l.trim_start().starts_with("heartbeat"))
        .unwrap_or_else(|| panic!("no heartbeat line:\n{text}"));
    assert!(
        line.contains("every 2s: last queued") && line.ends_with("delivered"),
        "{line}"
    );
}

#[test]
fn a_restart_does_not_repeat_a_heartbeat_that_is_not_due() {
    let test = "a_restart_does_not_repeat_a_heartbeat_that_is_not_due";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig {
        structure: "heartbeat_every = \"1h\"\n",
        ..SiteConfig::default()
    });
    let outbox = &site.outbox;
    let mut d = site.start(&cfg);
    d.wait_for(Duration::from_secs(60), "no heartbeat at start", || {
        heartbeats(outbox).len() == 1
    });
    d.wait_for(
        Duration::from_secs(60),
        "the first epoch was not accepted",
        || site.accepted() == 1,
    );
    d.stop_ok();
    let mut d = site.start(&cfg);
    // The checks run once right after start ("damwatch running"): wait for that, and then a
    // second more, during which a due heartbeat would have been queued.
    d.wait_for(
        Duration::from_secs(60),
        "the daemon did not start again",
        || d.log_text().matches("damwatch running").count() == 2,
    );
    std::thread::sleep(Duration::from_secs(1));
    d.stop_ok();
    assert_eq!(
        heartbeats(outbox).len(),
        1,
        "a heartbeat not due was sent again"
    );
    // Unless it is due: with the last one an hour and a minute ago, the next start sends one.
    site.db.exec(
        "UPDATE structures SET heartbeat_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now', '-61 minutes')",
    );
    let mut d = site.start(&cfg);
    d.wait_for(Duration::from_secs(60), "no heartbeat once due", || {
        heartbeats(outbox).len() == 2
    });
    d.stop_ok();
    let second = heartbeats(outbox)
        .into_iter()
        .find(|m| header(m, "Message-ID") == "<damwatch.wall.heartbeat.1@dam.example.org>")
        .unwrap_or_else(|| panic!("no second heartbeat"));
    // The previous heartbeat now dates from before the epoch was processed: "since the last
    // heartbeat" counts it, as the store says.
    assert!(
        plain(&second).contains("accepted, 0 failed or quarantined")
            && plain(&second).contains("since the last heartbeat")
            && plain(&second).contains(": 1 accepted"),
        "{}",
        plain(&second)
    );
}
