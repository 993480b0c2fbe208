#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The real daemon (`damwatch::daemon::run`) on a temp drop folder with a real SQLite file and
//! the file transport: corrupt files are quarantined with their reason, recorded as failed
//! epochs and reported by one email; the same content is processed once; files dropped while
//! the daemon was stopped are processed at start; a file copied slowly is taken once, complete.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use damwatch::config::Config;

struct Site {
    _dir: tempfile::TempDir,
    root: PathBuf,
    drop: PathBuf,
    outbox: PathBuf,
    config: Config,
}

fn site() -> Site {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let drop = root.join("drop");
    std::fs::create_dir_all(&drop).unwrap();
    let toml = r#"
version = 1
[store]
path = "damwatch.db"
[daemon]
settle = "200ms"
rescan_every = "1s"
[smtp]
transport = "file"
outbox_dir = "outbox"
from = "damwatch <damwatch@dam.example.org>"
  [smtp.retry]
  initial = "100ms"
  max = "1s"
[[structure]]
name = "wall"
drop = "drop"
surface = "concrete"
field_size = 1.0
  [structure.recipients]
  warning = ["eng@dam.example.org"]
"#;
    let cfg_path = root.join("damwatch.toml");
    std::fs::write(&cfg_path, toml).unwrap();
    let config = Config::load(&cfg_path).unwrap();
    Site {
        outbox: root.join("outbox"),
        root,
        drop,
        config,
        _dir: dir,
    }
}

/// Runs the daemon until `until` holds (polled every 50 ms) or `limit` passes; returns whether
/// it held. The daemon is stopped through its shutdown future, as SIGTERM would.
async fn run_until(config: &Config, limit: Duration, until: impl Fn() -> bool) -> bool {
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
        if until() {
            ok = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    tx.send(()).unwrap();
    daemon.await.unwrap().unwrap();
    ok
}

fn count(dir: &Path, suffix: &str) -> usize {
    std::fs::read_dir(dir)
        .map(|r| {
            r.filter_map(Result::ok)
                .filter(|e| e.file_name().to_string_lossy().ends_with(suffix))
                .count()
        })
        .unwrap_or(0)
}

async fn epochs(db: &Path) -> Vec<(String, String, i64)> {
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
    let rows: Vec<(String, String, i64)> =
        sqlx::query_as("SELECT file_path, status, size_bytes FROM epochs ORDER BY id")
            .fetch_all(&pool)
            .await
            .unwrap_or_default();
    pool.close().await;
    rows
}

const CORRUPT: &[u8] = b"LASF this is not a point cloud at all";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_corrupt_file_is_quarantined_reported_once_and_not_taken_twice() {
    let s = site();
    std::fs::write(s.drop.join("2026-12-01T08-00.las"), CORRUPT).unwrap();
    let q = s.drop.join("quarantine");
    let outbox = s.outbox.clone();
    let held = run_until(&s.config, Duration::from_secs(20), || {
        count(&q, ".error.txt") == 1 && count(&outbox, ".eml") == 1
    })
    .await;
    assert!(held, "no quarantine + email within 20 s");
    let note = std::fs::read_to_string(q.join("2026-12-01T08-00.las.error.txt")).unwrap();
    assert!(!note.trim().is_empty(), "the error note says why");
    assert!(!s.drop.join("2026-12-01T08-00.las").exists());
    let e = epochs(&s.root.join("damwatch.db")).await;
    assert_eq!(e.len(), 1, "{e:?}");
    assert_eq!(e[0].1, "failed");
    // The email names the structure and the failure.
    let eml = std::fs::read_dir(&s.outbox)
        .unwrap()
        .filter_map(Result::ok)
        .find(|e| e.file_name().to_string_lossy().ends_with(".eml"))
        .unwrap();
    let raw = std::fs::read(eml.path()).unwrap();
    let parsed = mailparse::parse_mail(&raw).unwrap();
    let subject = parsed
        .headers
        .iter()
        .find(|h| h.get_key().eq_ignore_ascii_case("subject"))
        .unwrap()
        .get_value();
    assert!(subject.contains("wall"), "{subject}");

    // The same content again (another name): the hash says it is known; nothing new.
    std::fs::write(s.drop.join("copy.las"), CORRUPT).unwrap();
    let drop = s.drop.clone();
    // 3 s = 15 settle periods and 3 rescans: ample time for a second take to show.
    let held = run_until(&s.config, Duration::from_secs(3), || {
        !drop.join("copy.las").exists() || count(&outbox, ".eml") > 1
    })
    .await;
    // A duplicate is neither quarantined nor moved (on_done = keep): it stays, unprocessed
    // again, so the wait runs out; what matters is that nothing new was recorded or sent.
    let _ = held;
    assert_eq!(epochs(&s.root.join("damwatch.db")).await.len(), 1);
    assert_eq!(
        count(&s.outbox, ".eml"),
        1,
        "one email per epoch, not per drop"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn files_dropped_while_stopped_are_taken_at_start_and_slow_copies_once_complete() {
    let s = site();
    // Dropped before the daemon starts.
    std::fs::write(s.drop.join("early.las"), b"LASF early, also broken").unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let cfg = s.config.clone();
    let daemon = tokio::spawn(async move {
        damwatch::daemon::run(cfg, async {
            let _ = rx.await;
        })
        .await
    });
    // A slow copy: 5 pieces, 120 ms apart (each pause shorter than settle = 200 ms, so a
    // settle check alone must keep waiting; the whole copy takes ~600 ms, 3 settle periods).
    let slow = s.drop.join("slow.xyz");
    let mut total = 0usize;
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&slow).unwrap();
        for i in 0..5 {
            let piece = format!("{i} {i} {i}\n").repeat(200);
            f.write_all(piece.as_bytes()).unwrap();
            f.flush().unwrap();
            total += piece.len();
            tokio::time::sleep(Duration::from_millis(120)).await;
        }
    }
    let db = s.root.join("damwatch.db");
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(20) {
        if epochs(&db).await.len() >= 2 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Give a late, second take of the slow file a chance to show up.
    tokio::time::sleep(Duration::from_millis(600)).await;
    let rows = epochs(&db).await;
    tx.send(()).unwrap();
    daemon.await.unwrap().unwrap();
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert!(rows.iter().any(|r| r.0.ends_with("early.las")), "{rows:?}");
    let slow_rows: Vec<_> = rows.iter().filter(|r| r.0.ends_with("slow.xyz")).collect();
    assert_eq!(slow_rows.len(), 1, "taken once: {rows:?}");
    assert_eq!(slow_rows[0].2 as usize, total, "taken only when complete");
}
