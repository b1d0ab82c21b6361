"""theta the paper's way: a straight line through log P(x) against log x, its error from the line fit.

The model paper (Lin et al., PNAS 2014) measures theta as the slope of log P(x) against log x at the
largest L, at Sigma_c, with the error "from the error estimation of linear fit". This module is that
estimator; the offset form P(x) = P0 + c x^theta (``fits.fit_px_offset``) stays beside it as this
package's own estimator (docs/analysis.md, "theta from P(x)", says when each is preferable).

The window rule (stated, fixed before looking at a table):

* upper end: ``X_HI`` = 0.1 (the default x window of every P(x) fit: above it P(x) is no power law);
* lower end: where the finite-size plateau stops mattering. The offset fit on the default window
  [1/N, 0.1] gives P0 and c; the lower end is the x above which the plateau is less than
  ``PLATEAU_SHARE`` = 10% of the power term, x_lo = (P0 / (PLATEAU_SHARE c))^(1/theta), and never
  below 1/N. With no plateau (P0 = 0) the window is [1/N, 0.1].
* refused when x_lo leaves less than a factor ``MIN_SPAN`` = 5 below 0.1, or fewer than ``MIN_BINS``
  non-empty bins: no line can be measured there.

The fit: weighted least squares of log(counts / (n_total bin width)) on log(bin centre) over the bins
wholly inside the window, each bin weighed by its Poisson error 1/sqrt(count) on the log density. The
interval is value +- z(confidence) x the slope's standard error, widened by sqrt(chi2/dof) when the
line misses the bins by more than their errors (what an unweighted line fit's error would carry). The
bootstrap over realisations (same window) is kept beside it in ``extra["bootstrap_ci"]`` and gives the
replicates the scaling relations read.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.stats import norm

from .bootstrap import Estimate, Resampler
from .common import AnalysisError, Refused, Window
from .fits import _window_counts, fit_px_offset

X_HI = 0.1
PLATEAU_SHARE = 0.1
MIN_SPAN = 5.0
MIN_BINS = 4
FORM = "loglog"   # extra["form"] of the paper's row


def fit_px_loglog(counts: np.ndarray, edges: np.ndarray, window: Window) -> dict:
    """Weighted LSQ of log P(x) on log x over the non-empty bins wholly inside ``window``.

    ``counts``: one histogram with underflow and overflow (len(edges)+1). Returns theta, its standard
    error, the intercept (log of the prefactor), chi2/dof, the bins used and the window."""
    c, e, total = _window_counts(counts, edges, window, "theta from log P(x) against log x")
    a, b = e[:-1], e[1:]
    keep = c > 0
    if keep.sum() < MIN_BINS:
        raise AnalysisError(f"theta from log P(x) against log x: {int(keep.sum())} non-empty bins in "
                            f"[{e[0]:.3g}, {e[-1]:.3g}], need {MIN_BINS}")
    x = np.log(np.sqrt(a * b))[keep]
    y = np.log(c[keep] / (total * (b - a)[keep]))
    w = c[keep]                               # 1 / var(log density) = count (Poisson)
    W, Wx, Wy = w.sum(), (w * x).sum(), (w * y).sum()
    Wxx, Wxy = (w * x * x).sum(), (w * x * y).sum()
    det = W * Wxx - Wx * Wx
    slope = (W * Wxy - Wx * Wy) / det
    icpt = (Wxx * Wy - Wx * Wxy) / det
    se = math.sqrt(W / det)
    dof = int(keep.sum()) - 2
    chi2 = float((w * (y - icpt - slope * x) ** 2).sum())
    return {"theta": float(slope), "se": se, "intercept": float(icpt), "chi2_dof": chi2 / dof if dof > 0 else math.nan,
            "bins": int(keep.sum()), "window": [float(e[0]), float(e[-1])], "n": float(c.sum())}


def loglog_window(counts: np.ndarray, edges: np.ndarray, N: int) -> tuple[Window, dict]:
    """The rule's window (module docstring) from the summed histogram of a file with N sites, and how."""
    base = Window(1.0 / N, X_HI)
    off = fit_px_offset(counts, edges, base)
    lo = 1.0 / N
    if off["P0"] > 0 and off["c"] > 0 and off["theta"] > 0:
        lo = max(lo, (off["P0"] / (PLATEAU_SHARE * off["c"])) ** (1.0 / off["theta"]))
    how = {"offset_theta": off["theta"], "P0": off["P0"], "c": off["c"],
           "rule": f"x from where the offset fit's plateau P0 is below {PLATEAU_SHARE:g} of c x^theta "
                   f"(and >= 1/N) to {X_HI:g}"}
    if X_HI / lo < MIN_SPAN:
        raise Refused(f"theta from log P(x) against log x: the plateau of P(x) reaches x = {lo:.3g} (the "
                      f"offset fit: P0 = {off['P0']:.3g}, c = {off['c']:.3g}, theta = {off['theta']:.3g}), "
                      f"less than a factor {MIN_SPAN:g} below {X_HI:g}: no straight line to fit at this size; "
                      f"the offset form is reported beside")
    return Window(lo, X_HI), how


def theta_loglog_estimate(counts: np.ndarray, edges: np.ndarray, N: int, resampler: Resampler, key: str,
                          window: Window | None = None, source: str = "") -> Estimate:
    """theta of one file's per-realisation P(x) histograms ``counts`` (n_real, len(edges)+1) the paper's way;
    ``window`` None: the rule's (module docstring), else used as given."""
    counts = np.asarray(counts, dtype=float)
    if counts.ndim != 2:
        raise AnalysisError(f"theta from log P(x): expected per-realisation histograms (n_real, bins), "
                            f"got shape {counts.shape}")
    total = counts.sum(axis=0)
    if window is None:
        w, how = loglog_window(total, edges, N)
    else:
        w, how = window, {"rule": "given (--window x=)"}
    point = fit_px_loglog(total, edges, w)
    use = Window(*point["window"])
    est = resampler.run("theta", lambda idx: fit_px_loglog(counts[idx[0]].sum(axis=0), edges, use)["theta"],
                        [(key, counts.shape[0])],
                        method="weighted LSQ of log P(x) on log x (the paper's); error from the line fit",
                        window={"x": point["window"]}, source=source)
    boot = [est.lo, est.hi]
    z = norm.ppf(0.5 + est.confidence / 2)
    est.lo, est.hi = est.value - z * point["se"], est.value + z * point["se"]
    est.apply_scale_factor("chi2/dof", point["chi2_dof"])
    est.extra.update({"form": FORM, "se": point["se"], "intercept": point["intercept"], "bins": point["bins"],
                      "bootstrap_ci": boot, "window_rule": how.pop("rule"), **{f"rule_{k}": v for k, v in how.items()}})
    return est
