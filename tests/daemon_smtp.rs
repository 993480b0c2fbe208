#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The real daemon with a real SMTP server on loopback (tests/smtp/server.py in its own venv):
//! an alert email queued while the server is down survives a daemon restart and is delivered
//! exactly once when the server comes back.

mod daemon_support;

use std::path::Path;
use std::time::Duration;

use daemon_support::{SiteConfig, SmtpServer, plain_smtp, query_rows, run_until};
use damwatch::config::Config;

async fn outbox(db: &Path) -> Vec<(String, i64, String)> {
    query_rows(
        db,
        "SELECT status, attempts, message_id FROM outbox ORDER BY id",
    )
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_email_queued_while_smtp_is_down_is_sent_once_after_it_returns() {
    let test = "an_email_queued_while_smtp_is_down_is_sent_once_after_it_returns";
    // The server is needed only later, but without a venv there is no point in the first half.
    if let Err(why) = daemon_support::python() {
        daemon_support::say_skipped(test, &why);
        return;
    }
    // A port nobody listens on (yet): bound and released, so connections are refused.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let dir = tempfile::tempdir().unwrap();
    let drop = dir.path().join("drop");
    std::fs::create_dir_all(&drop).unwrap();
    let cfg_path = SiteConfig {
        settle: "200ms",
        smtp: Some(plain_smtp(port, "2s", "100ms", "300ms")),
        field_size_m: 1.0,
        ..SiteConfig::default()
    }
    .write(dir.path());
    let config = Config::load(&cfg_path).unwrap();
    let db = dir.path().join("damwatch.db");
    // A corrupt epoch: its failure is a system alert, reported by one email.
    std::fs::write(drop.join("broken.las"), b"LASF broken").unwrap();

    // SMTP down: the row is queued and retried (at least 3 attempts), never marked sent.
    let held = run_until(&config, Duration::from_secs(20), || async {
        outbox(&db).await.first().is_some_and(|r| r.1 >= 3)
    })
    .await;
    assert!(held, "no retried outbox row: {:?}", outbox(&db).await);
    let rows = outbox(&db).await;
    assert_eq!(rows.len(), 1);
    assert_eq!(rows[0].0, "pending");

    // The server comes back while the daemon is stopped; the restarted daemon delivers.
    let server = SmtpServer::start_on(test, "plain", None, Some(port)).unwrap();
    let held = run_until(&config, Duration::from_secs(20), || {
        let n = server.count();
        async move { n >= 1 }
    })
    .await;
    assert!(held, "not delivered after the server returned");
    // Once more, for longer than several retry periods (300 ms): still exactly one.
    run_until(&config, Duration::from_millis(1500), || async { false }).await;
    assert_eq!(server.count(), 1);
    let rows = outbox(&db).await;
    assert_eq!(rows[0].0, "sent");
    let raw = server.message(1).0;
    let text = String::from_utf8_lossy(&raw);
    assert!(text.contains(&rows[0].2), "the stored Message-ID was sent");
}
