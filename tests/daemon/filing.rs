#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Where the real daemon (`damwatch::daemon::run`, a temp drop folder, a real SQLite file)
//! files what it processed: nothing in `archive/` or `quarantine/` is ever replaced (a scanner
//! that exports under a fixed name), a file whose content was stored before is filed as its
//! epoch was, and a file replaced while its epoch was stored is left to be processed.

use crate::daemon_support;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use daemon_support::{
    InProcess, SiteConfig, drop_epoch_as as drop_as, las_works, query_rows, wall,
};
use damwatch::config::Config;
use damwatch::simulate::{SimFormat, SimSpec, write_epoch};

struct Site {
    _dir: tempfile::TempDir,
    db: PathBuf,
    drop: PathBuf,
    config: Config,
}

/// A site with `daemon` as more `[daemon]` keys.
fn site(daemon: &str) -> Site {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let drop = root.join("drop");
    std::fs::create_dir_all(&drop).unwrap();
    let cfg_path = SiteConfig {
        settle: "200ms",
        smtp: None,
        daemon,
        ..SiteConfig::default()
    }
    .write(&root);
    Site {
        config: Config::load(&cfg_path).unwrap(),
        db: root.join("damwatch.db"),
        drop,
        _dir: dir,
    }
}

/// Polls `cond` every 50 ms for up to `limit`; true when it held.
async fn until(limit: Duration, mut cond: impl AsyncFnMut() -> bool) -> bool {
    let start = Instant::now();
    while start.elapsed() < limit {
        if cond().await {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    cond().await
}

async fn accepted(db: &Path) -> usize {
    let r: Vec<(i64,)> = query_rows(db, "SELECT id FROM epochs WHERE status = 'accepted'").await;
    r.len()
}

fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|r| {
            r.filter_map(Result::ok)
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scans_exported_under_one_name_are_all_archived_and_the_reference_stays_for_c2c() {
    let s = site("on_done = \"archive\"\n");
    let archive = s.drop.join("archive");
    let specs = [
        wall(0, &[]),
        wall(1, &[("001_002", 0.05)]),
        wall(2, &[("001_002", 0.06)]),
    ];
    let first = s.drop.join("scan.las");
    write_epoch(&specs[0], &s.drop.join(".probe.las"), SimFormat::Las).unwrap();
    if !las_works(
        "scans_exported_under_one_name_are_all_archived_and_the_reference_stays_for_c2c",
        &s.drop.join(".probe.las"),
    ) {
        return;
    }
    std::fs::remove_file(s.drop.join(".probe.las")).unwrap();
    let daemon = InProcess::start(&s.config);
    let mut contents = Vec::new();
    for (k, spec) in specs.iter().enumerate() {
        let p = drop_as(&s.drop, "scan.las", spec);
        contents.push(std::fs::read(&p).unwrap());
        // The sidecar goes with it.
        std::fs::write(
            s.drop.join("scan.las.json"),
            format!(r#"{{"notes": "scan {k}"}}"#),
        )
        .unwrap();
        let db = s.db.clone();
        let gone = until(Duration::from_secs(60), async || {
            accepted(&db).await == k + 1 && !first.exists()
        })
        .await;
        assert!(gone, "scan {k} was not accepted and archived within 60 s");
    }
    daemon.stop().await;

    let ids: Vec<(i64, String)> = query_rows(
        &s.db,
        "SELECT id, notes FROM epochs WHERE status = 'accepted' ORDER BY id",
    )
    .await;
    assert_eq!(ids.len(), 3, "{ids:?}");
    // The first keeps its name; the others get their epoch id before the extension.
    let expect = [
        "scan.las".to_string(),
        format!("scan.epoch-{}.las", ids[1].0),
        format!("scan.epoch-{}.las", ids[2].0),
    ];
    for (k, name) in expect.iter().enumerate() {
        let bytes = std::fs::read(archive.join(name)).unwrap();
        assert!(bytes == contents[k], "archive/{name} is not scan {k}");
        let side = std::fs::read_to_string(archive.join(format!("{name}.json"))).unwrap();
        assert!(side.contains(&format!("scan {k}")), "{name}.json: {side}");
    }
    assert_eq!(names(&archive).len(), 6, "{:?}", names(&archive));
    // The reference's file is still there, so the last epoch's changed field got its C2C.
    let c2c: Vec<(i64,)> = query_rows(
        &s.db,
        "SELECT c.epoch_id FROM comparisons c WHERE c.against = 'reference' \
         AND c.c2c_points IS NOT NULL ORDER BY c.epoch_id",
    )
    .await;
    assert!(
        c2c.iter().any(|(e,)| *e == ids[2].0),
        "no C2C in the third epoch: {c2c:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_file_already_stored_is_filed_as_its_epoch_was() {
    let test = "a_file_already_stored_is_filed_as_its_epoch_was";
    let s = site("");
    let good = drop_as(&s.drop, "scan.las", &wall(0, &[]));
    if !las_works(test, &good) {
        return;
    }
    let bad = s.drop.join("bad.las");
    std::fs::write(&bad, b"LASF not a point cloud").unwrap();
    let quarantine = s.drop.join("quarantine");
    let daemon = InProcess::start(&s.config);
    let db = s.db.clone();
    let q = quarantine.clone();
    let done = until(Duration::from_secs(60), async || {
        accepted(&db).await == 1 && q.join("bad.las").exists()
    })
    .await;
    assert!(
        done,
        "the scan was not accepted and the bad file quarantined"
    );
    daemon.stop().await;
    assert!(good.exists(), "on_done = keep keeps it");
    let rows: Vec<(i64, String)> =
        query_rows(&s.db, "SELECT id, status FROM epochs ORDER BY id").await;
    assert_eq!(rows.len(), 2, "{rows:?}");

    // As after a crash between the commit and the move (or the operator moving it back): the
    // failed file is in the drop folder again, and the accepted one is due for the archive.
    std::fs::rename(quarantine.join("bad.las"), &bad).unwrap();
    std::fs::remove_file(quarantine.join("bad.las.error.txt")).unwrap();
    let archive_cfg = SiteConfig {
        settle: "200ms",
        smtp: None,
        daemon: "on_done = \"archive\"\n",
        ..SiteConfig::default()
    }
    .write(s.db.parent().unwrap());
    let config = Config::load(&archive_cfg).unwrap();
    let daemon = InProcess::start(&config);
    let (g, b) = (good.clone(), bad.clone());
    let moved = until(Duration::from_secs(30), async || !g.exists() && !b.exists()).await;
    daemon.stop().await;
    assert!(moved, "left in the drop folder: {:?}", names(&s.drop));
    let failed_id = rows.iter().find(|r| r.1 == "failed").unwrap().0;
    let note = std::fs::read_to_string(quarantine.join("bad.las.error.txt")).unwrap();
    assert!(
        note.contains(&format!(
            "the same content as epoch {failed_id}, which failed: "
        )),
        "{note}"
    );
    assert!(s.drop.join("archive").join("scan.las").is_file());
    // Nothing new stored.
    let again: Vec<(i64, String)> =
        query_rows(&s.db, "SELECT id, status FROM epochs ORDER BY id").await;
    assert_eq!(again, rows);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_renamed_into_place_while_the_last_one_is_stored_is_processed_not_archived() {
    let test = "a_scan_renamed_into_place_while_the_last_one_is_stored_is_processed_not_archived";
    let s = site("on_done = \"archive\"\n");
    // Denser than the other walls (150 000 points), so that reading it takes long enough to
    // take the lock below meanwhile.
    let dense = |k| SimSpec {
        spacing_m: 0.02,
        ..wall(k, &[])
    };
    let path = drop_as(&s.drop, "scan.las", &dense(0));
    if !las_works(test, &path) {
        return;
    }
    // The next scan, ready to be renamed into place.
    let next_tmp = s.drop.join(".next.part");
    write_epoch(&dense(1), &next_tmp, SimFormat::Las).unwrap();
    let next = std::fs::read(&next_tmp).unwrap();
    let daemon = InProcess::start(&s.config);
    // Once the daemon has begun the file (its attempt is recorded), hold the database's write
    // lock, so that the epoch, read and checked meanwhile, waits to be stored; then rename the
    // next scan into place and let the transaction go.
    let start = Instant::now();
    let url = format!("sqlite://{}", s.db.display());
    let pool = loop {
        assert!(start.elapsed() < Duration::from_secs(30), "no database");
        if s.db.exists()
            && let Ok(p) = sqlx::SqlitePool::connect(&url).await
        {
            break p;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    };
    let mut lock = pool.acquire().await.unwrap();
    loop {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "the file was not begun"
        );
        let n: Result<i64, _> = sqlx::query_scalar("SELECT COUNT(*) FROM file_attempts")
            .fetch_one(&mut *lock)
            .await;
        if n.is_ok_and(|n| n > 0) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    sqlx::query("BEGIN IMMEDIATE")
        .execute(&mut *lock)
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_secs(4)).await;
    std::fs::rename(&next_tmp, &path).unwrap();
    sqlx::query("ROLLBACK").execute(&mut *lock).await.unwrap();
    drop(lock);
    pool.close().await;
    let db = s.db.clone();
    let p = path.clone();
    let both = until(Duration::from_secs(60), async || {
        accepted(&db).await == 2 && !p.exists()
    })
    .await;
    daemon.stop().await;
    assert!(
        both,
        "both scans were not accepted and archived: {:?}",
        names(&s.drop.join("archive"))
    );
    let archive = s.drop.join("archive");
    let ids: Vec<(i64,)> = query_rows(
        &s.db,
        "SELECT id FROM epochs WHERE status = 'accepted' ORDER BY id",
    )
    .await;
    // The first scan's file was replaced by the scanner's rename; the second, left in place
    // when the first's epoch was stored, was processed and then archived.
    assert_eq!(ids.len(), 2);
    assert_eq!(names(&archive), vec!["scan.las".to_string()]);
    assert!(std::fs::read(archive.join("scan.las")).unwrap() == next);
}
