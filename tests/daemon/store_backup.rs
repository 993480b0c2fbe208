#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `damwatch backup` through the real binary, against a real `damwatch run` writing the same
//! database. Backups taken in a loop while epochs arrive must each hold whole epochs only (every
//! accepted epoch with all its field results and its comparison with the reference), pass
//! SQLite's checks, and, taken after the last epoch while the daemon still runs (the last
//! commits then live in the write-ahead log, which a plain file copy would miss), hold every
//! accepted epoch. `--keep` leaves the newest dated copies. Every backup is recorded, and
//! `damwatch status` shows the last. A copy restored as the database serves `damwatch report`.

use crate::daemon_support;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use daemon_support::{Db, Site, SiteConfig, bin, drop_epoch, wall};

/// Runs `damwatch backup --config CFG ARGS...`; its stdout, panicking with its stderr on a
/// non-zero exit.
fn backup(cfg: &Path, args: &[&str]) -> String {
    let o = Command::new(bin())
        .args(["backup", "--config"])
        .arg(cfg)
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "backup {args:?}: {}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Accepted epochs of a copy whose rows are incomplete: fewer field results than the grid has
/// fields, or (after the reference) no comparison with the reference for every field.
fn torn_epochs(copy: &Path, fields: i64) -> Vec<Vec<String>> {
    let db = Db::new(copy);
    let rows = db.rows(
        "SELECT e.id,
                (SELECT COUNT(*) FROM field_results r WHERE r.epoch_id = e.id),
                (SELECT COUNT(*) FROM comparisons c WHERE c.epoch_id = e.id AND c.against = 'reference'),
                e.reference_epoch_id IS NULL
         FROM epochs e WHERE e.status = 'accepted'",
    );
    rows.into_iter()
        .filter(|r| {
            let results: i64 = r[1].parse().unwrap();
            let vs_ref: i64 = r[2].parse().unwrap();
            let is_reference = r[3] == "1";
            results != fields || (!is_reference && vs_ref != fields)
        })
        .collect()
}

fn dated(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_str()
                .unwrap()
                .starts_with("damwatch-")
        })
        .collect();
    v.sort();
    v
}

#[test]
fn backups_taken_while_the_daemon_writes_hold_whole_epochs_and_restore() {
    let test = "backups_taken_while_the_daemon_writes_hold_whole_epochs_and_restore";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig::default());
    let mut d = site.start_with_reference(&cfg);
    let fields = site
        .db
        .count("SELECT COUNT(*) FROM field_results WHERE epoch_id = 1");
    assert!(fields > 0);

    // Backups in a loop, into a folder keeping three, while the epochs arrive.
    let folder = site.dir.path().join("backups");
    std::fs::create_dir(&folder).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let looping = {
        let (stop, cfg, folder) = (stop.clone(), cfg.clone(), folder.clone());
        std::thread::spawn(move || {
            let mut n = 0;
            while !stop.load(Ordering::Relaxed) {
                // Dated copies are named by the second: one a second at most.
                std::thread::sleep(Duration::from_millis(1050));
                let out = backup(&cfg, &["--to", folder.to_str().unwrap(), "--keep", "3"]);
                assert!(out.contains("integrity ok"), "{out}");
                n += 1;
            }
            n
        })
    };
    let epochs = 4;
    for k in 1..=epochs {
        drop_epoch(&site.drop, &wall(k, &[("001_002", 0.002 * f64::from(k))]));
        d.wait_for(Duration::from_secs(60), "an epoch was not accepted", || {
            site.accepted() == i64::from(k) + 1
        });
        // Room for a backup of each state (the loop takes one a second).
        std::thread::sleep(Duration::from_millis(1200));
    }
    stop.store(true, Ordering::Relaxed);
    let taken = looping.join().unwrap();
    assert!(taken >= 2, "only {taken} backups while the epochs arrived");
    let kept = dated(&folder);
    assert_eq!(kept.len(), 3.min(taken), "{kept:?}");
    for copy in &kept {
        let torn = torn_epochs(copy, fields);
        assert!(torn.is_empty(), "{}: torn epochs {torn:?}", copy.display());
    }

    // After the last epoch, the daemon still running: every accepted epoch is in the copy.
    let last = site.dir.path().join("after-the-last-epoch.db");
    let out = backup(&cfg, &["--to", last.to_str().unwrap()]);
    assert!(
        out.contains(&format!("epochs {}", epochs + 1)) && out.contains("integrity ok"),
        "{out}"
    );
    assert!(torn_epochs(&last, fields).is_empty());
    let copy = Db::new(&last);
    assert_eq!(
        copy.count("SELECT COUNT(*) FROM epochs WHERE status = 'accepted'"),
        i64::from(epochs) + 1
    );
    assert_eq!(
        copy.count("SELECT COUNT(*) FROM comparisons"),
        site.db.count("SELECT COUNT(*) FROM comparisons")
    );
    assert_eq!(
        copy.count("SELECT COUNT(*) FROM outbox"),
        site.db.count("SELECT COUNT(*) FROM outbox")
    );
    // Recorded: `status` shows the last backup, in its table and its JSON.
    let status = |format: &str| {
        let o = Command::new(bin())
            .args(["status", "--format", format, "--config"])
            .arg(&cfg)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let table = status("table");
    // Recorded with its absolute path.
    let last_abs = last.canonicalize().unwrap();
    assert!(
        table.lines().any(|l| l.starts_with("last backup")
            && l.contains(last_abs.to_str().unwrap())
            && l.contains(&format!("{} epochs", epochs + 1))),
        "{table}"
    );
    let json: serde_json::Value = serde_json::from_str(&status("json")).unwrap();
    assert_eq!(
        json["last_backup"]["path"].as_str(),
        last_abs.to_str(),
        "{json}"
    );
    assert_eq!(
        site.db.count("SELECT COUNT(*) FROM backups"),
        i64::try_from(taken).unwrap() + 1
    );
    d.stop_ok();

    // Restored as the database of another folder, it serves the report of the last epoch.
    let restored = tempfile::tempdir().unwrap();
    std::fs::copy(&last, restored.path().join("damwatch.db")).unwrap();
    let rcfg = restored.path().join("damwatch.toml");
    std::fs::write(
        &rcfg,
        std::fs::read_to_string(&cfg).unwrap().replace(
            "drop = \"drop\"",
            &format!("drop = {:?}", site.drop.display().to_string()),
        ),
    )
    .unwrap();
    let o = Command::new(bin())
        .args([
            "report",
            "--structure",
            "wall",
            "--format",
            "json",
            "--config",
        ])
        .arg(&rcfg)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        report["epoch"]["id"].as_i64(),
        Some(i64::from(epochs) + 1),
        "{report}"
    );

    // --check of a copy (no configuration needed), and of a damaged one.
    let o = Command::new(bin())
        .args(["backup", "--check"])
        .arg(&last)
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success()
            && said.contains("integrity ok")
            && said.contains(&format!("epochs {}", epochs + 1)),
        "{said}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let damaged = site.dir.path().join("damaged.db");
    let mut bytes = std::fs::read(&last).unwrap();
    // Overwrite the second page whole (a table's root: the schema on page 1 stays valid, so
    // the file opens and only the check can tell). Pages are 16 KiB (see Store::open).
    let page = 16384;
    assert!(bytes.len() > 2 * page);
    bytes[page..2 * page].fill(0x5a);
    std::fs::write(&damaged, &bytes).unwrap();
    let o = Command::new(bin())
        .args(["backup", "--check"])
        .arg(&damaged)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("damaged.db"),
        "a damaged copy passed: {}{err}",
        String::from_utf8_lossy(&o.stdout)
    );

    // An empty file is a valid, empty SQLite database, but no damwatch database.
    let empty = site.dir.path().join("empty.db");
    std::fs::write(&empty, b"").unwrap();
    let o = Command::new(bin())
        .args(["backup", "--check"])
        .arg(&empty)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("not a damwatch database"),
        "{err}"
    );

    // A backup never overwrites, and --keep needs a folder.
    let new_file = site.dir.path().join("x.db");
    for args in [
        vec!["--to", last.to_str().unwrap()],
        vec!["--to", new_file.to_str().unwrap(), "--keep", "2"],
    ] {
        let o = Command::new(bin())
            .args(["backup", "--config"])
            .arg(&cfg)
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success()
                && (err.contains("exists already") || err.contains("needs a folder")),
            "{args:?}: {err}"
        );
    }
}
