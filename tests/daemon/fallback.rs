#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `[smtp.fallback]`: an email the first relay does not accept goes through the second one at
//! once, and that the first relay is broken is said (the outbox row, `status --check`,
//! `test-email`), so that it is repaired before the second one fails too. The real binary, a
//! real SQLite file, and real SMTP conversations with the loopback test server: the first
//! relay is a port where nothing listens.

use crate::daemon_support;

use std::process::Command;
use std::time::Duration;

use daemon_support::{
    Site, SiteConfig, SmtpServer, bin, drop_epoch, header, moved_rule, plain, plain_smtp,
    wait_until, wall,
};

/// `damwatch --config CONFIG ARGS...`, run to its end.
fn damwatch(config: &std::path::Path, args: &[&str]) -> std::process::Output {
    Command::new(bin())
        .arg("--config")
        .arg(config)
        .args(args)
        .output()
        .unwrap()
}

/// A loopback port where nothing listens (bound, then released).
fn dead_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

#[test]
fn an_email_the_first_relay_does_not_take_goes_through_the_fallback_and_that_is_said() {
    let test = "an_email_the_first_relay_does_not_take_goes_through_the_fallback_and_that_is_said";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let Some(server) = SmtpServer::start(test, "plain", None) else {
        return;
    };
    let dead = dead_port();
    let cfg = site.write_config(&SiteConfig {
        smtp: Some(format!(
            "{}[smtp.fallback]\nhost = \"127.0.0.1\"\nport = {}\ntls = \"none\"\n",
            plain_smtp(dead, "2s", "200ms", "1s"),
            server.port
        )),
        rules: moved_rule(None),
        ..SiteConfig::default()
    });
    let mut d = site.start_with_reference(&cfg);
    drop_epoch(&site.drop, &wall(1, &[("001_002", 0.02)]));
    // The alert arrives at the fallback at the first attempt (connection refused is
    // immediate), not after the retries of the first relay.
    assert!(
        wait_until(Duration::from_secs(60), || server.count() == 1),
        "no email at the fallback relay; log:\n{}",
        d.log_text()
    );
    let (raw, _) = server.message(1);
    assert!(
        header(&raw, "Subject").contains("wall"),
        "{}",
        header(&raw, "Subject")
    );
    assert!(plain(&raw).contains("001_002"));
    assert!(
        wait_until(Duration::from_secs(10), || site.db.count(
            "SELECT COUNT(*) FROM outbox WHERE status = 'sent' AND sent_via = 'fallback' \
             AND attempts = 1 AND last_error LIKE '%127.0.0.1:%'"
        ) == 1),
        "the row records the fallback and the first relay's failure: {:?}",
        site.db
            .rows("SELECT status, sent_via, attempts, last_error FROM outbox")
    );
    let log = d.log_text();
    assert!(
        log.contains("email sent through the fallback relay"),
        "{log}"
    );

    // The site's monitoring hears that the first relay is broken.
    let o = damwatch(&cfg, &["status", "--check"]);
    let out = String::from_utf8_lossy(&o.stdout);
    // WARNING (1) at least: the moved warning fires too; nothing critical.
    assert_eq!(o.status.code(), Some(1), "{out}");
    assert!(
        out.contains("\nWARNING: the last email (sent ")
            && out.contains("went through the fallback relay: the first relay failed: ")
            && out.contains(&format!("127.0.0.1:{dead}")),
        "{out}"
    );
    // And `damwatch status` says it on its own line.
    let o = damwatch(&cfg, &["status"]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{out}");
    assert!(
        out.lines().any(|l| l.starts_with("last email ")
            && l.contains("through the FALLBACK relay: the first relay failed: ")),
        "{out}"
    );
    d.stop_ok();

    // test-email tries each relay on its own: the fallback's is accepted, the first relay's
    // failure fails the command.
    let o = damwatch(&cfg, &["test-email", "--to", "eng@dam.example.org"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains(&format!(
            "through the first relay (127.0.0.1:{dead}) not sent"
        )) && err.contains(&format!(
            "through the fallback relay (127.0.0.1:{}) accepted",
            server.port
        )),
        "{err}"
    );
    assert!(wait_until(Duration::from_secs(10), || server.count() == 2));

    // Both relays down: test-email names each relay's own keys in its advice...
    let port = server.port;
    drop(server);
    let o = damwatch(&cfg, &["test-email", "--to", "eng@dam.example.org"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!(
            "127.0.0.1:{dead} could not be reached: check smtp.host and smtp.port"
        )) && err.contains(&format!(
            "127.0.0.1:{port} could not be reached: check smtp.fallback.host and smtp.fallback.port"
        )),
        "{err}"
    );
    // ...and an alert waits, with both failures, and is retried.
    let mut d = site.start(&cfg);
    // Another field moves too: a new transition, so a new email.
    drop_epoch(
        &site.drop,
        &wall(2, &[("001_002", 0.02), ("001_003", 0.02)]),
    );
    d.wait_for(
        Duration::from_secs(60),
        "the second alert did not fail at both relays",
        || {
            site.db.count(
                "SELECT COUNT(*) FROM outbox WHERE status = 'pending' AND attempts >= 1 \
                 AND last_error LIKE '%(the fallback); the first relay failed at connect%'",
            ) == 1
        },
    );
    d.stop_ok();
}
