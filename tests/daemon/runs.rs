#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The daemon's runs, through the real `damwatch run` binary: runs that die (SIGKILL, as the
//! watchdog or the out-of-memory killer would) are reported in one "damwatch runs again" email
//! to every recipient once a later start has kept running for `[daemon] stable_after`, and not
//! at every restart of a crash loop; a clean stop is not reported; `damwatch status` shows the
//! daemon running or stopped cleanly.

use crate::daemon_support;

use std::time::Duration;

use daemon_support::{Daemon, Site, SiteConfig, bin, eml_files, header, plain, wait_until, wall};

/// Emails in the outbox whose subject says damwatch runs again.
fn runs_again(site: &Site) -> Vec<Vec<u8>> {
    eml_files(&site.outbox)
        .into_iter()
        .filter(|m| header(m, "Subject").contains("damwatch runs again on"))
        .collect()
}

/// Log lines saying the daemon is running (one per start; the log is appended to).
fn running_lines(d: &Daemon) -> usize {
    d.log_text().matches("damwatch running").count()
}

fn status(cfg: &std::path::Path, json: bool) -> String {
    let mut c = std::process::Command::new(bin());
    c.arg("--config").arg(cfg).arg("status");
    if json {
        c.args(["--format", "json"]);
    }
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

#[test]
fn runs_that_died_are_reported_once_when_a_start_holds_and_a_clean_stop_is_not() {
    let test = "runs_that_died_are_reported_once_when_a_start_holds_and_a_clean_stop_is_not";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // 3 s: the kills below come well within it (a start is running after a fraction of a
    // second), and the test waits only a few seconds for the email.
    let cfg = site.write_config(&SiteConfig {
        alarm_recipients: true,
        daemon: "stable_after = \"3s\"\n",
        ..SiteConfig::default()
    });
    let d = site.start_with_reference(&cfg);
    let v: serde_json::Value = serde_json::from_str(&status(&cfg, true)).unwrap();
    assert_eq!(v["daemon"]["state"], "running", "{v}");
    d.signal("KILL");
    // A crash loop: the next start dies too, before it has held for stable_after.
    let mut d = site.start(&cfg);
    d.wait_for(Duration::from_secs(30), "the second start", || {
        running_lines(&d) >= 2
    });
    d.signal("KILL");
    d.wait_for_exit(Duration::from_secs(10)).unwrap();
    assert!(runs_again(&site).is_empty(), "nothing said during the loop");

    // A start that holds: one email for both deaths.
    let mut d = site.start(&cfg);
    d.wait_for(
        Duration::from_secs(30),
        "no \"runs again\" email after the start held",
        || !runs_again(&site).is_empty(),
    );
    let mails = runs_again(&site);
    assert_eq!(mails.len(), 1);
    let subject = header(&mails[0], "Subject");
    assert!(subject.ends_with("after 2 unclean stops"), "{subject}");
    let to = header(&mails[0], "To");
    assert!(
        to.contains("safety@dam.example.org") && to.contains("eng@dam.example.org"),
        "{to}"
    );
    let body = plain(&mails[0]);
    assert_eq!(
        body.matches("  started ").count(),
        2,
        "each run that died is listed: {body}"
    );
    assert!(
        body.contains("no scan was processed and no alarm was sent"),
        "{body}"
    );
    assert!(body.contains("journalctl -u damwatch --since"), "{body}");
    assert_eq!(
        site.db.count(
            "SELECT COUNT(*) FROM daemon_runs WHERE stopped_at IS NULL AND reported_at IS NULL"
        ),
        1,
        "only the running daemon is neither stopped nor reported"
    );
    d.stop_ok();
    let text = status(&cfg, false);
    assert!(
        text.contains("daemon          stopped cleanly at"),
        "{text}"
    );

    // After a clean stop, a start has nothing to report.
    let mut d = site.start(&cfg);
    d.wait_for(Duration::from_secs(30), "the fourth start", || {
        running_lines(&d) >= 4
    });
    // Twice stable_after: long enough for an email that should not come.
    assert!(!wait_until(Duration::from_secs(6), || runs_again(&site)
        .len()
        > 1));
    let text = status(&cfg, false);
    assert!(text.contains("daemon          running since"), "{text}");
    d.stop_ok();
}

#[test]
fn a_report_of_earlier_runs_that_cannot_be_queued_is_retried_until_it_is() {
    let test = "a_report_of_earlier_runs_that_cannot_be_queued_is_retried_until_it_is";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // expect_every 20 s makes the alert check run every 2 s (a tenth of it): the retry comes
    // within seconds. stable_after 1 s: the first try comes soon after the start.
    let cfg = site.write_config(&SiteConfig {
        alarm_recipients: true,
        daemon: "stable_after = \"1s\"\n",
        expect_every: Some("20s"),
        ..SiteConfig::default()
    });
    let d = site.start_with_reference(&cfg);
    d.signal("KILL");
    // The database refuses the report (as a full disk or a broken table would), then accepts
    // it again: a trigger of the real SQLite file.
    site.db.exec(
        "CREATE TRIGGER refuse_runs_again BEFORE INSERT ON outbox \
         WHEN NEW.subject LIKE '%runs again%' \
         BEGIN SELECT RAISE(ABORT, 'refused by the test'); END",
    );
    let mut d = site.start(&cfg);
    d.wait_for(Duration::from_secs(30), "the refused report logged", || {
        d.log_text()
            .contains("cannot report the earlier runs that stopped uncleanly")
    });
    assert!(runs_again(&site).is_empty());
    assert_eq!(
        site.db
            .count("SELECT COUNT(*) FROM daemon_runs WHERE reported_at IS NOT NULL"),
        0,
        "nothing marked reported while the report was refused"
    );
    site.db.exec("DROP TRIGGER refuse_runs_again");
    d.wait_for(
        Duration::from_secs(30),
        "the report queued at a later alert check",
        || !runs_again(&site).is_empty(),
    );
    assert_eq!(runs_again(&site).len(), 1);
    assert_eq!(
        site.db
            .count("SELECT COUNT(*) FROM daemon_runs WHERE reported_at IS NOT NULL"),
        1
    );
    d.stop_ok();
}
