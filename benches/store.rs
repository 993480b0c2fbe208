//! Storing one epoch of 10 000 fields, trend update included.
//!
//! A synthetic 200 m × 50 m wall in 1 m fields (10 000 fields, 30 points each) is ingested as a
//! reference and then as `DAMWATCH_BENCH_EPOCHS` (default 4) later epochs. For each, the fit
//! (`ingest::prepare`) and the store transaction (`ingest::write` + commit: the epoch row,
//! 10 000 field results, 10 000 comparisons with the reference, 10 000 with the previous epoch
//! and 50 000 trends) are timed separately; the store part is reported as time and rows/s.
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

const WIDTH_M: f64 = 200.0;
const HEIGHT_M: f64 = 50.0;
const POINTS_PER_FIELD: usize = 30;

fn wall(seed: u64) -> MemoryCloud {
    let mut rng = StdRng::seed_from_u64(seed);
    let noise = Normal::new(0.0, 0.002).unwrap();
    let n = (WIDTH_M * HEIGHT_M) as usize * POINTS_PER_FIELD;
    let mut pts = vec![
        [0.0, 0.0, 0.0],
        [WIDTH_M, 0.0, 0.0],
        [0.0, 0.0, HEIGHT_M],
        [WIDTH_M, 0.0, HEIGHT_M],
    ];
    for _ in 0..n {
        pts.push([
            rng.random_range(0.0..WIDTH_M),
            noise.sample(&mut rng),
            rng.random_range(0.0..HEIGHT_M),
        ]);
    }
    MemoryCloud::new(pts, None)
}

fn meta(k: usize) -> EpochMeta {
    EpochMeta {
        path: format!("/bench/epoch-{k}.las").into(),
        sha256: format!("{k:064x}"),
        size_bytes: 1,
        acquired_at: Utc.with_ymd_and_hms(2026, 1, 1, 0, 0, 0).unwrap()
            + Duration::days(30 * k as i64),
        time_source: TimeSource::Name,
        water_level_m: None,
        temperature_c: None,
        notes: None,
    }
}

#[tokio::main(flavor = "current_thread")]
async fn main() {
    let epochs: usize = std::env::var("DAMWATCH_BENCH_EPOCHS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(4);
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(&dir.path().join("bench.db")).await.unwrap();
    let mut cfg = StructureConfig::new("bench-wall", Surface::Concrete, [1.0, 1.0]);
    cfg.outward = Some([0.0, 1.0, 0.0]);
    println!(
        "epoch  fields   fit[s]  store[s]   rows   rows/s  (store: one transaction, synchronous=FULL)"
    );
    for k in 0..=epochs {
        let cloud = wall(k as u64);
        let t = Instant::now();
        let p = ingest::prepare(&store, &cfg, &cloud, &meta(k), None)
            .await
            .unwrap();
        let fit_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let mut tx = store.begin(FailAt::never()).await.unwrap();
        let out = ingest::write(&mut tx, &p, damwatch::store::DEFAULT_BATCH_ROWS)
            .await
            .unwrap();
        tx.commit().await.unwrap();
        let store_s = t.elapsed().as_secs_f64();
        let IngestOutcome::Accepted(s) = out else {
            panic!("epoch {k}: {out}");
        };
        println!(
            "{:>5} {:>7} {:>8.2} {:>9.3} {:>6} {:>8.0}{}",
            s.epoch_id,
            s.fields,
            fit_s,
            store_s,
            s.rows_written,
            s.rows_written as f64 / store_s,
            if s.is_reference { "  (reference)" } else { "" }
        );
    }
    // The reads inside each transaction: the previous epoch's fit and the whole trend series.
    let mut c = store.conn().await.unwrap();
    let t = Instant::now();
    let fit = damwatch::store::results::fit_of(&mut c, 2).await.unwrap();
    let fit_read_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let series = damwatch::store::results::series(&mut c, 1, 1)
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
    drop(c);
    let size = std::fs::metadata(dir.path().join("bench.db"))
        .map(|m| m.len())
        .unwrap_or(0)
        + std::fs::metadata(dir.path().join("bench.db-wal"))
            .map(|m| m.len())
            .unwrap_or(0);
    println!("database + WAL: {:.1} MB", size as f64 / 1e6);
}
