#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A structure whose configuration names its reference scan (`reference = FILE`): the real
//! `damwatch run` processes that file first, so it (and not the first scan dropped) becomes the
//! reference, and leaves it where it is. A configured reference that is missing or broken holds
//! back its own structure only: the others are monitored, the problem is logged, emailed (the
//! `epoch failed` alert) and shown by `status`, and the reference is taken once it is fixed.
//! Only when no structure can be monitored does the daemon stop, with the configuration-error
//! status.

use crate::daemon_support;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use daemon_support::{
    Daemon, Site, SiteConfig, bin, drop_epoch, eml_files, header, mail_with, plain, wall, wall_with,
};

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

/// Read-only and without migrations ([`daemon_support::Db`]): a second migrator racing the
/// daemon's on its new database fails (`table ... already exists`), and that would be the
/// test's fault. Nothing while the daemon has not created the tables yet.
fn stored(db: &Path) -> Stored {
    let db = daemon_support::Db::new(db);
    let epochs = db
        .rows(
            "SELECT id, file_path, reference_epoch_id FROM epochs WHERE status = 'accepted' \
             ORDER BY id",
        )
        .into_iter()
        .map(|r| (r[0].parse().unwrap(), r[1].clone(), r[2].parse().ok()))
        .collect();
    let reference = db
        .rows("SELECT reference_epoch_id FROM structures WHERE name = 'wall'")
        .first()
        .and_then(|r| r[0].parse().ok());
    (epochs, reference)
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

/// `damwatch run` on `config` (paths relative to its folder), which must stop at once because
/// no structure can be monitored: with the configuration-error status, which systemd does not
/// restart (`RestartPreventExitStatus=78`). Its standard error.
fn run_nothing_to_monitor(config: &Path) -> String {
    let out = Command::new(bin())
        .args(["run", "--config"])
        .arg(config)
        .current_dir(config.parent().unwrap())
        .env_remove("STATE_DIRECTORY")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(
        out.status.code(),
        Some(i32::from(damwatch::config::EXIT_CONFIG)),
        "{err}"
    );
    assert!(err.contains("no structure can be monitored"), "{err}");
    err
}

/// The only structure's configured reference is broken: the start stops with the
/// configuration-error status (systemd does not restart it), but the `epoch failed` email it
/// queued is delivered before the exit, not left in the outbox until a start that runs.
#[test]
fn a_start_that_cannot_monitor_anything_delivers_its_email_before_it_exits() {
    let test = "a_start_that_cannot_monitor_anything_delivers_its_email_before_it_exits";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    std::fs::remove_file(&site.first).unwrap();
    let dir = site.dir.path();
    std::fs::create_dir_all(dir.join("ref")).unwrap();
    std::fs::write(
        dir.join("ref/ref.las"),
        b"LASF and then nothing a LAS file has",
    )
    .unwrap();
    let cfg = site.write_config(&SiteConfig {
        structure: "reference = \"ref/ref.las\"\n",
        ..SiteConfig::default()
    });
    let err = run_nothing_to_monitor(&cfg);
    let mail = mail_with(&site.outbox, "epoch failed").unwrap_or_else(|| {
        panic!(
            "the queued email was not delivered before the exit: {:?}; {err}",
            site.db.rows("SELECT status, subject FROM outbox")
        )
    });
    assert!(plain(&mail).contains("ref.las"), "{}", plain(&mail));
    assert_eq!(
        site.db.rows("SELECT status FROM outbox"),
        vec![vec!["sent".to_string()]]
    );
}

#[test]
fn a_missing_configured_reference_of_the_only_structure_is_a_configuration_error() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    std::fs::create_dir_all(dir.join("drop")).unwrap();
    let cfg = config(dir, "ref/missing.las");
    let err = run_nothing_to_monitor(&cfg);
    assert!(err.contains("missing.las"), "{err}");
    assert!(err.contains("No such file or directory"), "{err}");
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
    assert!(err.contains("the daemon would not start"), "{err}");
}

/// The second structure, `gate`, with its drop folder `drop-b/` (its first scan becomes its
/// reference).
const GATE: &str = "[[structure]]\nname = \"gate\"\ndrop = \"drop-b\"\nsurface = \"concrete\"\n\
                    field_size = 2.0\n[structure.recipients]\nwarning = [\"eng@dam.example.org\"]\n";

/// A site where `wall` names `ref/ref.las` as its reference and has a scan waiting in its drop
/// folder, and `gate` has its first scan in `drop-b/`: the configuration's path, and the good
/// reference's bytes (the site's first wall scan, moved out of the drop folder).
fn two_structures(site: &Site) -> (std::path::PathBuf, Vec<u8>) {
    two_structures_with(site, "")
}

/// [`two_structures`] with more keys of `wall` (one a line).
fn two_structures_with(site: &Site, wall_keys: &str) -> (std::path::PathBuf, Vec<u8>) {
    let dir = site.dir.path();
    let good = std::fs::read(&site.first).unwrap();
    std::fs::remove_file(&site.first).unwrap();
    std::fs::create_dir_all(dir.join("ref")).unwrap();
    std::fs::create_dir_all(dir.join("drop-b")).unwrap();
    drop_epoch(&site.drop, &wall(1, &[]));
    drop_epoch(&dir.join("drop-b"), &wall_with(0, 999, Default::default()));
    let keys = format!("reference = \"ref/ref.las\"\n{wall_keys}");
    let mut text = SiteConfig {
        structure: &keys,
        ..SiteConfig::default()
    }
    .toml();
    text.push_str(GATE);
    let cfg = dir.join("damwatch.toml");
    std::fs::write(&cfg, text).unwrap();
    (cfg, good)
}

/// Puts `bytes` in place as `path` at once (a hidden temporary name, then a rename).
fn put_in_place(path: &Path, bytes: &[u8]) {
    let tmp = path.with_file_name(".ref.tmp");
    std::fs::write(&tmp, bytes).unwrap();
    std::fs::rename(&tmp, path).unwrap();
}

/// The count of `sql` on the site's database.
fn count(site: &Site, sql: &'static str) -> i64 {
    site.db.count(sql)
}

const WALL_ACCEPTED: &str = "SELECT COUNT(*) FROM epochs e JOIN structures s ON \
     s.id = e.structure_id WHERE s.name = 'wall' AND e.status = 'accepted'";
const WALL_FAILED: &str = "SELECT COUNT(*) FROM epochs e JOIN structures s ON \
     s.id = e.structure_id WHERE s.name = 'wall' AND e.status <> 'accepted'";
const GATE_ACCEPTED: &str = "SELECT COUNT(*) FROM epochs e JOIN structures s ON \
     s.id = e.structure_id WHERE s.name = 'gate' AND e.status = 'accepted'";

/// `damwatch status` of the site (table), as text.
fn status(cfg: &Path) -> String {
    let out = Command::new(bin())
        .arg("--config")
        .arg(cfg)
        .arg("status")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Once the wall's reference is taken: it is the configured file, and the scan that waited is
/// compared with it; then the daemon stops cleanly.
fn reference_taken_then_stop(site: &Site, d: &mut Daemon, what: &str) {
    d.wait_for(Duration::from_secs(60), what, || {
        count(site, WALL_ACCEPTED) == 2
    });
    assert!(
        d.log_text()
            .contains("the configured reference is the reference now"),
        "{}",
        d.log_text()
    );
    d.stop_ok();
    let rows = site.db.rows(
        "SELECT e.id, e.file_path, e.reference_epoch_id, s.reference_epoch_id FROM epochs e \
         JOIN structures s ON s.id = e.structure_id WHERE s.name = 'wall' AND \
         e.status = 'accepted' ORDER BY e.id",
    );
    assert!(rows[0][1].ends_with("ref/ref.las"), "{rows:?}");
    assert_eq!(
        rows[0][3], rows[0][0],
        "the structure's reference: {rows:?}"
    );
    assert_eq!(rows[1][2], rows[0][0], "compared with it: {rows:?}");
}

#[test]
fn a_broken_configured_reference_holds_back_its_structure_only_until_it_is_fixed() {
    let test = "a_broken_configured_reference_holds_back_its_structure_only_until_it_is_fixed";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let (cfg, good) = two_structures(&site);
    let reference = site.dir.path().join("ref/ref.las");
    // A truncated copy: the header promises points the file does not hold.
    put_in_place(&reference, &good[..good.len() / 2]);

    let mut d = site.start(&cfg);
    d.wait_for(
        Duration::from_secs(60),
        "gate was not monitored beside the broken reference",
        || count(&site, GATE_ACCEPTED) == 1,
    );
    assert!(d.running(), "the daemon stopped; log:\n{}", d.log_text());
    // The broken reference is a failed epoch of wall, and nothing of wall is accepted: its
    // dropped scan waits in the drop folder rather than becoming the reference.
    d.wait_for(
        Duration::from_secs(30),
        "no failed epoch for the reference",
        || count(&site, WALL_FAILED) == 1,
    );
    assert_eq!(count(&site, WALL_ACCEPTED), 0);
    assert!(site.drop.join("2026-01-08T08-00.las").is_file());
    assert!(!site.drop.join("quarantine").exists());
    // The journal names the file and the reason.
    let log = d.log_text();
    let held = log
        .lines()
        .find(|l| l.contains("this structure is not monitored until its configured reference"))
        .unwrap_or_else(|| panic!("no error line; log:\n{log}"));
    assert!(held.contains("ERROR"), "{held}");
    assert!(held.contains(&reference.display().to_string()), "{held}");
    assert!(held.contains("did not become the reference"), "{held}");
    assert!(
        held.contains("it is tried again once the file changes"),
        "{held}"
    );
    // The operators are told: the `epoch failed` email names the reference's file.
    d.wait_for(Duration::from_secs(30), "no epoch-failed email", || {
        mail_with(&site.outbox, "epoch failed").is_some()
    });
    let mail = mail_with(&site.outbox, "epoch failed").unwrap();
    assert!(header(&mail, "Subject").contains("wall"));
    assert!(plain(&mail).contains("ref.las"), "{}", plain(&mail));
    // So does `status`.
    let st = status(&cfg);
    let line = st
        .lines()
        .find(|l| l.contains("reference     NOT TAKEN"))
        .unwrap_or_else(|| panic!("{st}"));
    assert!(line.contains("ref.las failed as epoch"), "{line}");
    // The rescans (every second) do not read the unchanged file again: nothing more is
    // recorded, and no second email.
    std::thread::sleep(Duration::from_secs(3));
    assert_eq!(count(&site, WALL_FAILED), 1);
    assert_eq!(count(&site, WALL_ACCEPTED), 0);

    // The engineer puts the good file in its place: taken at the next rescan.
    put_in_place(&reference, &good);
    reference_taken_then_stop(&site, &mut d, "the fixed reference was not taken");
    assert!(!status(&cfg).contains("NOT TAKEN"));
}

#[test]
fn a_missing_configured_reference_is_reported_and_taken_when_it_appears() {
    let test = "a_missing_configured_reference_is_reported_and_taken_when_it_appears";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let (cfg, good) = two_structures(&site);
    let reference = site.dir.path().join("ref/ref.las");

    let mut d = site.start(&cfg);
    d.wait_for(
        Duration::from_secs(60),
        "gate was not monitored beside the missing reference",
        || count(&site, GATE_ACCEPTED) == 1,
    );
    let log = d.log_text();
    let held = log
        .lines()
        .find(|l| l.contains("this structure is not monitored until its configured reference"))
        .unwrap_or_else(|| panic!("no error line; log:\n{log}"));
    assert!(held.contains(&reference.display().to_string()), "{held}");
    assert!(held.contains("No such file or directory"), "{held}");
    assert!(held.contains("it is tried again at every rescan"), "{held}");
    // As for any file the system would not let damwatch read: recorded as failed (and
    // emailed) at the third attempt, two rescans on, not at the first.
    d.wait_for(
        Duration::from_secs(30),
        "no failed epoch for the reference",
        || count(&site, WALL_FAILED) == 1,
    );
    let error = site.db.rows(
        "SELECT e.error FROM epochs e JOIN structures s ON s.id = e.structure_id \
         WHERE s.name = 'wall'",
    );
    assert!(error[0][0].contains("read 3 times"), "{error:?}");
    d.wait_for(Duration::from_secs(30), "no epoch-failed email", || {
        mail_with(&site.outbox, "epoch failed").is_some()
    });
    let st = status(&cfg);
    assert!(
        st.contains(&format!(
            "reference     NOT TAKEN: {} does not exist",
            reference.display()
        )),
        "{st}"
    );
    // Recorded once: the rescans look for the file without recording it again.
    std::thread::sleep(Duration::from_secs(3));
    assert_eq!(count(&site, WALL_FAILED), 1);
    assert_eq!(count(&site, WALL_ACCEPTED), 0);

    put_in_place(&reference, &good);
    reference_taken_then_stop(
        &site,
        &mut d,
        "the reference was not taken once it appeared",
    );
}

/// The `epoch failed` emails in the site's outbox.
fn failed_emails(site: &Site) -> usize {
    eml_files(&site.outbox)
        .iter()
        .filter(|m| header(m, "Subject").contains("epoch failed"))
        .count()
}

#[test]
fn a_missing_configured_reference_is_told_once_not_at_every_start() {
    let test = "a_missing_configured_reference_is_told_once_not_at_every_start";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let (cfg, _) = two_structures(&site);
    let held = "did not become the reference";
    let helds = |d: &Daemon| d.log_text().matches(held).count();

    let mut d = site.start(&cfg);
    d.wait_for(Duration::from_secs(60), "no epoch-failed email", || {
        failed_emails(&site) == 1
    });
    assert_eq!(count(&site, WALL_FAILED), 1);
    assert_eq!(helds(&d), 1, "{}", d.log_text());
    d.stop_ok();

    // A restart (an update, a reboot) tries the file again: still missing, and after the same
    // three attempts it is the failure already recorded, not a new one.
    let mut d = site.start(&cfg);
    d.wait_for(
        Duration::from_secs(60),
        "the restarted daemon did not conclude on the missing reference",
        || helds(&d) == 2,
    );
    let log = d.log_text();
    let last = log.lines().rfind(|l| l.contains(held)).unwrap();
    assert!(last.contains("failed"), "{last}");
    // Its email would be queued in the transaction that recorded it, before that line.
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(count(&site, WALL_FAILED), 1, "{log}");
    assert_eq!(
        failed_emails(&site),
        1,
        "a second email for the same missing file"
    );
    assert!(d.running(), "{log}");
    d.stop_ok();
}

#[test]
fn the_heartbeat_of_a_structure_held_by_its_reference_says_it_is_not_monitored() {
    let test = "the_heartbeat_of_a_structure_held_by_its_reference_says_it_is_not_monitored";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let (cfg, good) = two_structures_with(&site, "heartbeat_every = \"1h\"\n");
    // A truncated reference: recorded as a failed epoch at once (the structure's row exists),
    // so the heartbeat, due at once the first time, goes out while the structure is held.
    put_in_place(
        &site.dir.path().join("ref/ref.las"),
        &good[..good.len() / 2],
    );
    let mut d = site.start(&cfg);
    d.wait_for(Duration::from_secs(60), "no heartbeat of wall", || {
        mail_with(&site.outbox, "[HEARTBEAT] wall").is_some()
    });
    d.stop_ok();
    let m = mail_with(&site.outbox, "[HEARTBEAT] wall").unwrap();
    let subject = header(&m, "Subject");
    assert!(subject.contains("NOT MONITORED"), "{subject}");
    let body = plain(&m);
    assert!(body.contains("wall is NOT MONITORED"), "{body}");
    assert!(body.contains("ref.las"), "names the file: {body}");
}
