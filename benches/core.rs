//! In-memory benchmark of the numerical core (no file I/O): frame, both fits and the
//! comparison on a synthetic wall pair. `cargo bench --bench core [-- POINTS_PER_EPOCH]`.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

#[path = "../tests/library/common/mod.rs"]
mod common;

use std::time::Instant;

use damwatch::analyze::{AnalysisOptions, analyze};
use damwatch::cloud::spill::MemoryCloud;
use damwatch::cluster::compare::CompareParams;
use damwatch::cluster::frame::FrameOptions;
use damwatch::cluster::{FitParams, Layout};

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let n: f64 = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(5_000_000.0);
    // A 100 m × 20 m wall; spacing chosen for the requested point count; 2 m fields.
    let spacing = (2000.0 / n).sqrt();
    let mut wall = common::Surface::wall(30.0, [100.0, 20.0], spacing, 0.003, 2.0);
    wall.origin = [500_000.0, 5_600_000.0, 100.0];
    wall.outliers = 0.005;
    let t = Instant::now();
    let r = MemoryCloud::new(wall.points(1), None);
    wall.deform.insert(
        (10, 3),
        common::Deform {
            tilt_u: 0.001,
            ..Default::default()
        },
    );
    let c = MemoryCloud::new(wall.points(2), None);
    let total = r.points().count() + c.points().count();
    eprintln!(
        "generated {total} points in {:.2} s",
        t.elapsed().as_secs_f64()
    );
    let opts = AnalysisOptions {
        frame: FrameOptions {
            outward: Some(wall.w),
            ..Default::default()
        },
        layout: Layout::square(2.0),
        fit: FitParams {
            rms_max: 0.025,
            ..FitParams::default()
        },
        compare: CompareParams::default(),
        c2c: true,
    };
    for round in 0..3 {
        let t = Instant::now();
        let a = analyze(&r, &c, &opts).unwrap();
        let s = t.elapsed().as_secs_f64();
        let sig = a.comparison.fields.iter().filter(|f| f.significant).count();
        println!(
            "round {round}: {total} points, {} fields ({sig} significant) in {s:.3} s = {:.1} M points/s",
            a.grid.fields.len(),
            total as f64 / s / 1e6
        );
    }
}
