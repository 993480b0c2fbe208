//! Storing one epoch of 10 000 fields, trend update included.
//!
//! A synthetic 200 m × 50 m wall in 1 m fields (10 000 fields, 30 points each) is ingested as a
//! reference and then as `DAMWATCH_BENCH_EPOCHS` (default 4) later epochs. For each, the fit
//! (`ingest::prepare`) and the store transaction (`ingest::write` + commit: the epoch row,
//! 10 000 field results, 10 000 comparisons with the reference, 10 000 with the previous epoch
//! and 50 000 trends) are timed separately; the store part is reported as time and rows/s.
//!
//! The target is relative: storing must take under 10 % of what `damwatch analyze` takes on a
//! 5 M point epoch of the same layout. So the same run also simulates such a pair (200 m × 50 m
//! at 4.47 cm spacing: 5.0 M points per epoch, 500 per field) and times the release binary's
//! `analyze --field-size 1` on it (skip with `DAMWATCH_BENCH_ANALYZE=0`). Both are reported as
//! wall time and as CPU time (user + system, all threads: from `/proc/self/stat` for the store,
//! from `/usr/bin/time` for analyze), because CPU time is much less disturbed by other load on
//! a shared machine than wall time.
//!
//! A long history: `DAMWATCH_BENCH_WIDTH_M=20 DAMWATCH_BENCH_DAYS=1 DAMWATCH_BENCH_EPOCHS=365
//! DAMWATCH_BENCH_ANALYZE=0` stores a year of daily epochs of 1 000 fields (the mean then
//! covers every epoch after the reference; the last lines show the cost at the end).
//!
//! Run: `cargo bench --bench store` (add `--profile dev` for a quick run: the dependencies,
//! SQLite and sqlx included, are optimised in the dev profile too).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Instant;

use chrono::{Duration, TimeZone, Utc};
use damwatch::cloud::spill::MemoryCloud;
use damwatch::cluster::Surface;
use damwatch::config::StructureConfig;
use damwatch::ingest::{self, EpochMeta, IngestOutcome};
use damwatch::store::{FailAt, Store, TimeSource};
use rand::{Rng, SeedableRng, rngs::StdRng};
use rand_distr::{Distribution, Normal};

const HEIGHT_M: f64 = 50.0;

/// Width of the wall, m: `DAMWATCH_BENCH_WIDTH_M`, default 200 (10 000 fields of 1 m).
fn width_m() -> f64 {
    std::env::var("DAMWATCH_BENCH_WIDTH_M")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(200.0)
}
const POINTS_PER_FIELD: usize = 30;

fn wall(seed: u64) -> MemoryCloud {
    let width = width_m();
    let mut rng = StdRng::seed_from_u64(seed);
    let noise = Normal::new(0.0, 0.002).unwrap();
    let n = (width * HEIGHT_M) as usize * POINTS_PER_FIELD;
    let mut pts = vec![
        [0.0, 0.0, 0.0],
        [width, 0.0, 0.0],
        [0.0, 0.0, HEIGHT_M],
        [width, 0.0, HEIGHT_M],
    ];
    for _ in 0..n {
        pts.push([
            rng.random_range(0.0..width),
            noise.sample(&mut rng),
            rng.random_range(0.0..HEIGHT_M),
        ]);
    }
    MemoryCloud::new(pts, None)
}

/// CPU time of this process so far (user + system, every thread), seconds; `/proc/self/stat`
/// counts in clock ticks of 1/100 s on Linux (USER_HZ), so the resolution is 10 ms.
fn cpu_s() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the command name (which is in parentheses and may hold spaces).
    let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) else {
        return f64::NAN;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of the line, 12 and 13 after the name.
    let tick = |i: usize| {
        f.get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    (tick(11) + tick(12)) / 100.0
}

/// `damwatch analyze` on a simulated 5 M point pair of the bench layout: (wall s, CPU s).
fn analyze_baseline(dir: &std::path::Path) -> Option<(f64, f64)> {
    let bin = env!("CARGO_BIN_EXE_damwatch");
    for (name, seed) in [("ref.las", "1"), ("cur.las", "2")] {
        let st = std::process::Command::new(bin)
            .args([
                "simulate",
                "--size",
                "200x50",
                "--spacing",
                "0.0447",
                "--seed",
                seed,
            ])
            .arg("--out")
            .arg(dir.join(name))
            .stdout(std::process::Stdio::null())
            .status()
            .ok()?;
        assert!(st.success(), "simulate failed");
    }
    let times = dir.join("time.txt");
    let out = std::process::Command::new("/usr/bin/time")
        .arg("-o")
        .arg(&times)
        .args(["-f", "%e %U %S", bin, "analyze"])
        .arg(dir.join("ref.las"))
        .arg(dir.join("cur.las"))
        .args(["--field-size", "1", "--format", "json"])
        .stdout(std::process::Stdio::null())
        .status()
        .ok()?;
    assert!(out.success(), "analyze failed");
    let t = std::fs::read_to_string(&times).ok()?;
    let v: Vec<f64> = t
        .lines()
        .last()?
        .split_whitespace()
        .filter_map(|x| x.parse().ok())
        .collect();
    let _ = std::fs::remove_file(dir.join("ref.las"));
    let _ = std::fs::remove_file(dir.join("cur.las"));
    Some((*v.first()?, v.get(1)? + v.get(2)?))
}

/// Days between epochs: `DAMWATCH_BENCH_DAYS`, default 30.
fn days_between() -> i64 {
    std::env::var("DAMWATCH_BENCH_DAYS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(30)
}

fn meta(k: usize) -> EpochMeta {
    EpochMeta {
        path: format!("/bench/epoch-{k}.las").into(),
        sha256: format!("{k:064x}"),
        size_bytes: 1,
        // Ten years back: a long series stays in the past (an epoch dated more than a day
        // ahead is failed, see ingest::acquired_in_the_future).
        acquired_at: Utc.with_ymd_and_hms(2016, 1, 1, 0, 0, 0).unwrap()
            + Duration::days(days_between() * k as i64),
        time_source: TimeSource::Name,
        water_level_m: None,
        temperature_c: None,
        notes: None,
        stamp: None,
        sidecar: None,
    }
}

#[tokio::main(flavor = "current_thread")]
async fn main() {
    // `RUST_LOG=damwatch=debug` prints the time of every stage of the transaction.
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let epochs: usize = std::env::var("DAMWATCH_BENCH_EPOCHS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(4);
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(&dir.path().join("bench.db")).await.unwrap();
    let mut cfg = StructureConfig::new("bench-wall", Surface::Concrete, [1.0, 1.0]);
    cfg.outward = Some([0.0, 1.0, 0.0]);
    let analyze = if std::env::var("DAMWATCH_BENCH_ANALYZE").as_deref() == Ok("0") {
        None
    } else {
        analyze_baseline(dir.path())
    };
    if let Some((wall, cpu)) = analyze {
        println!(
            "analyze, 5.0 M points per epoch, 10 000 fields of 1 m: {wall:.2} s wall, {cpu:.2} s CPU"
        );
    }
    println!(
        "epoch  fields   fit[s]  store[s]  cpu[s]   rows   rows/s  of analyze (wall / CPU)  (store: one transaction, synchronous=FULL)"
    );
    let mut later = Vec::new();
    for k in 0..=epochs {
        let cloud = wall(k as u64);
        let t = Instant::now();
        let p = ingest::prepare(&store, &cfg, &cloud, &meta(k), None)
            .await
            .unwrap();
        let fit_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let c0 = cpu_s();
        let mut tx = store.begin(FailAt::never()).await.unwrap();
        let out = ingest::write(&mut tx, &p, damwatch::store::DEFAULT_BATCH_ROWS)
            .await
            .unwrap();
        let tc = Instant::now();
        tx.commit().await.unwrap();
        tracing::debug!(commit_s = tc.elapsed().as_secs_f64(), "bench commit timing");
        let store_s = t.elapsed().as_secs_f64();
        let cpu = cpu_s() - c0;
        let IngestOutcome::Accepted(s) = out else {
            panic!("epoch {k}: {out}");
        };
        let share = match analyze {
            Some((w, c)) => format!(
                "{:>6.1} % / {:>5.1} %",
                100.0 * store_s / w,
                100.0 * cpu / c
            ),
            None => "-".into(),
        };
        // Long histories: the first epochs, every 50th and the last.
        if epochs <= 10 || k < 5 || k % 50 == 0 || k == epochs {
            println!(
                "{:>5} {:>7} {:>8.2} {:>9.3} {:>7.2} {:>6} {:>8.0}  {share}{}",
                s.epoch_id,
                s.fields,
                fit_s,
                store_s,
                cpu,
                s.rows_written,
                s.rows_written as f64 / store_s,
                if s.is_reference { "  (reference)" } else { "" }
            );
        }
        if !s.is_reference {
            later.push((store_s, cpu));
        }
    }
    if !later.is_empty() {
        let n = later.len() as f64;
        let (w, c) = later
            .iter()
            .fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y));
        print!(
            "mean of the epochs after the reference: {:.3} s wall, {:.2} s CPU",
            w / n,
            c / n
        );
        match analyze {
            Some((aw, ac)) => println!(
                " = {:.1} % / {:.1} % of analyze (target: below 10 %)",
                100.0 * w / n / aw,
                100.0 * c / n / ac
            ),
            None => println!(),
        }
    }
    // The reads inside each transaction: the previous epoch's fit and the whole trend series.
    let mut c = store.conn().await.unwrap();
    let t = Instant::now();
    let fit = damwatch::store::results::fit_of(&mut c, 2).await.unwrap();
    let fit_read_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let series = damwatch::store::results::series(&mut c, 1, 1, None)
        .await
        .unwrap();
    let series_s = t.elapsed().as_secs_f64();
    println!(
        "reads: one fit ({} rows) {:.3} s, the trend series ({} rows) {:.3} s",
        fit.len(),
        fit_read_s,
        series.len(),
        series_s
    );
    // What the daemon reads back after each commit to evaluate its rules: the current trend of
    // every field, per metric.
    let ids: Vec<String> = damwatch::store::results::comparisons_of(
        &mut c,
        2,
        damwatch::store::results::Against::Reference,
        None,
    )
    .await
    .unwrap()
    .into_iter()
    .map(|r| r.field_id)
    .collect();
    let ids: Vec<&str> = ids.iter().map(String::as_str).collect();
    let t = Instant::now();
    let current =
        damwatch::store::trends::current(&mut c, 1, 1, damwatch::store::Metric::ChangeN, &ids)
            .await
            .unwrap();
    println!(
        "reads: the current change-N trend of every field ({} rows) {:.3} s",
        current.len(),
        t.elapsed().as_secs_f64()
    );
    let t = Instant::now();
    let all = damwatch::store::trends::current_all(&mut c, 1, 1, &ids)
        .await
        .unwrap();
    println!(
        "reads: every metric's current trend of every field, one read ({} rows) {:.3} s",
        all.len(),
        t.elapsed().as_secs_f64()
    );
    let page_size: i64 = sqlx::query_scalar("PRAGMA page_size")
        .fetch_one(&mut *c)
        .await
        .unwrap();
    drop(c);
    // What a restarted daemon does at its first epoch: the series into an empty memo, inside a
    // transaction (streamed into the memo's form, not held as rows).
    let cold = Store::open(&dir.path().join("bench.db")).await.unwrap();
    let mut tx = cold.begin(FailAt::never()).await.unwrap();
    let t = Instant::now();
    let s = tx.series(1, 1).await.unwrap();
    let cold_s = t.elapsed().as_secs_f64();
    let values: usize = s.epochs.values().map(|e| e.values.len()).sum();
    tx.rollback().await.unwrap();
    println!(
        "cold memo: the series of {} epochs ({values} usable field values) {cold_s:.3} s",
        s.epochs.len()
    );
    drop(cold);
    let len = |name: &str| {
        std::fs::metadata(dir.path().join(name))
            .map(|m| m.len())
            .unwrap_or(0) as f64
            / 1e6
    };
    println!(
        "database {:.1} MB + WAL {:.1} MB, {page_size}-byte pages",
        len("bench.db"),
        len("bench.db-wal")
    );
    // `damwatch backup` of that database (the WAL not yet checkpointed, as on a running site).
    let args = damwatch::store::backup::BackupArgs {
        to: Some(dir.path().join("backup.db")),
        keep: None,
        check: None,
    };
    let t = Instant::now();
    let b = damwatch::store::backup::backup(&store, &args, Utc::now())
        .await
        .unwrap();
    let backup_s = t.elapsed().as_secs_f64();
    println!(
        "backup: {:.1} MB ({} epochs, {} field results) written and checked in {backup_s:.2} s, {:.0} MB/s",
        b.size_bytes as f64 / 1e6,
        b.epochs,
        b.field_results,
        b.size_bytes as f64 / 1e6 / backup_s
    );
}
