//! Statistical outlier removal, as PCL's `StatisticalOutlierRemoval` defines it.
//!
//! For each point, the mean distance to its `k` nearest neighbours (not counting itself); with μ
//! and σ the mean and sample standard deviation of those means over the set, a point whose mean
//! exceeds `μ + std_ratio·σ` is removed. In: one field's points; out: the points kept, in their
//! original order.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// Mean distance of every point to its `k` nearest neighbours, itself excluded (metres).
pub fn mean_knn_distances(points: &[[f32; 3]], k: usize) -> Vec<f64> {
    let n = points.len();
    if n < 2 || k == 0 {
        return vec![0.0; n];
    }
    let k = k.min(n - 1);
    let pts: Vec<[f64; 3]> = points
        .iter()
        .map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])])
        .collect();
    let Ok(tree) = ImmutableKdTree::<f64, 3>::new_from_slice(&pts) else {
        return brute_force_mean_knn(points, k);
    };
    let Some(want) = NonZeroUsize::new(k + 1) else {
        return vec![0.0; n];
    };
    pts.iter()
        .enumerate()
        .map(|(i, q)| {
            let found = tree
                .query(q)
                .nearest_n::<SquaredEuclidean<f64>>(want)
                .execute();
            // Drop the query point itself; with exact duplicates it may not come first.
            let mut sum = 0.0;
            let mut used = 0usize;
            let mut skipped_self = false;
            for r in &found {
                if !skipped_self && r.item as usize == i {
                    skipped_self = true;
                    continue;
                }
                if used == k {
                    break;
                }
                sum += r.distance.sqrt();
                used += 1;
            }
            sum / used.max(1) as f64
        })
        .collect()
}

/// The O(n²) definition, for tests and as a fallback.
pub fn brute_force_mean_knn(points: &[[f32; 3]], k: usize) -> Vec<f64> {
    let n = points.len();
    let k = k.min(n.saturating_sub(1));
    (0..n)
        .map(|i| {
            let p = points[i];
            let mut d: Vec<f64> = (0..n)
                .filter(|&j| j != i)
                .map(|j| {
                    let q = points[j];
                    let dx = f64::from(p[0]) - f64::from(q[0]);
                    let dy = f64::from(p[1]) - f64::from(q[1]);
                    let dz = f64::from(p[2]) - f64::from(q[2]);
                    dx * dx + dy * dy + dz * dz
                })
                .collect();
            d.sort_by(f64::total_cmp);
            if k == 0 {
                0.0
            } else {
                d[..k].iter().map(|x| x.sqrt()).sum::<f64>() / k as f64
            }
        })
        .collect()
}

/// The keep/remove decision from the per-point mean distances.
pub fn keep_mask(means: &[f64], std_ratio: f64) -> Vec<bool> {
    let n = means.len();
    if n < 2 {
        return vec![true; n];
    }
    let mu = means.iter().sum::<f64>() / n as f64;
    let var = means.iter().map(|d| (d - mu) * (d - mu)).sum::<f64>() / (n as f64 - 1.0);
    let limit = mu + std_ratio * var.sqrt();
    means.iter().map(|&d| d <= limit).collect()
}

/// One SOR round: the points kept, in order.
pub fn filter(points: &[[f32; 3]], k: usize, std_ratio: f64) -> Vec<[f32; 3]> {
    let mask = keep_mask(&mean_knn_distances(points, k), std_ratio);
    points
        .iter()
        .zip(mask)
        .filter(|(_, keep)| *keep)
        .map(|(p, _)| *p)
        .collect()
}
