//! Detailed analysis of a changed field: cloud-to-cloud distances.
//!
//! In: one field's reference and current points (f32 offsets from the field centre) and its
//! change N. Out: a [`C2c`]: the histogram of nearest-neighbour distances from each current point
//! to the reference points (exact: a grid search over the field, see [`PlaneIndex`], with a k-d
//! tree for queries far from the surface) and the share of points closer than change N (the
//! last column of the paper's Table 6).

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
    let mut d = nearest_distances(reference, current);
    let n = d.len();
    // Counting and selecting instead of sorting: the same values, in linear time.
    let within = d.iter().filter(|&&x| x < change_n_m).count();
    // Bins up to twice change N (at least 1 cm), so the share within change N sits mid-histogram.
    let top = (2.0 * change_n_m).max(0.01);
    let width = top / BINS as f64;
    let edges_m: Vec<f64> = (0..=BINS).map(|i| i as f64 * width).collect();
    let mut counts = vec![0u64; BINS];
    for &x in &d {
        let b = ((x / width).floor() as usize).min(BINS - 1);
        counts[b] += 1;
    }
    // The (n/2)-th smallest, and for even n the largest of the n/2 below it.
    let (below, &mut mid, _) = d.select_nth_unstable_by(n / 2, f64::total_cmp);
    let median_m = if n % 2 == 1 {
        mid
    } else {
        let lower = below.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        (lower + mid) / 2.0
    };
    Some(C2c {
        points: n as u64,
        pct_within_change: 100.0 * within as f64 / n as f64,
        median_m,
        edges_m,
        counts,
    })
}

/// Rings of cells the grid search looks at before it leaves a query to the k-d tree.
const MAX_RINGS: isize = 3;

/// The distance from every current point to its nearest reference point, exactly.
///
/// The grid search of [`PlaneIndex`] answers a query near the reference surface from a few
/// cells. A query far from it (a field that moved by decimetres, a bird) would need many rings,
/// so past [`MAX_RINGS`] the query goes to a k-d tree, built only when the first one needs it;
/// when more than one query in ten does, the rest of the field goes straight to the tree. Both
/// compute the same squared distance in f64 from the same f32 points.
fn nearest_distances(reference: &[[f32; 3]], current: &[[f32; 3]]) -> Vec<f64> {
    let index = PlaneIndex::new(reference);
    let mut tree: Option<Option<ImmutableKdTree<f64, 3>>> = None;
    let build = || {
        let rp: Vec<[f64; 3]> = reference
            .iter()
            .map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])])
            .collect();
        ImmutableKdTree::<f64, 3>::new_from_slice(&rp).ok()
    };
    let mut by_tree = 0usize;
    let mut out = Vec::with_capacity(current.len());
    for (k, q) in current.iter().enumerate() {
        let tree_only = by_tree > 16 && by_tree * 10 > k;
        let grid = if tree_only {
            None
        } else {
            index.nearest_within(q, MAX_RINGS)
        };
        let d2 = match grid {
            Some(d2) => d2,
            None => {
                by_tree += 1;
                match tree.get_or_insert_with(build) {
                    Some(t) => {
                        let qd = [f64::from(q[0]), f64::from(q[1]), f64::from(q[2])];
                        t.query(&qd)
                            .nearest_one::<SquaredEuclidean<f64>>()
                            .execute()
                            .distance
                    }
                    // The tree refused the points: the grid search is exact too, only slower.
                    None => index.nearest(q),
                }
            }
        };
        out.push(d2.sqrt());
    }
    out
}

/// Exact nearest-neighbour search among the points of one field.
///
/// A field's points lie near a plane parallel to (u, v), so they are bucketed in a 2-D grid
/// over (u, v) with about one point per cell. A query looks at its own cell, then at rings of
/// cells around it, and stops as soon as the next ring cannot hold anything closer: every point
/// in ring r (Chebyshev distance r from the query's cell, clamped to the grid) lies at least
/// (r − 1) cell sizes away in (u, v), so at least that far in 3-D. The answer is the exact
/// nearest distance, whatever the points' spread along w.
pub struct PlaneIndex {
    /// Points sorted by cell, as f64.
    pts: Vec<[f64; 3]>,
    /// `start[c]..start[c + 1]`: the points of cell c (row-major, `nu` cells a row).
    start: Vec<u32>,
    origin: [f64; 2],
    inv_h: f64,
    h: f64,
    nu: usize,
    nv: usize,
}

impl PlaneIndex {
    /// Indexes `points` (not empty).
    pub fn new(points: &[[f32; 3]]) -> Self {
        let n = points.len().max(1);
        let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
        for p in points {
            for k in 0..2 {
                lo[k] = lo[k].min(f64::from(p[k]));
                hi[k] = hi[k].max(f64::from(p[k]));
            }
        }
        let span = [(hi[0] - lo[0]).max(0.0), (hi[1] - lo[1]).max(0.0)];
        // About one point per cell over the points' bounding box; never more cells than points.
        let mut h = (span[0] * span[1] / n as f64).sqrt();
        if h.is_nan() || h <= 0.0 {
            h = (span[0].max(span[1]) / n as f64).max(1e-6);
        }
        // Saturating: the spans are bounded by the field, but nothing here may overflow.
        let cells = |h: f64| {
            (
                ((span[0] / h) as usize).saturating_add(1),
                ((span[1] / h) as usize).saturating_add(1),
            )
        };
        let (mut nu, mut nv) = cells(h);
        while nu.saturating_mul(nv) > 2 * n {
            h *= 1.5;
            (nu, nv) = cells(h);
        }
        let inv_h = 1.0 / h;
        let cell_of = |p: &[f32; 3]| {
            let cu = (((f64::from(p[0]) - lo[0]) * inv_h) as usize).min(nu - 1);
            let cv = (((f64::from(p[1]) - lo[1]) * inv_h) as usize).min(nv - 1);
            cv * nu + cu
        };
        let mut start = vec![0u32; nu * nv + 1];
        for p in points {
            start[cell_of(p) + 1] += 1;
        }
        for c in 0..nu * nv {
            start[c + 1] += start[c];
        }
        let mut fill: Vec<u32> = start[..nu * nv].to_vec();
        let mut pts = vec![[0.0; 3]; points.len()];
        for p in points {
            let c = cell_of(p);
            pts[fill[c] as usize] = [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])];
            fill[c] += 1;
        }
        Self {
            pts,
            start,
            origin: lo,
            inv_h,
            h,
            nu,
            nv,
        }
    }

    /// Squared distance from `q` to the nearest indexed point (infinite when there is none).
    pub fn nearest(&self, q: &[f32; 3]) -> f64 {
        self.nearest_within(q, isize::MAX).unwrap_or(f64::INFINITY)
    }

    /// [`PlaneIndex::nearest`], or `None` when the answer is not certain within `max_rings`
    /// rings of cells around the query's cell.
    pub fn nearest_within(&self, q: &[f32; 3], max_rings: isize) -> Option<f64> {
        let q = [f64::from(q[0]), f64::from(q[1]), f64::from(q[2])];
        let clamp = |x: f64, n: usize| -> isize {
            let i = ((x * self.inv_h).floor()).clamp(0.0, (n - 1) as f64);
            i as isize
        };
        let cu = clamp(q[0] - self.origin[0], self.nu);
        let cv = clamp(q[1] - self.origin[1], self.nv);
        let mut best = f64::INFINITY;
        let (nu, nv) = (self.nu as isize, self.nv as isize);
        let visit = |u: isize, v: isize, best: &mut f64| {
            if u < 0 || v < 0 || u >= nu || v >= nv {
                return;
            }
            let c = (v * nu + u) as usize;
            for p in &self.pts[self.start[c] as usize..self.start[c + 1] as usize] {
                let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
                let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                if d2 < *best {
                    *best = d2;
                }
            }
        };
        let rings = nu.max(nv);
        for r in 0..=rings {
            if r >= 1 {
                let bound = (r - 1) as f64 * self.h;
                if bound * bound >= best {
                    break;
                }
                if r > max_rings {
                    return None;
                }
            }
            if r == 0 {
                visit(cu, cv, &mut best);
                continue;
            }
            for u in cu - r..=cu + r {
                visit(u, cv - r, &mut best);
                visit(u, cv + r, &mut best);
            }
            for v in cv - r + 1..=cv + r - 1 {
                visit(cu - r, v, &mut best);
                visit(cu + r, v, &mut best);
            }
        }
        Some(best)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A reproducible stream of uniform numbers in [0, 1) (a 64-bit LCG).
    fn uniform(seed: u64) -> impl FnMut() -> f32 {
        let mut state = seed;
        move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) as f32
        }
    }

    /// The squared distance from `q` to its nearest point of `points`, by trying them all.
    fn brute_force(points: &[[f32; 3]], q: &[f32; 3]) -> f64 {
        points
            .iter()
            .map(|p| {
                let d: Vec<f64> = (0..3).map(|k| f64::from(p[k]) - f64::from(q[k])).collect();
                d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// The grid search gives exactly the brute-force nearest distance, on a noisy patch with
    /// outliers far off the plane, a hole, a duplicate and queries outside the patch.
    #[test]
    fn plane_index_matches_brute_force() {
        let mut rnd = uniform(12345);
        let mut refp: Vec<[f32; 3]> = Vec::new();
        while refp.len() < 3000 {
            let p = [2.0 * rnd() - 1.0, 2.0 * rnd() - 1.0, 0.003 * (rnd() - 0.5)];
            if p[0].hypot(p[1]) > 0.3 {
                refp.push(p); // a hole in the middle
            }
        }
        for k in 0..30 {
            refp.push([rnd() - 0.5, rnd() - 0.5, 0.2 + k as f32 * 0.05]);
        }
        refp.push(refp[7]);
        let index = PlaneIndex::new(&refp);
        let mut queries: Vec<[f32; 3]> = (0..2000)
            .map(|_| [2.4 * rnd() - 1.2, 2.4 * rnd() - 1.2, 0.01 * (rnd() - 0.5)])
            .collect();
        queries.extend([[0.0, 0.0, 0.0], [5.0, -5.0, 1.0], [0.0, 0.0, 3.0]]);
        for q in &queries {
            assert_eq!(index.nearest(q), brute_force(&refp, q), "query {q:?}");
        }
    }

    /// Queries far off the surface (a field moved by 0.5 m, and one by 2 cm) take the k-d tree
    /// for some or all points: the distances are still exactly the brute-force ones.
    #[test]
    fn far_queries_fall_back_to_the_tree_exactly() {
        let mut rnd = uniform(777);
        let refp: Vec<[f32; 3]> = (0..4000)
            .map(|_| [2.0 * rnd() - 1.0, 2.0 * rnd() - 1.0, 0.003 * (rnd() - 0.5)])
            .collect();
        for shift in [0.5f32, 0.02] {
            let cur: Vec<[f32; 3]> = (0..1500)
                .map(|_| {
                    [
                        2.0 * rnd() - 1.0,
                        2.0 * rnd() - 1.0,
                        shift + 0.003 * (rnd() - 0.5),
                    ]
                })
                .collect();
            let index = PlaneIndex::new(&refp);
            let within = cur
                .iter()
                .filter(|q| index.nearest_within(q, MAX_RINGS).is_some())
                .count();
            if shift > 0.1 {
                assert!(
                    within < cur.len() / 10,
                    "{within} of {} by the grid",
                    cur.len()
                );
            }
            let got = nearest_distances(&refp, &cur);
            for (q, d) in cur.iter().zip(&got) {
                let brute = brute_force(&refp, q).sqrt();
                assert_eq!(*d, brute, "shift {shift}, query {q:?}");
            }
        }
    }

    /// Degenerate patches: one point, and points on a line (zero area).
    #[test]
    fn plane_index_degenerate_patches() {
        let one = PlaneIndex::new(&[[0.5, 0.5, 0.0]]);
        assert_eq!(one.nearest(&[0.5, 1.5, 0.0]), 1.0);
        let line: Vec<[f32; 3]> = (0..100).map(|i| [i as f32 * 0.01, 0.0, 0.0]).collect();
        let index = PlaneIndex::new(&line);
        let d = index.nearest(&[0.505, 0.02, 0.0]);
        assert!(
            (d - (0.005f64.powi(2) + 0.02f64.powi(2))).abs() < 1e-9,
            "{d}"
        );
    }
}
