//! Pair statistics of a long series in `O(n log n)`: the Mann–Kendall score and order statistics
//! of the pairwise slopes, without forming the `n(n−1)/2` pairs.
//!
//! In: the samples of [`super::TrendWorkspace`], finite, −0 turned into +0 and sorted by
//! (time, value). Out: the same integers and the same slope values, bit for bit, as the direct
//! loop over the pairs there; a selection that cannot vouch for its answer returns `None` and
//! the caller falls back (to the direct loop, or for a long series to [`super::counting`]).
//!
//! Why: a field scanned daily for ten years has 3 650 epochs, 6.7 million pairs per series and
//! metric; scanned hourly for one year, 38 million pairs (300 MB of slopes). The direct loop
//! then costs seconds per series and the store's trend update hours per epoch.
//!
//! **Mann–Kendall.** With `P = n(n−1)/2` pairs, `T` pairs of equal times, `V` pairs of equal
//! values and `B` pairs equal in both, the pairs that differ in both are `P − T − V + B =
//! C + D` (concordant plus discordant), so `S = C − D = P − T − V + B − 2D`. In (time, value)
//! order no pair of equal times is out of order, so `D` is the number of strict inversions of
//! the values, counted by a merge sort.
//!
//! **Slopes.** For a pair `i < j` in that order with `t_i < t_j`, the slope is below `s` exactly
//! when `w_j(s) < w_i(s)` with `w(s) = y − s·t`; so the number of slopes below `s` is the
//! number of inversions of `w(s)` in time order, `O(n log n)`. The `k`-th slope is found by
//! randomized interval contraction (Matoušek, "Randomized optimal algorithm for slope
//! selection", 1991; Dillencourt, Mount & Netanyahu, 1992): keep an interval `[lo, hi)` that
//! holds it; sample pairs uniformly among the pairs whose slopes lie in it (the inversions
//! between the order by `w(lo)` and the keys `w(hi)`, listed by one merge sort); narrow the
//! interval to the sampled slopes around the wanted rank; repeat until the interval holds at
//! most a few `n` pairs, list them, compute their slopes as the direct loop does,
//! `(y_j − y_i)/(t_j − t_i)`, and select. With `r ≈ 2n` samples a round shrinks the interval
//! by about `√n`, so two or three rounds reach the listing. The first round samples pairs
//! directly (two random samples, equal times rejected). Several ranks close together (the two
//! middle slopes and the ends of the 95 % interval, about `0.65·n^1.5` ranks apart) are found by
//! one contraction to an interval that holds them all, when that span is at most `64·n`.
//!
//! Many pairs with one and the same slope (an exact line, a series that stays put for long
//! stretches, values and times on a grid) cannot be narrowed down this way: when one value
//! covers a quarter of the sampled slopes around the wanted ranks, the pairs below and at it are
//! counted exactly by their computed slopes (`O(n²)` time, no memory); ranks in that run get its
//! value, and ranks on either side are selected in intervals that stop `4ε` short of it.
//!
//! **Rounding.** `w(s)` is rounded, so a pair whose slope lies within `ε(s)` of a bound may be
//! put on the wrong side of it: `ε(s) = 16u·((max|y| + |s|·max|t|)/Δt_min + |s|)`, with `u` the
//! unit roundoff and `Δt_min` the smallest gap between distinct times (comparing two `w` errs by
//! at most `4u(|y| + |s·t|)`, which is a slope error of that over the gap, and the computed
//! slope itself is within `3u` of the true one; 16 is four times what that needs). An answer
//! more than `ε` inside its interval is exact: a misplaced pair lies on the same side of it
//! either way. Otherwise, or when a listed pair is out of time order (possible only by
//! rounding), or after repeated unlucky samples, the selection returns `None`.

/// A sort key and the sample's position in time order.
type Keyed = (f64, u32);

/// Scratch buffers of the pair statistics; they grow to the longest series seen.
#[derive(Debug, Clone, Default)]
pub(super) struct PairScratch {
    items: Vec<Keyed>,
    tmp: Vec<Keyed>,
    ranks: Vec<u64>,
    slopes: Vec<f64>,
}

/// A series sorted by (time, value), and the facts of it the slope selection needs.
pub(super) struct Series<'a> {
    pts: &'a [(f64, f64)],
    /// Number of pairs with distinct times.
    pairs: u64,
    /// Smallest gap between distinct times.
    min_gap: f64,
    /// Largest |t|.
    max_t: f64,
    /// Largest |y|.
    max_y: f64,
}

/// Unit roundoff of f64.
const U: f64 = f64::EPSILON / 2.0;

/// Stops the contraction once the interval holds at most this many pairs per sample.
const LIST_PER_SAMPLE: u64 = 8;

/// Rounds of contraction before giving up (each shrinks by about √n; a failed round, where the
/// wanted rank fell outside the sampled interval, has a probability of about 1e-4).
const MAX_ROUNDS: usize = 12;

/// Strict inversions of `src` (by key, ties not counted), sorting it stably by key; `visit`
/// gets, for every element taken from a right half before the rest of the left half, the
/// number of inversions counted before it, its id and that rest of the left half. `tmp` is
/// scratch of any content.
fn merge_inversions(
    src: &mut Vec<Keyed>,
    tmp: &mut Vec<Keyed>,
    mut visit: impl FnMut(u64, u32, &[Keyed]),
) -> u64 {
    let n = src.len();
    tmp.clear();
    tmp.resize(n, (0.0, 0));
    let mut count = 0u64;
    let mut width = 1;
    while width < n {
        let mut lo = 0;
        while lo < n {
            let mid = (lo + width).min(n);
            let hi = (lo + 2 * width).min(n);
            let (mut i, mut j, mut o) = (lo, mid, lo);
            while i < mid && j < hi {
                if src[j].0 < src[i].0 {
                    let rest = &src[i..mid];
                    visit(count, src[j].1, rest);
                    count += rest.len() as u64;
                    tmp[o] = src[j];
                    j += 1;
                } else {
                    tmp[o] = src[i];
                    i += 1;
                }
                o += 1;
            }
            tmp[o..o + (mid - i)].copy_from_slice(&src[i..mid]);
            o += mid - i;
            tmp[o..o + (hi - j)].copy_from_slice(&src[j..hi]);
            lo = hi;
        }
        std::mem::swap(src, tmp);
        width *= 2;
    }
    count
}

/// An interval `[lo, hi)` of slopes: `below_lo` pairs lie below it, `inside` in it.
#[derive(Debug, Clone, Copy)]
struct Bracket {
    lo: f64,
    hi: f64,
    below_lo: u64,
    inside: u64,
}

/// The value of a run of equal slopes that covers at least a quarter (and at least two) of the
/// sorted `window`, if any: a tie the contraction could not narrow down.
fn tie_run(window: &[f64]) -> Option<f64> {
    let need = (window.len() / 4).max(2);
    let mut k = 0;
    while k < window.len() {
        let run = window[k..].iter().take_while(|&&x| x == window[k]).count();
        if run >= need {
            return Some(window[k]);
        }
        k += run;
    }
    None
}

/// splitmix64: a small, fixed-seed generator, so that a series always gives the same samples.
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..m` (`m > 0`), by the multiply-high method.
    fn below(&mut self, m: u64) -> u64 {
        ((u128::from(self.next()) * u128::from(m)) >> 64) as u64
    }
}

/// Inversions of the values in (time, value) order: the discordant pairs `D`.
pub(super) fn discordant_pairs(pts: &[(f64, f64)], scratch: &mut PairScratch) -> u64 {
    scratch.items.clear();
    scratch
        .items
        .extend(pts.iter().enumerate().map(|(k, p)| (p.1, k as u32)));
    merge_inversions(&mut scratch.items, &mut scratch.tmp, |_, _, _| {})
}

impl<'a> Series<'a> {
    /// The facts of `pts` (sorted by (time, value), at least two distinct times, fewer than
    /// 2³² samples); `equal_time_pairs` is `T`.
    pub(super) fn new(pts: &'a [(f64, f64)], equal_time_pairs: u64) -> Self {
        let n = pts.len() as u64;
        let min_gap = pts
            .windows(2)
            .map(|w| w[1].0 - w[0].0)
            .filter(|&d| d > 0.0)
            .fold(f64::INFINITY, f64::min);
        Self {
            pts,
            pairs: n * (n - 1) / 2 - equal_time_pairs,
            min_gap,
            max_t: pts.iter().map(|p| p.0.abs()).fold(0.0, f64::max),
            max_y: pts.iter().map(|p| p.1.abs()).fold(0.0, f64::max),
        }
    }

    /// How far from `s` a slope may be and still be put on the wrong side of `s`.
    fn eps(&self, s: f64) -> f64 {
        16.0 * U * ((self.max_y + s.abs() * self.max_t) / self.min_gap + s.abs())
    }

    /// `w(s)` of sample `k`; `−∞` and `+∞` give keys that order by time and against it.
    fn key(&self, s: f64, k: usize) -> f64 {
        let (t, y) = self.pts[k];
        if s == f64::NEG_INFINITY {
            k as f64
        } else if s == f64::INFINITY {
            -t
        } else {
            y - s * t
        }
    }

    /// Number of slopes below `s` (as `w(s)` classifies them).
    fn below(&self, s: f64, scratch: &mut PairScratch) -> u64 {
        if s == f64::NEG_INFINITY {
            return 0;
        }
        if s == f64::INFINITY {
            return self.pairs;
        }
        scratch.items.clear();
        scratch
            .items
            .extend((0..self.pts.len()).map(|k| (self.key(s, k), k as u32)));
        merge_inversions(&mut scratch.items, &mut scratch.tmp, |_, _, _| {})
    }

    /// The exact slope of the pair `(a, b)` listed in `[lo, hi)`: `None` when the pair is not in
    /// time order (rounding put it there).
    fn slope(&self, a: u32, b: u32) -> Option<f64> {
        let (ti, yi) = self.pts[a as usize];
        let (tj, yj) = self.pts[b as usize];
        (a < b && tj > ti).then(|| (yj - yi) / (tj - ti))
    }

    /// Samples `count` slopes uniformly among all pairs with distinct times into
    /// `scratch.slopes`, by drawing two samples and rejecting equal times: no sort or merge.
    /// `false` (nothing usable) when tied times make most draws fail.
    fn sample_all_pairs(&self, count: u64, rng: &mut SplitMix, scratch: &mut PairScratch) -> bool {
        let n = self.pts.len() as u64;
        scratch.slopes.clear();
        let mut draws = 0u64;
        while (scratch.slopes.len() as u64) < count {
            draws += 1;
            if draws > 4 * count {
                return false;
            }
            let (a, b) = (rng.below(n) as usize, rng.below(n) as usize);
            let (i, j) = (a.min(b), a.max(b));
            let ((ti, yi), (tj, yj)) = (self.pts[i], self.pts[j]);
            if tj > ti {
                scratch.slopes.push((yj - yi) / (tj - ti));
            }
        }
        true
    }

    /// `count` slopes of pairs drawn uniformly among the pairs with distinct times (fixed seed),
    /// sorted by `total_cmp`; fewer or none when tied times make most draws fail.
    pub(super) fn sampled_slopes(&self, count: u64) -> Vec<f64> {
        let mut rng = SplitMix(0xC0FF ^ ((self.pts.len() as u64) << 20));
        let mut scratch = PairScratch::default();
        self.sample_all_pairs(count, &mut rng, &mut scratch);
        let mut v = scratch.slopes;
        v.sort_unstable_by(f64::total_cmp);
        v
    }

    /// Pairs whose computed slope is below `v`, and equal to it, by the direct loop.
    fn exact_counts(&self, v: f64) -> (u64, u64) {
        let (mut less, mut equal) = (0u64, 0u64);
        for (i, &(ti, yi)) in self.pts.iter().enumerate() {
            for &(tj, yj) in &self.pts[i + 1..] {
                if tj > ti {
                    let c = (yj - yi) / (tj - ti);
                    less += u64::from(c < v);
                    equal += u64::from(c == v);
                }
            }
        }
        (less, equal)
    }

    /// Lists the pairs with slopes in `[lo, hi)` whose rank among them is in `ranks` (sorted,
    /// repeats allowed), or all of them when `ranks` is `None`; their slopes go to
    /// `scratch.slopes`. Returns the number of pairs in the interval, or `None` when a listed
    /// pair is out of time order.
    fn list(
        &self,
        lo: f64,
        hi: f64,
        ranks: Option<&[u64]>,
        scratch: &mut PairScratch,
    ) -> Option<u64> {
        let PairScratch {
            items, tmp, slopes, ..
        } = scratch;
        // Order by w(lo), ties by time order; then the inversions of w(hi) in that order are the
        // pairs with slopes in [lo, hi).
        items.clear();
        items.extend((0..self.pts.len()).map(|k| (self.key(lo, k), k as u32)));
        items.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for it in items.iter_mut() {
            it.0 = self.key(hi, it.1 as usize);
        }
        slopes.clear();
        let mut ok = true;
        let mut next = 0;
        let count = merge_inversions(items, tmp, |before, right, rest| match ranks {
            None => {
                for &(_, left) in rest {
                    match self.slope(left, right) {
                        Some(s) => slopes.push(s),
                        None => ok = false,
                    }
                }
            }
            Some(r) => {
                let end = before + rest.len() as u64;
                while let Some(&want) = r.get(next) {
                    if want >= end {
                        break;
                    }
                    let left = rest[(want - before) as usize].1;
                    match self.slope(left, right) {
                        Some(s) => slopes.push(s),
                        None => ok = false,
                    }
                    next += 1;
                }
            }
        });
        ok.then_some(count)
    }

    /// The slopes of the 0-based `ranks` (ascending; close together, such as the two middle
    /// slopes and the interval ends) in the sorted pairwise slopes, exactly as sorting every
    /// pair's slope would give them; `None` when that cannot be vouched for (see the module doc).
    pub(super) fn select(&self, ranks: &[u64], scratch: &mut PairScratch) -> Option<Vec<f64>> {
        let (&first, &last) = (ranks.first()?, ranks.last()?);
        if !ranks.is_sorted() || last >= self.pairs {
            return None;
        }
        if self.max_y == 0.0 {
            // Every value is 0, so every slope is exactly (0 − 0)/Δt = 0 (and w(s) could not
            // tell pairs apart near s = 0).
            return Some(vec![0.0; ranks.len()]);
        }
        let mut rng = SplitMix(0x5EED ^ ((self.pts.len() as u64) << 20) ^ first);
        let all = Bracket {
            lo: f64::NEG_INFINITY,
            hi: f64::INFINITY,
            below_lo: 0,
            inside: self.pairs,
        };
        self.select_in(ranks, all, MAX_ROUNDS, &mut rng, scratch)
    }

    /// [`Self::select`] within `bracket`, which holds every rank, in at most `rounds` rounds.
    fn select_in(
        &self,
        ranks: &[u64],
        bracket: Bracket,
        rounds: usize,
        rng: &mut SplitMix,
        scratch: &mut PairScratch,
    ) -> Option<Vec<f64>> {
        let (&first, &last) = (ranks.first()?, ranks.last()?);
        let Bracket {
            mut lo,
            mut hi,
            mut below_lo,
            mut inside,
        } = bracket;
        let n = self.pts.len() as u64;
        let samples = (2 * n).max(64);
        // The interval must hold the ranks' own span as well.
        let list_max = LIST_PER_SAMPLE * samples + (last - first);
        for round in 0..rounds {
            if inside <= list_max {
                let listed = self.list(lo, hi, None, scratch)?;
                let slopes = &mut scratch.slopes;
                if listed != inside || slopes.len() as u64 != inside {
                    return None;
                }
                if first < below_lo || last - below_lo >= inside {
                    return None;
                }
                // Each rank selected in what is right of the previous one.
                let mut out = Vec::with_capacity(ranks.len());
                let mut start = 0usize;
                for &k in ranks {
                    let k = (k - below_lo) as usize;
                    if k < start {
                        // A repeated rank.
                        out.push(slopes[k]);
                        continue;
                    }
                    slopes[start..].select_nth_unstable_by(k - start, f64::total_cmp);
                    out.push(slopes[k]);
                    start = k + 1;
                }
                let inside_lo = lo == f64::NEG_INFINITY || out[0] - lo > self.eps(lo);
                let inside_hi = hi == f64::INFINITY || hi - out[out.len() - 1] > self.eps(hi);
                return (inside_lo && inside_hi).then_some(out);
            }
            // Sample pairs of the interval and take the sampled slopes around the wanted ranks,
            // with a margin of four standard deviations of a sampled rank (≤ √r/2) either side.
            if !(inside == self.pairs && self.sample_all_pairs(samples, rng, scratch)) {
                scratch.ranks.clear();
                for _ in 0..samples {
                    let r = rng.below(inside);
                    scratch.ranks.push(r);
                }
                scratch.ranks.sort_unstable();
                let ranks = std::mem::take(&mut scratch.ranks);
                let listed = self.list(lo, hi, Some(&ranks), scratch);
                scratch.ranks = ranks;
                if listed? != inside {
                    return None;
                }
            }
            let sampled = &mut scratch.slopes;
            sampled.sort_unstable_by(f64::total_cmp);
            let r = sampled.len() as f64;
            let margin = 2.0 * r.sqrt();
            let at = |rank: u64| (rank - below_lo) as f64 / inside as f64 * r;
            // Many pairs with one and the same slope (an exact line, values that stay put for
            // long stretches) cannot be narrowed down, and w(s) cannot tell them from slopes a
            // rounding error away. When every sampled slope around the wanted ranks is the same
            // value, count the pairs below and at it exactly, by their computed slopes: O(n²)
            // time but no memory.
            let window = |x: f64| (x.max(0.0) as usize).min(sampled.len() - 1);
            let (k_lo, k_hi) = (
                window((at(first) - margin).floor()),
                window((at(last) + margin).ceil()),
            );
            if let Some(v) = tie_run(&sampled[k_lo..=k_hi]) {
                // The ranks below the run, in it and above it; the parts outside are selected
                // in brackets that stop 4ε short of the run, where w(s) classifies its pairs
                // without error.
                let (less, equal) = self.exact_counts(v);
                let a = ranks.partition_point(|&k| k < less);
                let b = ranks.partition_point(|&k| k < less + equal);
                let left = rounds - round - 1;
                let mut out = Vec::with_capacity(ranks.len());
                if a > 0 {
                    let bound = v - 4.0 * self.eps(v);
                    let below = self.below(bound, scratch);
                    if bound <= lo || below < below_lo || ranks[a - 1] >= below {
                        return None;
                    }
                    let part = Bracket {
                        lo,
                        hi: bound,
                        below_lo,
                        inside: below - below_lo,
                    };
                    out.extend(self.select_in(&ranks[..a], part, left, rng, scratch)?);
                }
                out.extend(std::iter::repeat_n(v, b - a));
                if b < ranks.len() {
                    let bound = v + 4.0 * self.eps(v);
                    let below = self.below(bound, scratch);
                    if bound >= hi || below > below_lo + inside || ranks[b] < below {
                        return None;
                    }
                    let part = Bracket {
                        lo: bound,
                        hi,
                        below_lo: below,
                        inside: below_lo + inside - below,
                    };
                    out.extend(self.select_in(&ranks[b..], part, left, rng, scratch)?);
                }
                return Some(out);
            }
            // Bounds a little outside the sampled slopes, so that a run of equal slopes (values
            // and times on a grid) lies well inside the interval, not on its edge.
            let new_lo = match (at(first) - margin).floor() {
                k if k < 0.0 => lo,
                k => {
                    let v = sampled[k as usize];
                    (v - 4.0 * self.eps(v)).max(lo)
                }
            };
            let new_hi = match (at(last) + margin).ceil() {
                k if k >= r => hi,
                k => {
                    let v = sampled[k as usize];
                    (v + 4.0 * self.eps(v)).min(hi)
                }
            };
            if new_lo >= new_hi {
                return None;
            }
            let b_lo = if new_lo == lo {
                below_lo
            } else {
                self.below(new_lo, scratch)
            };
            let b_hi = if new_hi == hi {
                below_lo + inside
            } else {
                self.below(new_hi, scratch)
            };
            // Keep the narrower interval only if it still holds the wanted ranks (it fails to
            // with a probability of about 1e-4; the next round draws new samples).
            if b_lo <= first && last < b_hi {
                (lo, hi, below_lo, inside) = (new_lo, new_hi, b_lo, b_hi - b_lo);
            }
        }
        None
    }
}
