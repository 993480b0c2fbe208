//! The README's commands run as written, so it cannot rot. Every `damwatch …` line of the
//! "Analyse two epochs" section is run in a temporary folder, in order.
#![allow(clippy::unwrap_used, clippy::expect_used)]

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
