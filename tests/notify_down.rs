#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `damwatch notify-down`, the command `damwatch-down.service` runs when systemd reports the
//! daemon failed (OnFailure=): the real binary, a real database left by a daemon killed in the
//! middle of a scan, and a real SMTP conversation with the loopback test server. The test plays
//! systemd by setting the `$MONITOR_*` variables it passes to an OnFailure= unit.

mod daemon_support;

use std::process::{Command, Output};
use std::time::Duration;

use daemon_support::{
    Site, SiteConfig, SmtpServer, bin, header, plain, plain_smtp, wait_until, wall,
};
use damwatch::simulate::{SimFormat, write_epoch};

fn notify_down(config: &std::path::Path, env: &[(&str, &str)]) -> Output {
    Command::new(bin())
        .arg("--config")
        .arg(config)
        .arg("notify-down")
        .env_remove("MONITOR_SERVICE_RESULT")
        .env_remove("MONITOR_EXIT_CODE")
        .env_remove("MONITOR_EXIT_STATUS")
        .env_remove("MONITOR_INVOCATION_ID")
        .env_remove("MONITOR_UNIT")
        .envs(env.iter().copied())
        .output()
        .unwrap()
}

#[test]
fn the_daemon_stopping_is_emailed_to_every_recipient_with_its_cause_and_the_file_in_hand() {
    let test =
        "the_daemon_stopping_is_emailed_to_every_recipient_with_its_cause_and_the_file_in_hand";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let Some(server) = SmtpServer::start(test, "plain", None) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig {
        smtp: Some(plain_smtp(server.port, "5s", "1s", "1s")),
        alarm_recipients: true,
        ..SiteConfig::default()
    });
    let mut d = site.start_with_reference(&cfg);
    // A dense scan (about 6.7 M points as LAZ: seconds of decoding), and the daemon killed
    // while it processes it, as the watchdog would kill a hung one.
    let mut dense = wall(1, &[]);
    dense.spacing_m = 0.003;
    let tmp = site.drop.join(".dense.laz.part");
    write_epoch(&dense, &tmp, SimFormat::Laz).unwrap();
    let dense_path = site.drop.join("2026-01-08T08-00.laz");
    std::fs::rename(&tmp, &dense_path).unwrap();
    d.wait_for(
        Duration::from_secs(60),
        "the dense scan's processing did not begin",
        || {
            site.db
                .count("SELECT COUNT(*) FROM file_attempts WHERE failed_epoch_id IS NULL")
                == 1
        },
    );
    d.signal("KILL");
    d.wait_for_exit(Duration::from_secs(10)).unwrap();
    assert_eq!(
        site.accepted(),
        1,
        "the dense scan was stored before the kill; the test needs a longer one"
    );

    let o = notify_down(
        &cfg,
        &[
            ("MONITOR_UNIT", "damwatch.service"),
            ("MONITOR_SERVICE_RESULT", "watchdog"),
            ("MONITOR_EXIT_CODE", "dumped"),
            ("MONITOR_EXIT_STATUS", "ABRT"),
            ("MONITOR_INVOCATION_ID", "5e1f0c2a9b"),
        ],
    );
    let said = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "{said}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        said.contains("250"),
        "the server's reply is printed: {said}"
    );
    assert!(wait_until(Duration::from_secs(10), || server.count() == 1));
    let (raw, envelope) = server.message(1);
    let rcpt = envelope.to_string();
    assert!(
        rcpt.contains("eng@dam.example.org") && rcpt.contains("safety@dam.example.org"),
        "every recipient, alarm list and warning list: {rcpt}"
    );
    let subject = header(&raw, "Subject");
    assert!(
        subject.starts_with("[SYSTEM] damwatch stopped on ")
            && subject.contains("nothing is monitored until it runs again"),
        "{subject}"
    );
    let body = plain(&raw);
    for want in [
        "systemd's watchdog killed it",
        "no alarm is sent for any structure: wall",
        "systemd restarts it by itself",
        // The file the dead run had in hand, from the database.
        "It was processing:",
        "2026-01-08T08-00.laz",
        // The last accepted scan, from the database.
        "wall: acquired 2026-01-01 08:00 UTC",
        "journalctl _SYSTEMD_INVOCATION_ID=5e1f0c2a9b",
    ] {
        assert!(body.contains(want), "{want:?} missing from:\n{body}");
    }

    // The last failure, when systemd gives up restarting.
    let o = notify_down(
        &cfg,
        &[
            ("MONITOR_SERVICE_RESULT", "start-limit-hit"),
            ("MONITOR_EXIT_CODE", "exited"),
            ("MONITOR_EXIT_STATUS", "0"),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(wait_until(Duration::from_secs(10), || server.count() == 2));
    let (raw, _) = server.message(2);
    assert!(
        header(&raw, "Subject").contains("is not restarted"),
        "{}",
        header(&raw, "Subject")
    );
    let body = plain(&raw);
    assert!(
        body.contains("it stays stopped until someone starts it"),
        "{body}"
    );
    assert!(body.contains("journalctl -u damwatch.service"), "{body}");

    // No server: a non-zero exit that says so (systemd then shows damwatch-down failed too).
    drop(server);
    let o = notify_down(&cfg, &[("MONITOR_SERVICE_RESULT", "signal")]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("the email that damwatch.service stopped was not sent to"),
        "{err}"
    );
}
