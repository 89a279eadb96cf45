"""Summary statistics of Monte Carlo metrics: pure NumPy / math functions.

- :func:`mean_ci`: mean with a Student-t confidence interval (``n - 1`` degrees of freedom).
- :func:`wilson`: Wilson score interval of a binomial proportion.
- :func:`describe`: n, mean, standard deviation (``ddof = 1``), 95 % CI and the
  5/50/95/99 % quantiles (linear interpolation, NumPy's default) of each column,
  NaN entries of a column left out of that column.

The Student-t quantile is computed here (regularised incomplete beta by a
continued fraction, then bisection) so the package needs no SciPy at run time.
"""
from __future__ import annotations

import functools
import math

import numpy as np

#: Quantile levels reported by :func:`describe`.
QUANTILES = (0.05, 0.50, 0.95, 0.99)


def normal_quantile(p: float) -> float:
    """Standard normal quantile (Acklam's rational approximation refined by one Halley step; |err| < 1e-15)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must lie in (0, 1), got {p!r}")
    # Initial approximation (Acklam), then a Halley correction using erfc.
    a = (-3.969683028665376e01, 2.209460984245205e02, -2.759285104469687e02,
         1.383577518672690e02, -3.066479806614716e01, 2.506628277459239e00)
    b = (-5.447609879822406e01, 1.615858368580409e02, -1.556989798598866e02,
         6.680131188771972e01, -1.328068155288572e01)
    c = (-7.784894002430293e-03, -3.223964580411365e-01, -2.400758277161838e00,
         -2.549732539343734e00, 4.374664141464968e00, 2.938163982698783e00)
    d = (7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e00, 3.754408661907416e00)
    lo = 0.02425
    if p < lo:
        q = math.sqrt(-2 * math.log(p))
        x = (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) / \
            ((((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1)
    elif p <= 1 - lo:
        q = p - 0.5
        r = q * q
        x = (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * q / \
            (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1)
    else:
        q = math.sqrt(-2 * math.log1p(-p))
        x = -(((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) / \
            ((((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1)
    for _ in range(2):
        e = 0.5 * math.erfc(-x / math.sqrt(2)) - p
        u = e * math.sqrt(2 * math.pi) * math.exp(x * x / 2)
        x = x - u / (1 + x * u / 2)
    return x


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 10_000):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta function I_x(a, b)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    ln = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    front = math.exp(ln)
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def t_cdf(x: float, df: float) -> float:
    """Student-t cumulative distribution function."""
    tail = 0.5 * betainc(0.5 * df, 0.5, df / (df + x * x))
    return tail if x < 0 else 1.0 - tail


@functools.lru_cache(maxsize=1024)
def t_quantile(p: float, df: float) -> float:
    """Student-t quantile (inverse of :func:`t_cdf`) by bisection to machine precision."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must lie in (0, 1), got {p!r}")
    if not df > 0:
        raise ValueError(f"df must be > 0, got {df!r}")
    if math.isinf(df):
        return normal_quantile(p)
    if p == 0.5:
        return 0.0
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def mean_ci(x, level: float = 0.95):
    """(mean, low, high) of a 1-D sample: mean +- t_{(1+level)/2, n-1} s / sqrt(n).

    NaN entries are left out; fewer than 2 values give a NaN interval (and a NaN
    mean for none)."""
    x = np.asarray(x, np.float64).ravel()
    x = x[~np.isnan(x)]
    n = x.size
    if n == 0:
        return math.nan, math.nan, math.nan
    m = float(x.mean())
    if n < 2:
        return m, math.nan, math.nan
    half = t_quantile(0.5 * (1.0 + level), n - 1) * float(x.std(ddof=1)) / math.sqrt(n)
    return m, m - half, m + half


def wilson(k: int, n: int, level: float = 0.95):
    """(p_hat, low, high): Wilson score interval for k successes in n trials.

    p_hat = k / n; the interval is
    (p_hat + z^2/2n +- z sqrt(p_hat (1 - p_hat)/n + z^2/4n^2)) / (1 + z^2/n),
    z the normal quantile of (1 + level)/2.  n = 0 gives NaNs."""
    k, n = int(k), int(n)
    if n < 0 or not 0 <= k <= max(n, 0):
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return math.nan, math.nan, math.nan
    z = normal_quantile(0.5 * (1.0 + level))
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return p, low, high


def describe(x, level: float = 0.95, quantiles=QUANTILES) -> dict:
    """Statistics of the columns of ``x`` (n,) or (n, k), NaN entries excluded per column.

    Returns {"n", "mean", "std", "ci95_low", "ci95_high", "q05", "q50", "q95", "q99"}
    (the CI keys are named after ``level``), each a float for 1-D input or a list of
    k floats for 2-D input."""
    x = np.asarray(x, np.float64)
    vector = x.ndim > 1
    cols = x.reshape(x.shape[0], -1).T if vector else x.reshape(1, -1)
    tag = f"{round(level * 100):d}"
    names = ["n", "mean", "std", f"ci{tag}_low", f"ci{tag}_high"] + [f"q{round(q * 100):02d}" for q in quantiles]
    rows = {k: [] for k in names}
    for c in cols:
        c = c[~np.isnan(c)]
        m, lo, hi = mean_ci(c, level)
        rows["n"].append(int(c.size))
        rows["mean"].append(m)
        rows["std"].append(float(c.std(ddof=1)) if c.size > 1 else math.nan)
        rows[f"ci{tag}_low"].append(lo)
        rows[f"ci{tag}_high"].append(hi)
        qs = np.quantile(c, quantiles) if c.size else [math.nan] * len(quantiles)
        for q, v in zip(quantiles, qs):
            rows[f"q{round(q * 100):02d}"].append(float(v))
    return {k: (v if vector else v[0]) for k, v in rows.items()}


def proportion(flags, level: float = 0.95) -> dict:
    """{"n", "count", "p", "low", "high"} of a boolean sample with its Wilson interval."""
    flags = np.asarray(flags, bool).ravel()
    k, n = int(flags.sum()), int(flags.size)
    p, lo, hi = wilson(k, n, level)
    return {"n": n, "count": k, "p": p, "low": lo, "high": hi}
