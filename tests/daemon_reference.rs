#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A structure whose configuration names its reference scan (`reference = FILE`): the real
//! `damwatch run` processes that file first, so it (and not the first scan dropped) becomes the
//! reference, and leaves it where it is. A configured reference that is missing stops the
//! daemon at start with a message naming the key.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn damwatch(dir: &Path, args: &[&str]) {
    let out = Command::new(env!("CARGO_BIN_EXE_damwatch"))
        .args(args)
        .current_dir(dir)
        .env_remove("DAMWATCH_CONFIG")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "damwatch {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn config(dir: &Path, reference: &str) -> std::path::PathBuf {
    let path = dir.join("damwatch.toml");
    std::fs::write(
        &path,
        format!(
            "version = 1\n[store]\npath = \"damwatch.db\"\n[daemon]\nsettle = \"100ms\"\n\
             rescan_every = \"1s\"\n[[structure]]\nname = \"wall\"\ndrop = \"drop\"\n\
             reference = \"{reference}\"\nsurface = \"concrete\"\nfield_size = 2.0\n"
        ),
    )
    .unwrap();
    path
}

/// (epoch id, file path, reference epoch id) of every accepted epoch, and the structure's
/// reference.
type Stored = (Vec<(i64, String, Option<i64>)>, Option<i64>);

fn stored(db: &Path) -> Stored {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let store = damwatch::store::Store::open(db).await.unwrap();
        let epochs: Vec<(i64, String, Option<i64>)> = sqlx::query_as(
            "SELECT id, file_path, reference_epoch_id FROM epochs WHERE status = 'accepted' \
             ORDER BY id",
        )
        .fetch_all(store.pool())
        .await
        .unwrap();
        let mut c = store.conn().await.unwrap();
        let reference = damwatch::store::structures::by_name(&mut c, "wall")
            .await
            .unwrap()
            .and_then(|s| s.reference_epoch_id);
        drop(c);
        store.close().await;
        (epochs, reference)
    })
}

#[test]
fn the_configured_reference_goes_first_and_stays_where_it_is() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    std::fs::create_dir_all(dir.join("drop")).unwrap();
    std::fs::create_dir_all(dir.join("ref")).unwrap();
    std::fs::create_dir_all(dir.join("staging")).unwrap();
    // The reference (outside the drop folder), and the scan dropped first, before the daemon
    // starts: without the configured reference that scan would become the reference.
    for (seed, out) in [("1", "ref/ref.las"), ("2", "staging/2026-02-01T08-00.las")] {
        damwatch(
            dir,
            &[
                "simulate",
                "--size",
                "6x4",
                "--spacing",
                "0.05",
                "--seed",
                seed,
                "--out",
                out,
            ],
        );
    }
    std::fs::rename(
        dir.join("staging/2026-02-01T08-00.las"),
        dir.join("drop/2026-02-01T08-00.las"),
    )
    .unwrap();
    let cfg = config(dir, "ref/ref.las");
    let mut child = Command::new(env!("CARGO_BIN_EXE_damwatch"))
        .args(["run", "--config"])
        .arg(&cfg)
        .current_dir(dir)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let db = dir.join("damwatch.db");
    let deadline = Instant::now() + Duration::from_secs(60);
    let (epochs, reference) = loop {
        std::thread::sleep(Duration::from_millis(200));
        if db.exists() {
            let s = stored(&db);
            if s.0.len() >= 2 {
                break s;
            }
        }
        assert!(
            Instant::now() < deadline,
            "the daemon did not store two epochs in 60 s"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "the daemon exited early"
        );
    };
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let status = child.wait().unwrap();
    assert!(status.success(), "the daemon did not stop cleanly");
    assert_eq!(epochs.len(), 2, "{epochs:?}");
    let (ref_id, ref_path, ref_of_ref) = &epochs[0];
    assert!(ref_path.ends_with("ref/ref.las"), "{epochs:?}");
    assert_eq!(*ref_of_ref, None, "the reference is compared with nothing");
    assert_eq!(reference, Some(*ref_id), "the structure's reference");
    let (_, cur_path, cur_ref) = &epochs[1];
    assert!(cur_path.ends_with("2026-02-01T08-00.las"), "{epochs:?}");
    assert_eq!(
        *cur_ref,
        Some(*ref_id),
        "the dropped scan is compared with it"
    );
    // The reference file is left in place; nothing was archived or quarantined beside it.
    assert!(dir.join("ref/ref.las").is_file());
    let beside: Vec<_> = std::fs::read_dir(dir.join("ref"))
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert!(
        beside
            .iter()
            .all(|n| n.to_string_lossy().starts_with("ref.")),
        "{beside:?}"
    );
}

#[test]
fn a_missing_configured_reference_stops_the_daemon_naming_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    std::fs::create_dir_all(dir.join("drop")).unwrap();
    let cfg = config(dir, "ref/missing.las");
    let out = Command::new(env!("CARGO_BIN_EXE_damwatch"))
        .args(["run", "--config"])
        .arg(&cfg)
        .current_dir(dir)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("missing.las"), "{err}");
    assert!(err.contains("structure[wall].reference"), "{err}");
    // check-config says the same before anyone starts the service.
    let out = Command::new(env!("CARGO_BIN_EXE_damwatch"))
        .args(["check-config", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("missing.las") && err.contains("structure[wall].reference"),
        "{err}"
    );
}
