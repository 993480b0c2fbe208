#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `deploy/install.sh` into a temporary DESTDIR, and the systemd files it installs.
//!
//! The script runs on a temporary copy of the source tree (deploy/, docs/, config/), so that a
//! missing `config/damwatch.example.toml` can be replaced by a stand-in without touching the
//! repository, and with a dummy file as the binary (`--binary`): nothing here builds damwatch.
//! Checks: two runs give the same tree (paths, types, modes, contents); the expected files exist
//! with the expected modes; an existing configuration is never overwritten; a missing example
//! configuration stops the script before it installs anything; PREFIX moves the binary and the
//! unit's ExecStart=. Where the systemd tools are on PATH: `systemd-analyze verify` on the unit,
//! `systemd-analyze security --offline=true` (exposure ≤ 2.0), and systemd-sysusers and
//! systemd-tmpfiles applied to the DESTDIR (`--root`, as root only).

use std::collections::BTreeMap;
use std::fs;
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Copies `from` into `to` recursively (regular files and folders only).
fn copy_tree(from: &Path, to: &Path) {
    fs::create_dir_all(to).unwrap();
    for e in fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let t = e.file_type().unwrap();
        let dest = to.join(e.file_name());
        if t.is_dir() {
            copy_tree(&e.path(), &dest);
        } else if t.is_file() {
            fs::copy(e.path(), &dest).unwrap();
        }
    }
}

/// A temporary source tree: deploy/, docs/ and config/ of the repository, with a stand-in
/// example configuration when the repository has none yet. Returns the tree's root.
fn source_copy(dir: &Path, with_example: bool) -> PathBuf {
    let src = dir.join("src");
    copy_tree(&repo().join("deploy"), &src.join("deploy"));
    if repo().join("docs").is_dir() {
        copy_tree(&repo().join("docs"), &src.join("docs"));
    }
    fs::create_dir_all(src.join("config")).unwrap();
    let example = repo().join("config/damwatch.example.toml");
    let copy = src.join("config/damwatch.example.toml");
    if !with_example {
        return src;
    }
    if example.is_file() {
        fs::copy(&example, &copy).unwrap();
    } else {
        println!(
            "note: config/damwatch.example.toml does not exist yet: using a stand-in in the temporary copy"
        );
        fs::write(&copy, "# stand-in example configuration\nversion = 1\n").unwrap();
    }
    src
}

/// A dummy executable standing in for the damwatch binary.
fn dummy_binary(dir: &Path) -> PathBuf {
    let b = dir.join("damwatch-dummy");
    fs::write(&b, "#!/bin/sh\nexit 0\n").unwrap();
    fs::set_permissions(&b, fs::Permissions::from_mode(0o755)).unwrap();
    b
}

fn run_install(src: &Path, binary: &Path, destdir: &Path, prefix: Option<&str>) -> Output {
    let mut c = Command::new("sh");
    c.arg(src.join("deploy/install.sh"))
        .arg("--binary")
        .arg(binary)
        .env("DESTDIR", destdir)
        .env_remove("PREFIX");
    if let Some(p) = prefix {
        c.env("PREFIX", p);
    }
    c.output().expect("run sh deploy/install.sh")
}

fn assert_ok(o: &Output, what: &str) {
    assert!(
        o.status.success(),
        "{what} failed ({}):\nstdout:\n{}\nstderr:\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// One entry of a tree snapshot.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Node {
    Dir { mode: u32 },
    File { mode: u32, contents: Vec<u8> },
    Link { target: PathBuf },
}

/// Every path below `root` (relative), with its type, permission bits (incl. setgid) and contents.
fn snapshot(root: &Path) -> BTreeMap<PathBuf, Node> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Node>) {
        for e in fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            let rel = p.strip_prefix(root).unwrap().to_path_buf();
            let m = fs::symlink_metadata(&p).unwrap();
            let mode = m.permissions().mode() & 0o7777;
            if m.file_type().is_symlink() {
                out.insert(
                    rel,
                    Node::Link {
                        target: fs::read_link(&p).unwrap(),
                    },
                );
            } else if m.is_dir() {
                out.insert(rel, Node::Dir { mode });
                walk(root, &p, out);
            } else {
                out.insert(
                    rel,
                    Node::File {
                        mode,
                        contents: fs::read(&p).unwrap(),
                    },
                );
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, &mut out);
    out
}

fn mode_of(p: &Path) -> u32 {
    fs::symlink_metadata(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .permissions()
        .mode()
        & 0o7777
}

/// The `d` lines of the tmpfiles snippet: path → mode.
fn tmpfiles_dirs(snippet: &str) -> BTreeMap<String, u32> {
    snippet
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            (f.len() >= 3 && f[0] == "d")
                .then(|| (f[1].to_string(), u32::from_str_radix(f[2], 8).unwrap()))
        })
        .collect()
}

fn on_path(tool: &str) -> bool {
    Command::new("sh")
        .arg("-c")
        .arg(format!("command -v {tool}"))
        .output()
        .is_ok_and(|o| o.status.success())
}

#[test]
fn install_twice_gives_the_same_tree_with_the_expected_files_and_modes() {
    let tmp = tempfile::tempdir().unwrap();
    let src = source_copy(tmp.path(), true);
    let bin = dummy_binary(tmp.path());
    let dest = tmp.path().join("dest");

    assert_ok(&run_install(&src, &bin, &dest, None), "first install");
    let first = snapshot(&dest);
    let second_run = run_install(&src, &bin, &dest, None);
    assert_ok(&second_run, "second install");
    let second = snapshot(&dest);
    // Same paths first (a clearer message than a whole-map diff), then same nodes.
    let p1: Vec<&PathBuf> = first.keys().collect();
    let p2: Vec<&PathBuf> = second.keys().collect();
    assert_eq!(p1, p2, "the second run changed the set of paths");
    for (p, n) in &first {
        assert_eq!(
            Some(n),
            second.get(p),
            "{} differs after the second run",
            p.display()
        );
    }
    assert!(
        String::from_utf8_lossy(&second_run.stdout).contains("keeping the existing"),
        "the second run should report that it kept the configuration"
    );

    let example = fs::read(src.join("config/damwatch.example.toml")).unwrap();
    let file = |rel: &str, mode: u32, contents: &[u8]| {
        let p = dest.join(rel);
        assert_eq!(
            mode_of(&p),
            mode,
            "{rel}: mode {:o}, want {mode:o}",
            mode_of(&p)
        );
        assert_eq!(fs::read(&p).unwrap(), contents, "{rel}: contents");
    };
    file("usr/bin/damwatch", 0o755, &fs::read(&bin).unwrap());
    // With the default PREFIX the unit is installed unchanged.
    file(
        "lib/systemd/system/damwatch.service",
        0o644,
        &fs::read(src.join("deploy/damwatch.service")).unwrap(),
    );
    file(
        "lib/systemd/system/damwatch-backup.service",
        0o644,
        &fs::read(src.join("deploy/damwatch-backup.service")).unwrap(),
    );
    file(
        "lib/systemd/system/damwatch-down.service",
        0o644,
        &fs::read(src.join("deploy/damwatch-down.service")).unwrap(),
    );
    file(
        "lib/systemd/system/damwatch-backup.timer",
        0o644,
        &fs::read(src.join("deploy/damwatch-backup.timer")).unwrap(),
    );
    file(
        "usr/lib/sysusers.d/damwatch.conf",
        0o644,
        &fs::read(src.join("deploy/damwatch.sysusers")).unwrap(),
    );
    file(
        "usr/lib/tmpfiles.d/damwatch.conf",
        0o644,
        &fs::read(src.join("deploy/damwatch.tmpfiles")).unwrap(),
    );
    file("etc/damwatch/damwatch.toml", 0o644, &example);
    file(
        "usr/share/doc/damwatch/damwatch.example.toml",
        0o644,
        &example,
    );
    for doc in ["operator.md", "engineer.md", "formats.md"] {
        if src.join("docs").join(doc).is_file() {
            file(
                &format!("usr/share/doc/damwatch/{doc}"),
                0o644,
                &fs::read(src.join("docs").join(doc)).unwrap(),
            );
        }
    }

    // The folders have the modes the tmpfiles snippet gives them at boot, so the staged tree
    // and a booted system agree (setgid on /srv/damwatch included).
    let snippet = fs::read_to_string(src.join("deploy/damwatch.tmpfiles")).unwrap();
    let dirs = tmpfiles_dirs(&snippet);
    assert_eq!(
        dirs.keys().map(String::as_str).collect::<Vec<_>>(),
        [
            "/etc/damwatch",
            "/srv/damwatch",
            "/var/backups/damwatch",
            "/var/lib/damwatch"
        ]
    );
    for (path, mode) in &dirs {
        let p = dest.join(path.trim_start_matches('/'));
        assert_eq!(mode_of(&p), *mode, "{path}: mode {:o}", mode_of(&p));
    }
    assert_eq!(dirs["/srv/damwatch"], 0o2770);

    // The unit's own directory modes agree with the snippet (systemd applies them at start).
    let unit = fs::read_to_string(src.join("deploy/damwatch.service")).unwrap();
    assert!(unit.contains("StateDirectoryMode=0750") && dirs["/var/lib/damwatch"] == 0o750);
    assert!(unit.contains("ConfigurationDirectoryMode=0750") && dirs["/etc/damwatch"] == 0o750);
}

#[test]
fn an_existing_configuration_is_not_overwritten() {
    let tmp = tempfile::tempdir().unwrap();
    let src = source_copy(tmp.path(), true);
    let bin = dummy_binary(tmp.path());
    let dest = tmp.path().join("dest");
    let conf = dest.join("etc/damwatch/damwatch.toml");
    fs::create_dir_all(conf.parent().unwrap()).unwrap();
    let site = b"# the site's own configuration\nversion = 1\n";
    fs::write(&conf, site).unwrap();
    fs::set_permissions(&conf, fs::Permissions::from_mode(0o600)).unwrap();

    for run in ["first", "second"] {
        assert_ok(&run_install(&src, &bin, &dest, None), run);
        assert_eq!(
            fs::read(&conf).unwrap(),
            site,
            "{run} run changed the config"
        );
        assert_eq!(mode_of(&conf), 0o600, "{run} run changed the config's mode");
    }
    // The example still lands in the docs.
    assert_eq!(
        fs::read(dest.join("usr/share/doc/damwatch/damwatch.example.toml")).unwrap(),
        fs::read(src.join("config/damwatch.example.toml")).unwrap()
    );
}

#[test]
fn a_missing_example_configuration_stops_before_anything_is_installed() {
    let tmp = tempfile::tempdir().unwrap();
    let src = source_copy(tmp.path(), false);
    let bin = dummy_binary(tmp.path());
    let dest = tmp.path().join("dest");
    let o = run_install(&src, &bin, &dest, None);
    assert!(
        !o.status.success(),
        "install.sh succeeded without the example configuration"
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("damwatch.example.toml"),
        "unclear error: {err}"
    );
    assert!(
        !dest.exists(),
        "install.sh created {} before failing",
        dest.display()
    );
}

#[test]
fn a_missing_binary_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let src = source_copy(tmp.path(), true);
    let dest = tmp.path().join("dest");
    let o = run_install(&src, &tmp.path().join("no-such-binary"), &dest, None);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no-such-binary"), "unclear error: {err}");
    assert!(!dest.exists());
}

#[test]
fn prefix_moves_the_binary_and_the_units_execstart() {
    let tmp = tempfile::tempdir().unwrap();
    let src = source_copy(tmp.path(), true);
    let bin = dummy_binary(tmp.path());
    let dest = tmp.path().join("dest");
    assert_ok(
        &run_install(&src, &bin, &dest, Some("/opt/damwatch/")),
        "install with PREFIX",
    );
    assert_eq!(mode_of(&dest.join("opt/damwatch/bin/damwatch")), 0o755);
    assert!(!dest.join("usr/bin/damwatch").exists());
    let unit = fs::read_to_string(dest.join("lib/systemd/system/damwatch.service")).unwrap();
    assert!(
        unit.lines().any(|l| l
            == "ExecStart=/opt/damwatch/bin/damwatch run --config /etc/damwatch/damwatch.toml"),
        "ExecStart= does not follow PREFIX:\n{unit}"
    );
    assert!(!unit.contains("/usr/bin/damwatch"));
    let backup =
        fs::read_to_string(dest.join("lib/systemd/system/damwatch-backup.service")).unwrap();
    assert!(
        backup
            .lines()
            .any(|l| l.starts_with("ExecStart=/opt/damwatch/bin/damwatch backup ")),
        "the backup's ExecStart= does not follow PREFIX:\n{backup}"
    );
    assert!(!backup.contains("/usr/bin/damwatch"));
    let down = fs::read_to_string(dest.join("lib/systemd/system/damwatch-down.service")).unwrap();
    assert!(
        down.lines().any(|l| l
            == "ExecStart=/opt/damwatch/bin/damwatch notify-down --config /etc/damwatch/damwatch.toml"),
        "the down email's ExecStart= does not follow PREFIX:\n{down}"
    );
    assert!(!down.contains("/usr/bin/damwatch"));
    assert!(
        dest.join("opt/damwatch/share/doc/damwatch/damwatch.example.toml")
            .is_file()
    );
}

/// `systemd-analyze verify` refuses a unit whose ExecStart= binary does not exist, and
/// `--root` would need a whole systemd tree; so the check runs on copies whose ExecStart= names
/// the dummy binary by its absolute path. Everything else is the installed units, byte for byte:
/// the daemon, the backup service and its timer (verified together: the timer names the
/// service).
#[test]
fn systemd_analyze_verify_accepts_the_units() {
    if !on_path("systemd-analyze") {
        println!("skipped: systemd-analyze is not on PATH (apt-get install systemd provides it)");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let bin = dummy_binary(tmp.path());
    let unit = fs::read_to_string(repo().join("deploy/damwatch.service")).unwrap();
    assert!(unit.contains("ExecStart=/usr/bin/damwatch run --config /etc/damwatch/damwatch.toml"));
    let backup = fs::read_to_string(repo().join("deploy/damwatch-backup.service")).unwrap();
    assert!(backup.contains(
        "ExecStart=/usr/bin/damwatch backup --config /etc/damwatch/damwatch.toml --to /var/backups/damwatch --keep 14"
    ));
    // The daemon's failures start the down email.
    assert!(unit.lines().any(|l| l == "OnFailure=damwatch-down.service"));
    let down = fs::read_to_string(repo().join("deploy/damwatch-down.service")).unwrap();
    assert!(
        down.contains(
            "ExecStart=/usr/bin/damwatch notify-down --config /etc/damwatch/damwatch.toml"
        )
    );
    // A configuration that cannot be used is not restarted (the same file would fail again),
    // and both units share the state folder where the daemon keeps the configuration it last
    // started with, which the down email then uses (damwatch::last_good).
    assert!(
        unit.lines()
            .any(|l| l == format!("RestartPreventExitStatus={}", damwatch::config::EXIT_CONFIG))
    );
    for u in [&unit, &down] {
        assert!(u.lines().any(|l| l == "StateDirectory=damwatch"));
    }
    let mut copies = Vec::new();
    for (name, text) in [
        ("damwatch.service", unit),
        ("damwatch-backup.service", backup),
        ("damwatch-down.service", down),
        (
            "damwatch-backup.timer",
            fs::read_to_string(repo().join("deploy/damwatch-backup.timer")).unwrap(),
        ),
    ] {
        let copy = tmp.path().join(name);
        fs::write(
            &copy,
            text.replace("/usr/bin/damwatch", &bin.display().to_string()),
        )
        .unwrap();
        copies.push(copy);
    }
    let o = Command::new("systemd-analyze")
        .arg("verify")
        .args(&copies)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    // verify exits 0 even for unknown keys and unparsable values, which it only prints; so any
    // line about the units is a failure too.
    let about_unit: Vec<&str> = text.lines().filter(|l| l.contains("damwatch")).collect();
    assert!(
        o.status.success() && about_unit.is_empty(),
        "systemd-analyze verify ({}):\n{text}",
        o.status
    );
}

/// The exposure target of the deployment issue: `systemd-analyze security` ≤ 2.0 ("OK").
/// `--offline=true` exists from systemd 250 on; older versions skip.
#[test]
fn systemd_analyze_security_exposure_is_at_most_2() {
    if !on_path("systemd-analyze") {
        println!("skipped: systemd-analyze is not on PATH (apt-get install systemd provides it)");
        return;
    }
    let v = Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .unwrap();
    let version: Option<u32> = String::from_utf8_lossy(&v.stdout)
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok());
    if version.is_none_or(|n| n < 250) {
        println!("skipped: systemd-analyze {version:?} has no --offline (needs systemd >= 250)");
        return;
    }
    // The daemon, and the backup service that reads its database at night.
    for unit in [
        "damwatch.service",
        "damwatch-backup.service",
        "damwatch-down.service",
    ] {
        let o = Command::new("systemd-analyze")
            .args(["security", "--offline=true", "--no-pager"])
            .arg(repo().join("deploy").join(unit))
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&o.stdout);
        let line = text
            .lines()
            .find(|l| l.contains("Overall exposure level"))
            .unwrap_or_else(|| {
                panic!(
                    "{unit}: no exposure line:\n{text}\n{}",
                    String::from_utf8_lossy(&o.stderr)
                )
            });
        let score: f64 = line
            .rsplit(':')
            .next()
            .and_then(|s| s.split_whitespace().next())
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("{unit}: cannot read the score in {line:?}"));
        println!("{}", line.trim());
        assert!(score <= 2.0, "{unit}: exposure {score} > 2.0: {line}");
    }
}

/// systemd-sysusers and systemd-tmpfiles applied to the installed snippets inside the DESTDIR
/// (`--root`): the user exists with its home, and the folders and the credential placeholder
/// get their owners and modes. Needs root (tmpfiles changes owners).
#[test]
fn sysusers_and_tmpfiles_apply_to_the_staged_tree() {
    if !(on_path("systemd-sysusers") && on_path("systemd-tmpfiles")) {
        println!("skipped: systemd-sysusers or systemd-tmpfiles is not on PATH");
        return;
    }
    let uid = Command::new("id").arg("-u").output().unwrap();
    if String::from_utf8_lossy(&uid.stdout).trim() != "0" {
        println!("skipped: systemd-tmpfiles --root needs root to set owners");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let src = source_copy(tmp.path(), true);
    let bin = dummy_binary(tmp.path());
    let dest = tmp.path().join("dest");
    assert_ok(&run_install(&src, &bin, &dest, None), "install");
    let root = format!("--root={}", dest.display());
    let o = Command::new("systemd-sysusers")
        .arg(&root)
        .output()
        .unwrap();
    assert_ok(&o, "systemd-sysusers --root");
    let passwd = fs::read_to_string(dest.join("etc/passwd")).unwrap();
    let user = passwd
        .lines()
        .find(|l| l.starts_with("damwatch:"))
        .unwrap_or_else(|| panic!("no damwatch user in:\n{passwd}"));
    let f: Vec<&str> = user.split(':').collect();
    assert_eq!(f[5], "/var/lib/damwatch", "{user}");
    assert_eq!(f[6], "/usr/sbin/nologin", "{user}");
    let group = fs::read_to_string(dest.join("etc/group")).unwrap();
    assert!(group.lines().any(|l| l.starts_with("damwatch:")), "{group}");

    let o = Command::new("systemd-tmpfiles")
        .arg(&root)
        .arg("--create")
        .output()
        .unwrap();
    assert_ok(&o, "systemd-tmpfiles --root --create");
    // Owners as the snippet says, by the ids sysusers allocated inside the DESTDIR.
    let (uid, gid): (u32, u32) = (f[2].parse().unwrap(), f[3].parse().unwrap());
    let owner = |rel: &str| {
        let m = fs::metadata(dest.join(rel)).unwrap();
        (m.uid(), m.gid())
    };
    assert_eq!(owner("var/lib/damwatch"), (uid, gid));
    assert_eq!(owner("var/backups/damwatch"), (uid, gid));
    assert_eq!(owner("srv/damwatch"), (uid, gid));
    assert_eq!(owner("etc/damwatch"), (0, gid));
    assert_eq!(owner("etc/damwatch/smtp-password"), (0, gid));
    let pw = dest.join("etc/damwatch/smtp-password");
    assert_eq!(mode_of(&pw), 0o640);
    assert_eq!(fs::read(&pw).unwrap(), b"", "the placeholder is empty");
    assert_eq!(mode_of(&dest.join("srv/damwatch")), 0o2770);
    assert_eq!(mode_of(&dest.join("var/lib/damwatch")), 0o750);
    assert_eq!(mode_of(&dest.join("etc/damwatch")), 0o750);
    // A second application keeps an existing password (f lines never truncate).
    fs::write(&pw, "secret\n").unwrap();
    assert_ok(
        &Command::new("systemd-tmpfiles")
            .arg(&root)
            .arg("--create")
            .output()
            .unwrap(),
        "systemd-tmpfiles again",
    );
    assert_eq!(fs::read(&pw).unwrap(), b"secret\n");
}
