//! The README's commands run as written, so it cannot rot. Each `sh` block's `damwatch …` lines
//! run in a temporary folder, in order, through `sh -c` (quotes and redirections as a user's
//! shell reads them) with the test build of `damwatch` first on `PATH`:
//! - "Two commands": `cargo run --release -- demo` is the demo test (tests/demo.rs) and below;
//!   `cargo test` is what `.ci/run` runs.
//! - "After the demo": the demo, then every line; then what they did (an acknowledged alert, a
//!   JSON report, GeoJSON, two PNGs, the recorded re-baseline), and that the README's picture is
//!   byte for byte the one the `analyze` line draws from the demo's scans.
//! - "Analyse two epochs": every line.
//! - "Configuration": the README's TOML as the file, a simulated `scan.las`, then every line.
//! - "Installation as a service": `install.sh` into a temporary `DESTDIR` (instead of `sudo`),
//!   with the test binary in place of the release build, which the test does not make
//!   (`cargo build --release` is what `cargo run --release -- demo` does first).
//! - "Commands": the table names every subcommand `damwatch --help` lists.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::cli_support;

#[test]
fn readme_analyse_commands_run() {
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
    let section = readme.split("## Analyse two epochs").nth(1).unwrap();
    let block = section
        .split("```sh")
        .nth(1)
        .unwrap()
        .split("```")
        .next()
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut ran = 0;
    for line in block
        .lines()
        .map(str::trim)
        .filter(|l| l.starts_with("damwatch "))
    {
        let args: Vec<&str> = line.split_whitespace().skip(1).collect();
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_damwatch"))
            .args(&args)
            .current_dir(dir.path())
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{line}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        ran += 1;
    }
    assert_eq!(ran, 4);
    // The raster was written and is a PNG.
    let png = std::fs::read(dir.path().join("change.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG"));
}

/// The `sh` code block of a README section (the first one after the heading).
fn block(readme: &str, heading: &str, fence: &str) -> String {
    let section = readme
        .split(heading)
        .nth(1)
        .unwrap_or_else(|| panic!("no section {heading:?}"));
    let section = section.split("\n## ").next().unwrap();
    section
        .split(fence)
        .nth(1)
        .unwrap_or_else(|| panic!("no {fence} block in {heading:?}"))
        .split("```")
        .next()
        .unwrap()
        .to_string()
}

fn readme() -> String {
    std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap()
}

/// Runs a README line through `sh -c` in `dir`, with the test binary first on PATH.
fn sh(dir: &std::path::Path, line: &str) -> std::process::Output {
    let bin = std::path::Path::new(env!("CARGO_BIN_EXE_damwatch"))
        .parent()
        .unwrap()
        .to_path_buf();
    let path = std::env::join_paths(
        std::iter::once(bin).chain(std::env::split_paths(&std::env::var_os("PATH").unwrap())),
    )
    .unwrap();
    std::process::Command::new("sh")
        .arg("-c")
        .arg(line)
        .current_dir(dir)
        .env("PATH", path)
        .env_remove("DAMWATCH_CONFIG")
        .env("RUST_LOG", "warn")
        .output()
        .unwrap()
}

/// Runs every `damwatch …` line of a block; returns the lines and their stdout.
fn run_block(dir: &std::path::Path, block: &str) -> Vec<(String, String)> {
    let mut out = Vec::new();
    for line in block
        .lines()
        .map(str::trim)
        .filter(|l| l.starts_with("damwatch "))
    {
        let o = sh(dir, line);
        assert!(
            o.status.success(),
            "{line}: {}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        out.push((
            line.to_string(),
            String::from_utf8_lossy(&o.stdout).into_owned(),
        ));
    }
    out
}

#[test]
fn readme_tour_after_the_demo_runs() {
    let dir = tempfile::tempdir().unwrap();
    let demo = sh(dir.path(), "damwatch demo");
    assert!(
        demo.status.success(),
        "{}",
        String::from_utf8_lossy(&demo.stderr)
    );
    let ran = run_block(dir.path(), &block(&readme(), "## After the demo", "```sh"));
    assert!(ran.len() >= 12, "only {} commands", ran.len());
    let find = |what: &str| {
        ran.iter()
            .find(|(l, _)| l.contains(what))
            .unwrap_or_else(|| panic!("no README line with {what:?}"))
            .1
            .clone()
    };
    assert!(find(" status").contains("concrete-wall"));
    // The acknowledgement is stored: the list (run again now) shows who.
    let list = sh(
        dir.path(),
        "damwatch --config damwatch-demo/damwatch.toml alerts list",
    );
    assert!(String::from_utf8_lossy(&list.stdout).contains("J. Nowak"));
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("slope.json")).unwrap()).unwrap();
    assert!(json["fields"].as_array().is_some_and(|f| !f.is_empty()));
    let geo: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("slope.geojson")).unwrap()).unwrap();
    assert_eq!(geo["type"], "FeatureCollection");
    for png in ["slope-trend.png", "wall.png"] {
        assert!(
            std::fs::read(dir.path().join(png))
                .unwrap()
                .starts_with(b"\x89PNG"),
            "{png}"
        );
    }
    assert!(find("test-email").contains("accepted"));
    assert!(find(" ingest ").is_empty() || !find(" ingest ").contains("error"));
    // The picture in the README is the demo's: same scans, same drawing.
    let shown = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/docs/img/demo-wall-change-n.png"
    ))
    .unwrap();
    assert!(
        shown == std::fs::read(dir.path().join("wall.png")).unwrap(),
        "docs/img/demo-wall-change-n.png is not what the README's analyze line draws now: copy wall.png over it"
    );
    // The re-baseline is recorded: the wall's latest accepted epoch is now its reference.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let store = damwatch::store::Store::open(&dir.path().join("damwatch-demo/damwatch.db"))
            .await
            .unwrap();
        let mut c = store.conn().await.unwrap();
        let s = damwatch::store::structures::by_name(&mut c, "concrete-wall")
            .await
            .unwrap()
            .unwrap();
        let latest = damwatch::store::epochs::latest_accepted(&mut c, s.id)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(s.reference_epoch_id, Some(latest.id));
        let recorded: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM rebaselines WHERE structure_id = ? AND new_reference_epoch_id = ?",
        )
        .bind(s.id)
        .bind(latest.id)
        .fetch_one(&mut *c)
        .await
        .unwrap();
        assert_eq!(recorded, 1);
    });
}

#[test]
fn readme_configuration_is_valid_and_its_commands_run() {
    let dir = tempfile::tempdir().unwrap();
    let toml = block(&readme(), "## Configuration", "```toml");
    std::fs::write(dir.path().join("damwatch.toml"), &toml).unwrap();
    std::fs::create_dir_all(dir.path().join("drop/wall-a")).unwrap();
    let sim = sh(
        dir.path(),
        "damwatch simulate --size 6x4 --spacing 0.05 --seed 3 --out scan.las",
    );
    assert!(
        sim.status.success(),
        "{}",
        String::from_utf8_lossy(&sim.stderr)
    );
    let ran = run_block(dir.path(), &block(&readme(), "## Configuration", "```sh"));
    assert_eq!(ran.len(), 2);
    assert!(dir.path().join("damwatch.db").is_file());
}

#[test]
fn readme_installation_runs_into_a_destdir() {
    let b = block(&readme(), "## Installation as a service", "```sh");
    let lines: Vec<&str> = b.lines().map(str::trim).filter(|l| !l.is_empty()).collect();
    assert_eq!(lines, ["cargo build --release", "sudo deploy/install.sh"]);
    let dest = tempfile::tempdir().unwrap();
    let o = std::process::Command::new(concat!(env!("CARGO_MANIFEST_DIR"), "/deploy/install.sh"))
        .arg("--binary")
        .arg(env!("CARGO_BIN_EXE_damwatch"))
        .env("DESTDIR", dest.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(dest.path().join("etc/damwatch/damwatch.toml").is_file());
    assert!(
        dest.path()
            .join("lib/systemd/system/damwatch.service")
            .is_file()
    );
}

#[test]
fn readme_command_table_names_every_subcommand() {
    let help = std::process::Command::new(env!("CARGO_BIN_EXE_damwatch"))
        .arg("--help")
        .output()
        .unwrap();
    let help = String::from_utf8_lossy(&help.stdout).into_owned();
    let commands = cli_support::commands_in_help(&help);
    assert!(commands.len() >= 15, "{commands:?}");
    let readme = readme();
    let table = readme.split("## Commands").nth(1).unwrap();
    for c in commands {
        assert!(
            table.contains(&format!("| `{c}` |")),
            "README's command table lacks {c}"
        );
    }
}
