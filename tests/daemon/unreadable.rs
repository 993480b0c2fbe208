#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A scan the operating system refuses to read (here: no read permission, as when the upload
//! user's umask leaves a file unreadable to the daemon until someone fixes it; on a site also a
//! network file system that went away, or a disk's read error) says nothing about the scan.
//! Through the real `damwatch run` binary such a file is neither failed nor quarantined at the
//! first refusal: nothing is stored, it stays in the drop folder and is read again at the next
//! rescan. Readable again, it is accepted. Still refused at the last of its `READ_ATTEMPTS`
//! readings, it is failed and quarantined as before, with the operating system's reason.
//!
//! Root reads any file whatever its permissions, so as root the test runs the daemon as user
//! `nobody` (65534) through `setpriv`, on a copy of the binary in the site folder (which it
//! then owns); it says it skipped when `setpriv` cannot do that here.

use crate::daemon_support;

use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use daemon_support::{Daemon, Site, SiteConfig, wall, wall_with};
use damwatch::daemon::pipeline::READ_ATTEMPTS;
use damwatch::simulate::{SimFormat, write_epoch};

const NOBODY: u32 = 65534;

fn is_root() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("Uid:"))
                .and_then(|l| l.split_whitespace().nth(2).map(|e| e == "0"))
        })
        .unwrap_or(false)
}

fn chown_all(dir: &Path) {
    std::os::unix::fs::chown(dir, Some(NOBODY), Some(NOBODY)).unwrap();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            chown_all(&p);
        } else {
            std::os::unix::fs::chown(&p, Some(NOBODY), Some(NOBODY)).unwrap();
        }
    }
}

/// Writes `spec` complete at once (a hidden name, then a rename) as `name` with mode `000`.
fn drop_unreadable(
    drop: &Path,
    name: &str,
    spec: &damwatch::simulate::SimSpec,
) -> std::path::PathBuf {
    let part = drop.join(format!(".{name}.part"));
    write_epoch(spec, &part, SimFormat::Las).unwrap();
    std::fs::set_permissions(&part, std::fs::Permissions::from_mode(0o000)).unwrap();
    let to = drop.join(name);
    std::fs::rename(&part, &to).unwrap();
    to
}

#[test]
fn a_scan_the_system_cannot_read_is_read_again_and_failed_only_at_the_last_attempt() {
    let test = "a_scan_the_system_cannot_read_is_read_again_and_failed_only_at_the_last_attempt";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // Two seconds between rescans: the time the test has to make the first file readable
    // after its first refusal, before its last attempt.
    let cfg = site.write_config(&SiteConfig {
        rescan_every: Some("2s"),
        ..SiteConfig::default()
    });
    // Different content (seeds), so the second is not a duplicate of the first.
    let fixed = drop_unreadable(&site.drop, "2026-01-08T08-00.las", &wall(1, &[]));
    let lasting = drop_unreadable(
        &site.drop,
        "2026-01-15T08-00.las",
        &wall_with(2, 77, Default::default()),
    );
    let program = site.dir.path().join("damwatch");
    std::fs::copy(daemon_support::bin(), &program).unwrap();
    std::fs::set_permissions(&program, std::fs::Permissions::from_mode(0o755)).unwrap();
    let setpriv = [
        "setpriv",
        "--reuid=65534",
        "--regid=65534",
        "--clear-groups",
    ];
    let wrapper: &[&str] = if is_root() {
        chown_all(site.dir.path());
        let ok = Command::new(setpriv[0])
            .args(&setpriv[1..])
            .arg(&program)
            .arg("--version")
            .output()
            .is_ok_and(|o| o.status.success());
        if !ok {
            println!("{test}: skipped: cannot run the daemon as another user with setpriv here");
            eprintln!("{test}: skipped: cannot run the daemon as another user with setpriv here");
            return;
        }
        &setpriv
    } else {
        &[]
    };
    let log = site.dir.path().join("daemon.log");
    let mut d = Daemon::start_wrapped(&cfg, &log, wrapper, &program);
    d.wait_for(
        Duration::from_secs(60),
        "the reference was not accepted",
        || site.accepted() == 1,
    );
    let refused = |d: &Daemon, file: &Path| {
        d.log_text()
            .lines()
            .filter(|l| {
                l.contains("the file could not be read")
                    && l.contains(file.file_name().unwrap().to_str().unwrap())
            })
            .count()
    };
    d.wait_for(
        Duration::from_secs(60),
        "the unreadable file was not refused",
        || refused(&d, &fixed) >= 1,
    );
    // The uploader fixes the permission before the next rescan.
    std::fs::set_permissions(&fixed, std::fs::Permissions::from_mode(0o644)).unwrap();
    d.wait_for(
        Duration::from_secs(60),
        "the file made readable was not accepted",
        || site.accepted() == 2,
    );
    d.wait_for(
        Duration::from_secs(60),
        "the file that stays unreadable was not failed",
        || {
            site.db
                .count("SELECT COUNT(*) FROM epochs WHERE status = 'failed'")
                == 1
        },
    );
    d.stop_ok();

    let text = d.log_text();
    // Refused before its last attempt only, and never failed: it is the accepted one.
    assert!(
        refused(&d, &fixed) < READ_ATTEMPTS as usize,
        "{}\n{text}",
        refused(&d, &fixed)
    );
    assert!(
        fixed.is_file(),
        "the accepted file stays in the drop folder"
    );
    // The lasting one: refused at each attempt but the last, which failed it.
    assert_eq!(refused(&d, &lasting), READ_ATTEMPTS as usize - 1, "{text}");
    let errors = site
        .db
        .rows("SELECT file_path, error FROM epochs WHERE status = 'failed'");
    assert_eq!(errors.len(), 1, "{errors:?}");
    assert!(errors[0][0].ends_with("2026-01-15T08-00.las"), "{errors:?}");
    let why = &errors[0][1];
    assert!(
        why.contains("2026-01-15T08-00.las")
            && why.contains("ermission denied")
            && why.contains(&format!("read {READ_ATTEMPTS} times")),
        "{why}"
    );
    assert!(!lasting.exists(), "the failed file left the drop folder");
    let quarantined = site.drop.join("quarantine").join("2026-01-15T08-00.las");
    assert!(quarantined.is_file(), "{}", quarantined.display());
    let note = std::fs::read_to_string(
        site.drop
            .join("quarantine")
            .join("2026-01-15T08-00.las.error.txt"),
    )
    .unwrap();
    assert!(note.contains("ermission denied"), "{note}");
}
