#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The real daemon with a real SMTP server on loopback (tests/smtp/server.py in its own venv):
//! an alert email queued while the server is down survives a daemon restart and is delivered
//! exactly once when the server comes back.

use crate::daemon_support;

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

// The notifier's decisions, one delivery pass at a time ([`deliver_due`]), with a real outbox
// in a real SQLite file and the loopback server. server.py answers `550 5.1.1` to the local
// part `reject` and `451 4.3.0` to `tempfail`, and `535` to a wrong password.

use damwatch::alert::smtp::TlsMode;
use damwatch::daemon::notifier::deliver_due;
use damwatch::store::Store;

use daemon_support::{client_config as notifier_smtp, client_mailer as notifier_mailer};

/// A store in `dir` with one pending email to `to`, due now; returns the store.
async fn one_queued(dir: &Path, to: &[&str], message_id: &str) -> Store {
    let store = Store::open(&dir.join("damwatch.db")).await.unwrap();
    let now = damwatch::store::now();
    sqlx::query(
        "INSERT INTO outbox (message_id, recipients_json, subject, body_text, next_attempt_at, \
         created_at) VALUES (?, ?, '[ALARM] wall: 1 field firing', 'F1 moved', ?, ?)",
    )
    .bind(message_id)
    .bind(serde_json::to_string(to).unwrap())
    .bind(&now)
    .bind(&now)
    .execute(store.pool())
    .await
    .unwrap();
    store
}

type OutboxRow = (String, i64, Option<String>, Option<String>, Option<String>);

async fn the_row(store: &Store) -> OutboxRow {
    sqlx::query_as("SELECT status, attempts, last_error, pending_to, refused_to FROM outbox")
        .fetch_one(store.pool())
        .await
        .unwrap()
}

/// Makes the row due again at once (instead of waiting out the backoff).
async fn due_now(store: &Store) {
    sqlx::query("UPDATE outbox SET next_attempt_at = ?")
        .bind(damwatch::store::now())
        .execute(store.pool())
        .await
        .unwrap();
}

#[tokio::test]
async fn a_recipient_refused_for_good_does_not_stop_the_others() {
    let Some(server) = SmtpServer::start("refused_recipient", "plain", None) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let store = one_queued(
        dir.path(),
        &[
            "eng@dam.example.org",
            "reject@dam.example.org",
            "safety@dam.example.org",
        ],
        "<damwatch.wall.1.0@dam.example.org>",
    )
    .await;
    let mailer = notifier_mailer(&notifier_smtp(server.port, TlsMode::None));
    assert_eq!(deliver_due(&store, &mailer).await.unwrap(), 1);
    assert_eq!(server.count(), 1);
    let (raw, meta) = server.message(1);
    assert_eq!(
        meta["rcpt_tos"],
        serde_json::json!(["eng@dam.example.org", "safety@dam.example.org"])
    );
    assert!(String::from_utf8_lossy(&raw).contains("<damwatch.wall.1.0@dam.example.org>"));
    let (status, attempts, last_error, pending, refused) = the_row(&store).await;
    assert_eq!((status.as_str(), attempts, pending), ("sent", 1, None));
    let last_error = last_error.unwrap();
    assert!(
        last_error.contains("reject@dam.example.org") && last_error.contains("550"),
        "{last_error}"
    );
    assert!(refused.unwrap().contains("reject@dam.example.org (550"));
}

#[tokio::test]
async fn a_recipient_refused_for_now_is_retried_alone() {
    let Some(server) = SmtpServer::start("tempfail_recipient", "plain", None) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let store = one_queued(
        dir.path(),
        &["eng@dam.example.org", "tempfail@dam.example.org"],
        "<damwatch.wall.2.0@dam.example.org>",
    )
    .await;
    let mailer = notifier_mailer(&notifier_smtp(server.port, TlsMode::None));
    assert_eq!(deliver_due(&store, &mailer).await.unwrap(), 0);
    assert_eq!(server.count(), 1, "the accepted recipient got it at once");
    assert_eq!(
        server.message(1).1["rcpt_tos"],
        serde_json::json!(["eng@dam.example.org"])
    );
    let (status, attempts, last_error, pending, _) = the_row(&store).await;
    assert_eq!((status.as_str(), attempts), ("pending", 1));
    assert_eq!(pending.as_deref(), Some(r#"["tempfail@dam.example.org"]"#));
    assert!(last_error.unwrap().contains("451"));

    // The retry offers the email to the refused recipient only: eng gets no second copy.
    due_now(&store).await;
    deliver_due(&store, &mailer).await.unwrap();
    assert_eq!(server.count(), 1);
    let (status, attempts, _, pending, _) = the_row(&store).await;
    assert_eq!((status.as_str(), attempts), ("pending", 2));
    assert_eq!(pending.as_deref(), Some(r#"["tempfail@dam.example.org"]"#));
}

#[tokio::test]
async fn login_and_certificate_failures_are_retried_until_fixed() {
    const PW: &str = "the new password";
    let Some(server) =
        SmtpServer::start("login_retried", "starttls", Some(&format!("damwatch:{PW}")))
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let message_id = "<damwatch.wall.3.0@dam.example.org>";
    let store = one_queued(dir.path(), &["eng@dam.example.org"], message_id).await;
    let old = dir.path().join("old-password");
    let new = dir.path().join("new-password");
    std::fs::write(&old, "the old password\n").unwrap();
    std::fs::write(&new, format!("{PW}\n")).unwrap();
    let mut c = notifier_smtp(server.port, TlsMode::Starttls);
    c.username = Some("damwatch".into());

    // A certificate the client does not trust (as after the server's certificate changed).
    c.ca_file = Some(server.path("other-ca.pem"));
    c.password_file = Some(new.clone());
    deliver_due(&store, &notifier_mailer(&c)).await.unwrap();
    let (status, attempts, last_error, _, _) = the_row(&store).await;
    assert_eq!(
        (status.as_str(), attempts),
        ("pending", 1),
        "{last_error:?}"
    );

    // A rotated password: 535, still pending.
    c.ca_file = Some(server.path("ca.pem"));
    c.password_file = Some(old);
    due_now(&store).await;
    deliver_due(&store, &notifier_mailer(&c)).await.unwrap();
    let (status, attempts, last_error, _, _) = the_row(&store).await;
    assert_eq!((status.as_str(), attempts), ("pending", 2));
    assert!(last_error.unwrap().contains("535"));
    assert_eq!(server.count(), 0);

    // Fixed: delivered once, with the Message-ID it was queued with.
    c.password_file = Some(new);
    due_now(&store).await;
    assert_eq!(deliver_due(&store, &notifier_mailer(&c)).await.unwrap(), 1);
    assert_eq!(the_row(&store).await.0, "sent");
    assert_eq!(server.count(), 1);
    assert!(String::from_utf8_lossy(&server.message(1).0).contains(message_id));
}

#[tokio::test]
async fn an_email_every_recipient_refuses_for_good_is_marked_failed() {
    let Some(server) = SmtpServer::start("all_refused", "plain", None) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let store = one_queued(
        dir.path(),
        &["reject@dam.example.org"],
        "<damwatch.wall.4.0@dam.example.org>",
    )
    .await;
    let mailer = notifier_mailer(&notifier_smtp(server.port, TlsMode::None));
    assert_eq!(deliver_due(&store, &mailer).await.unwrap(), 0);
    let (status, attempts, last_error, _, _) = the_row(&store).await;
    assert_eq!((status.as_str(), attempts), ("failed", 1));
    let last_error = last_error.unwrap();
    assert!(
        last_error.contains("reject@dam.example.org") && last_error.contains("550"),
        "{last_error}"
    );
    assert_eq!(server.count(), 0);
}
