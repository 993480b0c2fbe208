#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `damwatch notify-down`, the command `damwatch-down.service` runs when systemd reports the
//! daemon failed (OnFailure=): the real binary, a real database left by a daemon killed in the
//! middle of a scan, and a real SMTP conversation with the loopback test server. The test plays
//! systemd by setting the `$MONITOR_*` variables it passes to an OnFailure= unit.

use crate::daemon_support;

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
        .env_remove("STATE_DIRECTORY")
        .envs(env.iter().copied())
        .output()
        .unwrap()
}

/// A site with its reference, the loopback SMTP server, and a configuration that sends there
/// with both recipient lists; `None` (said) when the test skips.
fn site_and_server(test: &str) -> Option<(Site, SmtpServer, std::path::PathBuf)> {
    let site = Site::new(test, &wall(0, &[]))?;
    let server = SmtpServer::start(test, "plain", None)?;
    let cfg = site.write_config(&SiteConfig {
        smtp: Some(plain_smtp(server.port, "5s", "1s", "1s")),
        alarm_recipients: true,
        ..SiteConfig::default()
    });
    Some((site, server, cfg))
}

#[test]
fn the_daemon_stopping_is_emailed_to_every_recipient_with_its_cause_and_the_file_in_hand() {
    let test =
        "the_daemon_stopping_is_emailed_to_every_recipient_with_its_cause_and_the_file_in_hand";
    let Some((site, server, cfg)) = site_and_server(test) else {
        return;
    };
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

/// `damwatch run --config CONFIG` once, to its end: (exit status, standard error).
fn run_once(config: &std::path::Path) -> (Option<i32>, String) {
    let o = Command::new(bin())
        .arg("--config")
        .arg(config)
        .arg("run")
        .output()
        .unwrap();
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn a_configuration_that_cannot_be_used_fails_the_start_at_once_and_is_emailed_all_the_same() {
    let test =
        "a_configuration_that_cannot_be_used_fails_the_start_at_once_and_is_emailed_all_the_same";
    let Some((site, server, cfg)) = site_and_server(test) else {
        return;
    };
    // systemd's StateDirectory=, where the daemon keeps the configuration it started with.
    let state = site.dir.path().join("state");
    std::fs::create_dir(&state).unwrap();
    let state_env = ("STATE_DIRECTORY", state.to_str().unwrap());
    let copy = state.join(damwatch::last_good::FILE_NAME);
    let mut d = daemon_support::Daemon::start_with_env(
        &cfg,
        &site.dir.path().join("daemon.log"),
        &[state_env],
    );
    d.wait_for(
        Duration::from_secs(60),
        "the reference was not accepted, or the configuration not saved",
        || site.accepted() == 1 && copy.is_file(),
    );
    d.stop_ok();
    let good = std::fs::read_to_string(&cfg).unwrap();
    assert!(
        std::fs::read_to_string(&copy).unwrap().ends_with(&good),
        "the copy holds the file as it was"
    );

    // An edit with a typo, then a restart: the start fails with EX_CONFIG (78), which
    // damwatch.service's RestartPreventExitStatus= names, and the message names the file.
    std::fs::write(&cfg, good.replace("field_size", "feld_size")).unwrap();
    let (code, err) = run_once(&cfg);
    assert_eq!(code, Some(78), "{err}");
    assert!(
        err.contains(&cfg.display().to_string()) && err.contains("feld_size"),
        "{err}"
    );
    assert!(
        std::fs::read_to_string(&copy).unwrap().ends_with(&good),
        "a start that failed does not replace the copy"
    );

    // The site's monitoring: the daemon is down (CRITICAL), and the configuration is said.
    let o = Command::new(bin())
        .arg("--config")
        .arg(&cfg)
        .args(["status", "--check"])
        .env(state_env.0, state_env.1)
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(2), "{out}");
    assert!(
        out.contains("\nWARNING: the configuration cannot be used: ")
            && out.contains("feld_size")
            && out.contains("\nCRITICAL: daemon stopped"),
        "{out}"
    );

    // What damwatch-down.service then runs: the email goes to the recipients of the
    // configuration the daemon last started with, and says what is wrong.
    let failed = [
        ("MONITOR_SERVICE_RESULT", "exit-code"),
        ("MONITOR_EXIT_CODE", "exited"),
        ("MONITOR_EXIT_STATUS", "78"),
        state_env,
    ];
    let o = notify_down(&cfg, &failed);
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(wait_until(Duration::from_secs(10), || server.count() == 1));
    let (raw, envelope) = server.message(1);
    let rcpt = envelope.to_string();
    assert!(
        rcpt.contains("eng@dam.example.org") && rcpt.contains("safety@dam.example.org"),
        "{rcpt}"
    );
    assert!(
        header(&raw, "Subject").contains("is not restarted"),
        "systemd does not restart a start that failed with 78: {}",
        header(&raw, "Subject")
    );
    let body = plain(&raw);
    for want in [
        "it exited with status 78: its configuration cannot be used",
        "it stays stopped until the file is corrected",
        "The configuration cannot be used: ",
        "feld_size",
        "damwatch check-config",
        "the configuration the daemon last started with",
        damwatch::last_good::FILE_NAME,
    ] {
        assert!(body.contains(want), "{want:?} missing from:\n{body}");
    }

    // The file removed altogether: the same.
    std::fs::remove_file(&cfg).unwrap();
    let (code, err) = run_once(&cfg);
    assert_eq!(code, Some(78), "{err}");
    let o = notify_down(&cfg, &failed);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(wait_until(Duration::from_secs(10), || server.count() == 2));
    let body = plain(&server.message(2).0);
    assert!(body.contains("cannot read the configuration"), "{body}");

    // No copy either (a daemon that never started): a failure that says so.
    let empty = site.dir.path().join("empty-state");
    std::fs::create_dir(&empty).unwrap();
    let o = notify_down(
        &cfg,
        &[
            ("MONITOR_SERVICE_RESULT", "exit-code"),
            ("STATE_DIRECTORY", empty.to_str().unwrap()),
        ],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("no configuration the daemon last started with was found")
            && err.contains("nobody can be told that damwatch stopped"),
        "{err}"
    );
    assert_eq!(server.count(), 2);
}
