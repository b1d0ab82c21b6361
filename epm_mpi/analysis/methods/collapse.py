"""Finite-size scaling collapses of rho(S, L) and rho(T, L), point estimate and bootstrap.

Collapse of a size distribution (S, or T with z in place of d_f):
rho(S, L) = S^-tau f(S / L^d_f), i.e. L^(d_f tau) rho(S, L) = g(S / L^d_f).
Each histogram gives points (X, Y) = (log(S/L^d_f), log rho + d_f tau log L)
with error 1/sqrt(count) on Y (Poisson, relative). The quality of a trial
(d_f, tau) is the mean, over every ordered pair of curves (i, j) and every
point of j inside the X-range of i, of (Y_j - Y_i(X_j))^2 / (var_j + var_i),
with Y_i interpolated linearly in (X, Y) between neighbouring points of i
(a chi^2 per overlapping point: about 1 for a collapse within errors).
It is minimised with Nelder-Mead from the best point of a coarse grid.
"""
from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator
from scipy.optimize import minimize

from ..common import AnalysisError, Window, geometric_centres
from .bootstrap import Estimate, Resampler

MIN_COUNT = 5          # bins with fewer counts are left out of a collapse
MIN_OVERLAP = 5        # overlapping points needed for a quality value
_BAD = 1e6
#: Interpolation of one curve at another's points, in (log S, log rho): "linear" (default), "pchip"
#: or "cubic". Linear interpolation of the curved cut-off region biases d_f low by ~1% at 10 bins
#: per decade (synthetic test: 1.283 +- 0.007 for 1.300); pchip / cubic reduce the bias only
#: partly (1.285 / 1.292) and double the scatter (0.014), noisy points being interpolated too.
INTERP = "linear"


def _interpolant(x, y, kind):
    if kind == "linear" or x.size < 3:
        return None
    if kind == "pchip":
        return PchipInterpolator(x, y, extrapolate=False)
    if kind == "cubic":
        return CubicSpline(x, y, extrapolate=False)
    raise AnalysisError(f"collapse interpolation {kind!r} is not one of linear, pchip, cubic")


# --- collapse of size distributions ----------------------------------------------------------

def _edges_list(edges, n: int, what: str) -> list[np.ndarray]:
    """One edge array per L (the S edges of a scene depend on N)."""
    if isinstance(edges, np.ndarray) and edges.ndim == 1:
        return [edges] * n
    edges = [np.asarray(e, float) for e in edges]
    if len(edges) != n:
        raise AnalysisError(f"collapse of rho({what}): {len(edges)} edge arrays for {n} histograms")
    return edges


def _curves(hists: list[np.ndarray], edges, window: Window, min_count: int, interp: str = INTERP):
    """Per L: (log centre, log density, variance of log density, interpolant of log density)."""
    lo = -np.inf if window.lo is None else window.lo
    hi = np.inf if window.hi is None else window.hi
    out = []
    for h, e in zip(hists, _edges_list(edges, len(hists), "")):
        centres = geometric_centres(e)
        widths = np.diff(e)
        h = np.asarray(h, float)
        if h.size != e.size + 1:
            raise AnalysisError(f"histogram with {h.size} entries does not match {e.size} edges "
                                f"(+ underflow and overflow)")
        tot = h.sum()
        if tot <= 0:
            out.append(None)
            continue
        c = h[1:-1]
        ok = (c >= min_count) & (centres >= lo) & (centres <= hi)
        x, y = np.log(centres[ok]), np.log(c[ok] / (tot * widths[ok]))
        out.append((x, y, 1.0 / c[ok], _interpolant(x, y, interp)))
    return out


def collapse_quality(curves, logL: np.ndarray, d_f: float, tau: float) -> float:
    """Mean chi^2 per overlapping point of the collapse at (d_f, tau) (see module doc)."""
    shifted = []
    for c, lL in zip(curves, logL):
        x, y, v = c[:3]
        shifted.append((x - d_f * lL, y + d_f * tau * lL, v, d_f * lL, d_f * tau * lL, c[3] if len(c) > 3 else None))
    total, npts = 0.0, 0
    for i, (xi, yi, vi, dxi, dyi, fi) in enumerate(shifted):
        if xi.size < 2:
            continue
        for j, (xj, yj, vj, _, _, _) in enumerate(shifted):
            if i == j:
                continue
            m = (xj >= xi[0]) & (xj <= xi[-1])
            if not m.any():
                continue
            # curve i at the scaled positions of j's points: the interpolant is built once on the
            # unscaled curve (scaling only shifts X and Y).
            yint = fi(xj[m] + dxi) + dyi if fi is not None else np.interp(xj[m], xi, yi)
            vint = np.interp(xj[m], xi, vi)
            total += float(np.sum((yj[m] - yint) ** 2 / (vj[m] + vint)))
            npts += int(m.sum())
    if npts < MIN_OVERLAP:
        return _BAD
    return total / npts


def _check_inside(what, name, value, rng):
    span = rng[1] - rng[0]
    if value <= rng[0] + 1e-3 * span or value >= rng[1] - 1e-3 * span:
        raise AnalysisError(f"collapse of rho({what}, L): the best {name} = {value:.3g} lies on the edge of the "
                            f"search range [{rng[0]:g}, {rng[1]:g}]; the data do not constrain the collapse "
                            f"(too few sizes or avalanches, or a window without the cut-off)")


def fit_collapse(hists: list[np.ndarray], edges, Ls, window: Window = Window(),
                 min_count: int = MIN_COUNT, tau: float | None = None, start: tuple | None = None,
                 d_range: tuple = (0.3, 4.0), tau_range: tuple = (0.8, 3.0), what: str = "S",
                 interp: str = INTERP) -> dict:
    """Best (d_f, tau) collapsing the summed histograms ``hists`` (one per L, with under/overflow).

    ``edges``: one array shared by all L, or a list with one array per L.
    ``tau`` fixed: only d_f is fitted. ``start``: skip the grid and start Nelder-Mead there."""
    Ls = np.asarray(Ls, float)
    if len(hists) != Ls.size:
        raise AnalysisError(f"collapse of rho({what}): {len(hists)} histograms for {Ls.size} sizes")
    if np.unique(Ls).size < 2:
        raise AnalysisError(f"collapse of rho({what}, L) needs at least 2 distinct L, got L = "
                            f"{sorted(set(int(v) for v in Ls))}")
    curves = _curves(hists, edges, window, min_count, interp)
    for c, L in zip(curves, Ls):
        if c is None:
            raise AnalysisError(f"collapse of rho({what}, L): the histogram at L = {int(L)} is empty")
        if c[0].size < 2:
            raise AnalysisError(f"collapse of rho({what}, L): at L = {int(L)} fewer than 2 bins have >= "
                                f"{min_count} counts inside the window {window}")
    logL = np.log(Ls)
    nm = {"xatol": 1e-4, "fatol": 1e-6, "maxiter": 2000}
    if tau is None:
        f = lambda p: collapse_quality(curves, logL, p[0], p[1])  # noqa: E731
        if start is None:
            # The quality is piecewise smooth (points enter and leave the overlaps): start
            # Nelder-Mead from the best few grid points and keep the best end point.
            grid = [(a, t) for a in np.linspace(*d_range, 38) for t in np.linspace(*tau_range, 23)]
            vals = np.array([f(g) for g in grid])
            starts = [grid[i] for i in np.argsort(vals)[:4]]
        else:
            starts = [start]
        r = min((minimize(f, np.asarray(s0, float), method="Nelder-Mead", options=nm,
                          bounds=[d_range, tau_range]) for s0 in starts), key=lambda res: res.fun)
        d_f, tau_f = map(float, r.x)
        _check_inside(what, "tau", tau_f, tau_range)
    else:
        f = lambda p: collapse_quality(curves, logL, p[0], tau)  # noqa: E731
        if start is None:
            start = (min(np.linspace(*d_range, 75), key=lambda a: f((a,))),)
        r = minimize(f, np.asarray(start[:1], float), method="Nelder-Mead", options=nm, bounds=[d_range])
        d_f, tau_f = float(r.x[0]), float(tau)
    _check_inside(what, "d_f" if what == "S" else "z", d_f, d_range)
    q = float(r.fun)
    if q >= _BAD:
        raise AnalysisError(f"collapse of rho({what}, L): the curves of different L do not overlap for any "
                            f"trial exponent (fewer than {MIN_OVERLAP} overlapping points)")
    return {"exponent": d_f, "tau": tau_f, "quality": q,
            "window": [window.lo, window.hi], "min_count": min_count}


def collapse_estimate(hists: list[np.ndarray], edges, Ls, resampler: Resampler, keys: list[str],
                      window: Window = Window(), min_count: int = MIN_COUNT, tau: float | None = None,
                      what: str = "S", names: tuple = ("d_f", "tau_collapse")) -> list[Estimate]:
    """Bootstrapped collapse of per-realisation histograms ``hists`` (list over L of (n_real, bins))."""
    hists = [np.asarray(h, float) for h in hists]
    point = fit_collapse([h.sum(axis=0) for h in hists], edges, Ls, window, min_count, tau, what=what)
    start = (point["exponent"], point["tau"])

    def stat(idx):
        p = fit_collapse([h[i].sum(axis=0) for h, i in zip(hists, idx)], edges, Ls, window, min_count, tau,
                         start=start, what=what)
        return p["exponent"], p["tau"]

    sym = "d_f" if what == "S" else "z"
    ests = resampler.run(names, stat, list(zip(keys, [h.shape[0] for h in hists])),
                         method=f"collapse L^({sym} tau) rho({what},L) vs {what}/L^{sym}, "
                                f"min chi2/pt = {point['quality']:.3g}" + ("" if tau is None else ", tau fixed"),
                         window={what: [window.lo, window.hi], "min_count": min_count},
                         source="L = " + ",".join(str(int(v)) for v in Ls))
    for e in ests:
        e.extra["quality"] = point["quality"]
    return ests


def collapse_estimate_tau_fixed(hists: list[np.ndarray], edges, Ls, resampler: Resampler, keys: list[str],
                                tau: Estimate, window: Window = Window(), min_count: int = MIN_COUNT,
                                what: str = "S", name: str = "d_f") -> Estimate:
    """d_f (or z) of the collapse L^(d_f tau) rho(S, L) vs S / L^d_f with tau fixed to the estimate ``tau``
    (the paper takes it from fixed stress at Sigma_c); only the cut-off exponent is fitted.

    Bootstrap: replicate r resamples the realisations of every histogram *and* takes replicate r of
    ``tau`` (``Resampler.run(paired=...)``), so the interval carries the uncertainty of tau. The chi^2 per
    overlapping point at the point estimate is ``extra['quality']``; the caller decides on refusal."""
    hists = [np.asarray(h, float) for h in hists]
    point = fit_collapse([h.sum(axis=0) for h in hists], edges, Ls, window, min_count, tau=tau.value, what=what)
    start = (point["exponent"],)

    def stat(idx, tau_r):
        return fit_collapse([h[i].sum(axis=0) for h, i in zip(hists, idx)], edges, Ls, window, min_count,
                            tau=tau_r, start=start, what=what)["exponent"]

    e = resampler.run(name, stat, list(zip(keys, [h.shape[0] for h in hists])), paired=[tau],
                      method=f"collapse L^({name} tau) rho({what},L) vs {what}/L^{name}, tau fixed to "
                             f"{tau.value:.4g} [{tau.lo:.4g}, {tau.hi:.4g}] (replicate by replicate), "
                             f"min chi2/pt = {point['quality']:.3g}",
                      window={what: [window.lo, window.hi], "min_count": min_count},
                      source="L = " + ",".join(str(int(v)) for v in Ls))
    e.extra.update({"quality": point["quality"], "tau_fixed": tau.value, "tau_fixed_ci": [tau.lo, tau.hi]})
    return e
