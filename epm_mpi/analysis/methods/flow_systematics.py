"""beta near Sigma_c on the points a finite system does not round off, with its systematic interval.

A finite system's flow curve is rounded near Sigma_c: gamma_dot = L^(-beta/nu) G((Sigma - Sigma_c) L^(1/nu)),
and Herschel-Bulkley (G(x) ~ x^beta) holds only for x = (Sigma - Sigma_c) L^(1/nu) >> 1. Pooling every size
down to x ~ 0.1 (the table of 2026-12-20: chi^2/dof 383, beta 1.50 [0.95, 2.00]) fits curves rounded
differently. The rule (docs/analysis.md, "beta near Sigma_c"):

1. Keep the points of the HB window with x >= ``X_BOUND`` (= 2: the local exponent of the synthetic
   G(x) = ((x + sqrt(x^2 + 4))/2)^beta is 0.7 beta at x = 2 and 0.93 beta at x = 5; the bound is checked,
   not trusted: step 2).
2. Fit beta per size on its kept points (sizes with >= 3). The sizes agree when every pair differs by less
   than max(2 combined standard errors, ``AGREE``) with ``AGREE`` = 0.05. Agreeing (or one size): beta from
   the kept points of every size, pooled. Disagreeing: the largest L alone (its kept points), since the
   rounding shrinks as L grows; the disagreement is said.
3. The systematic interval (:mod:`.systematics`): over size subsets (pooled mode, 3 or more sizes), and the
   scan of the window (upper end x0.7, x1.4) and of the bound (x2); the largest L alone: the scan only.
   The row's interval is its hull with the bootstrap interval.
The row of beta is the flow-curve collapse with the same systematic interval (size subsets, scan of the
upper end): it describes the rounding instead of cutting it away, so it keeps the points near Sigma_c of
every size. HB on the kept points stays beside as the paper's form: above any bound reachable near
Sigma_c the residual rounding still biases it low (synthetic G: 0.93 beta at x = 5; tests/test_beta_near.py:
1.26 to 1.38 for a true 1.5 at x >= 2, where the collapse gives 1.50 [1.49, 1.51]); it is the check that
the collapse's scaling form does not invent the exponent.
"""
from __future__ import annotations

import math

import numpy as np

from ..common import AnalysisError, Refused, Window
from . import flow as fl
from .systematics import PAIR_REPLICATES, Systematic, systematic_interval

X_BOUND = 2.0
AGREE = 0.05
HB_SCAN = {"upper end x0.7": ("hi", 0.7), "upper end x1.4": ("hi", 1.4), "bound x2": ("x", 2.0)}
COLLAPSE_SCAN = {"upper end x0.7": ("hi", 0.7), "upper end x1.4": ("hi", 1.4)}


def scaling_x(Ls, sigma, sigma_c: float, nu: float) -> np.ndarray:
    """(Sigma - Sigma_c) L^(1/nu) of every point."""
    return (np.asarray(sigma, float) - sigma_c) * np.asarray(Ls, float) ** (1.0 / nu)


def _hb(sigma, rate, sigma_c, window, log_rate_err=None) -> dict:
    """fit_hb_near with the standard error of beta: the residual of log(Sigma - Sigma_c) is (1/beta) times
    the error of log gamma_dot, so se(beta) = beta sigma_log / sqrt(sum (log gamma_dot - mean)^2)."""
    r = fl.fit_hb_near(sigma, rate, sigma_c, window, log_rate_err)
    m = r["mask"]
    lg = np.log(np.asarray(rate, float)[m])
    sxx = float(np.sum((lg - lg.mean()) ** 2))
    s = np.asarray(log_rate_err, float)[m] if log_rate_err is not None else np.full(m.sum(), np.nan)
    s = float(np.nanmedian(s)) if np.isfinite(s).any() else math.nan
    r["se"] = r["beta"] * s / math.sqrt(sxx) if sxx > 0 and math.isfinite(s) else math.nan
    return r


def unrounded_fit(Ls, sigma, rate, sigma_c: float, nu: float, window: Window, log_rate_err=None,
                  x_bound: float = X_BOUND) -> dict:
    """Steps 1 and 2 of the rule: beta, the points used (``mask``), the mode (every size or the largest L),
    the per-size values and why."""
    Ls, sigma, rate = (np.asarray(v, float) for v in (Ls, sigma, rate))
    err = np.full(Ls.size, np.nan) if log_rate_err is None else np.asarray(log_rate_err, float)
    keep = (scaling_x(Ls, sigma, sigma_c, nu) >= x_bound) & fl._in_window(sigma - sigma_c, window)
    per, fits = {}, {}
    for L in sorted({int(v) for v in Ls}):
        m = keep & (Ls == L)
        if m.sum() < fl.MIN_POINTS:
            per[str(L)] = f"{int(m.sum())} point(s) with x >= {x_bound:g}"
            continue
        fits[L] = _hb(sigma[m], rate[m], sigma_c, Window(), err[m])
        per[str(L)] = fits[L]["beta"]
    if not fits:
        raise Refused(f"beta near Sigma_c: no size has {fl.MIN_POINTS} flow points with (Sigma - Sigma_c) "
                      f"L^(1/nu) >= {x_bound:g} (nu = {nu:.4g}) in {window}: every point is rounded off by "
                      f"the size of the system; run flow points farther from Sigma_c or larger L (the "
                      f"flow-curve collapse is reported beside)")
    worst = None
    Lf = sorted(fits)
    for i, a in enumerate(Lf):
        for b in Lf[i + 1:]:
            d = abs(fits[a]["beta"] - fits[b]["beta"])
            se = math.hypot(fits[a]["se"], fits[b]["se"])
            tol = max(2 * se, AGREE) if math.isfinite(se) else AGREE
            if d > tol and (worst is None or d - tol > worst[0]):
                worst = (d - tol, a, b, d, tol)
    if worst is None:
        sizes = Lf
        m = keep & np.isin(Ls, sizes)
        mode = "every size" if len(sizes) > 1 else f"L = {sizes[0]} alone (the only size with {fl.MIN_POINTS} points)"
        why = (f"per-size beta agree within max(2 se, {AGREE:g})" if len(sizes) > 1
               else "one size above the bound")
    else:
        _, a, b, d, tol = worst
        sizes = [Lf[-1]]
        m = keep & (Ls == Lf[-1])
        mode = f"L = {Lf[-1]} alone"
        why = (f"per-size beta disagree (L = {a}: {fits[a]['beta']:.4g}, L = {b}: {fits[b]['beta']:.4g}, "
               f"|difference| {d:.3g} > {tol:.3g}): rounding still differs between sizes, the largest is used")
    r = _hb(sigma[m], rate[m], sigma_c, Window(), err[m])
    r.update({"mask": m, "mode": mode, "why": why, "sizes": sizes, "per_L": per, "x_bound": x_bound,
              "x_min": float(np.min(scaling_x(Ls[m], sigma[m], sigma_c, nu)))})
    return r


def _scanned(window: Window, x_bound: float, scan, key):
    if key is None:
        return window, x_bound
    what, f = scan[key]
    if what == "hi":
        if window.hi is None:
            raise AnalysisError("the window has no upper end to scan")
        return Window(window.lo, window.hi * f), x_bound
    return window, x_bound * f


def hb_systematic(Ls, sigma, rate, sigma_c: float, nu: float, window: Window, point: dict, noise: float,
                  log_rate_err=None) -> Systematic:
    """Step 3 of the rule for the HB row ``point`` (:func:`unrounded_fit`)."""
    Ls, sigma, rate = (np.asarray(v, float) for v in (Ls, sigma, rate))
    x = scaling_x(Ls, sigma, sigma_c, nu)

    def fit(sizes, key):
        w, xb = _scanned(window, point["x_bound"], HB_SCAN, key)
        m = np.isin(Ls, sizes) & (x >= xb) & fl._in_window(sigma - sigma_c, w)
        return fl.fit_hb_near(sigma[m], rate[m], sigma_c, Window())["beta"]

    def fit_err(sizes, v):
        m = np.isin(Ls, sizes) & (x >= point["x_bound"]) & fl._in_window(sigma - sigma_c, window)
        se = _hb(sigma[m], rate[m], sigma_c, Window(), None if log_rate_err is None
                 else np.asarray(log_rate_err, float)[m])["se"]
        if not math.isfinite(se):
            raise AnalysisError("no error of log gamma_dot")
        return se

    if len(point["sizes"]) >= 2:
        return systematic_interval(fit, point["sizes"], point["beta"], noise, HB_SCAN, fit_err)
    # the largest L alone: no subset of sizes; the scan is the interval
    out = Systematic(value=point["beta"], lo=point["beta"], hi=point["beta"])
    for key in HB_SCAN:
        try:
            out.scan[key] = float(fit(tuple(point["sizes"]), key))
        except AnalysisError as exc:
            out.scan[key] = f"no fit ({exc})"
    vals = [point["beta"]] + [v for v in out.scan.values() if isinstance(v, float)]
    out.lo, out.hi = min(vals), max(vals)
    out.accepted = len(vals) >= 2
    out.reason = (f"{point['mode']}: {point['why']}; interval from the window and bound scan" if out.accepted
                  else f"{point['mode']}: no scanned window could be fitted, the interval is not stated")
    return out


def collapse_systematic(Ls, sigma, rate, var_log_rate, sigma_c: float, nu: float, window: Window, value: float,
                        noise: float) -> Systematic:
    """The systematic interval of the flow-curve collapse: size subsets and the scan of the upper end."""
    Ls, sigma, rate, var = (np.asarray(v, float) for v in (Ls, sigma, rate, var_log_rate))

    def fit(sizes, key):
        w, _ = _scanned(window, 0.0, COLLAPSE_SCAN, key)
        m = np.isin(Ls, sizes)
        return fl.fit_flow_collapse(Ls[m], sigma[m], rate[m], var[m], sigma_c, nu, w)["beta"]

    def fit_err(sizes, v):
        # replicates with log gamma_dot drawn from its error per point, each started at the pair's value
        m = np.isin(Ls, sizes)
        rng = np.random.default_rng(list(sizes))
        reps = []
        for _ in range(PAIR_REPLICATES):
            r = rate[m] * np.exp(np.sqrt(np.nan_to_num(var[m])) * rng.standard_normal(m.sum()))
            try:
                reps.append(fl.fit_flow_collapse(Ls[m], sigma[m], r, var[m], sigma_c, nu, window, start=(v,))["beta"])
            except AnalysisError:
                pass
        if len(reps) < PAIR_REPLICATES // 2:
            raise AnalysisError("the replicates of the pair do not fit")
        return float(np.std(reps, ddof=1))
    # the sizes the collapse uses: those with 2 or more points in the window (a lone point at a larger L, a
    # run at Sigma_c, is no curve and makes no pair)
    used = fl.flow_curve_mask(Ls, sigma, np.nan_to_num(rate), sigma_c, window)
    return systematic_interval(fit, sorted({int(v) for v in Ls[used]}), value, noise, COLLAPSE_SCAN, fit_err)
