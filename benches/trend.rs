//! Trend statistics throughput.
//!
//! 1. The store's workload unit: 50 000 series of n = 40 (10 000 fields × 5 metrics per epoch).
//! 2. Long series (years of daily or hourly epochs): the direct loop over the n(n−1)/2 pairs
//!    against the O(n log n) path, on the same series in the same run, with the speed-up as
//!    their ratio (the results are checked equal), and the counting fallback of a long series
//!    the O(n log n) path cannot vouch for (forced here; also checked equal).
//!
//! `cargo bench --bench trend` (`-- quick` skips the longest direct runs).
#![allow(missing_docs, clippy::unwrap_used)]

use damwatch::trend::{self, TrendStats, TrendWorkspace};
use std::time::Instant;

/// A noisy, irregularly spaced series of `n` epochs, about `per_year` a year, values rounded to
/// 0.1 mm as stored results often are.
fn series(n: usize, per_year: f64) -> Vec<(f64, f64)> {
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut uniform = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|i| {
            let t = (i as f64 + 0.3 * uniform()) / per_year;
            let y =
                0.0005 * t + 0.001 * (uniform() - 0.5) + 0.0004 * (std::f64::consts::TAU * t).sin();
            (t, (y * 1e4).round() / 1e4)
        })
        .collect()
}

/// Seconds per call of `ws.trend` on `s`, repeated for at least ~0.3 s (at most `max_calls`).
fn time_per_call(ws: &mut TrendWorkspace, s: &[(f64, f64)], max_calls: usize) -> (f64, TrendStats) {
    let start = Instant::now();
    let mut calls = 0;
    let mut last = ws.trend(s, 4);
    calls += 1;
    while calls < max_calls && start.elapsed().as_secs_f64() < 0.3 {
        last = ws.trend(s, 4);
        calls += 1;
    }
    (start.elapsed().as_secs_f64() / calls as f64, last)
}

fn main() {
    let quick = std::env::args().any(|a| a == "quick");
    let s = series(40, 13.0);
    let calls = 50_000u32;
    let mut sink = 0.0;
    let start = Instant::now();
    for k in 0..calls {
        let mut s2 = s.clone();
        s2[0].1 += f64::from(k % 7);
        sink += trend::trend(&s2, 4).sen_slope_per_year;
    }
    let fresh = start.elapsed();
    let mut ws = TrendWorkspace::new();
    let mut s2 = s.clone();
    let start = Instant::now();
    for k in 0..calls {
        s2[0].1 = s[0].1 + f64::from(k % 7);
        sink += ws.trend(&s2, 4).sen_slope_per_year;
    }
    let reused = start.elapsed();
    println!(
        "{calls} calls, n = 40: {:.3} s with fresh buffers ({:.1} µs each), {:.3} s with a \
         reused workspace ({:.1} µs each); checksum {sink:.3}",
        fresh.as_secs_f64(),
        fresh.as_secs_f64() / f64::from(calls) * 1e6,
        reused.as_secs_f64(),
        reused.as_secs_f64() / f64::from(calls) * 1e6,
    );

    println!(
        "\nlong series (default path switch above n = {}):",
        trend::DIRECT_PAIRS_MAX_N
    );
    println!(
        "      n  per year   direct loop   O(n log n)   speed-up   direct slopes MB   counting fallback"
    );
    // The loop at every length (never the counting fallback), as before that existed.
    let mut direct = TrendWorkspace::with_direct_pairs_max(usize::MAX).with_pair_loop_max(u64::MAX);
    let mut fast = TrendWorkspace::with_direct_pairs_max(0);
    // The fallback of a long series the O(n log n) path cannot vouch for, forced.
    let mut counted = TrendWorkspace::with_direct_pairs_max(usize::MAX).with_pair_loop_max(0);
    for &(n, per_year) in &[
        (40usize, 13.0),
        (70, 26.0),
        (100, 52.0),
        (200, 52.0),
        (300, 52.0),
        (500, 52.0),
        (1_000, 365.0),
        (3_650, 365.0),
        (8_760, 8_760.0),
        (26_280, 8_760.0),
    ] {
        let s = series(n, per_year);
        let (tf, rf) = time_per_call(&mut fast, &s, 10_000);
        let pairs_mb = (n * (n - 1) / 2 * 8) as f64 / 1e6;
        let counting = if quick && n > 4_000 || n < 1_000 {
            "-".to_string()
        } else {
            let (tc, rc) = time_per_call(&mut counted, &s, 3);
            assert_eq!(
                format!("{rc:?}"),
                format!("{rf:?}"),
                "counting differs at n = {n}"
            );
            format!("{:.1} ms", tc * 1e3)
        };
        if quick && n > 4_000 || pairs_mb > 1_500.0 {
            println!(
                "{n:>7} {per_year:>9} {:>13} {:>10.3} ms {:>10} {pairs_mb:>18.0} {counting:>19}",
                "skipped",
                tf * 1e3,
                "-"
            );
            continue;
        }
        let (td, rd) = time_per_call(&mut direct, &s, 10_000);
        assert_eq!(
            format!("{rd:?}"),
            format!("{rf:?}"),
            "the two paths differ at n = {n}"
        );
        println!(
            "{n:>7} {per_year:>9} {:>10.3} ms {:>10.3} ms {:>9.1}× {pairs_mb:>18.0} {counting:>19}",
            td * 1e3,
            tf * 1e3,
            td / tf
        );
    }
}
