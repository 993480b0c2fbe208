#![allow(clippy::unwrap_used, clippy::expect_used)]
//! When the database refuses an epoch (here: a trigger that aborts every new epoch row, as a
//! full disk or a damaged file would), nothing can be recorded and no alert can go through
//! the outbox. The real `damwatch run` binary then keeps the file and retries it, emails the
//! recipients directly that monitoring is interrupted once the retry failed too (once, not at
//! every retry), and emails again when the epoch goes through.

use crate::daemon_support;

use std::time::Duration;

use daemon_support::{Site, SiteConfig, drop_epoch, eml_files, header, plain, wall};

/// Runs `sql` on the site's database with a writable connection of its own.
fn execute(db: &std::path::Path, sql: &str) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", db.display()))
            .await
            .unwrap();
        sqlx::raw_sql(sqlx::AssertSqlSafe(sql.to_string()))
            .execute(&pool)
            .await
            .unwrap();
        pool.close().await;
    });
}

#[test]
fn a_database_that_refuses_epochs_is_reported_directly_and_its_recovery_too() {
    let test = "a_database_that_refuses_epochs_is_reported_directly_and_its_recovery_too";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // Rescans every second: the kept file is retried every second.
    let cfg = site.write_config(&SiteConfig::default());
    let outbox = &site.outbox;
    let db_path = site.dir.path().join("damwatch.db");
    let mut d = site.start_with_reference(&cfg);

    execute(
        &db_path,
        "CREATE TRIGGER refuse_epochs BEFORE INSERT ON epochs \
         BEGIN SELECT RAISE(ABORT, 'injected: database or disk is full'); END;",
    );
    let file = drop_epoch(&site.drop, &wall(1, &[]));
    d.wait_for(Duration::from_secs(60), "no interruption email", || {
        !eml_files(outbox).is_empty()
    });
    let m = &eml_files(outbox)[0];
    let subject = header(m, "Subject");
    assert!(
        subject.contains("[SYSTEM] wall: monitoring interrupted"),
        "{subject}"
    );
    let body = plain(m);
    assert!(
        body.contains("injected: database or disk is full"),
        "{body}"
    );
    let name = file.file_name().unwrap().to_string_lossy().to_string();
    assert!(body.contains(&name), "names the file: {body}");
    assert!(header(m, "To").contains("eng@dam.example.org"));
    // Retried at every rescan (each fails and is logged), but emailed once: three more
    // seconds are three more failures and no second email.
    std::thread::sleep(Duration::from_secs(3));
    assert_eq!(eml_files(outbox).len(), 1);
    assert_eq!(site.accepted(), 1);
    let failures = d.log_text().matches("epoch not processed").count();
    assert!(failures >= 2, "retried: {failures} failures logged");
    assert!(file.exists(), "the file is kept for the retries");

    // Repaired: the next retry stores the epoch, and the recipients hear of it.
    execute(&db_path, "DROP TRIGGER refuse_epochs");
    d.wait_for(
        Duration::from_secs(60),
        "epoch not stored after the repair",
        || site.accepted() == 2 && eml_files(outbox).len() == 2,
    );
    d.stop_ok();
    let resumed = eml_files(outbox)
        .into_iter()
        .find(|m| header(m, "Subject").contains("monitoring resumed"))
        .expect("a resumed email");
    assert!(plain(&resumed).contains(&name));
}

#[test]
fn failing_periodic_checks_are_reported_directly_and_their_recovery_too() {
    let test = "failing_periodic_checks_are_reported_directly_and_their_recovery_too";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // Time-driven checks every 200 ms (a tenth of expect_every).
    let cfg = site.write_config(&SiteConfig {
        expect_every: Some("2s"),
        ..SiteConfig::default()
    });
    let outbox = &site.outbox;
    let db_path = site.dir.path().join("damwatch.db");
    let mut d = site.start_with_reference(&cfg);
    let with = |part: &str| {
        eml_files(outbox)
            .into_iter()
            .filter(|m| header(m, "Subject").contains(part))
            .count()
    };
    // The checks read the silences; without that table every check fails.
    execute(&db_path, "ALTER TABLE silences RENAME TO silences_gone");
    d.wait_for(Duration::from_secs(60), "no email about the checks", || {
        with("the periodic checks fail") == 1
    });
    let m = eml_files(outbox)
        .into_iter()
        .find(|m| header(m, "Subject").contains("the periodic checks fail"))
        .unwrap();
    assert!(
        plain(&m).contains("silences"),
        "names the error: {}",
        plain(&m)
    );
    // A second of checks (five more failures): still one email.
    std::thread::sleep(Duration::from_secs(1));
    assert_eq!(with("the periodic checks fail"), 1);

    execute(&db_path, "ALTER TABLE silences_gone RENAME TO silences");
    d.wait_for(
        Duration::from_secs(60),
        "no email about the recovery",
        || with("the periodic checks work again") == 1,
    );
    d.stop_ok();
}
