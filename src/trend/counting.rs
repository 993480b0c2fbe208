//! Pair statistics of a long series by counting over the pairs: `O(n²)` time per pass, a few
//! passes, and memory that does not grow with `n²`.
//!
//! In: the samples of [`super::TrendWorkspace`], finite, −0 turned into +0 and sorted by
//! (time, value), and the 0-based ranks wanted among the slopes of the pairs with distinct
//! times. Out: the Mann–Kendall S and those order statistics, the same to the bit as the direct
//! loop, which lists every slope (`n(n−1)/2` of them: 2.8 GB for three years of hourly epochs).
//! This is the fallback of a long series when the `O(n log n)` selection of [`super::pairs`]
//! cannot vouch for its answer; it is slower (seconds for 30 000 epochs) but exact and cannot
//! run a small server out of memory.
//!
//! How: slopes are compared by their `total_cmp` key, the 64-bit integer whose order is the
//! order `f64::total_cmp` gives (a bijection of the bits). Each wanted rank keeps a bracket of
//! keys known to hold it and the number of slopes below the bracket. A pass computes every
//! slope exactly as the direct loop does, `(y_j − y_i)/(t_j − t_i)`, and counts the slopes in
//! each of [`BUCKETS`] parts of each bracket, and the bracket shrinks to the part holding its
//! rank. The parts are equal steps of the slope value (the slopes crowd around the Sen slope,
//! and this shrinks the count fastest), or equal steps of the key where that would not split
//! (ends not finite, or a few ulp apart) or has not halved the key width (slopes spread over
//! many orders of magnitude); a key step shrinks the width `BUCKETS`-fold, so the passes end. Once a bracket holds at most [`COLLECT_MAX`] slopes, one more pass lists them and
//! the rank is selected among them; a bracket of a single key (a run of equal slopes) is its
//! answer.

/// Parts a bracket is split into per pass.
const BUCKETS: usize = 32;

/// Slopes listed for one rank at the end (8 MiB).
pub(super) const COLLECT_MAX: u64 = 1 << 20;

/// The key of `x` in `f64::total_cmp` order.
fn key(x: f64) -> i64 {
    let b = x.to_bits() as i64;
    b ^ (((b >> 63) as u64) >> 1) as i64
}

/// The value of a key (the map is its own inverse on the bits).
fn unkey(k: i64) -> f64 {
    f64::from_bits((k ^ (((k >> 63) as u64) >> 1) as i64) as u64)
}

/// Calls `f` with the slope of every pair with distinct times, computed as the direct loop
/// computes it; returns the Mann–Kendall S over those pairs.
fn for_each_slope(pts: &[(f64, f64)], mut f: impl FnMut(f64)) -> i64 {
    let mut s: i64 = 0;
    for (i, &(ti, yi)) in pts.iter().enumerate() {
        for &(tj, yj) in &pts[i + 1..] {
            if tj > ti {
                s += i64::from(yj > yi) - i64::from(yj < yi);
                f((yj - yi) / (tj - ti));
            }
        }
    }
    s
}

/// A wanted rank and what is known about it.
#[derive(Debug, Clone, Copy)]
struct Bracket {
    /// 0-based rank among all slopes.
    rank: u64,
    /// Smallest key the slope can have.
    lo: i64,
    /// Largest key the slope can have.
    hi: i64,
    /// Slopes with a key below `lo`.
    below: u64,
    /// Slopes with a key in `lo..=hi`.
    inside: u64,
    /// Split by key steps next (the last value split did not halve the key width).
    by_key: bool,
}

impl Bracket {
    /// The keys that start the `BUCKETS` parts of the bracket, and `hi + 1` after the last:
    /// non-decreasing, from `lo`. Equal steps of the value when the bracket's ends are finite
    /// and the steps give at least three distinct parts (slopes crowd around the Sen slope, so
    /// this shrinks the count fastest); otherwise equal steps of the key, which shrink its width
    /// `BUCKETS`-fold and so always end.
    fn edges(&self) -> [i64; BUCKETS + 1] {
        let mut e = [self.lo; BUCKETS + 1];
        e[BUCKETS] = self.hi.saturating_add(1);
        let (a, b) = (unkey(self.lo), unkey(self.hi));
        let step = (b - a) / BUCKETS as f64;
        if !self.by_key && a.is_finite() && b.is_finite() && step.is_finite() && step > 0.0 {
            for p in 1..BUCKETS {
                let k = key(a + step * p as f64).clamp(self.lo, self.hi);
                e[p] = k.max(e[p - 1]);
            }
            let distinct = e.windows(2).filter(|w| w[1] > w[0]).count();
            if distinct >= 3 {
                return e;
            }
        }
        let width = i128::from(self.hi) - i128::from(self.lo) + 1;
        for (p, edge) in e.iter_mut().enumerate().take(BUCKETS).skip(1) {
            let k = i128::from(self.lo) + width * p as i128 / BUCKETS as i128;
            *edge = i64::try_from(k).unwrap_or(self.hi);
        }
        e
    }
}

/// Mann–Kendall S and the slopes of `ranks` (0-based, each below the number of pairs with
/// distinct times, which must be at least one), in the order given; a bracket is listed once it
/// holds at most `collect_max` slopes ([`COLLECT_MAX`]; smaller in tests, to run more passes).
pub(super) fn counted_pair_statistics(
    pts: &[(f64, f64)],
    ranks: &[u64],
    collect_max: u64,
) -> (i64, Vec<f64>) {
    // First pass: S, the number of slopes and the range of their keys.
    let (mut lo, mut hi, mut m) = (i64::MAX, i64::MIN, 0u64);
    let s = for_each_slope(pts, |x| {
        let k = key(x);
        lo = lo.min(k);
        hi = hi.max(k);
        m += 1;
    });
    let mut brackets: Vec<Bracket> = ranks
        .iter()
        .map(|&rank| Bracket {
            rank: rank.min(m.saturating_sub(1)),
            lo,
            hi,
            below: 0,
            inside: m,
            by_key: false,
        })
        .collect();

    // Narrow every bracket that is too full and wider than one key. Brackets of different
    // ranks are often the same (all start as the whole range): each distinct one is counted
    // once.
    let open = |b: &Bracket| b.inside > collect_max && b.lo < b.hi;
    while brackets.iter().any(open) {
        let mut groups: Vec<(i64, i64, [i64; BUCKETS + 1])> = Vec::new();
        for b in brackets.iter().filter(|b| open(b)) {
            if !groups.iter().any(|g| (g.0, g.1) == (b.lo, b.hi)) {
                groups.push((b.lo, b.hi, b.edges()));
            }
        }
        let mut counts = vec![[0u64; BUCKETS]; groups.len()];
        for_each_slope(pts, |x| {
            let k = key(x);
            for (g, c) in groups.iter().zip(counts.iter_mut()) {
                if k >= g.0 && k <= g.1 {
                    // The last part start ≤ k (the first is `lo`, so there is one).
                    let part = g.2[1..BUCKETS].partition_point(|&e| e <= k);
                    c[part] += 1;
                }
            }
        });
        for b in brackets.iter_mut().filter(|b| open(b)) {
            let Some(g) = groups.iter().position(|g| (g.0, g.1) == (b.lo, b.hi)) else {
                continue;
            };
            let edges = &groups[g].2;
            let mut below = b.below;
            for (part, &c) in counts[g].iter().enumerate() {
                if b.rank < below + c {
                    let (lo, hi) = (edges[part], edges[part + 1] - 1);
                    // A value split that kept more than half the keys (slopes spread over
                    // many orders of magnitude) is followed by a key split, which shrinks the
                    // width 32-fold: at most about 26 passes whatever the slopes.
                    let old = i128::from(b.hi) - i128::from(b.lo);
                    let by_key = 2 * (i128::from(hi) - i128::from(lo)) > old;
                    *b = Bracket {
                        lo,
                        hi,
                        below,
                        inside: c,
                        by_key,
                        ..*b
                    };
                    break;
                }
                below += c;
            }
        }
    }

    // List the slopes of each bracket that is not a single key, and select.
    let mut listed: Vec<Vec<f64>> = brackets
        .iter()
        .map(|b| {
            if b.lo < b.hi {
                Vec::with_capacity(usize::try_from(b.inside).unwrap_or(0))
            } else {
                Vec::new()
            }
        })
        .collect();
    if brackets.iter().any(|b| b.lo < b.hi) {
        for_each_slope(pts, |x| {
            let k = key(x);
            for (b, list) in brackets.iter().zip(listed.iter_mut()) {
                if b.lo < b.hi && k >= b.lo && k <= b.hi {
                    list.push(x);
                }
            }
        });
    }
    let values = brackets
        .iter()
        .zip(listed.iter_mut())
        .map(|(b, list)| {
            if b.lo == b.hi {
                unkey(b.lo)
            } else {
                // The passes compute the same slopes, so the counts agree and the rank is in
                // the list; the guards only keep a broken invariant from panicking.
                let r = usize::try_from(b.rank - b.below).unwrap_or(0);
                if list.is_empty() {
                    f64::NAN
                } else {
                    let r = r.min(list.len() - 1);
                    *list.select_nth_unstable_by(r, f64::total_cmp).1
                }
            }
        })
        .collect();
    (s, values)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_order_as_total_cmp_and_invert() {
        let xs = [
            f64::NEG_INFINITY,
            -1e300,
            -1.5,
            -5e-324,
            -0.0,
            0.0,
            5e-324,
            1e-300,
            2.5,
            f64::MAX,
            f64::INFINITY,
        ];
        for w in xs.windows(2) {
            assert!(key(w[0]) < key(w[1]), "{} < {}", w[0], w[1]);
        }
        for &x in &xs {
            assert_eq!(unkey(key(x)).to_bits(), x.to_bits());
        }
    }
}
