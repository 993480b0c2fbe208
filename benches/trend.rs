//! Trend statistics throughput: the store's workload unit, 50 000 series of n = 40 (10 000 fields
//! × 5 metrics per epoch). `cargo bench --bench trend`.
#![allow(missing_docs)]

use damwatch::trend::{self, TrendWorkspace};

fn main() {
    // A noisy, irregularly spaced series of 40 epochs over 3 years.
    let s: Vec<(f64, f64)> = (0..40)
        .map(|i| {
            let t = f64::from(i) * 0.075 + 0.01 * f64::from(i % 3);
            (t, 0.002 * t + 0.001 * (f64::from(i) * 1.7).sin())
        })
        .collect();
    let calls = 50_000u32;
    let mut sink = 0.0;
    let start = std::time::Instant::now();
    for k in 0..calls {
        let mut s2 = s.clone();
        s2[0].1 += f64::from(k % 7);
        sink += trend::trend(&s2, 4).sen_slope_per_year;
    }
    let fresh = start.elapsed();
    let mut ws = TrendWorkspace::new();
    let mut s2 = s.clone();
    let start = std::time::Instant::now();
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
}
