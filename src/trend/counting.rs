//! Pair statistics of a long series by counting over the pairs: `O(n²)` time per pass, a few
//! passes, and memory that does not grow with `n²`.
//!
//! In: the samples of [`super::TrendWorkspace`], finite, −0 turned into +0 and sorted by
//! (time, value), and the 0-based ranks wanted among the slopes of the pairs with distinct
//! times. Out: the Mann–Kendall S and those order statistics, the same to the bit as the direct
//! loop, which lists every slope (`n(n−1)/2` of them: 2.8 GB for three years of hourly epochs).
//! This is the fallback of a long series when the `O(n log n)` selection of [`super::pairs`]
//! cannot vouch for its answer: two passes over the pairs where the loop needs one, but exact
//! and without the loop's memory, which would run a small server out of it.
//!
//! How: slopes are compared by their `total_cmp` key, the 64-bit integer whose order is the
//! order `f64::total_cmp` gives (a bijection of the bits). Each wanted rank keeps a bracket of
//! keys known to hold it and the number of slopes below the bracket. A pass computes every
//! slope exactly as the direct loop does, `(y_j − y_i)/(t_j − t_i)`, and counts the slopes in
//! each of [`BUCKETS`] parts of each bracket, and the bracket shrinks to the part holding its
//! rank. The first pass (which also counts S) cuts the whole range at slopes sampled around the
//! rank's place among a sample of pairs, so its part is a few dozen samples wide and usually
//! small enough to list. Later passes, when needed, cut at equal steps of the slope value, or
//! at equal steps of the key where that would not split (ends not finite, or a few ulp apart)
//! or has not halved the key width (slopes spread over many orders of magnitude); a key step
//! shrinks the width `BUCKETS`-fold, so the passes end. Once a bracket holds at most
//! [`COLLECT_MAX`] slopes, one more pass lists them and the rank is selected among them; a
//! bracket of a single key (a run of equal slopes) is its answer. The sample only places the
//! cuts: the counts, and so the result, do not depend on it.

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

/// Slopes sampled to place the first pass's parts.
const SAMPLE: u64 = 16_384;

/// Offsets in sampled slopes, either side of a rank's place in the sample, of the first pass's
/// part boundaries: close together at the place, spreading out (by about 1.6× each) to ±720
/// samples, more than ten times the sampling error of the place (±64 for the middle rank), so
/// the rank almost always lands in a part of a few dozen samples' width.
const SAMPLE_OFFSETS: [u64; 15] = [1, 2, 3, 4, 7, 10, 17, 27, 43, 69, 110, 176, 281, 450, 720];

/// The first pass's part starts for `rank` of `pairs`: the whole key range, cut at sampled
/// slopes around the rank's place in `sample` (sorted); `None` without enough samples.
fn sampled_edges(sample: &[f64], rank: u64, pairs: u64) -> Option<[i64; BUCKETS + 1]> {
    let r = sample.len() as u64;
    if r < 2 * BUCKETS as u64 || pairs == 0 {
        return None;
    }
    let place = (u128::from(rank) * u128::from(r) / u128::from(pairs)) as u64;
    let at = |i: u64| key(sample[i.min(r - 1) as usize]);
    let mut e = [key(f64::NEG_INFINITY); BUCKETS + 1];
    e[BUCKETS] = key(f64::INFINITY) + 1;
    for (j, &d) in SAMPLE_OFFSETS.iter().rev().enumerate() {
        e[1 + j] = at(place.saturating_sub(d));
    }
    e[16] = at(place);
    for (j, &d) in SAMPLE_OFFSETS.iter().enumerate() {
        e[17 + j] = at(place + d);
    }
    Some(e)
}

/// Mann–Kendall S and the slopes of `ranks` (0-based, each below `pairs`, the number of pairs
/// with distinct times, which must be at least one), in the order given; a bracket is listed
/// once it holds at most `collect_max` slopes ([`COLLECT_MAX`]; smaller in tests, to run more
/// passes).
///
/// The first pass computes S and counts each rank's slopes in parts cut at sampled slopes
/// around it, so that real series need two passes in all (that one and the listing); the
/// brackets it leaves are narrowed further as described in the module doc when needed.
pub(super) fn counted_pair_statistics(
    pts: &[(f64, f64)],
    ranks: &[u64],
    pairs: u64,
    collect_max: u64,
) -> (i64, Vec<f64>) {
    let sample = super::pairs::Series::new(pts, 0).sampled_slopes(SAMPLE);
    let mut brackets: Vec<Bracket> = ranks
        .iter()
        .map(|&rank| Bracket {
            rank: rank.min(pairs.saturating_sub(1)),
            lo: key(f64::NEG_INFINITY),
            hi: key(f64::INFINITY),
            below: 0,
            inside: pairs,
            by_key: false,
        })
        .collect();

    // Passes over the pairs until every bracket is small enough to list or a single key.
    // Brackets of different ranks often have the same parts (the two middle ranks, or all of
    // them once they meet): each distinct set of parts is counted once.
    let open = |b: &Bracket| b.inside > collect_max && b.lo < b.hi;
    let mut s = None;
    while s.is_none() || brackets.iter().any(open) {
        let first = s.is_none();
        let mut groups: Vec<[i64; BUCKETS + 1]> = Vec::new();
        let mut group_of = vec![usize::MAX; brackets.len()];
        for (i, b) in brackets.iter().enumerate() {
            if !first && !open(b) {
                continue;
            }
            let edges = if first {
                sampled_edges(&sample, b.rank, pairs).unwrap_or_else(|| b.edges())
            } else {
                b.edges()
            };
            group_of[i] = groups.iter().position(|g| *g == edges).unwrap_or_else(|| {
                groups.push(edges);
                groups.len() - 1
            });
        }
        // One search per slope whatever the number of groups: every group's part starts,
        // merged into one sorted list; a group's part is a run of the merged parts.
        let mut cuts: Vec<i64> = groups.iter().flatten().copied().collect();
        cuts.sort_unstable();
        cuts.dedup();
        if cuts.len() < 2 {
            // No rank asked for: S alone.
            s.get_or_insert(for_each_slope(pts, |_| {}));
            break;
        }
        let (first_cut, last_cut) = (cuts[0], cuts[cuts.len() - 1]);
        let mut merged = vec![0u64; cuts.len() - 1];
        let pass_s = for_each_slope(pts, |x| {
            let k = key(x);
            if k >= first_cut && k < last_cut {
                // The last cut ≤ k.
                merged[cuts[1..].partition_point(|&e| e <= k)] += 1;
            }
        });
        let counts: Vec<[u64; BUCKETS]> = groups
            .iter()
            .map(|g| {
                let mut c = [0u64; BUCKETS];
                for (part, c) in c.iter_mut().enumerate() {
                    let from = cuts.partition_point(|&e| e < g[part]);
                    let to = cuts.partition_point(|&e| e < g[part + 1]);
                    *c = merged[from..to].iter().sum();
                }
                c
            })
            .collect();
        s.get_or_insert(pass_s);
        for (b, &g) in brackets.iter_mut().zip(&group_of) {
            if g == usize::MAX {
                continue;
            }
            let edges = &groups[g];
            let mut below = b.below;
            for (part, &c) in counts[g].iter().enumerate() {
                if b.rank < below + c {
                    let (lo, hi) = (edges[part], edges[part + 1] - 1);
                    // A value split that kept more than half the keys (slopes spread over
                    // many orders of magnitude) is followed by a key split, which shrinks the
                    // width 32-fold: at most about 26 passes whatever the slopes.
                    let old = i128::from(b.hi) - i128::from(b.lo);
                    let by_key = !first && 2 * (i128::from(hi) - i128::from(lo)) > old;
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
    let s = s.unwrap_or(0);

    // List the slopes of each distinct bracket that is not a single key (ranks in the same
    // bracket, often the two middle ones, share one list), and select.
    let mut lists: Vec<((i64, i64), Vec<f64>)> = Vec::new();
    let list_of: Vec<Option<usize>> = brackets
        .iter()
        .map(|b| {
            (b.lo < b.hi).then(|| {
                lists
                    .iter()
                    .position(|(r, _)| *r == (b.lo, b.hi))
                    .unwrap_or_else(|| {
                        let cap = usize::try_from(b.inside).unwrap_or(0);
                        lists.push(((b.lo, b.hi), Vec::with_capacity(cap)));
                        lists.len() - 1
                    })
            })
        })
        .collect();
    if !lists.is_empty() {
        for_each_slope(pts, |x| {
            let k = key(x);
            for ((lo, hi), list) in lists.iter_mut() {
                if k >= *lo && k <= *hi {
                    list.push(x);
                }
            }
        });
    }
    let values = brackets
        .iter()
        .zip(&list_of)
        .map(|(b, l)| match l {
            None => unkey(b.lo),
            Some(i) => {
                // The passes compute the same slopes, so the counts agree and the rank is in
                // the list; the guards only keep a broken invariant from panicking. Selecting
                // one rank reorders the list but leaves it the same multiset, so a second rank
                // selected in it is still right.
                let list = &mut lists[*i].1;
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
    fn no_ranks_give_s_alone() {
        // S of (0,0), (1,1), (2,0): +1 (0→1), 0 (0→0), −1 (1→0).
        let (s, v) = counted_pair_statistics(&[(0.0, 0.0), (1.0, 1.0), (2.0, 0.0)], &[], 3, 16);
        assert_eq!((s, v.len()), (0, 0));
        let (s, v) = counted_pair_statistics(&[(0.0, 0.0), (1.0, 1.0), (2.0, 2.0)], &[1], 3, 16);
        assert_eq!((s, v), (3, vec![1.0]));
    }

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
