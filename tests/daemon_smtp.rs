#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The real daemon with a real SMTP server on loopback (tests/smtp/server.py in its own venv):
//! an alert email queued while the server is down survives a daemon restart and is delivered
//! exactly once when the server comes back.

mod smtp_support;

use std::path::Path;
use std::time::{Duration, Instant};

use damwatch::config::Config;
use smtp_support::SmtpServer;

async fn outbox(db: &Path) -> Vec<(String, i64, String)> {
    // Read-only and without migrations: the daemon owns the schema, and a second migrator
    // racing it at start-up would be the test's fault, not the daemon's. Before the daemon
    // created the tables the answer is "nothing yet".
    if !db.exists() {
        return Vec::new();
    }
    let url = format!("sqlite://{}?mode=ro", db.display());
    let Ok(pool) = sqlx::SqlitePool::connect(&url).await else {
        return Vec::new();
    };
    let rows: Vec<(String, i64, String)> =
        sqlx::query_as("SELECT status, attempts, message_id FROM outbox ORDER BY id")
            .fetch_all(&pool)
            .await
            .unwrap_or_default();
    pool.close().await;
    rows
}

/// Runs the daemon until `until` holds or `limit` passes.
async fn run_until<F, Fut>(config: &Config, limit: Duration, until: F) -> bool
where
    F: Fn() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let cfg = config.clone();
    let daemon = tokio::spawn(async move {
        damwatch::daemon::run(cfg, async {
            let _ = rx.await;
        })
        .await
    });
    let start = Instant::now();
    let mut ok = false;
    while start.elapsed() < limit {
        if until().await {
            ok = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let _ = tx.send(());
    if let Err(e) = daemon.await.unwrap() {
        panic!("the daemon stopped with an error: {e:#}");
    }
    ok
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_email_queued_while_smtp_is_down_is_sent_once_after_it_returns() {
    let test = "an_email_queued_while_smtp_is_down_is_sent_once_after_it_returns";
    // The server is needed only later, but without a venv there is no point in the first half.
    if let Err(why) = smtp_support::python() {
        smtp_support::say_skipped(test, &why);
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
    let cfg_path = dir.path().join("damwatch.toml");
    std::fs::write(
        &cfg_path,
        format!(
            r#"
version = 1
[store]
path = "damwatch.db"
[daemon]
settle = "200ms"
rescan_every = "1s"
[smtp]
host = "127.0.0.1"
port = {port}
tls = "none"
from = "damwatch <damwatch@dam.example.org>"
timeout = "2s"
  [smtp.retry]
  initial = "100ms"
  max = "300ms"
[[structure]]
name = "wall"
drop = "drop"
surface = "concrete"
field_size = 1.0
  [structure.recipients]
  warning = ["eng@dam.example.org"]
"#
        ),
    )
    .unwrap();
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
