"""theta: from <DeltaSigma>(L) of the extremal files (:func:`theta_from_increment`) and from P(x) of each
fixed-stress file, in two forms (:func:`theta_from_px`: power x^theta, offset P0 + c x^theta); which of them
the tau relation and the paper's row take (:func:`pick_theta`).
"""
from __future__ import annotations

import math

import numpy as np

from . import fits
from .bootstrap import Estimate, Resampler
from .common import NotApplicable, Window, fixed_stress_source, label, need
from .critical_stress import ExtremalSizes
from .report import Exponents, Options
from .theta_loglog import theta_loglog_estimate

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
