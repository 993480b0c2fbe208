//! `damwatch demo`: a year of a concrete wall and an earth slope, end to end, in one folder.
//!
//! In: the current directory (and hidden options for a quicker run). Out: `./damwatch-demo/`
//! holding a configuration, two drop folders filled with simulated monthly epochs of 2026 (a
//! tilting wall field under a seasonal swing; a sliding slope field beside a vegetation patch;
//! one truncated file), the SQLite store the real daemon filled from them, the `.eml` alert
//! emails of the file transport, and a summary on stdout. The daemon is
//! [`crate::daemon::run`] itself, stopped once every dropped file has an epoch row and every
//! email is written, or after a timeout (then the demo fails saying what is missing).

use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use chrono::{DateTime, TimeZone, Utc};

use crate::cluster::Rect;
use crate::config::Config;
use crate::simulate::{FieldDeformation, SimFormat, SimSpec, SurfaceKind, Vegetation, write_epoch};
use crate::store::Store;
use crate::store::report::{EpochSel, ReportArgs};

/// The folder the demo creates in the current directory.
pub const DIR_NAME: &str = "damwatch-demo";
/// The file inside [`DIR_NAME`] that marks it as the demo's own (so a re-run may delete it).
pub const MARKER: &str = ".damwatch-demo";
/// The concrete wall's structure name.
pub const WALL: &str = "concrete-wall";
/// The earth slope's structure name.
pub const SLOPE: &str = "earth-slope";
/// The wall field that tilts steadily (row 1, column 2: u 4–6 m, v 2–4 m).
pub const WALL_TILT_FIELD: &str = "001_002";
/// The slope field that slides outward (row 1, column 3: u 6–8 m, v 2–4 m).
pub const SLOPE_SLIDE_FIELD: &str = "001_003";
/// Tilt of the wall field per month, gon.
pub const TILT_GON_PER_MONTH: f64 = 0.04;
/// Amplitude of the seasonal swing of the whole wall along its normal, metres.
pub const SEASONAL_M: f64 = 0.0015;
/// Slide of the slope field per month along its normal, metres.
pub const SLIDE_M_PER_MONTH: f64 = 0.003;
/// Name of the truncated file dropped into the slope's folder with the full demo (12 epochs).
pub const CORRUPT_NAME: &str = "2026-06-15T12-00.las";

/// Name of the truncated file for a demo of `epochs` months: mid-month after the first half of
/// them (so it falls inside the simulated year, between two good epochs).
pub fn corrupt_name(epochs: u32) -> String {
    format!("2026-{:02}-15T12-00.las", (epochs / 2).clamp(1, 12))
}

/// `damwatch demo` options (all hidden: the default is the full demo).
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Monthly epochs per structure, from January 2026 (3 to 12).
    #[arg(long, hide = true, default_value_t = 12, value_parser = clap::value_parser!(u32).range(3..=12))]
    pub epochs: u32,
    /// Smaller surfaces (10 m × 6 m instead of 20 m × 10 m), for quick tests.
    #[arg(long, hide = true)]
    pub small: bool,
    /// Give up after this many seconds of daemon time.
    #[arg(long, hide = true, default_value_t = 90)]
    pub timeout_s: u64,
}

/// The wall's and the slope's rules and settings, as written into the demo's configuration.
/// Limits are chosen at least 0.02 gon / 2 mm away from any epoch's true value (the simulated
/// fits scatter by ~0.003 gon and ~0.1 mm per 2 m field).
const STRUCTURES_TOML: &str = r#"
[[structure]]
name = "concrete-wall"
drop = "drop/concrete-wall"
# A "monitoring running" email every week (the first at the start): when it stops coming,
# alarms cannot reach anybody either.
heartbeat_every = "7d"
surface = "concrete"
field_size = 2.0
  [structure.recipients]
  warning = ["engineer@dam.example.org"]
  alarm = ["engineer@dam.example.org", "safety@dam.example.org"]
  # 0.04 gon a month: over 0.10 gon from April (0.12), fires at persistence 2 in May.
  [[structure.rule]]
  name = "tilt-warning"
  metric = "angle"
  level = "warning"
  above = 0.10
  persistence = 2
  # Over 0.30 gon in September (0.32).
  [[structure.rule]]
  name = "tilt-alarm"
  metric = "angle"
  level = "alarm"
  above = 0.30
  # The seasonal swing (±1.5 mm along the normal) stays below this: no field fires on it.
  [[structure.rule]]
  name = "offset-warning"
  metric = "offset"
  level = "warning"
  above = 0.004

[[structure]]
name = "earth-slope"
drop = "drop/earth-slope"
heartbeat_every = "7d"
surface = "earth"
field_size = 2.0
  [structure.recipients]
  warning = ["engineer@dam.example.org"]
  alarm = ["engineer@dam.example.org", "safety@dam.example.org"]
  # 3 mm a month: over 10 mm from May (12 mm), fires at persistence 2 in June.
  [[structure.rule]]
  name = "slide-warning"
  metric = "offset"
  level = "warning"
  above = 0.010
  persistence = 2
  # Over 25 mm in October (27 mm).
  [[structure.rule]]
  name = "slide-alarm"
  metric = "offset"
  level = "alarm"
  above = 0.025
"#;

/// A TOML string literal for `s` (quotes and escapes as TOML wants them).
fn toml_str(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

/// The demo's configuration file.
fn config_text(root: &Path) -> String {
    let outbox = root.join("outbox");
    format!(
        "# Written by `damwatch demo`. Relative paths are relative to this file's folder.\n\
         version = 1\n\n\
         [store]\npath = \"damwatch.db\"\n\n\
         [daemon]\n# Short, so the demo does not wait: the files are renamed into place anyway.\n\
         settle = \"200ms\"\nrescan_every = \"1s\"\non_done = \"keep\"\n\n\
         [smtp]\n# Emails become .eml files instead of going to a mail server.\n\
         transport = \"file\"\noutbox_dir = {}\n\
         from = \"damwatch demo <damwatch@dam.example.org>\"\n\
           [smtp.retry]\n  initial = \"1s\"\n  max = \"10s\"\n\
         {STRUCTURES_TOML}",
        toml_str(&outbox.to_string_lossy())
    )
}

/// Acquisition time of month `m` (0 = January 2026): the 1st at 08:00 UTC.
fn month_time(m: u32) -> anyhow::Result<DateTime<Utc>> {
    Utc.with_ymd_and_hms(2026, m + 1, 1, 8, 0, 0)
        .single()
        .with_context(|| format!("month {m} of 2026 has no 1st at 08:00"))
}

/// The file name of an epoch: its acquisition time, as the daemon orders and dates them.
fn epoch_name(t: DateTime<Utc>) -> String {
    format!("{}.las", t.format("%Y-%m-%dT%H-%M"))
}

fn size_m(small: bool) -> [f64; 2] {
    if small { [10.0, 6.0] } else { [20.0, 10.0] }
}

/// Every field id of a grid of 2 m fields over `size` (both sizes divide evenly).
fn field_ids(size: [f64; 2]) -> Vec<String> {
    let (cols, rows) = (
        (size[0] / 2.0).round() as u32,
        (size[1] / 2.0).round() as u32,
    );
    (0..rows)
        .flat_map(|r| (0..cols).map(move |c| format!("{r:03}_{c:03}")))
        .collect()
}

/// The wall in month `m`: every field swings by ±1.5 mm·sin(2π·m/12) along the normal, and
/// [`WALL_TILT_FIELD`] tilts by 0.04 gon a month on top.
fn wall_spec(m: u32, small: bool) -> anyhow::Result<SimSpec> {
    let size = size_m(small);
    let swing = SEASONAL_M * (2.0 * std::f64::consts::PI * f64::from(m) / 12.0).sin();
    let mut deformations = BTreeMap::new();
    for id in field_ids(size) {
        let tilt = if id == WALL_TILT_FIELD {
            TILT_GON_PER_MONTH * f64::from(m)
        } else {
            0.0
        };
        deformations.insert(
            id,
            FieldDeformation {
                tilt_u_gon: tilt,
                offset_m: swing,
                ..FieldDeformation::default()
            },
        );
    }
    Ok(SimSpec {
        kind: SurfaceKind::Wall,
        size_m: size,
        spacing_m: 0.05,
        noise_m: 0.001,
        field_size_m: [2.0, 2.0],
        deformations,
        acquired_at: month_time(m)?,
        seed: 1000 + u64::from(m),
        ..SimSpec::default()
    })
}

/// The slope in month `m`: a vegetation patch at the left (u 0–3 m, v 3–6 m) and
/// [`SLOPE_SLIDE_FIELD`] sliding outward by 3 mm a month.
fn slope_spec(m: u32, small: bool) -> anyhow::Result<SimSpec> {
    let mut deformations = BTreeMap::new();
    deformations.insert(
        SLOPE_SLIDE_FIELD.to_string(),
        FieldDeformation {
            offset_m: SLIDE_M_PER_MONTH * f64::from(m),
            ..FieldDeformation::default()
        },
    );
    Ok(SimSpec {
        kind: SurfaceKind::Slope,
        slope_deg: 30.0,
        size_m: size_m(small),
        spacing_m: 0.05,
        noise_m: 0.003,
        vegetation: vec![Vegetation {
            rect: Rect {
                u0: 0.0,
                v0: 3.0,
                u1: 3.0,
                v1: 6.0,
            },
            fraction: 0.15,
        }],
        field_size_m: [2.0, 2.0],
        deformations,
        acquired_at: month_time(m)?,
        seed: 2000 + u64::from(m),
        ..SimSpec::default()
    })
}

/// Makes `root` empty and ours: removes an earlier demo (recognised by [`MARKER`]), refuses
/// anything else.
fn prepare_dir(root: &Path) -> anyhow::Result<()> {
    match std::fs::symlink_metadata(root) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => anyhow::bail!("cannot look at {}: {e}", root.display()),
        Ok(m) if m.is_dir() && root.join(MARKER).is_file() => {
            std::fs::remove_dir_all(root)
                .with_context(|| format!("removing the earlier demo folder {}", root.display()))?;
        }
        Ok(_) => anyhow::bail!(
            "{} already exists and was not made by `damwatch demo` (it has no {MARKER} file): \
             move it away or run the demo in another folder",
            root.display()
        ),
    }
    std::fs::create_dir_all(root).with_context(|| format!("creating {}", root.display()))?;
    std::fs::write(
        root.join(MARKER),
        "made by `damwatch demo`; the next run deletes this folder\n",
    )
    .with_context(|| format!("writing {}", root.join(MARKER).display()))?;
    Ok(())
}

/// Simulates `spec` into `staging` and renames the LAS file into `drop` (the way a complete
/// file should arrive); the `.truth.json` stays in `staging`.
fn drop_epoch(spec: &SimSpec, staging: &Path, drop: &Path) -> anyhow::Result<String> {
    let name = epoch_name(spec.acquired_at);
    let tmp = staging.join(&name);
    write_epoch(spec, &tmp, SimFormat::Las)
        .with_context(|| format!("simulating {}", tmp.display()))?;
    std::fs::rename(&tmp, drop.join(&name))
        .with_context(|| format!("moving {} into {}", tmp.display(), drop.display()))?;
    Ok(name)
}

/// What the store shows of the dropped files.
#[derive(Debug, Default)]
struct Progress {
    /// (structure, file name) pairs without an epoch row yet.
    missing: Vec<String>,
    /// Outbox rows not yet sent.
    unsent: i64,
}

impl Progress {
    fn done(&self) -> bool {
        self.missing.is_empty() && self.unsent == 0
    }
}

async fn progress(
    db: &Path,
    expected: &BTreeMap<&'static str, Vec<String>>,
) -> Result<Progress, sqlx::Error> {
    let opts = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(db)
        .read_only(true);
    let pool = sqlx::SqlitePool::connect_with(opts).await?;
    let rows: Vec<(String, String)> = sqlx::query_as(
        "SELECT s.name, e.file_path FROM epochs e JOIN structures s ON s.id = e.structure_id",
    )
    .fetch_all(&pool)
    .await?;
    let unsent: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM outbox WHERE status <> 'sent'")
        .fetch_one(&pool)
        .await?;
    pool.close().await;
    let seen: BTreeSet<(String, String)> = rows
        .into_iter()
        .map(|(s, p)| {
            let name = Path::new(&p)
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or(p);
            (s, name)
        })
        .collect();
    let mut missing = Vec::new();
    for (s, names) in expected {
        for n in names {
            if !seen.contains(&(s.to_string(), n.clone())) {
                missing.push(format!("{s}/{n}"));
            }
        }
    }
    Ok(Progress { missing, unsent })
}

/// Polls the store until every dropped file has an epoch row and the outbox is empty, or
/// `timeout` passes; returns the last state seen.
async fn wait_done(
    db: &Path,
    expected: &BTreeMap<&'static str, Vec<String>>,
    timeout: Duration,
) -> Progress {
    let start = Instant::now();
    loop {
        // The database appears when the daemon starts; until then every file is missing.
        let p = if db.is_file() {
            progress(db, expected).await.unwrap_or_else(|_| Progress {
                missing: vec!["(the database could not be read yet)".into()],
                unsent: 0,
            })
        } else {
            Progress {
                missing: vec!["(no database yet)".into()],
                unsent: 0,
            }
        };
        if p.done() || start.elapsed() >= timeout {
            return p;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Runs the daemon on `config` until the dropped files are processed.
async fn run_daemon(
    config: Config,
    db: &Path,
    expected: &BTreeMap<&'static str, Vec<String>>,
    timeout: Duration,
) -> anyhow::Result<()> {
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let mut daemon = tokio::spawn(crate::daemon::run(config, async {
        let _ = rx.await;
    }));
    let p = tokio::select! {
        r = &mut daemon => {
            return match r {
                Ok(Ok(())) => Err(anyhow::anyhow!("the daemon stopped before the files were processed")),
                Ok(Err(e)) => Err(e.context("the daemon failed")),
                Err(e) => Err(anyhow::anyhow!("the daemon task failed: {e}")),
            };
        }
        p = wait_done(db, expected, timeout) => p,
    };
    let _ = tx.send(());
    daemon
        .await
        .map_err(|e| anyhow::anyhow!("the daemon task failed: {e}"))?
        .context("the daemon failed")?;
    if !p.done() {
        let mut what = Vec::new();
        if !p.missing.is_empty() {
            what.push(format!("not processed: {}", p.missing.join(", ")));
        }
        if p.unsent > 0 {
            what.push(format!("{} emails not written", p.unsent));
        }
        anyhow::bail!(
            "the daemon did not finish within {} s: {}",
            timeout.as_secs(),
            what.join("; ")
        );
    }
    Ok(())
}

/// The `.eml` files of `outbox` with their contents.
fn eml_files(outbox: &Path) -> anyhow::Result<Vec<(PathBuf, String)>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(outbox).with_context(|| format!("listing {}", outbox.display()))? {
        let p = e
            .with_context(|| format!("listing {}", outbox.display()))?
            .path();
        if p.extension().is_some_and(|x| x == "eml") {
            let text = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
            out.push((p, String::from_utf8_lossy(&text).into_owned()));
        }
    }
    out.sort();
    Ok(out)
}

/// Prints the per-structure summary, the wall's latest report and where to look.
async fn summary(root: &Path, db: &Path, out: &mut dyn Write) -> anyhow::Result<()> {
    let store = Store::open(db)
        .await
        .with_context(|| format!("opening {}", db.display()))?;
    let emls = eml_files(&root.join("outbox"))?;
    let rel = |p: &Path| {
        p.strip_prefix(root.parent().unwrap_or(root))
            .unwrap_or(p)
            .display()
            .to_string()
    };
    let pool = store.pool();
    for name in [WALL, SLOPE] {
        let counts: Vec<(String, i64)> = sqlx::query_as(
            "SELECT e.status, COUNT(*) FROM epochs e JOIN structures s ON s.id = e.structure_id \
             WHERE s.name = ? GROUP BY e.status ORDER BY e.status",
        )
        .bind(name)
        .fetch_all(pool)
        .await?;
        let n = |st: &str| counts.iter().find(|c| c.0 == st).map(|c| c.1).unwrap_or(0);
        writeln!(
            out,
            "\n== {name}: {} epochs accepted, {} failed",
            n("accepted"),
            n("failed")
        )?;
        let failed: Vec<(String, Option<String>)> = sqlx::query_as(
            "SELECT e.file_path, e.error FROM epochs e JOIN structures s ON s.id = e.structure_id \
             WHERE s.name = ? AND e.status = 'failed' ORDER BY e.id",
        )
        .bind(name)
        .fetch_all(pool)
        .await?;
        for (f, why) in failed {
            let file = Path::new(&f)
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or(f);
            writeln!(
                out,
                "   failed: {file}: {} (quarantined in drop/{name}/quarantine/)",
                why.unwrap_or_default()
            )?;
        }
        // Every transition an email reports as news: started firing, escalated, one-off event.
        let fired: Vec<(String, String, Option<String>)> = sqlx::query_as(
            "SELECT json_extract(t.transition_json, '$.level'), \
                    json_extract(t.transition_json, '$.message'), e.acquired_at \
             FROM alert_transitions t JOIN structures s ON s.id = t.structure_id \
             LEFT JOIN epochs e ON e.id = t.epoch_id \
             WHERE s.name = ? \
               AND json_extract(t.transition_json, '$.kind') IN ('firing', 'escalated', 'event') \
             ORDER BY t.id",
        )
        .bind(name)
        .fetch_all(pool)
        .await?;
        writeln!(out, "   alerts that fired: {}", fired.len())?;
        for (level, message, at) in fired {
            let at = at
                .as_deref()
                .map(|a| a.get(..10).unwrap_or(a))
                .unwrap_or("?");
            writeln!(out, "   - {at} {level}: {message}")?;
        }
        let mails: Vec<(String, String)> = sqlx::query_as(
            "SELECT o.message_id, o.subject FROM outbox o JOIN structures s ON s.id = o.structure_id \
             WHERE s.name = ? ORDER BY o.id",
        )
        .bind(name)
        .fetch_all(pool)
        .await?;
        writeln!(out, "   emails written: {}", mails.len())?;
        for (mid, subject) in mails {
            let bare = mid.trim_matches(|c| c == '<' || c == '>');
            let file = emls
                .iter()
                .find(|(_, text)| text.contains(bare))
                .map(|(p, _)| rel(p))
                .unwrap_or_else(|| "(no .eml file found)".into());
            writeln!(out, "   - {file}: {subject}")?;
        }
    }
    writeln!(out, "\n== damwatch status\n")?;
    let config = Config::load(&root.join("damwatch.toml"))?;
    crate::ops::status(
        &config,
        &store,
        crate::ops::OpsFormat::Table,
        chrono::Utc::now(),
        out,
    )
    .await
    .context("printing the status")?;
    writeln!(out, "\n== Latest report of {WALL}\n")?;
    let args = ReportArgs {
        structure: Some(WALL.to_string()),
        epoch: EpochSel::Latest,
        format: crate::analyze::OutputFormat::Table,
    };
    crate::store::report::report(&store, &args, out)
        .await
        .with_context(|| format!("reporting the latest epoch of {WALL}"))?;
    store.close().await;
    let cfg = format!("{DIR_NAME}/damwatch.toml");
    writeln!(
        out,
        "\n== Where to look\n\
         \x20  {DIR_NAME}/                 everything (delete it, or run `damwatch demo` again)\n\
         \x20  {DIR_NAME}/drop/<name>/     the scans the daemon took; quarantine/ holds the bad one\n\
         \x20  {DIR_NAME}/simulated/<name>/ what each simulated epoch truly holds (*.truth.json)\n\
         \x20  {DIR_NAME}/outbox/*.eml     the alert emails\n\
         \x20  damwatch --config {cfg} status\n\
         \x20  damwatch --config {cfg} status --check     (one line and exit 0/1/2/3 for a monitoring system)\n\
         \x20  damwatch --config {cfg} alerts list      (then: alerts ack ID --by NAME)\n\
         \x20  damwatch --config {cfg} report --structure {WALL}\n\
         \x20  damwatch --config {cfg} trend --structure {WALL} --metric angle --field {WALL_TILT_FIELD}\n\
         \x20  damwatch --config {cfg} trend --structure {SLOPE} --metric offset --plot slope.png\n\
         \x20  damwatch --config {cfg} export --structure {SLOPE}\n\
         \x20  damwatch --config {cfg} backup --to demo-backup.db      (a checked copy of the database)\n\
         \x20  damwatch --config {cfg} run     (the daemon itself: drop more scans into drop/<name>/)"
    )?;
    Ok(())
}

/// Runs `damwatch demo` in the current directory.
pub fn run(args: &DemoArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let cwd = std::env::current_dir().context("reading the current directory")?;
    let root = cwd.join(DIR_NAME);
    prepare_dir(&root)?;
    let mut expected: BTreeMap<&'static str, Vec<String>> = BTreeMap::new();
    for name in [WALL, SLOPE] {
        for sub in ["drop", "simulated"] {
            let d = root.join(sub).join(name);
            std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
        }
        expected.insert(name, Vec::new());
    }
    let outbox = root.join("outbox");
    std::fs::create_dir_all(&outbox).with_context(|| format!("creating {}", outbox.display()))?;
    let cfg_path = root.join("damwatch.toml");
    std::fs::write(&cfg_path, config_text(&root))
        .with_context(|| format!("writing {}", cfg_path.display()))?;

    crate::print_out(&format!(
        "Simulating {} monthly epochs of 2026 for {WALL} and {SLOPE} in {} ...\n",
        args.epochs,
        root.display()
    ))?;
    let corrupt_after = args.epochs / 2;
    for m in 0..args.epochs {
        let w = wall_spec(m, args.small)?;
        let s = slope_spec(m, args.small)?;
        let (wd, sd) = (root.join("drop").join(WALL), root.join("drop").join(SLOPE));
        let wn = drop_epoch(&w, &root.join("simulated").join(WALL), &wd)?;
        let sn = drop_epoch(&s, &root.join("simulated").join(SLOPE), &sd)?;
        if m + 1 == corrupt_after {
            // A transfer cut short: the first third of a real slope file, between two months.
            let bytes = std::fs::read(sd.join(&sn))
                .with_context(|| format!("reading {}", sd.join(&sn).display()))?;
            let bad = sd.join(corrupt_name(args.epochs));
            std::fs::write(&bad, &bytes[..bytes.len() / 3])
                .with_context(|| format!("writing {}", bad.display()))?;
            expected
                .entry(SLOPE)
                .or_default()
                .push(corrupt_name(args.epochs));
        }
        expected.entry(WALL).or_default().push(wn);
        expected.entry(SLOPE).or_default().push(sn);
    }
    crate::print_out(&format!(
        "Simulated in {:.1} s. Running the daemon on {} \
         (its warning about the truncated file is part of the demo) ...\n",
        started.elapsed().as_secs_f64(),
        cfg_path.display()
    ))?;
    let config = Config::load(&cfg_path)?;
    let db = config.store.path.clone();
    let rt = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    rt.block_on(async {
        let t = Instant::now();
        run_daemon(config, &db, &expected, Duration::from_secs(args.timeout_s)).await?;
        crate::print_out(&format!(
            "The daemon processed every file in {:.1} s.\n",
            t.elapsed().as_secs_f64()
        ))?;
        let stdout = std::io::stdout();
        let mut out = stdout.lock();
        summary(&root, &db, &mut out).await
    })?;
    crate::print_out(&format!(
        "\nDemo done in {:.1} s.\n",
        started.elapsed().as_secs_f64()
    ))?;
    Ok(())
}
