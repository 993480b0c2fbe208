#!/usr/bin/env python3
"""Reference values for the trend statistics in src/trend.rs.

Run from anywhere: `python3 tests/data/trend/make_fixtures.py`. The script creates its own venv
beside itself (`.venv`, gitignored), installs numpy, scipy, pymannkendall and mpmath into it by
package name, re-runs itself there and writes `fixtures.json` beside itself.

Every series is stored with its samples in a shuffled order (the Rust code must sort by time
itself). For each series:

- `mk`: Mann-Kendall S, Var(S), Z (continuity-corrected), two-sided p and Kendall's tau
  = S / (n(n-1)/2).
  * Series without tied times: pymannkendall's `original_test` on the values in time order
    (`mk.source = "pymannkendall"`). With distinct times the time order is unambiguous, so this is
    exactly the test the Rust code claims to reproduce.
  * Series with tied times (`mk.source = "kendall_both_ties"`): pymannkendall only sees a list of
    values and would count a pair at the same time by its position in the list, so its answer
    depends on an arbitrary order. There the reference is S = sum over pairs of
    sign(dt)*sign(dy) (a pair at the same time counts 0) and Kendall's variance with ties in
    both variables, written out below and cross-checked against scipy.stats.kendalltau
    (asymptotic method), whose statistic and p-value are computed independently from the same
    definitions.
  `mk.p_accurate` is 2*norm.sf(|Z|), which keeps its relative accuracy in the far tail where
  pymannkendall's 2*(1 - norm.cdf(|Z|)) rounds to 0.
- `sen`: scipy.stats.theilslopes(y, t) (alpha = 0.95, method 'separate'): slope, intercept,
  low_slope, high_slope. NaN is written as null.
- `ols`: scipy.stats.linregress(t, y): slope, intercept, stderr; plus `slope_exact`,
  `intercept_exact` and `stderr_exact` computed in exact rational arithmetic on the binary values
  (rounded once at the end), because linregress forms stderr as sqrt((1 - r^2) * ssy / ssx / df),
  which loses about half the digits when r^2 is close to 1.

`erfc`: pairs (x, erfc(x)) evaluated with mpmath at 50 significant digits at the exact binary
value of x, for checking the Rust erfc.

Every float is written as a string holding Python's shortest round-trip decimal (`repr`), and NaN
as null: the Rust test parses them with the correctly rounded `str::parse::<f64>`, because a
JSON parser's float conversion need not be exact to the last bit (serde_json's default is not),
and one ulp in x moves erfc(x) by a relative 2x^2 ulp.
"""

import json
import os
import subprocess
import sys
import venv
import warnings
from fractions import Fraction
from pathlib import Path

HERE = Path(__file__).resolve().parent
VENV = HERE / ".venv"
PACKAGES = ["numpy", "scipy", "pymannkendall", "mpmath"]


def ensure_venv():
    """Re-execute this script inside its own venv, creating it on first use."""
    py = VENV / "bin" / "python"
    if Path(sys.prefix).resolve() == VENV.resolve():
        return
    if not py.exists():
        venv.EnvBuilder(with_pip=True).create(VENV)
        subprocess.check_call([str(py), "-m", "pip", "install", "--quiet", *PACKAGES])
    os.execv(str(py), [str(py), str(Path(__file__).resolve()), *sys.argv[1:]])


ensure_venv()

import mpmath  # noqa: E402
import numpy as np  # noqa: E402
import pymannkendall as pmk  # noqa: E402
import scipy  # noqa: E402
from scipy import stats  # noqa: E402

mpmath.mp.dps = 50

# The 0.975 normal quantile that src/trend.rs hard-codes: scipy's theilslopes uses
# norm.ppf(0.025) for alpha = 0.95; its negation is exact.
Z975 = 1.9599639845400545
assert -stats.norm.ppf(0.025) == Z975, stats.norm.ppf(0.025)


def num(v):
    """A float as its exact shortest decimal string; None (null) for NaN or None."""
    if v is None:
        return None
    v = float(v)
    return None if not np.isfinite(v) else repr(v)


def tie_sums(a):
    """Sums over groups of equal values (group size k): k(k-1), k(k-1)(k-2), k(k-1)(2k+5)."""
    _, counts = np.unique(np.asarray(a, dtype=float), return_counts=True)
    k = [int(c) for c in counts]
    return (
        sum(c * (c - 1) for c in k),
        sum(c * (c - 1) * (c - 2) for c in k),
        sum(c * (c - 1) * (2 * c + 5) for c in k),
    )


def mk_both_ties(t, y):
    """Mann-Kendall with ties in time and value (Kendall's variance with ties in both)."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    n = len(t)
    st = np.sign(t[None, :] - t[:, None])
    sy = np.sign(y[None, :] - y[:, None])
    s = int(np.triu(st * sy, 1).sum())
    u1, u2, u3 = tie_sums(t)
    v1, v2, v3 = tie_sums(y)
    var = (n * (n - 1) * (2 * n + 5) - u3 - v3) / 18
    var += u2 * v2 / (9 * n * (n - 1) * (n - 2)) + u1 * v1 / (2 * n * (n - 1))
    if s > 0:
        z = (s - 1) / np.sqrt(var)
    elif s < 0:
        z = (s + 1) / np.sqrt(var)
    else:
        z = 0.0
    p = 2 * stats.norm.sf(abs(z))
    tau = s / (0.5 * n * (n - 1))
    # Independent cross-check with scipy's Kendall tau-b (asymptotic): same S and variance.
    res = stats.kendalltau(t, y, method="asymptotic")
    if np.isfinite(res.statistic):
        n0 = n * (n - 1) / 2
        s_scipy = res.statistic * np.sqrt((n0 - u1 / 2) * (n0 - v1 / 2))
        assert abs(s_scipy - s) < 1e-9 * max(1, abs(s)), (s_scipy, s)
        p_nocc = 2 * stats.norm.sf(abs(s) / np.sqrt(var))
        assert abs(res.pvalue - p_nocc) <= 1e-12 + 1e-9 * p_nocc, (res.pvalue, p_nocc)
    return dict(s=s, var_s=float(var), z=float(z), p=float(p), tau=float(tau))


def ols_exact(t, y):
    """OLS slope, intercept and slope standard error in exact rationals, rounded once."""
    tf = [Fraction(float(v)) for v in t]
    yf = [Fraction(float(v)) for v in y]
    n = len(tf)
    tm = sum(tf) / n
    ym = sum(yf) / n
    sxx = sum((a - tm) ** 2 for a in tf)
    sxy = sum((a - tm) * (b - ym) for a, b in zip(tf, yf))
    syy = sum((b - ym) ** 2 for b in yf)
    if sxx == 0:
        return None, None, None
    slope = sxy / sxx
    intercept = ym - slope * tm
    ssr = syy - sxy * sxy / sxx
    var_slope = ssr / (n - 2) / sxx
    # sqrt of the correctly rounded variance: relative error below 1 ulp of the result.
    return float(slope), float(intercept), float(mpmath.sqrt(mpmath.mpf(var_slope.numerator) / var_slope.denominator))


def fixture(name, t, y, rng):
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    assert len(t) == len(y) and len(t) >= 4
    order = np.argsort(t, kind="stable")
    time_ties = len(np.unique(t)) < len(t)
    if time_ties:
        mk = mk_both_ties(t, y)
        mk["source"] = "kendall_both_ties"
    else:
        r = pmk.original_test(y[order])
        mk = dict(s=int(r.s), var_s=float(r.var_s), z=float(r.z), p=float(r.p), tau=float(r.Tau))
        mine = mk_both_ties(t, y)
        assert mine["s"] == mk["s"] and abs(mine["var_s"] - mk["var_s"]) <= 1e-9 * mk["var_s"]
        mk["source"] = "pymannkendall"
        mk["p_accurate"] = float(2 * stats.norm.sf(abs(r.z)))
    if "p_accurate" not in mk:
        mk["p_accurate"] = mk["p"]
    for key in ("var_s", "z", "p", "p_accurate", "tau"):
        mk[key] = num(mk[key])
    with warnings.catch_warnings():
        # Expected for heavy ties in both t and y: Sen's variance term is negative, scipy takes
        # its square root (NaN) and returns no interval.
        warnings.filterwarnings("ignore", "invalid value encountered in sqrt", RuntimeWarning)
        ts = stats.theilslopes(y, t)
    lr = stats.linregress(t, y)
    se, ie, sde = ols_exact(t, y)
    perm = rng.permutation(len(t))
    return dict(
        name=name,
        n=len(t),
        t=[num(v) for v in t[perm]],
        y=[num(v) for v in y[perm]],
        mk=mk,
        sen=dict(
            slope=num(ts.slope),
            intercept=num(ts.intercept),
            low_slope=num(ts.low_slope),
            high_slope=num(ts.high_slope),
        ),
        ols=dict(
            slope=num(lr.slope),
            intercept=num(lr.intercept),
            stderr=num(lr.stderr),
            slope_exact=num(se),
            intercept_exact=num(ie),
            stderr_exact=num(sde),
        ),
    )


def irregular_times(rng, n, mean_gap=0.25, start=None):
    gaps = rng.exponential(mean_gap, n)
    gaps = np.maximum(gaps, 1.0 / 365.25)  # at least a day apart
    t0 = rng.uniform(0.0, 2.0) if start is None else start
    return t0 + np.cumsum(gaps) - gaps[0]


def tied_times(rng, n, cells, step):
    """Times on a coarse grid, drawn until some repeat and at least two differ."""
    while True:
        t = np.round(rng.uniform(0.0, cells, n)) * step
        if 2 <= len(np.unique(t)) < n:
            return t


def series(rng):
    out = []
    for n in range(4, 41):
        # Noisy random series with a random (sometimes negative, sometimes zero) slope.
        t = irregular_times(rng, n)
        slope = rng.choice([-1.0, 0.0, 1.0]) * rng.uniform(0.0, 3.0)
        y = rng.normal(10.0, 1.0) + slope * t + rng.normal(0.0, 1.0, n)
        out.append((f"noisy_n{n}", t, y))
        # Millimetre-scale deflections with a small trend and noise of the same order.
        t = irregular_times(rng, n, mean_gap=0.1)
        y = 0.004 - 0.0015 * t + rng.normal(0.0, 0.0008, n)
        out.append((f"mm_negative_n{n}", t, y))
        # Ties in values (rounded to a coarse resolution).
        t = irregular_times(rng, n)
        y = np.round(rng.normal(0.0, 1.0, n) + 0.3 * t, 0)
        out.append((f"value_ties_n{n}", t, y))
        # Ties in times (epochs on a coarse grid, some repeated) with noisy values.
        if n % 3 == 1:
            t = tied_times(rng, n, 0.6 * n, 0.5)
            y = 0.2 * t + rng.normal(0.0, 1.0, n)
            out.append((f"time_ties_n{n}", t, y))
        # Ties in both.
        if n % 5 == 0:
            t = tied_times(rng, n, 0.3 * n, 1.0)
            y = np.round(-0.5 * t + rng.normal(0.0, 1.5, n))
            out.append((f"both_ties_n{n}", t, y))
        # Strictly monotone series (very small p: far-tail check).
        if n % 4 == 0:
            t = irregular_times(rng, n)
            y = np.cumsum(rng.uniform(0.01, 1.0, n))
            out.append((f"monotone_inc_n{n}", t, y))
            out.append((f"monotone_dec_n{n}", t, -y * 1e-3))
        # Constant series.
        if n % 6 == 4:
            t = irregular_times(rng, n)
            out.append((f"constant_n{n}", t, np.full(n, 3.25)))
        # Equal spacing (monthly), as pymannkendall assumes.
        if n % 7 == 0:
            t = np.arange(n) / 12.0
            y = np.sin(2 * np.pi * t) + 0.05 * np.arange(n) + rng.normal(0, 0.2, n)
            out.append((f"monthly_seasonal_n{n}", t, y))
        # Exact straight line (OLS stderr from linregress loses digits here).
        if n % 9 == 4:
            t = irregular_times(rng, n)
            out.append((f"line_n{n}", t, 2.0 - 0.375 * t))
    # Times far from zero (years since an early origin): stresses the intercept.
    t = 20.0 + irregular_times(rng, 25)
    out.append(("late_origin_n25", t, 1.0 + 0.01 * t + rng.normal(0, 0.02, 25)))
    # Heavy ties in both: Sen's variance term is negative, scipy gives no interval.
    out.append(("negative_sen_variance", [0.0, 0.0, 0.0, 0.0, 1.0], [5.0, 5.0, 5.0, 5.0, 6.0]))
    # One value differs, all others tied.
    out.append(("one_step", [0.0, 0.5, 1.0, 1.5, 2.0, 2.5], [1.0, 1.0, 1.0, 2.0, 2.0, 2.0]))
    # Two epochs at the same time with different values, otherwise a clean rise.
    out.append(("duplicate_epoch", [0.0, 1.0, 1.0, 2.0, 3.0], [0.0, 1.0, 0.8, 2.0, 3.0]))
    return out


def erfc_table():
    xs = [0.0, 1e-300, 1e-10, 1e-3, 0.1, 0.3, 0.46875, 0.46876, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0,
          3.99999, 4.0, 4.00001, 5.0, 6.0, 7.5, 10.0, 15.0, 20.0, 25.0, 26.5]
    xs += [float(v) for v in np.linspace(0.0, 8.0, 161)]
    xs += [-v for v in [0.1, 0.46875, 0.5, 1.0, 2.0, 4.0, 6.0]]
    out = []
    for x in sorted(set(xs)):
        out.append([num(x), num(mpmath.erfc(mpmath.mpf(x)))])
    return out


def main():
    rng = np.random.default_rng(20240611)
    fixtures = [fixture(name, t, y, rng) for name, t, y in series(rng)]
    doc = dict(
        generator="tests/data/trend/make_fixtures.py",
        versions=dict(numpy=np.__version__, scipy=scipy.__version__, pymannkendall=pmk.__version__,
                      mpmath=mpmath.__version__),
        z975=num(Z975),
        fixtures=fixtures,
        erfc=erfc_table(),
    )
    path = HERE / "fixtures.json"
    # One series (and one erfc pair) per line: compact, and a change shows as a changed line.
    def dumps(v):
        return json.dumps(v, separators=(",", ":"), allow_nan=False)

    head = {k: v for k, v in doc.items() if k not in ("fixtures", "erfc")}
    lines = ["{"]
    lines += [f" {dumps(k)}: {dumps(v)}," for k, v in head.items()]
    lines.append(' "fixtures": [')
    lines.append(",\n".join("  " + dumps(f) for f in doc["fixtures"]))
    lines.append(" ],")
    lines.append(' "erfc": [')
    lines.append(",\n".join("  " + dumps(e) for e in doc["erfc"]))
    lines.append(" ]")
    lines.append("}")
    text = "\n".join(lines) + "\n"
    assert json.loads(text) == doc
    with open(path, "w") as f:
        f.write(text)
    print(f"wrote {len(fixtures)} series and {len(doc['erfc'])} erfc values to {path.name}")


if __name__ == "__main__":
    main()
