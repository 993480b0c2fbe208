//! Trend statistics over epochs: Theil–Sen, Mann–Kendall, OLS, and a seasonal (HST) model.
//!
//! In: one field's metric as `(t, value)` samples, `t` in years on any origin (see
//! [`years_between`]), in any order, irregularly spaced. Non-finite samples are skipped. Out:
//! [`TrendStats`] from [`trend`], and a [`SeasonalFit`] from [`seasonal_trend`]. Pure and
//! synchronous: no I/O, no allocation beyond a few vectors sized by the sample count.
//!
//! # The trend statistics ([`trend`])
//! The samples are sorted by time (ties by value), so the result does not depend on their order.
//! With `n` samples, `(t_i, y_i)` in time order:
//!
//! - **Mann–Kendall** (as pymannkendall's `original_test` on the values in time order):
//!   `S = Σ_{i<j} sign(t_j − t_i)·sign(y_j − y_i)`;
//!   `Var(S) = [n(n−1)(2n+5) − Σ_v v(v−1)(2v+5) − Σ_u u(u−1)(2u+5)] / 18 +
//!   [Σ_u u(u−1)(u−2)]·[Σ_v v(v−1)(v−2)] / [9n(n−1)(n−2)] + [Σ_u u(u−1)]·[Σ_v v(v−1)] / [2n(n−1)]`
//!   over groups of `v` equal values and `u` equal times; `Z = (S − sign S)/√Var(S)` (continuity
//!   correction; `Z = 0` when `S = 0`); two-sided `p = 2·(1 − Φ(|Z|)) = erfc(|Z|/√2)`; Kendall's
//!   `τ = S / (n(n−1)/2)`. Without tied times every `u`-sum is 0 and this is exactly
//!   pymannkendall's test. With tied times pymannkendall would count a pair at the same time by
//!   its position in the list, i.e. by an arbitrary order; here such a pair counts 0 and the
//!   variance is Kendall's with ties in both variables (the one scipy's `kendalltau` uses), so the
//!   result is the same whatever the order of the input.
//! - **Theil–Sen** (as `scipy.stats.theilslopes(y, t, alpha=0.95)`, method "separate"): the slope
//!   is the median of the pairwise slopes `(y_j − y_i)/(t_j − t_i)` over the pairs with
//!   `t_j > t_i`, using the real epoch times (not an equal spacing). The intercept is
//!   `median(y) − slope·median(t)`. The 95 % interval (Sen 1968, eq. 2.6) takes the order
//!   statistics of the `N` sorted pairwise slopes at 0-based indices
//!   `R_l = round((N − z·σ)/2) − 1` and `R_u = round((N + z·σ)/2)`, clamped to `[0, N − 1]`,
//!   with `σ² = [n(n−1)(2n+5) − Σ_u u(u−1)(2u+5) − Σ_v v(v−1)(2v+5)]/18`, `z` = the 0.975 normal
//!   quantile ([`Z_975`]) and `round` rounding halves to even (as numpy). When heavy ties make
//!   `σ²` negative there is no interval (NaN, as scipy).
//! - **OLS**: slope `Sxy/Sxx`, intercept `ȳ − slope·t̄`, standard error of the slope
//!   `√(SSR/(n−2)/Sxx)` with the residual sum of squares `SSR` summed from the residuals (this is
//!   `scipy.stats.linregress`'s `stderr`, computed without its cancellation when `r² ≈ 1`).
//!
//! Status: fewer than `max(min_epochs, 4)` samples, or fewer than two distinct times, give
//! [`TrendStatus::InsufficientData`] with every statistic NaN: no statement, never "no trend".
//! Otherwise every statistic is defined: a constant series gives `S = 0`, `Var(S) = 0`, `Z = 0`,
//! `p = 1`, `τ = 0`, slopes 0 and standard error 0. The only NaN left in an `ok` result is the
//! Sen interval when its variance term is negative (and the OLS values if distinct times are so
//! close that `Sxx` underflows to 0).
//!
//! Cost: up to [`DIRECT_PAIRS_MAX_N`] samples, one loop over the `n(n−1)/2` pairs (order
//! statistics by selection, not sorting), `O(n²)` time and memory. Longer series (years of daily
//! or hourly epochs) count S by a merge sort and select the Sen slope and its interval ends by
//! randomized slope selection, `O(n log n)` expected time and `O(n)` memory, with the same
//! results to the bit; see the `pairs` module. In the rare case it cannot vouch for a selection
//! it falls back to the loop, or, beyond [`PAIR_LOOP_MAX_PAIRS`] pairs, to counting over the
//! pairs in a few passes (the `counting` module: `O(n²)` time, memory independent of `n²`,
//! again the same results to the bit). A [`TrendWorkspace`] reuses its vectors across calls.
//!
//! # The seasonal (HST) model ([`seasonal_trend`])
//! The hydrostatic–season–time model of dam surveillance (Willm & Beaujoint, 1967) separates a
//! displacement into a reversible response to the reservoir level, a reversible annual
//! (thermal) cycle and an irreversible drift. Fitted by least squares:
//!
//! `y(t) = c₀ + c₁·t + a₁·sin 2πt + b₁·cos 2πt [+ a₂·sin 4πt + b₂·cos 4πt] [+ d₁·z + d₂·z² + d₃·z³] + ε`
//!
//! with `t` in years and `z = (h − h_min)/(h_max − h_min) ∈ [0, 1]` the level relative to the
//! lowest and highest level of the fitted epochs (so `d₁…d₃` are in the value's unit and `z = 0`
//! is the lowest level seen). `c₁` is the irreversible trend per year; `a₁ sin + b₁ cos` is
//! reported as an amplitude `A` and phase `φ` with `A·sin(2πt + φ)`. The phase refers to the
//! caller's `t = 0`: measure `t` from a 1 January (e.g. with [`years_between`]) for a calendar
//! phase. The semi-annual pair is optional ([`SeasonalOptions::semiannual`]); the level terms are
//! used when every epoch carries a finite level and the levels are not all equal.
//!
//! Assumptions: independent errors of equal variance (with autocorrelated residuals the standard
//! errors are optimistic); a fixed annual cycle; a cubic hydrostatic response without lag; a
//! linear drift over the span. It is used only when the epochs span at least one year (a shorter
//! span cannot tell the annual cycle from the drift) and there are more than `p + 2` samples for
//! `p` parameters; otherwise [`seasonal_trend`] refuses with a [`SeasonalRefusal`] saying why, as
//! it does when the design is (nearly) singular.

use chrono::{DateTime, Utc};

mod counting;
mod pairs;

/// Days in the year used for times: the Julian year, 365.25 days of 86 400 s (no calendar, no
/// leap seconds), so a year is the same length whatever the dates.
pub const DAYS_PER_YEAR: f64 = 365.25;

/// Seconds in a [`DAYS_PER_YEAR`] year.
const SECONDS_PER_YEAR: f64 = DAYS_PER_YEAR * 86_400.0;

/// Years (of 365.25 days) from `t0` to `t`; negative when `t` is before `t0`.
pub fn years_between(t0: DateTime<Utc>, t: DateTime<Utc>) -> f64 {
    let d = t.signed_duration_since(t0);
    // Seconds and nanoseconds apart: an i64 count of nanoseconds overflows after 292 years.
    (d.num_seconds() as f64 + f64::from(d.subsec_nanos()) * 1e-9) / SECONDS_PER_YEAR
}

/// Whether there were enough epochs for a trend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrendStatus {
    /// Statistics computed.
    Ok,
    /// Fewer epochs than the minimum (or fewer than two distinct times): no statement about a
    /// trend (never "no trend"); every statistic is NaN.
    InsufficientData,
}

/// Trend statistics of one series. Slopes are value units per year; NaN where not computed.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrendStats {
    /// `ok` or `insufficient_data`.
    pub status: TrendStatus,
    /// Number of (finite) samples used.
    pub n: usize,
    /// Theil–Sen slope, units per year (median of pairwise slopes).
    pub sen_slope_per_year: f64,
    /// Intercept of the Sen line at t = 0: median(y) − slope·median(t), units (as scipy).
    pub sen_intercept: f64,
    /// 95 % confidence interval of the Sen slope, per year (as scipy's `theilslopes`); NaN when
    /// heavy ties make Sen's variance term negative.
    pub sen_ci_per_year: [f64; 2],
    /// Mann–Kendall S (an integer).
    pub mk_s: f64,
    /// Variance of S with the tie correction (ties in values and, if any, in times).
    pub mk_var_s: f64,
    /// Z with the continuity correction.
    pub mk_z: f64,
    /// Two-sided p-value (normal approximation).
    pub mk_p: f64,
    /// Kendall's τ = S / (n(n−1)/2).
    pub kendall_tau: f64,
    /// OLS slope, per year.
    pub ols_slope_per_year: f64,
    /// OLS intercept at t = 0, units.
    pub ols_intercept: f64,
    /// Standard error of the OLS slope, per year.
    pub ols_se_per_year: f64,
}

impl TrendStats {
    /// The result for too few samples: status `insufficient_data`, every statistic NaN.
    pub fn insufficient(n: usize) -> Self {
        Self {
            status: TrendStatus::InsufficientData,
            n,
            sen_slope_per_year: f64::NAN,
            sen_intercept: f64::NAN,
            sen_ci_per_year: [f64::NAN; 2],
            mk_s: f64::NAN,
            mk_var_s: f64::NAN,
            mk_z: f64::NAN,
            mk_p: f64::NAN,
            kendall_tau: f64::NAN,
            ols_slope_per_year: f64::NAN,
            ols_intercept: f64::NAN,
            ols_se_per_year: f64::NAN,
        }
    }
}

/// Minimum number of epochs for Mann–Kendall's normal approximation.
pub const MIN_EPOCHS: usize = 4;

/// The 0.975 quantile of the standard normal distribution, for the 95 % Sen interval: the value
/// scipy's `norm.ppf(0.025)` returns, negated (the interval's indices are rounded, so the exact
/// binary value matters at the rounding boundaries).
pub const Z_975: f64 = 1.959_963_984_540_054_5;

/// Trend statistics of `(t_years, value)` samples; non-finite samples are skipped.
///
/// Allocates its working vectors per call; use a [`TrendWorkspace`] to reuse them.
pub fn trend(samples: &[(f64, f64)], min_epochs: usize) -> TrendStats {
    TrendWorkspace::new().trend(samples, min_epochs)
}

/// Reusable buffers for [`trend`]: the sorted samples, the sorted values and the pairwise slopes.
#[derive(Debug, Clone, Default)]
pub struct TrendWorkspace {
    /// Finite samples sorted by (time, value).
    samples: Vec<(f64, f64)>,
    /// Values sorted, for value ties and the median.
    values: Vec<f64>,
    /// Pairwise slopes of the pairs with distinct times.
    slopes: Vec<f64>,
    /// Buffers of the `O(n log n)` pair statistics.
    pair_scratch: pairs::PairScratch,
    /// Longest series that takes the direct loop over the pairs; longer ones use [`pairs`].
    /// (`None`: [`DIRECT_PAIRS_MAX_N`].)
    direct_max_n: Option<usize>,
    /// Most pairs the direct loop may list when a long series falls back to it; beyond, the
    /// fallback counts instead ([`counting`]). (`None`: [`PAIR_LOOP_MAX_PAIRS`].)
    loop_max_pairs: Option<u64>,
    /// Slopes the counting fallback lists per rank at the end (`None`: its default).
    count_collect_max: Option<u64>,
}

/// Most pairs (8 bytes of slope each: 32 MiB) the direct loop lists for a long series that the
/// `O(n log n)` path could not vouch for (about 2 900 epochs); a longer series is counted over
/// its pairs in a few passes instead, with memory that does not grow with `n²`. The loop is
/// faster, the counting bounded: 3 years of hourly epochs would need 2.8 GB of slopes per
/// series and worker thread.
pub const PAIR_LOOP_MAX_PAIRS: u64 = 4 << 20;

/// Longest series for which the direct loop over the `n(n−1)/2` pairs is used; longer series
/// use the `O(n log n)` algorithms of the `pairs` module (same results, bit for bit). The crossover
/// measured by `cargo bench --bench trend` is about here.
pub const DIRECT_PAIRS_MAX_N: usize = 100;

/// Tie sums over groups of equal values of size `k`.
#[derive(Debug, Clone, Copy, Default)]
struct TieSums {
    /// Σ k(k−1).
    pairs: i128,
    /// Σ k(k−1)(k−2).
    triples: i128,
    /// Σ k(k−1)(2k+5), the term of Var(S).
    var_term: i128,
}

impl TieSums {
    /// Sums over the runs of equal values of an already sorted sequence.
    fn of_sorted(sorted: impl Iterator<Item = f64>) -> Self {
        let mut sums = Self::default();
        let mut add = |k: i128| {
            sums.pairs += k * (k - 1);
            sums.triples += k * (k - 1) * (k - 2);
            sums.var_term += k * (k - 1) * (2 * k + 5);
        };
        let mut prev: Option<f64> = None;
        let mut run: i128 = 0;
        for v in sorted {
            if prev == Some(v) {
                run += 1;
            } else {
                if run > 1 {
                    add(run);
                }
                run = 1;
                prev = Some(v);
            }
        }
        if run > 1 {
            add(run);
        }
        sums
    }
}

/// What [`TrendWorkspace::prepare`] finds from the sorted samples and their ties alone.
struct Prepared {
    /// Ties among the times.
    time_ties: TieSums,
    /// Ties among the values.
    value_ties: TieSums,
    /// Var(S), tie-corrected.
    var_s: f64,
    /// Pairs with distinct times (the slopes).
    m: usize,
    /// 0-based ranks of the Sen slope among the slopes: the two middle ones (equal when odd).
    median_ranks: (usize, usize),
    /// 0-based ranks of the ends of Sen's 95 % interval (`None` when σ² < 0).
    ci_ranks: Option<(usize, usize)>,
}

/// The `k`-th smallest element (0-based) of `v`, in `O(len)`; reorders `v`.
fn order_stat(v: &mut [f64], k: usize) -> f64 {
    *v.select_nth_unstable_by(k, f64::total_cmp).1
}

/// Median of an already sorted, non-empty sequence given by index; the mean of the two middle
/// elements when the length is even (as numpy: `(a + b) / 2`).
fn median_sorted(len: usize, at: impl Fn(usize) -> f64) -> f64 {
    if len % 2 == 1 {
        at(len / 2)
    } else {
        (at(len / 2 - 1) + at(len / 2)) / 2.0
    }
}

impl TrendWorkspace {
    /// Empty buffers; they grow to the largest series seen.
    pub fn new() -> Self {
        Self::default()
    }

    /// Empty buffers, with series longer than `n` samples (instead of [`DIRECT_PAIRS_MAX_N`])
    /// taking the `O(n log n)` path: for benchmarks and checks of the two paths (the results
    /// are the same).
    pub fn with_direct_pairs_max(n: usize) -> Self {
        Self {
            direct_max_n: Some(n),
            ..Self::default()
        }
    }

    /// This workspace with the fallback of long series counting over the pairs whenever it
    /// would list more than `pairs` slopes (instead of [`PAIR_LOOP_MAX_PAIRS`]).
    pub fn with_pair_loop_max(mut self, pairs: u64) -> Self {
        self.loop_max_pairs = Some(pairs);
        self
    }

    /// Sorts the finite samples into `self.samples` and their values into `self.values`, and
    /// computes what needs only the ties; `None` when there are too few samples or distinct
    /// times for a trend.
    fn prepare(&mut self, samples: &[(f64, f64)], min_epochs: usize) -> Option<Prepared> {
        // `+ 0.0` turns −0 into +0, so that sorting by `total_cmp` never separates equal values.
        self.samples.clear();
        self.samples.extend(
            samples
                .iter()
                .filter(|(t, y)| t.is_finite() && y.is_finite())
                .map(|&(t, y)| (t + 0.0, y + 0.0)),
        );
        self.samples
            .sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
        let pts = &self.samples;
        let n = pts.len();
        let distinct_times = if n == 0 {
            0
        } else {
            1 + pts.windows(2).filter(|w| w[1].0 != w[0].0).count()
        };
        if n < min_epochs.max(MIN_EPOCHS) || distinct_times < 2 {
            return None;
        }

        self.values.clear();
        self.values.extend(pts.iter().map(|p| p.1));
        self.values.sort_unstable_by(f64::total_cmp);
        let time_ties = TieSums::of_sorted(pts.iter().map(|p| p.0));
        let value_ties = TieSums::of_sorted(self.values.iter().copied());

        // Mann–Kendall's variance and Sen's σ², which need only the ties.
        let nn = n as i128;
        // n(n−1)(2n+5) less the tie terms of both variables: 18·Var(S) without the cross terms,
        // and 18·σ² of Sen's interval.
        let base = nn * (nn - 1) * (2 * nn + 5) - time_ties.var_term - value_ties.var_term;
        // Without tied times the cross terms are exactly 0, so this is pymannkendall's value.
        let var_s = base as f64 / 18.0
            + (time_ties.triples as f64 * value_ties.triples as f64)
                / (9.0 * (nn * (nn - 1) * (nn - 2)) as f64)
            + (time_ties.pairs as f64 * value_ties.pairs as f64) / (2.0 * (nn * (nn - 1)) as f64);
        // The pairs with distinct times (at least one: there are two distinct times), and the
        // 0-based ranks of the Sen slope (the two middle ones when even) and of its interval.
        let m = (nn * (nn - 1) / 2 - time_ties.pairs / 2) as usize;
        let mid = m / 2;
        let median_ranks = if m % 2 == 1 {
            (mid, mid)
        } else {
            (mid - 1, mid)
        };
        Some(Prepared {
            time_ties,
            value_ties,
            var_s,
            m,
            median_ranks,
            ci_ranks: sen_ci_ranks(m, base),
        })
    }

    /// As [`trend`], reusing this workspace's buffers.
    pub fn trend(&mut self, samples: &[(f64, f64)], min_epochs: usize) -> TrendStats {
        let Some(Prepared {
            time_ties,
            value_ties,
            var_s,
            m,
            median_ranks,
            ci_ranks,
        }) = self.prepare(samples, min_epochs)
        else {
            return TrendStats::insufficient(self.samples.len());
        };
        let pts = &self.samples;
        let n = pts.len();

        let limit = self.direct_max_n.unwrap_or(DIRECT_PAIRS_MAX_N);
        let fast = if n > limit && n < u32::MAX as usize {
            pair_statistics(
                pts,
                &time_ties,
                &value_ties,
                median_ranks,
                ci_ranks,
                &mut self.pair_scratch,
            )
        } else {
            None
        };
        let loop_max = self.loop_max_pairs.unwrap_or(PAIR_LOOP_MAX_PAIRS);
        let (s, sen, sen_ci) = match fast {
            Some(r) => r,
            None if m as u64 > loop_max => counted_statistics(
                pts,
                median_ranks,
                ci_ranks,
                m,
                self.count_collect_max.unwrap_or(counting::COLLECT_MAX),
            ),
            None => direct_pair_statistics(pts, &mut self.slopes, median_ranks, ci_ranks),
        };
        let z = if s == 0 {
            0.0
        } else if var_s > 0.0 {
            (s - s.signum()) as f64 / var_s.sqrt()
        } else {
            // Unreachable for a real series (S ≠ 0 implies a positive variance); kept defined.
            f64::NAN
        };
        let p = erfc(z.abs() * std::f64::consts::FRAC_1_SQRT_2);
        let tau = s as f64 / (0.5 * n as f64 * (n - 1) as f64);
        let median_t = median_sorted(n, |k| pts[k].0);
        let median_y = median_sorted(n, |k| self.values[k]);
        let sen_intercept = median_y - sen * median_t;

        // OLS. Means shifted by the first sample: exact for a constant series (slope exactly 0)
        // and accurate for times far from 0.
        let nf = n as f64;
        let (t0, y0) = pts[0];
        let t_mean = t0 + pts.iter().map(|p| p.0 - t0).sum::<f64>() / nf;
        let y_mean = y0 + pts.iter().map(|p| p.1 - y0).sum::<f64>() / nf;
        let (mut sxx, mut sxy) = (0.0, 0.0);
        for &(t, y) in pts {
            let (dt, dy) = (t - t_mean, y - y_mean);
            sxx += dt * dt;
            sxy += dt * dy;
        }
        let (ols_slope, ols_intercept, ols_se) = if sxx > 0.0 {
            let slope = sxy / sxx;
            let ssr: f64 = pts
                .iter()
                .map(|&(t, y)| {
                    let r = (y - y_mean) - slope * (t - t_mean);
                    r * r
                })
                .sum();
            (
                slope,
                y_mean - slope * t_mean,
                (ssr / (nf - 2.0) / sxx).sqrt(),
            )
        } else {
            // Distinct times so close that Sxx underflows: no defined slope.
            (f64::NAN, f64::NAN, f64::NAN)
        };

        TrendStats {
            status: TrendStatus::Ok,
            n,
            sen_slope_per_year: sen,
            sen_intercept,
            sen_ci_per_year: sen_ci,
            mk_s: s as f64,
            mk_var_s: var_s,
            mk_z: z,
            mk_p: p,
            kendall_tau: tau,
            ols_slope_per_year: ols_slope,
            ols_intercept,
            ols_se_per_year: ols_se,
        }
    }
}

/// The 0-based ranks of the ends of Sen's 95 % interval among `m` sorted slopes, from
/// `base` = 18·σ²; `None` when heavy ties make σ² negative.
fn sen_ci_ranks(m: usize, base: i128) -> Option<(usize, usize)> {
    // scipy forms σ² as (1/18)·base, not base/18; the same here keeps the same rounding at the
    // index boundaries.
    let sigsq = (1.0 / 18.0) * base as f64;
    (sigsq >= 0.0).then(|| {
        let sigma = sigsq.sqrt();
        let mf = m as f64;
        let upper = (((mf + Z_975 * sigma) / 2.0).round_ties_even() as usize).min(m - 1);
        let lower = (((mf - Z_975 * sigma) / 2.0).round_ties_even() as i64 - 1).max(0) as usize;
        (lower, upper)
    })
}

/// Mann–Kendall S, the Sen slope and its interval by the direct loop over the pairs: `O(n²)`
/// time and memory (the slopes go to `slopes`).
fn direct_pair_statistics(
    pts: &[(f64, f64)],
    slopes: &mut Vec<f64>,
    median_ranks: (usize, usize),
    ci_ranks: Option<(usize, usize)>,
) -> (i64, f64, [f64; 2]) {
    // One pass over the pairs: the Mann–Kendall score and the pairwise slopes. The samples are
    // in time order, so t_j ≥ t_i for j > i and equal times are skipped.
    let n = pts.len();
    slopes.clear();
    slopes.reserve(n * (n - 1) / 2);
    let mut s: i64 = 0;
    for (i, &(ti, yi)) in pts.iter().enumerate() {
        for &(tj, yj) in &pts[i + 1..] {
            if tj > ti {
                s += i64::from(yj > yi) - i64::from(yj < yi);
                slopes.push((yj - yi) / (tj - ti));
            }
        }
    }
    // The upper middle slope is selected first; selection leaves the smaller slopes before it
    // and the larger after it, so the other ranks are selected in those halves only.
    let slopes = &mut slopes[..];
    let mid = median_ranks.1;
    let upper_mid = order_stat(slopes, mid);
    let sen = if median_ranks.0 == mid {
        upper_mid
    } else {
        // The largest of the smaller half is the lower middle element.
        let lower_mid = slopes[..mid]
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        (lower_mid + upper_mid) / 2.0
    };
    let sen_ci = match ci_ranks {
        Some((lower, upper)) => {
            // lower ≤ mid ≤ upper always (σ ≥ 0); each end is found in its own half.
            let pick = |slopes: &mut [f64], k: usize| match k.cmp(&mid) {
                std::cmp::Ordering::Less => order_stat(&mut slopes[..mid], k),
                std::cmp::Ordering::Equal => upper_mid,
                std::cmp::Ordering::Greater => order_stat(&mut slopes[mid + 1..], k - mid - 1),
            };
            [pick(slopes, lower), pick(slopes, upper)]
        }
        None => [f64::NAN; 2],
    };
    (s, sen, sen_ci)
}

/// As [`direct_pair_statistics`] by counting over the pairs ([`counting`]): `O(n²)` time in a
/// few passes, memory bounded by [`counting::COLLECT_MAX`] slopes per rank.
fn counted_statistics(
    pts: &[(f64, f64)],
    median_ranks: (usize, usize),
    ci_ranks: Option<(usize, usize)>,
    pairs: usize,
    collect_max: u64,
) -> (i64, f64, [f64; 2]) {
    let mut ranks = vec![median_ranks.0 as u64, median_ranks.1 as u64];
    if let Some((lower, upper)) = ci_ranks {
        ranks.extend([lower as u64, upper as u64]);
    }
    let (s, v) = counting::counted_pair_statistics(pts, &ranks, pairs as u64, collect_max);
    // As the direct loop: the middle slope, or the mean of the two middle ones.
    let sen = if median_ranks.0 == median_ranks.1 {
        v[1]
    } else {
        (v[0] + v[1]) / 2.0
    };
    let sen_ci = if ci_ranks.is_some() {
        [v[2], v[3]]
    } else {
        [f64::NAN; 2]
    };
    (s, sen, sen_ci)
}

/// As [`direct_pair_statistics`] in `O(n log n)` time and `O(n)` memory (see [`pairs`]); `None`
/// when a selection cannot vouch for its result.
fn pair_statistics(
    pts: &[(f64, f64)],
    time_ties: &TieSums,
    value_ties: &TieSums,
    median_ranks: (usize, usize),
    ci_ranks: Option<(usize, usize)>,
    scratch: &mut pairs::PairScratch,
) -> Option<(i64, f64, [f64; 2])> {
    let n = pts.len() as i128;
    // Pairs equal in both time and value.
    let mut both: i128 = 0;
    let mut run: i128 = 1;
    for w in pts.windows(2) {
        if w[1] == w[0] {
            run += 1;
        } else {
            both += run * (run - 1) / 2;
            run = 1;
        }
    }
    both += run * (run - 1) / 2;
    let d = i128::from(pairs::discordant_pairs(pts, scratch));
    let differ = n * (n - 1) / 2 - time_ties.pairs / 2 - value_ties.pairs / 2 + both;
    let s = i64::try_from(differ - 2 * d).ok()?;

    let series = pairs::Series::new(pts, u64::try_from(time_ties.pairs / 2).ok()?);
    let (m0, m1) = (median_ranks.0 as u64, median_ranks.1 as u64);
    let sen_of = |v: &[f64]| if m0 == m1 { v[0] } else { (v[0] + v[1]) / 2.0 };
    let (sen, sen_ci) = match ci_ranks {
        // The interval's ends lie about 0.65·n^1.5 ranks apart around the median: up to a
        // span of 64·n slopes listed, one selection finds all four ranks; beyond, three.
        Some((lower, upper)) if ((upper - lower) as u64) <= 64 * pts.len() as u64 => {
            let v = series.select(&[lower as u64, m0, m1, upper as u64], scratch)?;
            (sen_of(&v[1..3]), [v[0], v[3]])
        }
        Some((lower, upper)) => {
            let mid = series.select(&[m0, m1], scratch)?;
            let lo = series.select(&[lower as u64], scratch)?;
            let hi = series.select(&[upper as u64], scratch)?;
            (sen_of(&mid), [lo[0], hi[0]])
        }
        None => (sen_of(&series.select(&[m0, m1], scratch)?), [f64::NAN; 2]),
    };
    Some((s, sen, sen_ci))
}

// ---------------------------------------------------------------------------------------------
// The normal distribution.

/// Complementary error function `erfc(x) = 1 − erf(x)`, with a relative error of a few 1e-16
/// over the whole range (checked against 50-digit values in the fixtures).
///
/// W. J. Cody's rational Chebyshev approximations ("Rational Chebyshev approximations for the
/// error function", Math. Comp. 23 (1969) 631–637; the coefficients of his later CALERF routine):
/// `|x| ≤ 0.46875`: `erf(x) = x·P₄(x²)/Q₄(x²)`, `erfc = 1 − erf`;
/// `0.46875 < |x| ≤ 4`: `erfc(x) = exp(−x²)·P₈(x)/Q₈(x)`;
/// `x > 4`: `erfc(x) = exp(−x²)/x·(1/√π + P₅(x⁻²)/(x²·Q₅(x⁻²)))`, 0 beyond x = 26.543 (below
/// the smallest normal number). `exp(−x²)` is formed as `exp(−x̂²)·exp(−(x − x̂)(x + x̂))` with
/// `x̂` = x cut to 1/16, which avoids the error of rounding `x²` before the exponential.
/// Negative arguments use `erfc(−x) = 2 − erfc(x)`. NaN gives NaN.
#[allow(clippy::excessive_precision)] // the coefficients as published, digit for digit
pub fn erfc(x: f64) -> f64 {
    const A: [f64; 5] = [
        3.16112374387056560e00,
        1.13864154151050156e02,
        3.77485237685302021e02,
        3.20937758913846947e03,
        1.85777706184603153e-1,
    ];
    const B: [f64; 4] = [
        2.36012909523441209e01,
        2.44024637934444173e02,
        1.28261652607737228e03,
        2.84423683343917062e03,
    ];
    const C: [f64; 9] = [
        5.64188496988670089e-1,
        8.88314979438837594e00,
        6.61191906371416295e01,
        2.98635138197400131e02,
        8.81952221241769090e02,
        1.71204761263407058e03,
        2.05107837782607147e03,
        1.23033935479799725e03,
        2.15311535474403846e-8,
    ];
    const D: [f64; 8] = [
        1.57449261107098347e01,
        1.17693950891312499e02,
        5.37181101862009858e02,
        1.62138957456669019e03,
        3.29079923573345963e03,
        4.36261909014324716e03,
        3.43936767414372164e03,
        1.23033935480374942e03,
    ];
    const P: [f64; 6] = [
        3.05326634961232344e-1,
        3.60344899949804439e-1,
        1.25781726111229246e-1,
        1.60837851487422766e-2,
        6.58749161529837803e-4,
        1.63153871373020978e-2,
    ];
    const Q: [f64; 5] = [
        2.56852019228982242e00,
        1.87295284992346725e00,
        5.27905102951428412e-1,
        6.05183413124413191e-2,
        2.33520497626869185e-3,
    ];
    /// 1/√π.
    const FRAC_1_SQRT_PI: f64 = 5.6418958354775628695e-1;
    /// Above this, erfc(x) is below the smallest normal f64.
    const X_BIG: f64 = 26.543;

    if x.is_nan() {
        return f64::NAN;
    }
    let y = x.abs();
    if y <= 0.46875 {
        let ysq = y * y;
        let mut num = A[4] * ysq;
        let mut den = ysq;
        for i in 0..3 {
            num = (num + A[i]) * ysq;
            den = (den + B[i]) * ysq;
        }
        let erf = x * (num + A[3]) / (den + B[3]);
        return 1.0 - erf;
    }
    let upper = if y >= X_BIG {
        0.0
    } else {
        let r = if y <= 4.0 {
            let mut num = C[8] * y;
            let mut den = y;
            for i in 0..7 {
                num = (num + C[i]) * y;
                den = (den + D[i]) * y;
            }
            (num + C[7]) / (den + D[7])
        } else {
            let ysq = 1.0 / (y * y);
            let mut num = P[5] * ysq;
            let mut den = ysq;
            for i in 0..4 {
                num = (num + P[i]) * ysq;
                den = (den + Q[i]) * ysq;
            }
            let r = ysq * (num + P[4]) / (den + Q[4]);
            (FRAC_1_SQRT_PI - r) / y
        };
        let y16 = (y * 16.0).trunc() / 16.0;
        let del = (y - y16) * (y + y16);
        (-y16 * y16).exp() * (-del).exp() * r
    };
    if x < 0.0 { 2.0 - upper } else { upper }
}

/// Standard normal upper tail `1 − Φ(z) = erfc(z/√2)/2`, accurate in the far tail.
pub fn normal_sf(z: f64) -> f64 {
    0.5 * erfc(z * std::f64::consts::FRAC_1_SQRT_2)
}

/// Standard normal distribution function `Φ(z) = erfc(−z/√2)/2`.
pub fn normal_cdf(z: f64) -> f64 {
    0.5 * erfc(-z * std::f64::consts::FRAC_1_SQRT_2)
}

// ---------------------------------------------------------------------------------------------
// The seasonal (HST) model.

/// One epoch for [`seasonal_trend`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SeasonalSample {
    /// Time, years (see [`years_between`]); the annual terms have period 1 in this unit.
    pub t_years: f64,
    /// The metric's value, its own unit.
    pub value: f64,
    /// Reservoir level at the epoch, metres; `None` when not known.
    pub level_m: Option<f64>,
}

/// Which optional terms [`seasonal_trend`] fits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SeasonalOptions {
    /// Add the semi-annual pair sin 4πt, cos 4πt.
    pub semiannual: bool,
    /// Fit the level terms z, z², z³ when every epoch carries a level.
    pub use_level: bool,
}

impl Default for SeasonalOptions {
    /// Annual terms only, level terms when available.
    fn default() -> Self {
        Self {
            semiannual: false,
            use_level: true,
        }
    }
}

/// A harmonic term `a·sin ωt + b·cos ωt = A·sin(ωt + φ)` with its uncertainty.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Harmonic {
    /// Coefficient `a` of the sine, value units.
    pub sin_coef: f64,
    /// Coefficient `b` of the cosine, value units.
    pub cos_coef: f64,
    /// Standard error of `a`, value units.
    pub sin_se: f64,
    /// Standard error of `b`, value units.
    pub cos_se: f64,
    /// Amplitude `A = √(a² + b²)`, value units.
    pub amplitude: f64,
    /// Standard error of `A` (first-order propagation), value units.
    pub amplitude_se: f64,
    /// Phase `φ = atan2(b, a)`, radians in (−π, π].
    pub phase_rad: f64,
    /// Standard error of `φ` (first-order propagation), radians.
    pub phase_se_rad: f64,
    /// When the term is at its maximum: a fraction of the period in `[0, 1)` after `t = 0` (for
    /// the annual term with `t` counted from 1 January, 0.5 is about 2 July).
    pub peak_fraction: f64,
}

impl Harmonic {
    /// From the coefficients, their variances and covariance.
    fn new(a: f64, b: f64, var_a: f64, var_b: f64, cov_ab: f64) -> Self {
        let amp = a.hypot(b);
        let phase = b.atan2(a);
        let amp2 = amp * amp;
        // ∂A/∂a = a/A, ∂A/∂b = b/A; ∂φ/∂a = −b/A², ∂φ/∂b = a/A².
        let var_amp = (a * a * var_a + b * b * var_b + 2.0 * a * b * cov_ab) / amp2;
        let var_phase = (b * b * var_a + a * a * var_b - 2.0 * a * b * cov_ab) / (amp2 * amp2);
        // sin(2πf + φ) = 1 at 2πf + φ = π/2.
        let peak = ((std::f64::consts::FRAC_PI_2 - phase) / std::f64::consts::TAU).rem_euclid(1.0);
        Self {
            sin_coef: a,
            cos_coef: b,
            sin_se: var_a.max(0.0).sqrt(),
            cos_se: var_b.max(0.0).sqrt(),
            amplitude: amp,
            amplitude_se: var_amp.max(0.0).sqrt(),
            phase_rad: phase,
            phase_se_rad: var_phase.max(0.0).sqrt(),
            peak_fraction: peak,
        }
    }
}

/// The hydrostatic terms `d₁·z + d₂·z² + d₃·z³` of the seasonal model.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LevelTerms {
    /// Lowest level of the fitted epochs (z = 0), metres.
    pub h_min_m: f64,
    /// Highest level of the fitted epochs (z = 1), metres.
    pub h_max_m: f64,
    /// `[d₁, d₂, d₃]`, value units (z is dimensionless).
    pub coef: [f64; 3],
    /// Standard errors of `coef`, value units.
    pub se: [f64; 3],
}

/// The fitted seasonal model; see the module doc for the formula.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SeasonalFit {
    /// Number of (finite) samples used.
    pub n: usize,
    /// Number of fitted parameters `p` (4, 6, 7 or 9).
    pub n_params: usize,
    /// Time from the first to the last epoch, years.
    pub span_years: f64,
    /// `c₀`: the model at t = 0 without the seasonal terms and at z = 0, value units.
    pub intercept: f64,
    /// `c₁`: the irreversible trend, value units per year.
    pub trend_per_year: f64,
    /// Standard error of `c₁`, value units per year.
    pub trend_se_per_year: f64,
    /// The annual term (period one year).
    pub annual: Harmonic,
    /// The semi-annual term, when fitted.
    pub semiannual: Option<Harmonic>,
    /// The level terms, when fitted.
    pub level: Option<LevelTerms>,
    /// Residual standard deviation `√(SSR/(n − p))`, value units.
    pub residual_sigma: f64,
}

/// Why [`seasonal_trend`] did not fit the model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SeasonalRefusal {
    /// The epochs span less than a year: the annual cycle cannot be told from the trend.
    #[error("seasonal model not fitted: the epochs span {span_years:.3} years, less than one")]
    SpanUnderOneYear {
        /// Time from the first to the last finite epoch, years (0 with fewer than two).
        span_years: f64,
    },
    /// Not more samples than parameters + 2.
    #[error(
        "seasonal model not fitted: {n} samples for {n_params} parameters (needs at least {})",
        n_params + 3
    )]
    TooFewSamples {
        /// Samples available.
        n: usize,
        /// Parameters of the model asked for.
        n_params: usize,
    },
    /// The terms cannot be separated by these epochs (e.g. every epoch at the same time of year,
    /// or fewer distinct levels than level terms).
    #[error(
        "seasonal model not fitted: the terms are not separable on these epochs (condition number {condition:.3e})"
    )]
    Degenerate {
        /// Condition number of the column-scaled design matrix (infinite for a zero column).
        condition: f64,
    },
}

/// Largest condition number of the column-scaled design accepted: beyond it the coefficients
/// would lose more than half of their digits (1e8 · 2.2e-16 ≈ 2e-8 relative).
const MAX_CONDITION: f64 = 1e8;

/// Fits the seasonal (HST) model to the samples; non-finite times or values are skipped.
pub fn seasonal_trend(
    samples: &[SeasonalSample],
    options: &SeasonalOptions,
) -> Result<SeasonalFit, SeasonalRefusal> {
    use nalgebra::{DMatrix, DVector};
    use std::f64::consts::TAU;

    let pts: Vec<&SeasonalSample> = samples
        .iter()
        .filter(|s| s.t_years.is_finite() && s.value.is_finite())
        .collect();
    let n = pts.len();
    let (t_min, t_max) = pts
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), s| {
            (lo.min(s.t_years), hi.max(s.t_years))
        });
    let span_years = if n >= 2 { t_max - t_min } else { 0.0 };
    if span_years < 1.0 {
        return Err(SeasonalRefusal::SpanUnderOneYear { span_years });
    }

    // Level terms only when every epoch has a finite level and the levels differ.
    let levels: Option<(f64, f64)> = if options.use_level {
        pts.iter()
            .try_fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), s| {
                match s.level_m {
                    Some(h) if h.is_finite() => Some((lo.min(h), hi.max(h))),
                    _ => None,
                }
            })
            .filter(|(lo, hi)| hi > lo)
    } else {
        None
    };
    let n_params =
        4 + if options.semiannual { 2 } else { 0 } + if levels.is_some() { 3 } else { 0 };
    if n <= n_params + 2 {
        return Err(SeasonalRefusal::TooFewSamples { n, n_params });
    }

    // Design matrix. Time centred on its mean (c₀ moved back to t = 0 afterwards) and the
    // angle taken from the fraction of the year (exact) for accuracy at large t.
    let t_mean = pts.iter().map(|s| s.t_years).sum::<f64>() / n as f64;
    let mut x = DMatrix::<f64>::zeros(n, n_params);
    let y = DVector::<f64>::from_iterator(n, pts.iter().map(|s| s.value));
    for (i, s) in pts.iter().enumerate() {
        let t = s.t_years;
        let angle = TAU * (t - t.floor());
        let mut row = vec![1.0, t - t_mean, angle.sin(), angle.cos()];
        if options.semiannual {
            row.push((2.0 * angle).sin());
            row.push((2.0 * angle).cos());
        }
        if let (Some((lo, hi)), Some(h)) = (levels, s.level_m) {
            let z = (h - lo) / (hi - lo);
            row.extend([z, z * z, z * z * z]);
        }
        for (j, v) in row.into_iter().enumerate() {
            x[(i, j)] = v;
        }
    }

    // Scale the columns to unit length so that the condition number measures the separability
    // of the terms, not their units.
    let norms: Vec<f64> = (0..n_params).map(|j| x.column(j).norm()).collect();
    if norms.iter().any(|&c| c <= 0.0 || !c.is_finite()) {
        return Err(SeasonalRefusal::Degenerate {
            condition: f64::INFINITY,
        });
    }
    for (j, &c) in norms.iter().enumerate() {
        x.column_mut(j).scale_mut(1.0 / c);
    }
    let xs = x.clone();
    let svd = nalgebra::linalg::SVD::try_new(x, true, true, f64::EPSILON, 1000).ok_or(
        SeasonalRefusal::Degenerate {
            condition: f64::INFINITY,
        },
    )?;
    let (Some(u), Some(v_t)) = (svd.u.as_ref(), svd.v_t.as_ref()) else {
        return Err(SeasonalRefusal::Degenerate {
            condition: f64::INFINITY,
        });
    };
    let sv = &svd.singular_values;
    let s_max = sv.max();
    let s_min = sv.min();
    let condition = s_max / s_min;
    if condition.is_nan() || condition > MAX_CONDITION {
        return Err(SeasonalRefusal::Degenerate { condition });
    }

    // β = V Σ⁻¹ Uᵀ y (scaled), residuals, and Cov(β) = σ² V Σ⁻² Vᵀ.
    let uty = u.transpose() * &y;
    let w = DVector::from_iterator(n_params, uty.iter().zip(sv.iter()).map(|(a, s)| a / s));
    let v = v_t.transpose();
    let beta_scaled = &v * w;
    let resid = &y - &xs * &beta_scaled;
    let dof = (n - n_params) as f64;
    let sigma2 = resid.norm_squared() / dof;
    let mut v_over_s = v.clone();
    for (k, &s) in sv.iter().enumerate() {
        v_over_s.column_mut(k).scale_mut(1.0 / s);
    }
    let cov_scaled = &v_over_s * v_over_s.transpose();
    let beta: Vec<f64> = (0..n_params).map(|j| beta_scaled[j] / norms[j]).collect();
    let cov = |j: usize, k: usize| sigma2 * cov_scaled[(j, k)] / (norms[j] * norms[k]);
    let se = |j: usize| cov(j, j).max(0.0).sqrt();

    let annual = Harmonic::new(beta[2], beta[3], cov(2, 2), cov(3, 3), cov(2, 3));
    let mut next = 4;
    let semiannual = if options.semiannual {
        next += 2;
        Some(Harmonic::new(
            beta[4],
            beta[5],
            cov(4, 4),
            cov(5, 5),
            cov(4, 5),
        ))
    } else {
        None
    };
    let level = levels.map(|(lo, hi)| LevelTerms {
        h_min_m: lo,
        h_max_m: hi,
        coef: [beta[next], beta[next + 1], beta[next + 2]],
        se: [se(next), se(next + 1), se(next + 2)],
    });

    Ok(SeasonalFit {
        n,
        n_params,
        span_years,
        intercept: beta[0] - beta[1] * t_mean,
        trend_per_year: beta[1],
        trend_se_per_year: se(1),
        annual,
        semiannual,
        level,
        residual_sigma: sigma2.sqrt(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};

    /// Irregular times that are multiples of 1/64: every difference and every slope of a line
    /// with a binary-fraction slope is then exact in f64.
    fn binary_times(n: usize) -> Vec<f64> {
        let mut t = 0.0;
        (0..n)
            .map(|k| {
                t += f64::from(1 + (k as u32 * 7) % 5) / 64.0;
                t
            })
            .collect()
    }

    #[test]
    fn too_few_samples_is_insufficient_not_no_trend() {
        let three = [(0.0, 1.0), (1.0, 2.0), (2.0, 3.0)];
        let r = trend(&three, 0);
        assert_eq!(r.status, TrendStatus::InsufficientData);
        assert_eq!(r.n, 3);
        assert!(r.mk_p.is_nan() && r.sen_slope_per_year.is_nan() && r.ols_se_per_year.is_nan());
        // min_epochs above 4 raises the bar.
        let five: Vec<(f64, f64)> = (0..5).map(|k| (f64::from(k), f64::from(k))).collect();
        assert_eq!(trend(&five, 6).status, TrendStatus::InsufficientData);
        assert_eq!(trend(&five, 5).status, TrendStatus::Ok);
        // Non-finite samples do not count.
        let with_nan = [
            (0.0, 1.0),
            (1.0, f64::NAN),
            (2.0, 3.0),
            (f64::INFINITY, 4.0),
            (3.0, 5.0),
        ];
        let r = trend(&with_nan, 4);
        assert_eq!((r.status, r.n), (TrendStatus::InsufficientData, 3));
        // All at one time: no time axis, no statement.
        let same_time: Vec<(f64, f64)> = (0..6).map(|k| (2.0, f64::from(k))).collect();
        assert_eq!(trend(&same_time, 4).status, TrendStatus::InsufficientData);
        assert_eq!(trend(&[], 4).n, 0);
    }

    #[test]
    fn exact_line_gives_exact_slopes_and_full_concordance() {
        let n = 12usize;
        let t = binary_times(n);
        // Slope and intercept are binary fractions, so y, every Δy and every slope are exact.
        let samples: Vec<(f64, f64)> = t.iter().rev().map(|&t| (t, 1.5 - 0.375 * t)).collect();
        let r = trend(&samples, 4);
        assert_eq!(r.status, TrendStatus::Ok);
        assert_eq!(r.sen_slope_per_year, -0.375);
        assert_eq!(r.sen_ci_per_year, [-0.375, -0.375]);
        assert_eq!(r.sen_intercept, 1.5);
        // OLS on exact data: the slope is within rounding of a few sums of 12 terms
        // (≤ 12·2⁻⁵³ relative each), far below 1e-13; the residuals are rounding noise.
        assert!((r.ols_slope_per_year + 0.375).abs() < 1e-13);
        assert!((r.ols_intercept - 1.5).abs() < 1e-13);
        assert!(r.ols_se_per_year < 1e-14);
        // All pairs discordant: S = −n(n−1)/2, τ = −1, Var(S) = n(n−1)(2n+5)/18 (no ties).
        let pairs = (n * (n - 1) / 2) as f64;
        assert_eq!(r.mk_s, -pairs);
        assert_eq!(r.kendall_tau, -1.0);
        let var = (n * (n - 1) * (2 * n + 5)) as f64 / 18.0;
        assert_eq!(r.mk_var_s, var);
        assert_eq!(r.mk_z, (-pairs + 1.0) / var.sqrt());
        // p = 2(1 − Φ(|Z|)) = erfc(|Z|/√2); the two ways of scaling by √2 differ by an ulp of
        // the argument, i.e. a relative 2·x²·2⁻⁵³ ≈ 4e-15 of p at x = |Z|/√2 ≈ 3.2.
        let want = erfc(r.mk_z.abs() / std::f64::consts::SQRT_2);
        assert!((r.mk_p / want - 1.0).abs() < 1e-14);
        assert!(r.mk_p < 1e-4);
    }

    #[test]
    fn constant_series_has_defined_zero_statistics() {
        let samples: Vec<(f64, f64)> = binary_times(9).into_iter().map(|t| (t, 0.1)).collect();
        let r = trend(&samples, 4);
        assert_eq!(r.status, TrendStatus::Ok);
        assert_eq!(
            (r.mk_s, r.mk_var_s, r.mk_z, r.mk_p, r.kendall_tau),
            (0.0, 0.0, 0.0, 1.0, 0.0)
        );
        assert_eq!(r.sen_slope_per_year, 0.0);
        assert_eq!(r.sen_ci_per_year, [0.0, 0.0]);
        assert_eq!(r.sen_intercept, 0.1);
        assert_eq!(
            (r.ols_slope_per_year, r.ols_intercept, r.ols_se_per_year),
            (0.0, 0.1, 0.0)
        );
    }

    #[test]
    fn tied_times_count_zero_and_order_does_not_matter() {
        // Two epochs at t = 1 with values 1.0 and 0.8: pymannkendall would score that pair by
        // its position in the list; here it counts 0 in either order.
        let a = [(0.0, 0.0), (1.0, 1.0), (1.0, 0.8), (2.0, 2.0), (3.0, 3.0)];
        let b = [(3.0, 3.0), (1.0, 0.8), (0.0, 0.0), (2.0, 2.0), (1.0, 1.0)];
        let (ra, rb) = (trend(&a, 4), trend(&b, 4));
        assert_eq!(ra, rb);
        // 10 pairs, 1 at equal times, the other 9 concordant.
        assert_eq!(ra.mk_s, 9.0);
        // Kendall's variance with u = {2} in time, no value ties: (5·4·15 − 2·1·9)/18.
        assert_eq!(ra.mk_var_s, (300.0 - 18.0) / 18.0);
        // Reusing a workspace gives the same result as a fresh one.
        let mut ws = TrendWorkspace::new();
        let _ = ws.trend(
            &[(0.0, 5.0), (0.5, 1.0), (0.7, 9.0), (1.0, 2.0), (4.0, 0.0)],
            4,
        );
        assert_eq!(ws.trend(&b, 4), ra);
    }

    /// The statistics with the direct pair loop for every length, or with the `O(n log n)`
    /// path from length 5 on.
    fn both_paths(samples: &[(f64, f64)]) -> (TrendStats, TrendStats) {
        let mut direct =
            TrendWorkspace::with_direct_pairs_max(usize::MAX).with_pair_loop_max(u64::MAX);
        let mut fast = TrendWorkspace::with_direct_pairs_max(4);
        (direct.trend(samples, 4), fast.trend(samples, 4))
    }

    /// Every statistic equal to the bit (NaN equal to NaN).
    fn assert_same(what: &str, a: &TrendStats, b: &TrendStats) {
        let bits = |t: &TrendStats| {
            [
                t.sen_slope_per_year,
                t.sen_intercept,
                t.sen_ci_per_year[0],
                t.sen_ci_per_year[1],
                t.mk_s,
                t.mk_var_s,
                t.mk_z,
                t.mk_p,
                t.kendall_tau,
                t.ols_slope_per_year,
                t.ols_intercept,
                t.ols_se_per_year,
            ]
            .map(f64::to_bits)
        };
        assert_eq!((a.status, a.n), (b.status, b.n), "{what}");
        assert_eq!(bits(a), bits(b), "{what}:\n direct {a:?}\n   fast {b:?}");
    }

    /// Whether the `O(n log n)` path vouches for the Sen slope and interval of `samples` itself
    /// (without falling back to the pair loop).
    fn fast_path_vouches(samples: &[(f64, f64)]) -> bool {
        let mut ws = TrendWorkspace::new();
        let Some(p) = ws.prepare(samples, 4) else {
            return false;
        };
        pair_statistics(
            &ws.samples,
            &p.time_ties,
            &p.value_ties,
            p.median_ranks,
            p.ci_ranks,
            &mut ws.pair_scratch,
        )
        .is_some()
    }

    /// The cases of the bit-for-bit comparisons: lengths 5…1500 of noisy trends on irregular
    /// times, values on a 0.1 mm grid and times on a daily grid with two scans a day (many
    /// equal slopes, tied times), few distinct times and values (heavy ties in both), an exact
    /// line, a constant series, all zeros, a step, the irregular series far from the origin.
    fn long_series_cases() -> Vec<(String, Vec<(f64, f64)>)> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let noise = Normal::new(0.0, 1.0).unwrap();
        let mut cases: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
        for &n in &[5usize, 6, 7, 12, 33, 64, 101, 250, 400, 1000, 1500] {
            let irregular: Vec<(f64, f64)> = (0..n)
                .map(|_| {
                    let t = rng.random_range(0.0..8.0);
                    (t, 0.003 * t + 0.002 * noise.sample(&mut rng))
                })
                .collect();
            let grid: Vec<(f64, f64)> = (0..n)
                .map(|k| {
                    let t = (k / 2) as f64 / 365.25;
                    let y = 0.0004 * t + 0.0003 * noise.sample(&mut rng);
                    (t, (y * 1e4).round() / 1e4)
                })
                .collect();
            let few = (n as u32 / 3).max(2);
            let repeated: Vec<(f64, f64)> = (0..n)
                .map(|_| {
                    let t = f64::from(rng.random_range(0..few)) * 0.1;
                    (t, f64::from(rng.random_range(-3..4)) * 0.001)
                })
                .collect();
            let times = binary_times(n);
            let line = times.iter().map(|&t| (t, 0.25 * t - 1.0)).collect();
            let constant = times.iter().map(|&t| (t, 0.004)).collect();
            let zeros = times.iter().map(|&t| (t, 0.0)).collect();
            let step = times
                .iter()
                .enumerate()
                .map(|(k, &t)| (t, if k < n / 2 { 0.0 } else { 0.01 }))
                .collect();
            let offset = irregular
                .iter()
                .map(|&(t, y)| (t + 2026.0, y + 5.0))
                .collect();
            for (name, c) in [
                ("irregular", irregular),
                ("grid", grid),
                ("repeated", repeated),
                ("line", line),
                ("constant", constant),
                ("zeros", zeros),
                ("step", step),
                ("offset", offset),
            ] {
                cases.push((format!("{name}, n = {n}"), c));
            }
        }
        cases
    }

    #[test]
    fn long_series_path_equals_the_pair_loop_to_the_bit() {
        // The O(n log n) path must give exactly the direct loop's numbers (it selects the same
        // computed slopes, and S is an integer), so the comparison is bit for bit, no
        // tolerance.
        let cases = long_series_cases();
        let mut vouched = 0;
        for (what, c) in &cases {
            let (d, f) = both_paths(c);
            assert_same(what, &d, &f);
            vouched += usize::from(fast_path_vouches(c));
        }
        // The comparison above proves nothing if the fast path fell back to the loop: falling
        // back is meant for inputs it cannot vouch for (absurd magnitudes), and every case here
        // (ties and runs of equal slopes included) must be handled by the fast path itself.
        assert!(
            vouched == cases.len(),
            "the O(n log n) path vouched for only {vouched} of {} cases",
            cases.len()
        );
    }

    #[test]
    fn counting_fallback_equals_the_pair_loop_to_the_bit() {
        // The fallback of long series computes the same slopes as the loop and selects the same
        // ranks in the same total order, so again bit for bit. Run once with the real listing
        // size (one or two passes at these lengths) and once listing at most 16 slopes per
        // rank, which makes every case go through the narrowing passes down to brackets of a
        // few keys or a single key (the runs of equal slopes).
        let mut direct =
            TrendWorkspace::with_direct_pairs_max(usize::MAX).with_pair_loop_max(u64::MAX);
        let mut counted = TrendWorkspace::with_direct_pairs_max(usize::MAX).with_pair_loop_max(0);
        let mut narrow = TrendWorkspace::with_direct_pairs_max(usize::MAX).with_pair_loop_max(0);
        narrow.count_collect_max = Some(16);
        // And slopes over 300 orders of magnitude, where splitting by value alone would shrink
        // the brackets slowly and the key splits take over.
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let spread: Vec<(f64, f64)> = (0..400)
            .map(|_| {
                let y = 10f64.powf(rng.random_range(-150.0..150.0));
                (
                    rng.random_range(0.0..3.0),
                    if rng.random() { y } else { -y },
                )
            })
            .collect();
        let mut cases = long_series_cases();
        cases.push(("values of 1e-150 to 1e150".to_string(), spread));
        for (what, c) in &cases {
            let d = direct.trend(c, 4);
            assert_same(what, &d, &counted.trend(c, 4));
            assert_same(&format!("{what}, narrowed"), &d, &narrow.trend(c, 4));
        }
    }

    #[test]
    fn a_series_the_fast_path_cannot_vouch_for_is_counted_not_listed() {
        // Two scans 1e-12 years (30 µs) apart make the smallest time gap, and with it the
        // rounding bound of the fast path's keys (w = y − s·t, an error of a few ulp of y over
        // that gap), larger than the slopes themselves: it cannot vouch for a selection. Such a
        // series falls back; with more pairs than the loop may list (set to 1 000 here, to keep
        // the test small) it is counted, and the result is still the loop's to the bit.
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let noise = Normal::new(0.0, 1.0).unwrap();
        let mut samples: Vec<(f64, f64)> = (0..300)
            .map(|_| {
                let t = rng.random_range(0.0..5.0);
                (t, 0.003 * t + 0.002 * noise.sample(&mut rng))
            })
            .collect();
        let (t, y) = samples[0];
        samples.push((t + 1e-12, y + 0.001));
        assert!(
            !fast_path_vouches(&samples),
            "the case must reach the fallback"
        );
        let d = TrendWorkspace::with_direct_pairs_max(usize::MAX)
            .with_pair_loop_max(u64::MAX)
            .trend(&samples, 4);
        let mut ws = TrendWorkspace::with_direct_pairs_max(4).with_pair_loop_max(1000);
        ws.count_collect_max = Some(64);
        assert_same("a 1e-12 year gap", &d, &ws.trend(&samples, 4));
    }

    #[test]
    #[allow(clippy::excessive_precision)] // the reference values as evaluated, 17 digits
    fn erfc_matches_tabulated_values() {
        // erfc to 17 digits (evaluated in 50-digit arithmetic; they agree with Abramowitz &
        // Stegun table 7.1 to its 15 digits). Relative tolerance 1e-15: Cody's approximations
        // are good to a few 1e-16 (the fixture test checks 181 points against 50-digit values).
        for (x, want) in [
            (0.0, 1.0),
            (0.5, 0.479_500_122_186_953_46),
            (1.0, 0.157_299_207_050_285_13),
            (2.0, 0.004_677_734_981_047_265_8),
            (3.0, 2.209_049_699_858_544_1e-5),
            (5.0, 1.537_459_794_428_034_9e-12),
            (-1.0, 1.842_700_792_949_714_9),
        ] {
            let got = erfc(x);
            assert!(
                ((got - want) / want).abs() < 1e-15,
                "erfc({x}) = {got}, want {want}"
            );
        }
        assert_eq!(erfc(30.0), 0.0);
        assert_eq!(erfc(-30.0), 2.0);
        assert!(erfc(f64::NAN).is_nan());
        assert!((normal_cdf(0.0) - 0.5).abs() < 1e-16);
        assert!((normal_cdf(Z_975) - 0.975).abs() < 1e-15);
        assert!((normal_sf(Z_975) - 0.025).abs() < 1e-16);
    }

    #[test]
    fn years_between_uses_julian_years() {
        let t0 = DateTime::parse_from_rfc3339("2020-01-01T00:00:00Z")
            .unwrap()
            .to_utc();
        // 365.25 days later is exactly one year, whatever the calendar says.
        let t1 = t0 + chrono::TimeDelta::seconds(31_557_600);
        assert_eq!(years_between(t0, t1), 1.0);
        assert_eq!(years_between(t1, t0), -1.0);
        // Half a second: sub-second parts count.
        let t2 = t0 + chrono::TimeDelta::milliseconds(500);
        assert!((years_between(t0, t2) - 0.5 / 31_557_600.0).abs() < 1e-22);
        assert!((years_between(t2, t0) + 0.5 / 31_557_600.0).abs() < 1e-22);
        // 2020 is a leap year: 366 days is a bit more than one Julian year.
        let t3 = DateTime::parse_from_rfc3339("2021-01-01T00:00:00Z")
            .unwrap()
            .to_utc();
        assert_eq!(years_between(t0, t3), 366.0 / 365.25);
    }

    /// Synthetic epochs: about monthly over `years`, jittered by ± 10 days, with a seasonal
    /// level (the reservoir is drawn down in summer) plus an independent part.
    fn synthetic_epochs(rng: &mut rand::rngs::StdRng, years: f64) -> Vec<(f64, f64)> {
        let months = (years * 12.0) as usize;
        (0..months)
            .map(|k| {
                let t = (k as f64 + 0.5) / 12.0 + rng.random_range(-10.0..10.0) / DAYS_PER_YEAR;
                let h = 240.0
                    + 6.0 * (std::f64::consts::TAU * t + 1.2).sin()
                    + rng.random_range(-4.0..4.0);
                (t, h)
            })
            .collect()
    }

    /// `|est − truth| ≤ 4·se`. With a correct model and Gaussian noise each check fails with
    /// probability 6e-5 (a little more for the t distribution of 60-odd degrees of freedom);
    /// the seed is fixed, so the outcome is deterministic, and a wrong estimator or a standard
    /// error too small by a factor of a few fails it. (Over 400 seeds the errors divided by
    /// their standard errors had standard deviations of 0.95–0.99 for every checked term.)
    fn within_4_se(name: &str, est: f64, se: f64, truth: f64) {
        assert!(se.is_finite() && se > 0.0, "{name}: se {se}");
        assert!(
            (est - truth).abs() <= 4.0 * se,
            "{name}: {est} vs {truth}, se {se}"
        );
    }

    #[test]
    fn seasonal_model_recovers_trend_annual_cycle_and_level_terms() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(0x5eed_7e2d);
        let sigma = 0.0004; // metres of noise
        let noise = Normal::new(0.0, sigma).unwrap();
        let epochs = synthetic_epochs(&mut rng, 6.0);
        let (h_lo, h_hi) = epochs
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, u), e| {
                (l.min(e.1), u.max(e.1))
            });
        let (c0, c1, amp, phase) = (0.012, 0.0015, 0.003, 0.7);
        let d = [0.004, -0.002, 0.0015];
        let samples: Vec<SeasonalSample> = epochs
            .iter()
            .map(|&(t, h)| {
                let z = (h - h_lo) / (h_hi - h_lo);
                let value = c0
                    + c1 * t
                    + amp * (std::f64::consts::TAU * t + phase).sin()
                    + d[0] * z
                    + d[1] * z * z
                    + d[2] * z * z * z
                    + noise.sample(&mut rng);
                SeasonalSample {
                    t_years: t,
                    value,
                    level_m: Some(h),
                }
            })
            .collect();
        let fit = seasonal_trend(&samples, &SeasonalOptions::default()).unwrap();
        assert_eq!((fit.n, fit.n_params), (72, 7));
        within_4_se("trend", fit.trend_per_year, fit.trend_se_per_year, c1);
        within_4_se(
            "amplitude",
            fit.annual.amplitude,
            fit.annual.amplitude_se,
            amp,
        );
        within_4_se(
            "phase",
            fit.annual.phase_rad,
            fit.annual.phase_se_rad,
            phase,
        );
        let level = fit.level.unwrap();
        assert_eq!((level.h_min_m, level.h_max_m), (h_lo, h_hi));
        for k in 0..3 {
            within_4_se("level", level.coef[k], level.se[k], d[k]);
        }
        // σ̂²·dof/σ² is χ² with dof = 65 degrees of freedom: σ̂/σ has a standard deviation of
        // about 1/√(2·dof) = 0.088; allow 4 of them.
        let rel = 4.0 / (2.0 * 65.0_f64).sqrt();
        assert!(
            (fit.residual_sigma / sigma - 1.0).abs() < rel,
            "{}",
            fit.residual_sigma
        );
        // The intercept is the model at t = 0, z = 0 without the season; its error is of the
        // order of se(trend)·mean(t) plus se(d₁); 4σ with σ ≈ sigma is generous but still far
        // below the size of every term (≥ 1.5 mm).
        assert!(
            (fit.intercept - c0).abs() < 4.0 * 2.0 * sigma,
            "{}",
            fit.intercept
        );
    }

    #[test]
    fn seasonal_model_without_level_with_semiannual_term() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(42);
        let sigma = 0.5;
        let noise = Normal::new(0.0, sigma).unwrap();
        let epochs = synthetic_epochs(&mut rng, 4.0);
        let (c1, a1, b1, a2, b2) = (-0.8, 2.0, -1.0, 0.0, 0.7);
        let samples: Vec<SeasonalSample> = epochs
            .iter()
            .enumerate()
            .map(|(k, &(t, h))| {
                let w = std::f64::consts::TAU * t;
                let value = 10.0
                    + c1 * t
                    + a1 * w.sin()
                    + b1 * w.cos()
                    + a2 * (2.0 * w).sin()
                    + b2 * (2.0 * w).cos()
                    + noise.sample(&mut rng);
                // One epoch without a level: the level terms are not fitted.
                let level_m = (k != 3).then_some(h);
                SeasonalSample {
                    t_years: t,
                    value,
                    level_m,
                }
            })
            .collect();
        let opts = SeasonalOptions {
            semiannual: true,
            use_level: true,
        };
        let fit = seasonal_trend(&samples, &opts).unwrap();
        assert!(fit.level.is_none());
        assert_eq!(fit.n_params, 6);
        within_4_se("trend", fit.trend_per_year, fit.trend_se_per_year, c1);
        let semi = fit.semiannual.unwrap();
        within_4_se("a2", semi.sin_coef, semi.sin_se, a2);
        within_4_se("b2", semi.cos_coef, semi.cos_se, b2);
        within_4_se("a1", fit.annual.sin_coef, fit.annual.sin_se, a1);
        within_4_se("b1", fit.annual.cos_coef, fit.annual.cos_se, b1);
        within_4_se(
            "amplitude",
            fit.annual.amplitude,
            fit.annual.amplitude_se,
            a1.hypot(b1),
        );
        // Peak of 2 sin w − cos w = √5 sin(w + φ), φ = atan2(−1, 2): at (π/2 − φ)/2π.
        let peak = (std::f64::consts::FRAC_PI_2 - (-1.0f64).atan2(2.0)) / std::f64::consts::TAU;
        let peak_se = fit.annual.phase_se_rad / std::f64::consts::TAU;
        within_4_se("peak", fit.annual.peak_fraction, peak_se, peak);
    }

    #[test]
    fn seasonal_model_refuses_short_spans_small_samples_and_aliased_designs() {
        let s = |t: f64, v: f64| SeasonalSample {
            t_years: t,
            value: v,
            level_m: None,
        };
        let opts = SeasonalOptions::default();
        // Eleven months of monthly epochs: under one year.
        let short: Vec<_> = (0..12).map(|k| s(f64::from(k) / 12.0, 1.0)).collect();
        assert!(matches!(
            seasonal_trend(&short, &opts),
            Err(SeasonalRefusal::SpanUnderOneYear { span_years }) if (span_years - 11.0 / 12.0).abs() < 1e-12
        ));
        assert!(matches!(
            seasonal_trend(&[], &opts),
            Err(SeasonalRefusal::SpanUnderOneYear { .. })
        ));
        // Four parameters need at least 7 samples: 6 spanning two years are refused.
        let six: Vec<_> = (0..6).map(|k| s(f64::from(k) * 0.4 + 0.1, 1.0)).collect();
        assert_eq!(
            seasonal_trend(&six, &opts),
            Err(SeasonalRefusal::TooFewSamples { n: 6, n_params: 4 })
        );
        let seven: Vec<_> = (0..7).map(|k| s(f64::from(k) * 0.4 + 0.1, 1.0)).collect();
        assert!(seasonal_trend(&seven, &opts).is_ok());
        // Every epoch on 1 January: the sine column is zero, the season is not observable.
        let yearly: Vec<_> = (0..10).map(|k| s(f64::from(k), f64::from(k))).collect();
        assert!(matches!(
            seasonal_trend(&yearly, &opts),
            Err(SeasonalRefusal::Degenerate { .. })
        ));
        // Every epoch at the same two times of year: sin and cos are collinear with the constant.
        let two: Vec<_> = (0..10)
            .map(|k| s(f64::from(k / 2) + 0.25 * f64::from(k % 2) + 0.1, 0.0))
            .collect();
        assert!(matches!(
            seasonal_trend(&two, &opts),
            Err(SeasonalRefusal::Degenerate { .. })
        ));
    }
}
