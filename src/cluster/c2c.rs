//! Detailed analysis of a changed field: cloud-to-cloud distances.
//!
//! In: one field's reference and current points (f32 offsets from the field centre) and its
//! change N. Out: a [`C2c`]: the histogram of nearest-neighbour distances from each current point
//! to the reference points (k-d tree) and the share of points closer than change N (the last
//! column of the paper's Table 6).

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// Cloud-to-cloud result of one field.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct C2c {
    /// Current points compared.
    pub points: u64,
    /// Percentage of current points whose nearest reference point is closer than change N.
    pub pct_within_change: f64,
    /// Median distance, metres.
    pub median_m: f64,
    /// Histogram bin edges, metres (bins + 1 values, from 0).
    pub edges_m: Vec<f64>,
    /// Points per bin; the last bin also holds everything beyond the last edge.
    pub counts: Vec<u64>,
}

/// Number of histogram bins.
pub const BINS: usize = 20;

/// C2C distances of one field. `None` when either side has no points.
pub fn c2c(reference: &[[f32; 3]], current: &[[f32; 3]], change_n_m: f64) -> Option<C2c> {
    if reference.is_empty() || current.is_empty() {
        return None;
    }
    let rp: Vec<[f64; 3]> = reference
        .iter()
        .map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])])
        .collect();
    let tree = ImmutableKdTree::<f64, 3>::new_from_slice(&rp).ok()?;
    let mut d: Vec<f64> = current
        .iter()
        .map(|p| {
            let q = [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])];
            tree.query(&q)
                .nearest_one::<SquaredEuclidean<f64>>()
                .execute()
                .distance
                .sqrt()
        })
        .collect();
    d.sort_by(f64::total_cmp);
    let n = d.len();
    let within = d.partition_point(|&x| x < change_n_m);
    // Bins up to twice change N (at least 1 cm), so the share within change N sits mid-histogram.
    let top = (2.0 * change_n_m).max(0.01);
    let width = top / BINS as f64;
    let edges_m: Vec<f64> = (0..=BINS).map(|i| i as f64 * width).collect();
    let mut counts = vec![0u64; BINS];
    for &x in &d {
        let b = ((x / width).floor() as usize).min(BINS - 1);
        counts[b] += 1;
    }
    let median_m = if n % 2 == 1 {
        d[n / 2]
    } else {
        (d[n / 2 - 1] + d[n / 2]) / 2.0
    };
    Some(C2c {
        points: n as u64,
        pct_within_change: 100.0 * within as f64 / n as f64,
        median_m,
        edges_m,
        counts,
    })
}
