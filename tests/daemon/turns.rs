#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Two structures, one with a backlog: the structures with files waiting take turns, one file
//! each, so the other structure's scan is processed after at most a file or two of the
//! backlog, not after all of it; each structure's files still go oldest first, and a stop
//! while the backlog is being worked through ends the daemon promptly. The real daemon
//! (`damwatch::daemon::run`) in-process on temp drop folders with a real SQLite file.

use crate::daemon_support;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use daemon_support::{InProcess, SiteConfig, drop_epoch, las_works, query_rows, wall, wall_with};
use damwatch::config::Config;

/// Epochs in the backlog of structure `wall` (the first is its reference).
const BACKLOG: u32 = 8;

/// The configuration of the tests' site: `wall` (drop folder `drop/`) and `gate` (`drop-b/`).
fn two_structures(root: &std::path::Path) -> Config {
    let mut text = SiteConfig::default().toml();
    text.push_str(
        "[[structure]]\nname = \"gate\"\ndrop = \"drop-b\"\nsurface = \"concrete\"\n\
         field_size = 2.0\n[structure.recipients]\nwarning = [\"eng@dam.example.org\"]\n",
    );
    let path = root.join("damwatch.toml");
    std::fs::write(&path, text).unwrap();
    Config::load(&path).unwrap()
}

/// (structure, file name) of every epoch, in the order they were stored.
async fn stored(db: &std::path::Path) -> Vec<(String, String)> {
    query_rows(
        db,
        "SELECT s.name, e.file_path FROM epochs e JOIN structures s ON s.id = e.structure_id \
         ORDER BY e.id",
    )
    .await
}

/// Drops [`BACKLOG`] scans of `wall` into `root/drop` and one of `gate` into `root/drop-b`,
/// all before the start (the first scan finds them all at once); returns wall's files in
/// their order and gate's file, or `None` when [`las_works`] said the test skipped.
fn backlog(test: &str, root: &Path) -> Option<(Vec<PathBuf>, PathBuf)> {
    let (a, b) = (root.join("drop"), root.join("drop-b"));
    std::fs::create_dir_all(&a).unwrap();
    std::fs::create_dir_all(&b).unwrap();
    let first = drop_epoch(&a, &wall(0, &[]));
    if !las_works(test, &first) {
        return None;
    }
    let mut files = vec![first];
    for k in 1..BACKLOG {
        files.push(drop_epoch(&a, &wall(k, &[])));
    }
    let gate = drop_epoch(&b, &wall_with(3, 999, Default::default()));
    Some((files, gate))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_backlog_in_one_drop_folder_does_not_hold_up_another_structure() {
    let test = "a_backlog_in_one_drop_folder_does_not_hold_up_another_structure";
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let Some((backlog, gate)) = backlog(test, root) else {
        return;
    };
    let config = two_structures(root);
    let db = root.join("damwatch.db");

    let daemon = InProcess::start(&config);
    let start = Instant::now();
    let all = usize::try_from(BACKLOG).unwrap() + 1;
    while stored(&db).await.len() < all && start.elapsed() < Duration::from_secs(180) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let order = stored(&db).await;
    daemon.stop().await;
    assert_eq!(order.len(), all, "not every file was processed: {order:#?}");

    let at = order.iter().position(|(s, _)| s == "gate").unwrap();
    // One of `wall`'s files when both folders' files were ready at the same check, two when
    // `gate`'s settled a check later: never the whole backlog.
    assert!(
        at <= 2,
        "gate's scan came after {at} of wall's {BACKLOG} files: {order:#?}"
    );
    assert_eq!(order[at].1, gate.display().to_string());
    let walls: Vec<String> = order
        .iter()
        .filter(|(s, _)| s == "wall")
        .map(|(_, f)| f.clone())
        .collect();
    let expected: Vec<String> = backlog.iter().map(|p| p.display().to_string()).collect();
    assert_eq!(walls, expected, "wall's files not oldest first");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stop_during_a_backlog_ends_the_daemon_promptly() {
    let test = "a_stop_during_a_backlog_ends_the_daemon_promptly";
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    if backlog(test, root).is_none() {
        return;
    }
    let config = two_structures(root);
    let db = root.join("damwatch.db");

    let daemon = InProcess::start(&config);
    let start = Instant::now();
    while stored(&db).await.is_empty() && start.elapsed() < Duration::from_secs(120) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(!stored(&db).await.is_empty(), "no epoch within 120 s");
    // A stop between two files (or during one) ends the run without working through the rest
    // of the backlog: the email wait (3 s) and the blocking threads' (1 s) at most, with room.
    let asked = Instant::now();
    tokio::time::timeout(Duration::from_secs(15), daemon.stop())
        .await
        .expect("the daemon did not stop within 15 s of the stop");
    println!(
        "stopped {:?} after the stop with {} of {} files stored",
        asked.elapsed(),
        stored(&db).await.len(),
        BACKLOG + 1
    );
}
