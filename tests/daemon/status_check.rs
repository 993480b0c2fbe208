#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `damwatch status --check`, the line and exit status a monitoring system (Nagios, Icinga,
//! Zabbix, Checkmk) polls, so that the site's own monitoring sees damwatch's alarms and a dead
//! daemon even when email does not get through. The real binary on a real daemon's database.

use crate::daemon_support;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use daemon_support::{Site, SiteConfig, SmtpServer, bin, drop_epoch, moved_rule, plain_smtp, wall};

/// (exit status, standard output) of `damwatch --config CONFIG status --check`.
fn check(config: &Path) -> (i32, String) {
    let o = Command::new(bin())
        .arg("--config")
        .arg(config)
        .args(["status", "--check"])
        // The site's own folder, where the daemon keeps the copy of the last good
        // configuration: none from elsewhere (a real installation's) is ever read.
        .env("STATE_DIRECTORY", config.parent().unwrap())
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned(),
    )
}

#[test]
fn the_check_says_ok_warning_critical_and_unknown_with_the_plugin_exit_statuses() {
    let test = "the_check_says_ok_warning_critical_and_unknown_with_the_plugin_exit_statuses";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // A warning above 1 cm (the tests' `moved`) and an alarm above 3 cm, of the offset.
    let rules = format!(
        "{}[[structure.rule]]\nname = \"moved-far\"\nmetric = \"offset\"\nlevel = \"alarm\"\n\
         above = 0.03\n",
        moved_rule(None)
    );
    let cfg = site.write_config(&SiteConfig {
        alarm_recipients: true,
        rules,
        ..SiteConfig::default()
    });

    let (code, out) = check(&cfg);
    assert_eq!(code, 3, "no database yet: {out}");
    assert!(out.starts_with("DAMWATCH UNKNOWN - "), "{out}");
    let (code, out) = check(&site.dir.path().join("missing.toml"));
    assert_eq!(code, 3, "{out}");
    assert!(out.starts_with("DAMWATCH UNKNOWN - "), "{out}");

    let mut d = site.start_with_reference(&cfg);
    let (code, out) = check(&cfg);
    assert_eq!(code, 0, "{out}");
    assert!(
        out.starts_with("DAMWATCH OK - daemon running, 1 structure, no alert firing | "),
        "{out}"
    );
    assert!(out.contains("alarms_firing=0 warnings_firing=0"), "{out}");

    // 2 cm: the warning fires.
    drop_epoch(&site.drop, &wall(1, &[("001_002", 0.02)]));
    d.wait_for(Duration::from_secs(60), "epoch 1 not accepted", || {
        site.accepted() == 2
    });
    let (code, out) = check(&cfg);
    assert_eq!(code, 1, "{out}");
    assert!(
        out.starts_with("DAMWATCH WARNING - wall: 1 warning firing | "),
        "{out}"
    );

    // 4 cm: the alarm fires too, and CRITICAL comes first.
    drop_epoch(&site.drop, &wall(2, &[("001_002", 0.04)]));
    d.wait_for(Duration::from_secs(60), "epoch 2 not accepted", || {
        site.accepted() == 3
    });
    let (code, out) = check(&cfg);
    assert_eq!(code, 2, "{out}");
    assert!(
        out.starts_with("DAMWATCH CRITICAL - wall: 1 alarm firing; wall: 1 warning firing | "),
        "{out}"
    );
    assert!(out.contains("alarms_firing=1 warnings_firing=1"), "{out}");
    assert!(out.contains("\nCRITICAL: wall: 1 alarm firing\n"), "{out}");
    println!("{out}");

    // The daemon stopped: nothing is monitored, whatever else holds.
    d.stop_ok();
    let (code, out) = check(&cfg);
    assert_eq!(code, 2, "{out}");
    assert!(
        out.starts_with("DAMWATCH CRITICAL - daemon stopped (cleanly at "),
        "{out}"
    );

    // Emails queued long ago and still pending (a relay down for hours): one of the structure
    // and one about no structure, written as the outbox holds them.
    site.db.exec(
        "INSERT INTO outbox (structure_id, message_id, recipients_json, subject, body_text, \
         status, next_attempt_at, created_at) VALUES ((SELECT id FROM structures), '<old.1@t>', \
         '[\"eng@dam.example.org\"]', 's', 'b', 'pending', '2026-01-01T00:00:00.000Z', \
         '2026-01-01T00:00:00.000Z')",
    );
    site.db.exec(
        "INSERT INTO outbox (structure_id, message_id, recipients_json, subject, body_text, \
         status, next_attempt_at, created_at) VALUES (NULL, '<old.2@t>', \
         '[\"eng@dam.example.org\"]', 's', 'b', 'pending', '2026-01-01T00:00:00.000Z', \
         '2026-01-01T00:00:00.000Z')",
    );
    let (code, out) = check(&cfg);
    assert_eq!(code, 2, "{out}");
    assert!(
        out.contains("\nCRITICAL: wall: an email waits for "),
        "{out}"
    );
    assert!(out.contains("(the mail path is broken)"), "{out}");
    assert!(
        out.contains("\nCRITICAL: a system email waits for "),
        "{out}"
    );
    assert!(out.contains("emails_pending=2"), "{out}");
}

#[test]
fn an_email_the_mail_server_refused_for_good_is_critical() {
    let test = "an_email_the_mail_server_refused_for_good_is_critical";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let Some(server) = SmtpServer::start(test, "plain", None) else {
        return;
    };
    // The test server answers 550 to recipients named `reject`: a permanent refusal.
    let text = SiteConfig {
        smtp: Some(plain_smtp(server.port, "5s", "100ms", "100ms")),
        rules: moved_rule(None),
        ..SiteConfig::default()
    }
    .toml()
    .replace("eng@dam.example.org", "reject@dam.example.org");
    let cfg = site.dir.path().join("damwatch.toml");
    std::fs::write(&cfg, text).unwrap();
    let mut d = site.start_with_reference(&cfg);
    drop_epoch(&site.drop, &wall(1, &[("001_002", 0.02)]));
    d.wait_for(
        Duration::from_secs(60),
        "the alert email was not refused",
        || {
            site.db
                .count("SELECT COUNT(*) FROM outbox WHERE status = 'failed'")
                == 1
        },
    );
    let (code, out) = check(&cfg);
    d.stop_ok();
    assert_eq!(code, 2, "{out}");
    assert!(
        out.contains("CRITICAL: wall: 1 email given up on (the mail server refused them)"),
        "{out}"
    );
    assert!(out.contains("emails_failed=1"), "{out}");
}

#[test]
fn status_shows_a_recipient_the_mail_server_refuses_while_the_others_get_the_emails() {
    let test = "status_shows_a_recipient_the_mail_server_refuses_while_the_others_get_the_emails";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let Some(server) = SmtpServer::start(test, "plain", None) else {
        return;
    };
    // Alarms to eng@ and to the safety officer, whose address the server refuses for good (the
    // test server answers 550 to the local part `reject`); warnings to eng@ only.
    let rules = "[[structure.rule]]\nname = \"moved-far\"\nmetric = \"offset\"\n\
                 level = \"alarm\"\nabove = 0.03\n"
        .to_string();
    let text = SiteConfig {
        smtp: Some(plain_smtp(server.port, "5s", "100ms", "100ms")),
        alarm_recipients: true,
        rules,
        ..SiteConfig::default()
    }
    .toml()
    .replace("safety@dam.example.org", "reject@dam.example.org");
    let cfg = site.dir.path().join("damwatch.toml");
    std::fs::write(&cfg, text).unwrap();
    let mut d = site.start_with_reference(&cfg);
    let db = &site.db;
    let sent = |n: i64| {
        move || {
            db.count("SELECT COUNT(*) FROM outbox WHERE status = 'sent' AND refused_to IS NOT NULL")
                == n
        }
    };
    // The alarm fires: delivered to eng@, refused for reject@.
    drop_epoch(&site.drop, &wall(1, &[("001_002", 0.04)]));
    d.wait_for(
        Duration::from_secs(60),
        "the alarm email was not sent",
        sent(1),
    );
    let table = status(&cfg);
    let line = table
        .lines()
        .find(|l| l.starts_with("  REFUSED"))
        .unwrap_or_else(|| panic!("no refused recipient in status:\n{table}"));
    assert!(line.contains("reject@dam.example.org (550"), "{line}");
    assert!(line.contains("the last email"), "{line}");
    assert!(
        !table.contains("eng@dam.example.org"),
        "eng@ got it:\n{table}"
    );
    // The monitoring system hears of it too.
    let (code, out) = check(&cfg);
    assert_eq!(code, 2, "the alarm fires: {out}");
    assert!(
        out.contains("WARNING: wall: recipient reject@dam.example.org (550"),
        "{out}"
    );
    // The alarm resolves: that email is refused too, and status counts both.
    drop_epoch(&site.drop, &wall(2, &[]));
    d.wait_for(
        Duration::from_secs(60),
        "the resolution email was not sent",
        sent(2),
    );
    d.stop_ok();
    let table = status(&cfg);
    assert!(
        table.contains("reject@dam.example.org (550") && table.contains("the last 2 emails"),
        "{table}"
    );
    let json = status_json(&cfg);
    let refused = &json["structures"][0]["recipients_refused"];
    assert_eq!(refused.as_array().map(Vec::len), Some(1), "{json}");
    assert_eq!(refused[0]["address"], "reject@dam.example.org");
    assert_eq!(refused[0]["emails"], 2);
}

/// `damwatch --config CONFIG status`, its standard output (it must succeed).
fn status(config: &Path) -> String {
    let o = Command::new(bin())
        .arg("--config")
        .arg(config)
        .arg("status")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// `damwatch --config CONFIG status --format json`, parsed.
fn status_json(config: &Path) -> serde_json::Value {
    let o = Command::new(bin())
        .arg("--config")
        .arg(config)
        .args(["status", "--format", "json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}
