"""The hooks by which the estimates apply the systematic-interval rule (``systematics``, docs/analysis.md,
"Systematic intervals") and the paper's beta and theta rows (``beta_near``, ``theta_loglog``).

Each hook takes the estimate an estimator has just built and what it was fitted on; it states the
systematic interval in the estimate and returns the refusal reason (None when the rule accepts).
"""
from __future__ import annotations

import math

import numpy as np

from . import beta_near as bn
from . import flow as fl
from .bootstrap import Estimate, Resampler
from .common import Window
from .systematics import collapse_quality_interval, collapse_systematic, widen_to_systematic


def _noise(e: Estimate) -> float:
    """The row's statistical half-width: its bootstrap interval before the chi2 widening."""
    lo, hi = e.gof.get("ci_unscaled", [e.lo, e.hi]) if e.gof else [e.lo, e.hi]
    return 0.5 * (hi - lo)


def collapse_verdict(e: Estimate, hists: list, edges: list, Ls: list, window: Window, what: str,
                     tau: float | None) -> str | None:
    """The rule for a rho(S, L) / rho(T, L) collapse row ``e`` fitted on the per-realisation histograms
    ``hists`` (one per L); ``tau`` fixed, or None (fitted with the exponent: each subset refits it)."""
    by_L = {int(L): np.asarray(h, float).sum(axis=0) for L, h in zip(Ls, hists)}
    ed = {int(L): np.asarray(x, float) for L, x in zip(Ls, edges)}
    sysm = collapse_systematic(by_L, ed, window, e.value, _noise(e), what=what, tau=tau)
    widen_to_systematic(e, sysm)
    if tau is not None:
        try:
            e.extra["quality_interval"] = list(collapse_quality_interval(by_L, ed, window, e.value, what, tau))
        except Exception:  # noqa: BLE001 - a comparison only, never a reason to lose the row
            pass
    return None if sysm.accepted else f"systematic-interval rule: {sysm.reason}"


def flow_collapse_verdict(e: Estimate, Ls, sigma, rate, var_log_rate, sigma_c: float, nu: float,
                          window: Window) -> str | None:
    """The rule for the flow-curve collapse row ``e``."""
    sysm = bn.collapse_systematic(Ls, sigma, rate, var_log_rate, sigma_c, nu, window, e.value, _noise(e))
    widen_to_systematic(e, sysm)
    return None if sysm.accepted else f"systematic-interval rule: {sysm.reason}"


def hb_unrounded(points, sigma_c, sc0: float, paired: list, nu: Estimate, window: Window,
                 resampler: Resampler, how: str) -> Estimate:
    """beta from HB near Sigma_c on the points with (Sigma - Sigma_c) L^(1/nu) >= ``bn.X_BOUND``
    (``beta_near.unrounded_fit``), bootstrapped over every flow file (Sigma_c replicate by replicate when
    fitted), with the systematic interval. ``points``: a ``FlowPoints``."""
    err = points.log_rate_errors(resampler)
    p = points.points([np.arange(fw.shape[0]) for fw in points.windows])
    Ls = np.asarray(points.Ls, float)
    point = bn.unrounded_fit(Ls, p[:, 0], p[:, 1], sc0, nu.value, window, err)
    used = point["mask"]

    def stat(idx, *sc):
        q = points.points(idx)[used]
        return fl.fit_hb_near(q[:, 0], q[:, 1], sc[0] if sc else sc0, Window())["beta"]

    e = resampler.run("beta", stat, points.groups, paired=paired,
                      method=f"Herschel-Bulkley Sigma = Sigma_c + A gamma_dot^(1/beta) on the points with "
                             f"(Sigma - Sigma_c) L^(1/nu) >= {point['x_bound']:g} ({point['mode']}); Sigma_c {how}",
                      window={"Sigma-Sigma_c": [window.lo, window.hi], "points used": point["used"]},
                      source=f"flow L={','.join(str(L) for L in point['sizes'])}, {point['n']} of "
                             f"{len(points.keys)} points")
    sysm = bn.hb_systematic(Ls, p[:, 0], p[:, 1], sc0, nu.value, window, point, _noise(e), err)
    widen_to_systematic(e, sysm)
    e.extra.update({"from": "HB near Sigma_c, unrounded", "A": point["A"], "A_sigma": point["A_sigma"],
                    "sigma_c": sc0, "n": point["n"], "used": point["used"], "x_bound": point["x_bound"],
                    "x_min": point["x_min"], "mode": point["mode"], "why": point["why"],
                    "beta_per_L": point["per_L"], "sigma_c_from": how})
    if not sysm.accepted:
        e.mark_refused(f"systematic-interval rule: {sysm.reason}")
    return e


def finite(v) -> bool:
    return isinstance(v, float) and math.isfinite(v)
