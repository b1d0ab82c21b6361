"""theta: from <DeltaSigma>(L) of the extremal files (:func:`theta_from_increment`) and from P(x) of each
fixed-stress file, in three forms (:func:`theta_from_px`: power x^theta, offset P0 + c x^theta, and the paper's
line through log P(x), :func:`theta_loglog_estimate`); which of them the tau relation and the paper's row take
(:func:`pick_theta`, :func:`paper_row`). The fits on arrays are :mod:`..methods.fits`.

theta the paper's way: a straight line through log P(x) against log x, its error from the line fit. The model
paper (Lin et al., PNAS 2014) measures theta as the slope of log P(x) against log x at the largest L, at
Sigma_c, with the error "from the error estimation of linear fit". This module holds that estimator and its
window rule (the line fit is ``fits.fit_px_loglog``); the offset form P(x) = P0 + c x^theta
(``fits.fit_px_offset``) stays beside it as this package's own estimator (docs/analysis.md, "theta from
P(x)", says when each is preferable).

The window rule (stated, fixed before looking at a table):

* upper end: ``X_HI`` = 0.1 (the default x window of every P(x) fit: above it P(x) is no power law);
* lower end: where the finite-size plateau stops mattering. The offset fit on the default window
  [1/N, 0.1] gives P0 and c; the lower end is the x above which the plateau is less than
  ``PLATEAU_SHARE`` = 10% of the power term, x_lo = (P0 / (PLATEAU_SHARE c))^(1/theta), and never
  below 1/N. With no plateau (P0 = 0) the window is [1/N, 0.1].
* refused when x_lo leaves less than a factor ``MIN_SPAN`` = 5 below 0.1, or fewer than
  ``fits.LINE_MIN_BINS`` = 4 non-empty bins: no line can be measured there.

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

from ..common import AnalysisError, NotApplicable, Refused, Window, fixed_stress_source, label, need
from ..methods import fits
from ..methods.bootstrap import Estimate, Resampler
from ..report import Exponents, Options
from .critical_stress import ExtremalSizes

#: theta as the model paper (Lin, Lerner, Rosso, Wyart, PNAS 2014; SPEC §4) measures it.
PAPER = {"theta": "line through log P(x) against log x at fixed stress, largest L, Sigma nearest Sigma_c (window: "
                  "above the plateau, to 0.1; error from the line fit)"}

#: The window rule of the paper's line (module docstring).
X_HI = 0.1
PLATEAU_SHARE = 0.1
MIN_SPAN = 5.0
FORM = "loglog"   # extra["form"] of the paper's row


def theta_from_increment(sizes: ExtremalSizes, d: int, resampler: Resampler) -> Estimate:
    """theta from <DeltaSigma>(L) ~ L^(-d/(1+theta))."""
    if np.unique(sizes.Ls).size < 2:
        raise NotApplicable("theta from <DeltaSigma>(L) needs extremal files at 2 or more sizes")
    e = fits.theta_increment_estimate(list(sizes.Ls), [fits.increment_sums(b) for b in sizes.blocks], d,
                                      resampler, sizes.keys)
    e.name = "theta"
    e.extra["from"] = "increment"
    return e


def theta_from_px(res: dict, form: str, resampler: Resampler, window: Window) -> Estimate:
    """theta from P(x) of one fixed-stress file, fitted as ``form`` (power: x^theta; offset: P0 + c x^theta;
    loglog: the paper's line through log P(x), on its rule's window unless ``window`` has an end given)."""
    if form == "loglog":
        given = (window.resolve(1.0 / res["scene"].N, 0.1) if (window.lo is not None or window.hi is not None)
                 else None)
        e = theta_loglog_estimate(need(res, "px_counts", "theta from P(x)"), res["edges"]["x"], res["scene"].N,
                                  resampler, label(res), window=given, source=fixed_stress_source(res))
    else:
        e = fits.theta_px_estimate(need(res, "px_counts", "theta from P(x)"), res["edges"]["x"], window, resampler,
                                   label(res), form=form, source=fixed_stress_source(res))
    e.extra["L"] = res["scene"].lattice.L
    e.extra["sigma"] = res["scene"].protocol.sigma
    e.extra["from"] = "px"
    e.extra["path"] = label(res)
    return e


def loglog_window(counts: np.ndarray, edges: np.ndarray, N: int) -> tuple[Window, dict]:
    """The rule's window (module docstring) from the summed histogram of a file with N sites, and how."""
    base = Window(1.0 / N, X_HI)
    off = fits.fit_px_offset(counts, edges, base)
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
    point = fits.fit_px_loglog(total, edges, w)
    use = Window(*point["window"])
    est = resampler.run("theta", lambda idx: fits.fit_px_loglog(counts[idx[0]].sum(axis=0), edges, use)["theta"],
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


def pick_theta(exps: Exponents, opt: Options) -> Estimate | None:
    """theta for the tau relation: from P(x) at the largest L and the Sigma nearest Sigma_c (the largest Sigma
    without one; the paper's line first, then the offset form), else from <DeltaSigma>."""
    px = exps.theta_px
    if opt.theta_from in ("auto", "px") and px:
        Lmax = max(e.extra["L"] for e in px)
        best = [e for e in px if e.extra["L"] == Lmax]
        ref = exps.sigma_c.value if exps.sigma_c is not None else opt.sigma_c
        sig = lambda e: float(e.extra.get("sigma", math.nan))  # noqa: E731
        near = min(abs(sig(e) - ref) if ref is not None else -sig(e) for e in best)
        best = [e for e in best if (abs(sig(e) - ref) if ref is not None else -sig(e)) == near] or best
        for form in ("loglog", "offset", "power"):
            for e in best:
                if e.extra.get("form") == form:
                    return e
    if opt.theta_from in ("auto", "increment"):
        return exps.theta_increment
    return None


def paper_row(exps: Exponents, opt: Options) -> dict:
    """The paper's theta: the line through log P(x) at the largest L with P(x) (whatever --theta-from picks for
    the tau relation); refused there, the row is missing and says why (not another form or size)."""
    Lmax = max((e.extra["L"] for e in exps.theta_px), default=None)
    line = [e for e in exps.theta_px if e.extra.get("form") == FORM and e.extra["L"] == Lmax]
    return {"theta": pick_theta(Exponents(theta_px=line, sigma_c=exps.sigma_c), Options(theta_from="px",
                                                                                         sigma_c=opt.sigma_c))
            if line else None}
