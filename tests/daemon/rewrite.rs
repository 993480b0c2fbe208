#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A scan rewritten in place while the real `damwatch run` binary reads it (a scanner program
//! exporting again over the same file) is neither stored from a mix of two versions nor
//! quarantined as broken: nothing is stored, the file stays, and its final version is taken
//! once it is stable.

use crate::daemon_support;

use std::io::Write;
use std::time::{Duration, Instant};

use daemon_support::{Site, SiteConfig, drop_epoch_as, wall};
use damwatch::simulate::{SimFormat, SimSpec, write_epoch};

fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Epoch `k` of the test wall at 5 mm spacing (2.4 M points, about 72 MB): long enough to read
/// that the rewrite below usually starts while the daemon is still reading it.
fn dense(k: u32, seed: u64) -> SimSpec {
    SimSpec {
        spacing_m: 0.005,
        seed,
        ..wall(k, &[])
    }
}

/// Rounds of the race below before the test gives up. The rewrite must begin while the daemon
/// reads the file (about 0.1 s); on a loaded machine the test thread can miss that window, and
/// then the daemon rightly stores the complete first version before the rewrite. Such a round
/// proves nothing and is repeated with a new file.
const ROUNDS: u32 = 4;

#[test]
fn a_file_rewritten_while_it_is_read_is_taken_again_once_complete_not_quarantined() {
    let test = "a_file_rewritten_while_it_is_read_is_taken_again_once_complete_not_quarantined";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let config = site.write_config(&SiteConfig {
        settle: "300ms",
        ..SiteConfig::default()
    });
    let mut d = site.start_with_reference(&config);

    let epochs = || {
        site.db
            .rows("SELECT status, sha256, point_count FROM epochs ORDER BY id")
    };
    let mut overlapped = None;
    // The hashes of every complete file dropped (each round's A and B).
    let mut complete = Vec::new();
    for round in 0..ROUNDS {
        let k = round + 1;
        // Version B, the one the scanner program ends up writing, made outside the drop folder.
        let b_path = site.dir.path().join(format!("version-b-{k}.las"));
        write_epoch(&dense(k, 7 + 2 * u64::from(k)), &b_path, SimFormat::Las).unwrap();
        let b = std::fs::read(&b_path).unwrap();
        let b_hash = sha256_hex(&b);
        // Version A arrives complete (by a rename), its sidecar (empty: nothing to say) there
        // before it, so that it is taken at once: a renamed scan without a sidecar waits a
        // moment for one, and the test thread, done hashing A by then, would begin the rewrite
        // before the daemon begins to read ...
        let spec = dense(k, 6 + 2 * u64::from(k));
        let name = format!("{}.las", spec.acquired_at.format("%Y-%m-%dT%H-%M"));
        std::fs::write(site.drop.join(format!("{name}.json")), "{}").unwrap();
        let path = drop_epoch_as(&site.drop, &name, &spec);
        let a_hash = sha256_hex(&std::fs::read(&path).unwrap());
        assert_ne!(a_hash, b_hash);
        complete.extend([a_hash.clone(), b_hash.clone()]);
        // ... and is rewritten in place as soon as the daemon starts on it: truncated, then B
        // written in 4 MiB pieces 10 ms apart (about 0.2 s in all).
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let start = Instant::now();
        while !d
            .log_text()
            .lines()
            .any(|l| l.contains("processing") && l.contains(&name))
        {
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "the daemon did not start on the file; log:\n{}",
                d.log_text()
            );
            std::thread::sleep(Duration::from_millis(1));
        }
        {
            let mut f = std::fs::File::create(&path).unwrap();
            for piece in b.chunks(4 << 20) {
                f.write_all(piece).unwrap();
                f.flush().unwrap();
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        // Until B is stored, or anything fails.
        d.wait_for(
            Duration::from_secs(120),
            "no epoch of the rewritten file was stored",
            || {
                epochs().iter().any(|r| r[1] == b_hash)
                    || site
                        .db
                        .count("SELECT COUNT(*) FROM epochs WHERE status <> 'accepted'")
                        > 0
            },
        );
        // Give a second chance to anything still queued (a late duplicate or failure would
        // show).
        std::thread::sleep(Duration::from_millis(800));
        let rows = epochs();
        if rows.iter().any(|r| r[1] == a_hash && r[0] == "accepted") {
            // The daemon read A whole before the rewrite began: a missed race, not a result.
            eprintln!("{test}: round {k}: the rewrite began after A was read; trying again");
            continue;
        }
        overlapped = Some((rows, b_hash));
        break;
    }
    d.stop_ok();
    let log = d.log_text();
    let Some((rows, b_hash)) = overlapped else {
        panic!(
            "in {ROUNDS} rounds the rewrite never began while the daemon read the file; log:\n{log}"
        );
    };

    // Every epoch accepted (nothing failed, nothing in quarantine), the last one with B's hash
    // and B's points, and none from a mix of the two versions: each stored hash is a complete
    // file's (the reference, the A of each missed round, the B of each round).
    assert!(
        rows.iter().all(|r| r[0] == "accepted"),
        "{rows:?}; log:\n{log}"
    );
    assert!(
        rows[1..].iter().all(|r| complete.contains(&r[1])),
        "an epoch of neither version: {rows:?}; log:\n{log}"
    );
    assert_eq!(rows.last().unwrap()[1], b_hash, "{rows:?}; log:\n{log}");
    let quarantine = site.drop.join("quarantine");
    let quarantined = std::fs::read_dir(&quarantine)
        .map(|r| r.count())
        .unwrap_or(0);
    assert_eq!(quarantined, 0, "log:\n{log}");
    // The daemon saw the change (the rewrite began while it read A; had it finished A first,
    // A would be stored, which the round above rules out).
    assert!(
        log.contains("the file changed while it was being read"),
        "log:\n{log}"
    );
}
