//! Shared by the `store_*` integration tests: a synthetic wall generator (plane plus Gaussian
//! noise, with an optional per-point deformation) and helpers for a temporary store.

#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use chrono::{DateTime, Duration, TimeZone, Utc};
use damwatch::cloud::spill::MemoryCloud;
use damwatch::cluster::{Frame, Grid, Surface};
use damwatch::config::StructureConfig;
use damwatch::ingest::EpochMeta;
use damwatch::store::{Store, TimeSource};
use rand::{Rng, SeedableRng, rngs::StdRng};
use rand_distr::{Distribution, Normal};

/// A vertical wall in the world x–z plane, facing +y.
#[derive(Debug, Clone, Copy)]
pub struct Wall {
    /// Along x, metres.
    pub width_m: f64,
    /// Along z, metres.
    pub height_m: f64,
    /// Points per epoch (besides the four exact corners).
    pub points: usize,
    /// Noise along y, metres (1σ).
    pub sigma_m: f64,
}

/// One epoch of the wall: uniform points plus `noise` along y, each moved by `deform(p)` (a
/// world displacement). The four corners are exact, so the frame's extent is the wall's.
pub fn epoch(wall: &Wall, seed: u64, deform: impl Fn([f64; 3]) -> [f64; 3]) -> MemoryCloud {
    let mut rng = StdRng::seed_from_u64(seed);
    let noise = Normal::new(0.0, wall.sigma_m).unwrap();
    let mut pts = Vec::with_capacity(wall.points + 4);
    for (x, z) in [
        (0.0, 0.0),
        (wall.width_m, 0.0),
        (0.0, wall.height_m),
        (wall.width_m, wall.height_m),
    ] {
        pts.push([x, 0.0, z]);
    }
    for _ in 0..wall.points {
        let x = rng.random_range(0.0..wall.width_m);
        let z = rng.random_range(0.0..wall.height_m);
        let p = [x, noise.sample(&mut rng), z];
        let d = deform(p);
        pts.push([p[0] + d[0], p[1] + d[1], p[2] + d[2]]);
    }
    MemoryCloud::new(pts, None)
}

/// No deformation.
pub fn still(_: [f64; 3]) -> [f64; 3] {
    [0.0; 3]
}

/// The structure config the tests use: concrete, outward +y, square fields.
pub fn structure(name: &str, field_m: f64) -> StructureConfig {
    let mut s = StructureConfig::new(name, Surface::Concrete, [field_m, field_m]);
    s.outward = Some([0.0, 1.0, 0.0]);
    s
}

/// The time origin of the tests' epochs (in the past, with room: an epoch dated more than a
/// day ahead of the present is failed, and the longest series spans a few years).
pub fn t0() -> DateTime<Utc> {
    Utc.with_ymd_and_hms(2023, 3, 1, 8, 0, 0).unwrap()
}

/// Metadata of a synthetic epoch: a made-up content hash from `tag`, acquired `days` after t0.
pub fn meta(tag: &str, days: i64) -> EpochMeta {
    use sha2::Digest;
    let hash: String = sha2::Sha256::digest(tag.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    EpochMeta {
        path: format!("/scans/{tag}.las").into(),
        sha256: hash,
        size_bytes: 1000,
        acquired_at: t0() + Duration::days(days),
        time_source: TimeSource::Sidecar,
        water_level_m: Some(231.5),
        temperature_c: Some(4.0),
        notes: Some(format!("epoch {tag}")),
        stamp: None,
        sidecar: None,
    }
}

/// A fresh store in a temporary folder (kept alive by the returned guard).
pub async fn temp_store() -> (tempfile::TempDir, Store) {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(&dir.path().join("damwatch.db")).await.unwrap();
    (dir, store)
}

/// The frozen frame and grid of a structure.
pub async fn frame_grid(store: &Store, name: &str) -> (Frame, Grid) {
    let mut c = store.conn().await.unwrap();
    damwatch::store::structures::by_name(&mut c, name)
        .await
        .unwrap()
        .unwrap()
        .frame_grid()
        .unwrap()
        .unwrap()
}

/// Row counts of every table, to check that a failed transaction left nothing.
pub async fn counts(store: &Store) -> Vec<(&'static str, i64)> {
    let mut out = Vec::new();
    for t in TABLES {
        let sql = format!("SELECT COUNT(*) FROM {t}");
        let n: i64 = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
            .fetch_one(store.pool())
            .await
            .unwrap();
        out.push((*t, n));
    }
    out
}

/// Every table of the schema.
pub const TABLES: &[&str] = &[
    "structures",
    "rebaselines",
    "epochs",
    "field_results",
    "comparisons",
    "field_trends",
    "alerts",
    "alert_events",
    "silences",
    "outbox",
    "outbox_events",
];
