#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A rule removed from the configuration while its alert fires, through the real `damwatch
//! run` binary and a restart: the first time-driven check of the new run ends the alert with a
//! recorded `retired` transition and tells the people who were told it fires. Before, such a
//! state stayed firing in every email and heartbeat for good.
//!
//! Wall of 5 × 3 fields (2 m), the rule `moved` (offset over 10 mm, warning); field 001_002
//! moves 20 mm.

use crate::daemon_support;

use std::time::Duration;

use daemon_support::{
    Site, SiteConfig, drop_epoch, eml_files, header, mail_with, moved_rule, plain, wall,
};

#[test]
fn a_firing_alert_whose_rule_was_removed_ends_at_the_next_start() {
    let test = "a_firing_alert_whose_rule_was_removed_ends_at_the_next_start";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig {
        rules: moved_rule(None),
        ..SiteConfig::default()
    });
    let mut d = site.start_with_reference(&cfg);
    // 20 mm against a 10 mm limit: ten times the 1 mm noise of the simulated scans.
    drop_epoch(&site.drop, &wall(1, &[("001_002", 0.020)]));
    d.wait_for(Duration::from_secs(60), "epoch 1 not reported", || {
        site.accepted() == 2 && eml_files(&site.outbox).len() == 1
    });
    d.stop_ok();
    let phase = || {
        site.db.rows(
            "SELECT json_extract(state_json, '$.phase') FROM alert_states \
             WHERE json_extract(state_json, '$.alert') = 'moved'",
        )
    };
    assert_eq!(phase(), [["firing".to_string()]]);

    // The engineer removes the rule.
    let cfg = site.write_config(&SiteConfig::default());
    let mut d = site.start(&cfg);
    d.wait_for(Duration::from_secs(60), "the end was not told", || {
        eml_files(&site.outbox).len() == 2
    });
    d.stop_ok();
    assert_eq!(phase(), [["resolved".to_string()]]);
    let kinds = site.db.rows(
        "SELECT json_extract(transition_json, '$.kind') FROM alert_transitions \
         WHERE json_extract(transition_json, '$.alert') = 'moved' ORDER BY id",
    );
    assert_eq!(
        kinds,
        [["firing".to_string()], ["retired".to_string()]],
        "{kinds:?}"
    );
    // Not an all-clear: nothing was measured.
    let m = &mail_with(&site.outbox, "[CONFIGURATION]").unwrap_or_else(|| {
        let subjects: Vec<String> = eml_files(&site.outbox)
            .iter()
            .map(|m| header(m, "Subject"))
            .collect();
        panic!("no [CONFIGURATION] email: {subjects:?}")
    });
    assert!(
        plain(m).contains("no longer in the configuration"),
        "{}",
        plain(m)
    );
}
