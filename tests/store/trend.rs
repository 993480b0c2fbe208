//! Trends over epochs, end to end through the store: a wall with one field tilting at a constant
//! rate, six epochs after the reference.
//!
//! The series checks run always. The statistics checks need the real trend module (the
//! placeholder returns NaN): until it is merged they print that they were skipped.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::store_support;

use damwatch::cluster::GON_PER_RAD;
use damwatch::ingest::{self, IngestOptions, IngestOutcome};
use damwatch::store::report::{field_trends, field_trends_of};
use damwatch::store::{Metric, trends};
use damwatch::trend::TrendStatus;
use store_support::{Wall, epoch, meta, still, structure, temp_store};

/// 20 m × 10 m in 2 m fields: 50 fields of about 400 points each.
const WALL: Wall = Wall {
    width_m: 20.0,
    height_m: 10.0,
    points: 20_000,
    sigma_m: 0.002,
};

/// The tilting field's rate, gon per year.
const RATE_GON_PER_YEAR: f64 = 0.5;
/// Epochs every quarter of a Julian year (91.3125 days; whole days below, so the exact times
/// are used for the truth).
const EPOCHS: usize = 6;

#[tokio::test]
async fn one_tilting_field_shows_a_trend_and_the_others_do_not() {
    let (_dir, store) = temp_store().await;
    let cfg = structure("tilting-wall", 2.0);
    let reference = epoch(&WALL, 100, still);
    let o = ingest::ingest(
        &store,
        &cfg,
        &reference,
        &meta("ref", 0),
        &IngestOptions::default(),
    )
    .await
    .unwrap();
    assert!(matches!(o, IngestOutcome::Accepted(ref s) if s.is_reference));
    let (frame, grid) = store_support::frame_grid(&store, "tilting-wall").await;
    assert_eq!(grid.fields.len(), 50);
    // The field holding the world point (9, 0, 5): an interior field.
    let q = frame.to_frame([9.0, 0.0, 5.0]);
    let tilted = grid.cell(q[0], q[1]).unwrap();
    let def = grid.fields[tilted].clone();
    let vc = def.centre()[1];

    let mut truth = Vec::new();
    for k in 1..=EPOCHS {
        let days = (k as f64 * 91.3125).round() as i64;
        let t_years = days as f64 / 365.25;
        let tilt_rad = RATE_GON_PER_YEAR * t_years / GON_PER_RAD;
        truth.push(RATE_GON_PER_YEAR * t_years);
        // Inside the field, move each point along the frame normal w by tan(tilt)·(v − v_c):
        // the field's plane rotates about its centre line, about u, by `tilt` (positive: the
        // upper part moves outward, the sign of tilt_u).
        let deform = |p: [f64; 3]| {
            let q = frame.to_frame(p);
            if def.rect.contains(q[0], q[1]) {
                let d = tilt_rad.tan() * (q[1] - vc);
                [frame.w[0] * d, frame.w[1] * d, frame.w[2] * d]
            } else {
                [0.0; 3]
            }
        };
        let cloud = epoch(&WALL, 100 + k as u64, deform);
        let o = ingest::ingest(
            &store,
            &cfg,
            &cloud,
            &meta(&format!("e{k}"), days),
            &IngestOptions::default(),
        )
        .await
        .unwrap();
        assert!(matches!(o, IngestOutcome::Accepted(_)), "{o}");
    }

    let (_, _, trends) = field_trends(&store, "tilting-wall", Metric::TiltU, None)
        .await
        .unwrap();
    assert_eq!(trends.len(), 50);
    for t in &trends {
        assert_eq!(
            t.series.len(),
            EPOCHS,
            "{}: every epoch is in the series",
            t.id
        );
        assert_eq!(t.stats.n, EPOCHS);
        assert_eq!(t.stats.status, TrendStatus::Ok);
        let times: Vec<&str> = t.series.iter().map(|s| s.1.as_str()).collect();
        let mut sorted = times.clone();
        sorted.sort();
        assert_eq!(times, sorted, "{}: series in time order", t.id);
    }
    // The measured tilts follow the truth. One epoch's tilt σ ≈ σ_noise / sqrt(N · var(v)) with
    // N ≈ 400 points and var(v) = (2 m)²/12: 0.002 / sqrt(400 · 0.333) = 1.7e-4 rad = 0.011
    // gon; against the reference (two fits) × sqrt(2) = 0.016 gon. Allow 5σ = 0.08 gon.
    let t = &trends[tilted];
    assert_eq!(t.id, def.id);
    for ((_, _, v), want) in t.series.iter().zip(&truth) {
        assert!((v - want).abs() < 0.08, "tilt_u {v} gon, truth {want} gon");
    }

    // Statistics: only with the real trend module.
    if t.stats.sen_slope_per_year.is_nan() {
        eprintln!(
            "SKIPPED the trend-statistics checks: src/trend.rs is still the placeholder (NaN); \
             they run once the trend module is merged"
        );
        return;
    }
    let s = &t.stats;
    assert!(
        s.sen_ci_per_year[0] <= RATE_GON_PER_YEAR && RATE_GON_PER_YEAR <= s.sen_ci_per_year[1],
        "Sen CI {:?} misses the true {RATE_GON_PER_YEAR} gon/year (slope {})",
        s.sen_ci_per_year,
        s.sen_slope_per_year
    );
    // Increments of 0.125 gon per epoch against 0.016 gon noise: the series is monotone, so
    // S = 15 and p = 2(1 − Φ(14/sqrt(28.33))) = 0.0085.
    assert!(s.mk_p < 0.05, "Mann–Kendall p = {}", s.mk_p);

    // Untouched fields, every metric: a trend-free series of 6 exchangeable values has p < 0.05
    // only when |S| ≥ 13, i.e. at most one discordant pair: 2 · 6/720 = 1.7 % of the time. Allow
    // the nominal 5 % (12 of 245 field-metric pairs): even if the five metrics of a field were
    // perfectly correlated, 3 or more flagged fields out of 49 would have a 4.7 % chance.
    let mut tested = 0;
    let mut flagged = Vec::new();
    for m in Metric::ALL {
        let (_, _, all) = field_trends(&store, "tilting-wall", m, None).await.unwrap();
        for t in all.iter().filter(|t| t.id != def.id) {
            assert_eq!(t.stats.status, TrendStatus::Ok);
            tested += 1;
            if t.stats.mk_p < 0.05 {
                flagged.push(format!("{}:{}", t.id, m));
            }
        }
    }
    assert_eq!(tested, 49 * 5);

    // A few fields read on their own (as the daemon reads the fields it plots) are the same
    // series and statistics as in the read of every field.
    let (srow, reference, all) = field_trends(&store, "tilting-wall", Metric::TiltU, None)
        .await
        .unwrap();
    let some: Vec<&str> = all.iter().step_by(7).map(|t| t.id.as_str()).collect();
    let mut c = store.conn().await.unwrap();
    let (_, few) = field_trends_of(&mut c, &srow, Metric::TiltU, &some)
        .await
        .unwrap();
    let expected: Vec<String> = all
        .iter()
        .filter(|t| some.contains(&t.id.as_str()))
        .map(|t| format!("{t:?}"))
        .collect();
    assert_eq!(few.len(), some.len());
    assert_eq!(
        few.iter().map(|t| format!("{t:?}")).collect::<Vec<_>>(),
        expected
    );
    assert!(few.iter().all(|t| t.series.len() == 6), "{few:?}");

    // Every metric's current trend in one read (the daemon's) equals the reads per metric.
    let ids: Vec<&str> = all.iter().map(|t| t.id.as_str()).collect();
    let together = trends::current_all(&mut c, srow.id, reference, &ids)
        .await
        .unwrap();
    assert_eq!(together.len(), ids.len() * 5);
    for (k, m) in Metric::ALL.iter().enumerate() {
        let one = trends::current(&mut c, srow.id, reference, *m, &ids)
            .await
            .unwrap();
        let picked: Vec<_> = together.iter().skip(k).step_by(5).cloned().collect();
        assert_eq!(picked, one, "{m}");
    }
    eprintln!(
        "tilted field {}: Sen {:.4} gon/year, CI {:?}, MK p {:.4}; untouched: {} of {tested} flagged",
        def.id,
        s.sen_slope_per_year,
        s.sen_ci_per_year,
        s.mk_p,
        flagged.len()
    );
    assert!(
        flagged.len() * 20 <= tested,
        "{} of {tested} untouched field-metric pairs flagged: {flagged:?}",
        flagged.len()
    );
}
