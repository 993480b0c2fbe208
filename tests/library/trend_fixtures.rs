#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `damwatch::trend` against independent implementations: the fixtures in
//! `tests/data/trend/fixtures.json`, written by `tests/data/trend/make_fixtures.py` with
//! pymannkendall (`original_test`), scipy (`theilslopes`, `linregress`, `kendalltau`), exact
//! rational arithmetic (OLS) and mpmath (erfc at 50 digits).
//!
//! Tolerances, and why:
//! - S: exact. It is an integer counted exactly on both sides; any difference is a wrong pair.
//! - Var(S): relative 1e-9. It grows as n³/9 (to 7 400 for n = 40), so relative is the
//!   meaningful scale; both sides form an integer divided by 18 (plus, with tied times, two
//!   products of integers divided by integers), so they agree to a few ulp.
//! - Z: absolute 1e-9 (|Z| < 10 here, so absolute ≈ relative); both compute (S ∓ 1)/√Var(S).
//! - p: absolute 1e-9 against pymannkendall, whose 2·(1 − Φ(|Z|)) is accurate to about 1e-16
//!   absolutely but not relatively (it is exactly 0 beyond |Z| ≈ 8.3, where our erfc is not);
//!   relative 1e-12 against `2·norm.sf(|Z|)`, which keeps its relative accuracy in the tail:
//!   scaling Z by 1/√2 perturbs the argument of erfc(x) by an ulp, i.e. p by a relative
//!   2·x²·2⁻⁵³ ≤ 1e-14 for x ≤ 7, and the two erfc implementations add a few 1e-16 each.
//! - τ: absolute 1e-12 (|τ| ≤ 1, one division on each side).
//! - Slopes (Sen slope and interval, OLS slope and its standard error): absolute
//!   1e-12 · scale with scale = max(√(Syy/Sxx), |Sen slope|, |interval ends|). √(Syy/Sxx) is the
//!   slope that would explain all of y's spread by t (|OLS slope| = |r|·√(Syy/Sxx)); rounding
//!   errors of sums over the samples are a few n·2⁻⁵³ of it (< 1e-14 for n ≤ 40). The Sen values
//!   are single pairwise slopes or means of two, computed with the same IEEE operations on both
//!   sides, so they agree to an ulp of the largest slope involved; a wrong order statistic
//!   (index off by one) differs by a gap between distinct pairwise slopes, which is orders of
//!   magnitude above 1e-12 · scale.
//! - Intercepts: absolute 1e-12 · (max|y| + scale · max|t|), the size of the terms whose
//!   difference they are.
//! - OLS standard error against scipy: scipy forms it as √((1 − r²)·Syy/Sxx/df), whose 1 − r²
//!   carries an absolute error of a few 2⁻⁵³; near r² = 1 (the exact lines) that is a relative
//!   error of ~1e-8 in the standard error. So the squares are compared, to 1e-12 · scale², which
//!   bounds scipy's error (≤ 1e-15 · scale²); the standard error itself is compared to the
//!   exact rational value at 1e-12 · scale.

use damwatch::trend::{self, TrendStatus, TrendWorkspace};
use serde::Deserialize;

/// A float stored as its shortest round-trip decimal string and parsed with the correctly
/// rounded `str::parse` (a JSON parser's float conversion need not be exact to the last bit:
/// serde_json's default is not, and an ulp in an input shows at these tolerances).
#[derive(Deserialize, Clone, Copy)]
#[serde(try_from = "String")]
struct F(f64);

impl TryFrom<String> for F {
    type Error = std::num::ParseFloatError;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse().map(F)
    }
}

#[derive(Deserialize)]
struct Doc {
    z975: F,
    fixtures: Vec<Fixture>,
    erfc: Vec<[F; 2]>,
}

#[derive(Deserialize)]
struct Fixture {
    name: String,
    n: usize,
    t: Vec<F>,
    y: Vec<F>,
    mk: Mk,
    sen: Sen,
    ols: Ols,
}

#[derive(Deserialize)]
struct Mk {
    source: String,
    s: i64,
    var_s: F,
    z: F,
    p: F,
    p_accurate: F,
    tau: F,
}

#[derive(Deserialize)]
struct Sen {
    slope: Option<F>,
    intercept: Option<F>,
    low_slope: Option<F>,
    high_slope: Option<F>,
}

#[derive(Deserialize)]
struct Ols {
    slope: Option<F>,
    intercept: Option<F>,
    stderr: Option<F>,
    slope_exact: Option<F>,
    intercept_exact: Option<F>,
    stderr_exact: Option<F>,
}

fn doc() -> Doc {
    serde_json::from_str(include_str!("../data/trend/fixtures.json")).unwrap()
}

/// `got` within `tol` of `want`; a `None` (NaN in the reference) must be NaN here.
fn close(name: &str, what: &str, got: f64, want: Option<f64>, tol: f64) {
    match want {
        None => assert!(
            got.is_nan(),
            "{name}: {what} = {got}, reference has none (NaN)"
        ),
        Some(w) => assert!(
            (got - w).abs() <= tol,
            "{name}: {what} = {got:e}, reference {w:e}, difference {:e} > {tol:e}",
            (got - w).abs()
        ),
    }
}

fn samples(f: &Fixture) -> Vec<(f64, f64)> {
    f.t.iter().zip(&f.y).map(|(t, y)| (t.0, y.0)).collect()
}

/// A reference value; `None` stands for NaN.
fn o(v: Option<F>) -> Option<f64> {
    v.map(|F(v)| v)
}

/// √(Syy/Sxx), from two-pass centred sums.
fn spread_slope(f: &Fixture) -> f64 {
    let (t, y): (Vec<f64>, Vec<f64>) = samples(f).into_iter().unzip();
    let n = t.len() as f64;
    let tm = t.iter().sum::<f64>() / n;
    let ym = y.iter().sum::<f64>() / n;
    let sxx: f64 = t.iter().map(|t| (t - tm) * (t - tm)).sum();
    let syy: f64 = y.iter().map(|y| (y - ym) * (y - ym)).sum();
    (syy / sxx).sqrt()
}

#[test]
fn fixtures_cover_what_they_claim() {
    let d = doc();
    assert_eq!(
        d.z975.0,
        trend::Z_975,
        "the fixture's 0.975 quantile is scipy's"
    );
    let names: Vec<&str> = d.fixtures.iter().map(|f| f.name.as_str()).collect();
    for kind in [
        "noisy",
        "mm_negative",
        "value_ties",
        "time_ties",
        "both_ties",
        "monotone_inc",
        "monotone_dec",
        "constant",
        "monthly_seasonal",
        "line",
        "negative_sen_variance",
    ] {
        assert!(
            names.iter().any(|n| n.starts_with(kind)),
            "no {kind} series"
        );
    }
    let ns: Vec<usize> = d.fixtures.iter().map(|f| f.n).collect();
    assert_eq!((ns.iter().min(), ns.iter().max()), (Some(&4), Some(&40)));
    let tied = d
        .fixtures
        .iter()
        .filter(|f| f.mk.source == "kendall_both_ties");
    assert!(tied.count() >= 10, "too few series with tied times");
    assert!(
        d.fixtures.iter().any(|f| f.mk.p_accurate.0 < 1e-10),
        "no far-tail p"
    );
    assert!(
        d.fixtures.iter().any(|f| f.sen.low_slope.is_none()),
        "no series without interval"
    );
}

#[test]
fn mann_kendall_matches_reference() {
    for f in &doc().fixtures {
        let r = trend::trend(&samples(f), 4);
        let (name, mk) = (&f.name, &f.mk);
        assert_eq!(r.status, TrendStatus::Ok, "{name}");
        assert_eq!(r.n, f.n, "{name}");
        assert_eq!(r.mk_s, mk.s as f64, "{name}: S ({})", mk.source);
        let var_tol = 1e-9 * mk.var_s.0.max(1.0);
        close(name, "Var(S)", r.mk_var_s, Some(mk.var_s.0), var_tol);
        close(name, "Z", r.mk_z, Some(mk.z.0), 1e-9);
        close(name, "p", r.mk_p, Some(mk.p.0), 1e-9);
        let p_tail = mk.p_accurate.0;
        close(name, "p (tail)", r.mk_p, Some(p_tail), 1e-12 * p_tail);
        close(name, "tau", r.kendall_tau, Some(mk.tau.0), 1e-12);
    }
}

#[test]
fn sen_and_ols_match_scipy_and_exact_values() {
    for f in &doc().fixtures {
        let r = trend::trend(&samples(f), 4);
        let (sen, ols, name) = (&f.sen, &f.ols, &f.name);
        let scale = [sen.slope, sen.low_slope, sen.high_slope]
            .into_iter()
            .flatten()
            .fold(spread_slope(f), |m, v| m.max(v.0.abs()));
        let tol = 1e-12 * scale;
        let y_max = f.y.iter().fold(0.0f64, |m, v| m.max(v.0.abs()));
        let t_max = f.t.iter().fold(0.0f64, |m, v| m.max(v.0.abs()));
        let tol_int = 1e-12 * (y_max + scale * t_max);

        close(name, "Sen slope", r.sen_slope_per_year, o(sen.slope), tol);
        close(
            name,
            "Sen intercept",
            r.sen_intercept,
            o(sen.intercept),
            tol_int,
        );
        close(name, "Sen low", r.sen_ci_per_year[0], o(sen.low_slope), tol);
        close(
            name,
            "Sen high",
            r.sen_ci_per_year[1],
            o(sen.high_slope),
            tol,
        );

        close(name, "OLS slope", r.ols_slope_per_year, o(ols.slope), tol);
        close(
            name,
            "OLS slope (exact)",
            r.ols_slope_per_year,
            o(ols.slope_exact),
            tol,
        );
        close(
            name,
            "OLS intercept",
            r.ols_intercept,
            o(ols.intercept),
            tol_int,
        );
        let exact_int = o(ols.intercept_exact);
        close(
            name,
            "OLS intercept (exact)",
            r.ols_intercept,
            exact_int,
            tol_int,
        );
        close(
            name,
            "OLS se (exact)",
            r.ols_se_per_year,
            o(ols.stderr_exact),
            tol,
        );
        let se2 = r.ols_se_per_year * r.ols_se_per_year;
        match o(ols.stderr) {
            Some(scipy) => close(
                name,
                "OLS se² (scipy)",
                se2,
                Some(scipy * scipy),
                tol * scale,
            ),
            // scipy 1.17 gives a constant y no r and so no stderr; the residuals are all 0, the
            // standard error is 0, and the exact value above already said so.
            None => assert_eq!(
                o(ols.stderr_exact),
                Some(0.0),
                "{name}: scipy has no stderr"
            ),
        }
    }
}

/// Debug text compares NaN equal to NaN, which `PartialEq` does not.
fn same(a: &trend::TrendStats, b: &trend::TrendStats) -> bool {
    format!("{a:?}") == format!("{b:?}")
}

#[test]
fn order_non_finite_samples_workspace_reuse_and_the_long_series_path_do_not_change_results() {
    let mut ws = TrendWorkspace::new();
    for f in &doc().fixtures {
        let s = samples(f);
        let r = trend::trend(&s, 4);
        let mut reversed = s.clone();
        reversed.reverse();
        assert!(
            same(&trend::trend(&reversed, 4), &r),
            "{}: reversed",
            f.name
        );
        let mut dirty = s.clone();
        dirty.insert(s.len() / 2, (f64::NAN, 1.0));
        dirty.push((1.0, f64::INFINITY));
        dirty.insert(0, (f64::NEG_INFINITY, f64::NAN));
        assert!(
            same(&trend::trend(&dirty, 4), &r),
            "{}: with non-finite samples",
            f.name
        );
        assert!(same(&ws.trend(&s, 4), &r), "{}: reused workspace", f.name);
        // The O(n log n) path for long series, forced on these short ones: the same numbers
        // to the bit, so it matches the references exactly as the pair loop does.
        let mut long_path = TrendWorkspace::with_direct_pairs_max(4);
        assert!(
            same(&long_path.trend(&s, 4), &r),
            "{}: O(n log n) path",
            f.name
        );
    }
}

#[test]
fn erfc_matches_50_digit_values() {
    // Cody's approximations are good to about 1e-16 relative and the evaluation adds a few
    // roundings; 1e-15 relative is the accuracy the p-values need and claim.
    let mut worst = 0.0f64;
    for &[F(x), F(want)] in &doc().erfc {
        let got = trend::erfc(x);
        let rel = ((got - want) / want).abs();
        worst = worst.max(rel);
        assert!(
            rel <= 1e-15,
            "erfc({x}) = {got:e}, want {want:e}, relative error {rel:e}"
        );
    }
    println!("worst relative error of erfc over the table: {worst:.2e}");
}
