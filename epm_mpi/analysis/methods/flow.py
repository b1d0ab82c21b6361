"""beta near Sigma_c: the Herschel-Bulkley fit over a stated window of Sigma - Sigma_c, and the finite-size
collapse of the flow curves.

Far from Sigma_c the flow curve bends (Herschel-Bulkley does not hold over the whole range), so the window
in Sigma - Sigma_c is the main systematic of beta (SPEC §4; issue 22: the fit over every point from
0.018 to 0.28 moved by 0.09 without the nearest points). The model paper fits near Sigma_c, over several
sizes, and collapses the curves of several L:

* :func:`fit_hb_near`: Sigma = Sigma_c + A gamma_dot^(1/beta), least squares of log(Sigma - Sigma_c)
  against log gamma_dot (the form the paper fits), on the points of every size with
  0 < Sigma - Sigma_c <= hi (default ``NEAR_HI`` = 0.05); the scan of hi is reported beside.
* :func:`fit_flow_collapse`: gamma_dot L^(beta/nu) = G((Sigma - Sigma_c) L^(1/nu)): beta minimising the
  chi^2 per overlapping point of the rescaled curves (the quality of ``collapse.collapse_quality``, which
  in these variables is the rho(S, L) collapse with d_f -> -1/nu and tau -> -beta), with nu and Sigma_c
  given (the pipeline takes them from the extremal fit, replicate by replicate) or fitted too.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from ..common import AnalysisError, Window
from . import collapse as col

NEAR_HI = 0.05                              # default upper end of Sigma - Sigma_c near Sigma_c
SCAN_FACTORS = (0.5, 0.7, 1.0, 1.4, 2.0)    # of the upper end, in the reported scan
MIN_POINTS = 3                              # a line through 2 points has no error to test
BETA_RANGE = (0.2, 6.0)
#: Interpolation of one flow curve at another's points. A few points per size, each precise to a few 0.1%,
#: across the curved crossover: linear interpolation in (log, log) misses by more than the errors
#: (noise-free synthetic curves, 6 points per size a factor 2 apart, 0.3% errors: chi2/pt 21 at the true
#: beta), PCHIP does not (0.55). The rho(S, L) collapse keeps linear (many noisy bins; collapse.INTERP).
FLOW_INTERP = "pchip"
NU_RANGE = (0.2, 6.0)


def _in_window(dx: np.ndarray, window: Window) -> np.ndarray:
    """Points above Sigma_c inside the window; the ends are inclusive to rounding (Sigma_c + 0.05 - Sigma_c
    is not 0.05 in floating point)."""
    tol = 1e-9
    ok = dx > 0
    if window.lo is not None:
        ok &= dx >= window.lo * (1 - tol) - tol * 1e-3
    if window.hi is not None:
        ok &= dx <= window.hi * (1 + tol) + tol * 1e-3
    return ok


def fit_hb_near(sigma, rate, sigma_c: float, window: Window, log_rate_err=None) -> dict:
    """Sigma - Sigma_c = A_sigma gamma_dot^(1/beta) on the points with Sigma - Sigma_c in ``window`` (and > 0).

    Least squares of log(Sigma - Sigma_c) against log gamma_dot, pooling every size given. Also returns A
    of the form gamma_dot = A (Sigma - Sigma_c)^beta (``fit_herschel_bulkley``'s convention, for
    the figures), and, with ``log_rate_err`` (errors of log gamma_dot per point), the chi^2/dof of the line
    (residuals in log(Sigma - Sigma_c), errors (1/beta) log_rate_err)."""
    sigma, rate = np.asarray(sigma, float), np.asarray(rate, float)
    dx = sigma - sigma_c
    ok = _in_window(dx, window) & (rate > 0) & np.isfinite(rate)
    if ok.sum() < MIN_POINTS:
        raise AnalysisError(f"beta near Sigma_c: {int(ok.sum())} flow point(s) with Sigma - Sigma_c in {window} "
                            f"and above Sigma_c = {sigma_c:.4g} (need {MIN_POINTS}); points at Sigma - Sigma_c = "
                            f"{np.round(dx, 4).tolist()}")
    lx, lg = np.log(dx[ok]), np.log(rate[ok])
    if np.unique(lg).size < 2:
        raise AnalysisError("beta near Sigma_c: the flow points in the window have one strain rate")
    inv_beta, la = np.polyfit(lg, lx, 1)
    if not inv_beta > 0:
        raise AnalysisError(f"beta near Sigma_c: Sigma - Sigma_c does not grow with gamma_dot in the window "
                            f"(slope {inv_beta:.3g})")
    beta = 1.0 / float(inv_beta)
    out = {"beta": beta, "A_sigma": math.exp(la), "A": math.exp(-la * beta), "sigma_c": float(sigma_c),
           "n": int(ok.sum()), "used": [float(dx[ok].min()), float(dx[ok].max())], "mask": ok,
           "chi2_dof": math.nan}
    if log_rate_err is not None and ok.sum() > 2:
        s = np.asarray(log_rate_err, float)[ok] * inv_beta
        if np.all(np.isfinite(s)) and np.all(s > 0):
            r = lx - la - inv_beta * lg
            out["chi2_dof"] = float(np.sum((r / s) ** 2) / (ok.sum() - 2))
    return out


def hb_window_scan(sigma, rate, sigma_c: float, window: Window, factors=SCAN_FACTORS) -> tuple[list, dict]:
    """beta near Sigma_c with the upper end of ``window`` scaled by ``factors``: the list of
    {"Sigma-Sigma_c": [lo, hi], "beta": value or "no fit (...)", "n": points} and the ``window_moved`` dict."""
    scan, moved = [], {}
    for f in factors:
        w = Window(window.lo, window.hi * f)
        try:
            r = fit_hb_near(sigma, rate, sigma_c, w)
            b, n = r["beta"], r["n"]
        except AnalysisError as exc:
            b, n = f"no fit ({exc})", 0
        scan.append({"Sigma-Sigma_c": [w.lo, w.hi], "beta": b, "n": n})
        if f != 1.0:
            moved[f"hi={w.hi:.3g}"] = b
    return scan, moved


# --- the finite-size collapse of the flow curves ----------------------------------------------

def flow_curve_mask(Ls, sigma, rate, sigma_c: float, window: Window = Window()) -> np.ndarray:
    """The points :func:`flow_curves` (so the collapse) uses: above Sigma_c inside ``window``, with a rate > 0,
    of a size with 2 or more such points."""
    Ls, sigma, rate = (np.asarray(v, float) for v in (Ls, sigma, rate))
    m = _in_window(sigma - sigma_c, window) & (rate > 0)
    for L in np.unique(Ls):
        if np.count_nonzero(m & (Ls == L)) < 2:
            m &= Ls != L
    return m


def flow_curves(Ls, sigma, rate, var_log_rate, sigma_c: float, window: Window = Window(),
                interp: str = FLOW_INTERP) -> tuple:
    """Per size: (log(Sigma - Sigma_c), log gamma_dot, variance of log gamma_dot, interpolant) of its points
    above Sigma_c inside ``window``, in increasing Sigma; and the sizes kept (those with 2 or more points)."""
    Ls, sigma, rate, var = (np.asarray(v, float) for v in (Ls, sigma, rate, var_log_rate))
    curves, kept = [], []
    use = flow_curve_mask(Ls, sigma, rate, sigma_c, window)
    for L in np.unique(Ls):
        m = (Ls == L) & use
        if m.sum() < 2:
            continue
        o = np.argsort(sigma[m])
        x, y = np.log(sigma[m] - sigma_c)[o], np.log(rate[m])[o]
        f = col._interpolant(x, y, interp)
        if f is not None:  # the shift back into unscaled X can land a rounding error outside [x0, x1]: clip
            f = (lambda g, a, b: (lambda t: g(np.clip(t, a, b))))(f, x[0], x[-1])
        curves.append((x, y, var[m][o], f))
        kept.append(L)
    return curves, np.array(kept)


def flow_collapse_quality(curves, logL: np.ndarray, beta: float, nu: float) -> float:
    """chi^2 per overlapping point of gamma_dot L^(beta/nu) against (Sigma - Sigma_c) L^(1/nu).

    In (X, Y) = (log dx + log L / nu, log gamma_dot + beta/nu log L) this is ``collapse_quality`` with
    d_f = -1/nu and tau = -beta (X = x - d_f log L, Y = y + d_f tau log L): one implementation of the
    pairwise comparison serves both collapses."""
    return col.collapse_quality(curves, logL, -1.0 / nu, -beta)


def _check_inside(name, value, rng):
    span = rng[1] - rng[0]
    if value <= rng[0] + 1e-3 * span or value >= rng[1] - 1e-3 * span:
        raise AnalysisError(f"flow-curve collapse: the best {name} = {value:.3g} lies on the edge of the search "
                            f"range [{rng[0]:g}, {rng[1]:g}]; the curves do not constrain it")


def fit_flow_collapse(Ls, sigma, rate, var_log_rate, sigma_c: float | None, nu: float | None,
                      window: Window = Window(), start: tuple | None = None) -> dict:
    """beta (and nu, Sigma_c when None) collapsing the flow curves of several sizes.

    ``Ls``, ``sigma``, ``rate``, ``var_log_rate``: one entry per flow point. With nu and Sigma_c given only
    beta is fitted (grid, then bounded Brent around the best grid point); otherwise Nelder-Mead over
    (beta, nu, Sigma_c) from the best points of a grid (Sigma_c below the lowest flowing point).
    ``start``: (beta, nu, Sigma_c) of the point estimate, for bootstrap replicates."""
    sigma = np.asarray(sigma, float)
    if np.unique(np.asarray(Ls)).size < 2:
        raise AnalysisError(f"flow-curve collapse: flow points at one size only (L = "
                            f"{sorted(set(int(v) for v in np.asarray(Ls)))}); it needs 2 or more")

    def quality(b, n, s):
        curves, kept = flow_curves(Ls, sigma, rate, var_log_rate, s, window)
        if len(curves) < 2:
            return col._BAD
        return flow_collapse_quality(curves, np.log(kept), b, n)

    if sigma_c is not None and nu is not None:
        curves, kept = flow_curves(Ls, sigma, rate, var_log_rate, sigma_c, window)
        if len(curves) < 2:
            raise AnalysisError(f"flow-curve collapse: fewer than 2 sizes have 2 or more flow points with "
                                f"Sigma - Sigma_c in {window} above Sigma_c = {sigma_c:.4g}")
        f = lambda b: flow_collapse_quality(curves, np.log(kept), b, nu)  # noqa: E731
        grid = np.linspace(*BETA_RANGE, 117)

        def around(b0, step):
            lo, hi = max(BETA_RANGE[0], b0 - step), min(BETA_RANGE[1], b0 + step)
            res = minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"xatol": 1e-5})
            at_lo = lo > BETA_RANGE[0] and res.x <= lo + 1e-3 * step
            at_hi = hi < BETA_RANGE[1] and res.x >= hi - 1e-3 * step
            return res, not (at_lo or at_hi)

        r, inner = (None, False) if start is None else around(start[0], 0.25)
        if not inner:  # no start (the point estimate), or a replicate's minimum beyond its bracket: the grid
            r, _ = around(grid[int(np.argmin([f(b) for b in grid]))], grid[1] - grid[0])
        beta, q, nu_f, sc_f = float(r.x), float(r.fun), float(nu), float(sigma_c)
        n_points = sum(c[0].size for c in curves)
    else:
        s_min = float(sigma.min())
        if start is None:
            sc_grid = [sigma_c] if sigma_c is not None else s_min - np.geomspace(1e-3, 0.2, 12)
            nu_grid = [nu] if nu is not None else np.linspace(0.5, 3.0, 11)
            grid = [(b, n, s) for b in np.linspace(0.5, 4.0, 15) for n in nu_grid for s in sc_grid]
            vals = np.array([quality(*g) for g in grid])
            starts = [grid[i] for i in np.argsort(vals)[:3]]
        else:
            starts = [start]
        free = [True, nu is None, sigma_c is None]

        def unpack(p):
            it = iter(p)
            b = next(it)
            n = next(it) if free[1] else nu
            s = next(it) if free[2] else sigma_c
            return b, n, s

        def cost(p):
            b, n, s = unpack(p)
            if not (BETA_RANGE[0] < b < BETA_RANGE[1] and NU_RANGE[0] < n < NU_RANGE[1]):
                return col._BAD
            return quality(b, n, s)

        best = None
        for s0 in starts:
            p0 = [v for v, fr in zip(s0, free) if fr]
            r = minimize(cost, np.asarray(p0, float), method="Nelder-Mead",
                         options={"xatol": 1e-5, "fatol": 1e-7, "maxiter": 4000})
            if best is None or r.fun < best.fun:
                best = r
        beta, nu_f, sc_f = map(float, unpack(best.x))
        q = float(best.fun)
        if nu is None:
            _check_inside("nu", nu_f, NU_RANGE)
        curves, _ = flow_curves(Ls, sigma, rate, var_log_rate, sc_f, window)
        n_points = sum(c[0].size for c in curves)
    _check_inside("beta", beta, BETA_RANGE)
    if q >= col._BAD:
        raise AnalysisError("flow-curve collapse: the rescaled curves of different L do not overlap for any "
                            f"trial beta (fewer than {col.MIN_OVERLAP} overlapping points)")
    return {"beta": beta, "nu": nu_f, "sigma_c": sc_f, "quality": q, "n_points": n_points}


def fit_herschel_bulkley(sigma, rate, sigma_c: float | None, window: Window = Window()) -> dict:
    """gamma_dot = A (Sigma - Sigma_c)^beta by least squares in log-log.

    ``sigma_c`` None: fitted too (3 parameters, needs >= 4 points). ``window`` on Sigma - Sigma_c."""
    sigma, rate = np.asarray(sigma, float), np.asarray(rate, float)
    if sigma_c is not None:
        dx = sigma - sigma_c
        ok = (dx > 0) & (rate > 0) & np.isfinite(rate)
        if window.lo is not None:
            ok &= dx >= window.lo
        if window.hi is not None:
            ok &= dx <= window.hi
        if ok.sum() < 2:
            raise AnalysisError(f"beta: {int(ok.sum())} flow-curve point(s) with Sigma - Sigma_c in "
                                f"{window} and Sigma > Sigma_c = {sigma_c:.4g} (need 2); points at Sigma = "
                                f"{np.round(sigma, 4).tolist()}")
        beta, la = np.polyfit(np.log(dx[ok]), np.log(rate[ok]), 1)
        return {"beta": float(beta), "A": math.exp(la), "sigma_c": float(sigma_c), "n": int(ok.sum()),
                "used": [float(dx[ok].min()), float(dx[ok].max())]}
    ok = (rate > 0) & np.isfinite(rate)
    if ok.sum() < 4:
        raise AnalysisError(f"beta with Sigma_c free: {int(ok.sum())} flowing points, need at least 4")
    s, r = sigma[ok], rate[ok]

    def cost(p):
        sigma_c_fit, beta, la = p
        dx = s - sigma_c_fit
        if np.any(dx <= 0):
            return 1e10 + float(np.sum(np.maximum(-dx, 0)))
        return float(np.sum((np.log(r) - la - beta * np.log(dx)) ** 2))

    best = None
    for frac in (0.5, 0.9, 0.99):
        sigma_c_start = s.min() - (1 - frac) * (s.max() - s.min()) - 1e-3
        b0, la0 = np.polyfit(np.log(s - sigma_c_start), np.log(r), 1)
        res = minimize(cost, [sigma_c_start, b0, la0], method="Nelder-Mead", options={"xatol": 1e-8, "fatol": 1e-12,
                                                                            "maxiter": 4000})
        if best is None or res.fun < best.fun:
            best = res
    sigma_c_fit, beta, la = map(float, best.x)
    return {"beta": beta, "A": math.exp(la), "sigma_c": sigma_c_fit, "n": int(ok.sum()),
            "used": [float(s.min() - sigma_c_fit), float(s.max() - sigma_c_fit)]}
