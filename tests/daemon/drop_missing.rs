#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A drop folder missing at the start (a network share not mounted yet at boot): the daemon
//! starts with the other structures, raises `system:drop_unreadable` for that one, and takes it
//! up when the folder appears. When no drop folder at all can be watched, it exits at once with
//! the configuration-error status. The real binary, a real SQLite file, the file transport.

use crate::daemon_support;

use std::time::Duration;

use daemon_support::{Site, SiteConfig, drop_epoch, header, mail_with, plain, wall, wall_with};

/// The second structure, `gate`, with its drop folder `drop-b/`.
const GATE: &str = "[[structure]]\nname = \"gate\"\ndrop = \"drop-b\"\nsurface = \"concrete\"\n\
                    field_size = 2.0\nexpect_every = \"30s\"\n[structure.recipients]\n\
                    warning = [\"eng@dam.example.org\"]\n";

#[test]
fn a_missing_drop_folder_is_reported_and_taken_up_when_it_appears() {
    let test = "a_missing_drop_folder_is_reported_and_taken_up_when_it_appears";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // expect_every 30 s: a time-driven check every 3 s, no overdue alert within the test.
    let mut text = SiteConfig {
        expect_every: Some("30s"),
        ..SiteConfig::default()
    }
    .toml();
    text.push_str(GATE);
    let cfg = site.dir.path().join("damwatch.toml");
    std::fs::write(&cfg, text).unwrap();
    let gate = site.dir.path().join("drop-b");

    // `wall` is monitored although `gate`'s folder does not exist.
    let mut d = site.start_with_reference(&cfg);
    let alert = || mail_with(&site.outbox, "drop folder unreadable");
    d.wait_for(
        Duration::from_secs(30),
        "no drop-folder alert for gate",
        || alert().is_some(),
    );
    let raw = alert().unwrap();
    assert!(
        header(&raw, "Subject").contains("gate"),
        "{}",
        header(&raw, "Subject")
    );
    let body = plain(&raw);
    assert!(
        body.contains(&format!(
            "the drop folder {} cannot be read",
            gate.display()
        )),
        "{body}"
    );

    // The share appears, with a scan in it: taken up at a rescan (every second), processed.
    std::fs::create_dir(&gate).unwrap();
    drop_epoch(&gate, &wall_with(3, 999, Default::default()));
    d.wait_for(
        Duration::from_secs(60),
        "gate's scan was not processed once its folder appeared",
        || {
            site.db.count(
                "SELECT COUNT(*) FROM epochs e JOIN structures s ON s.id = e.structure_id \
                 WHERE s.name = 'gate' AND e.status = 'accepted'",
            ) == 1
        },
    );
    assert!(
        d.log_text().contains("the drop folder can be watched now"),
        "{}",
        d.log_text()
    );
    d.stop_ok();
}

#[test]
fn no_drop_folder_that_can_be_watched_is_a_configuration_error() {
    let test = "no_drop_folder_that_can_be_watched_is_a_configuration_error";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    std::fs::remove_dir_all(&site.drop).unwrap();
    let cfg = site.write_config(&SiteConfig::default());
    let mut d = site.start(&cfg);
    let status = d
        .wait_for_exit(Duration::from_secs(30))
        .unwrap_or_else(|| panic!("still running after 30 s; log:\n{}", d.log_text()));
    assert_eq!(
        status.code(),
        Some(i32::from(damwatch::config::EXIT_CONFIG)),
        "log:\n{}",
        d.log_text()
    );
    assert!(
        d.log_text().contains("no drop folder can be watched"),
        "{}",
        d.log_text()
    );
}
