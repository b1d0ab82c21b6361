"""The cut-off of rho(X, L) read at fixed levels: where X^tau rho(X) has fallen to a fraction of its peak.

With rho(X, L) = X^-tau f(X / L^d_f), X^tau rho(X, L) = f(X / L^d_f): the same curve at every L, stretched
along X by L^d_f. Every feature of it then moves as L^d_f, and so does X_q, where the curve has fallen to
q times its peak, whatever q. If the curve changes shape with L, X_q moves with a slope that depends on q,
and the ratio of two levels (the width of the cut-off, X_0.01 / X_0.5) moves with L: that is the test of
one-parameter scaling (:func:`level_estimates`, ``shape``).

Two bands of levels, each read as one horizontal collapse of the curve (common exponent, one offset per
level, least squares in log X, i.e. the mean of the band's per-level slopes): the shoulder (the curve from
0.7 to 0.3 of its peak) and the far tail (0.1 to 0.01). A chi2 collapse over every bin (:mod:`.collapse`) is
weighted by the counts, so it reads mostly the shoulder.
"""
from __future__ import annotations

import math

import numpy as np

from ..common import AnalysisError, geometric_centres
from .bootstrap import Estimate, Resampler
from .fits import line_chi2_dof

#: The levels of the cut-off, as fractions of the peak of X^tau rho(X), and their names in the rows.
LEVELS = {"1/2": 0.5, "1/e": math.exp(-1.0), "0.1": 0.1, "0.01": 0.01}
#: The bands read as horizontal collapses: five levels each, geometric between the ends.
BANDS = {"shoulder": (0.7, 0.3), "far tail": (0.1, 0.01)}
BAND_POINTS = 5
#: The width of the cut-off whose drift with L is the shape test: the far level over the near one.
SHAPE_LEVELS = ("0.01", "1/2")


def band_levels(band: str) -> np.ndarray:
    hi, lo = BANDS[band]
    return np.geomspace(hi, lo, BAND_POINTS)


def scaled_curve(counts: np.ndarray, edges: np.ndarray, tau: float, x_min: float) -> tuple[np.ndarray, np.ndarray]:
    """(log X, X^tau rho(X)) on the bins with X >= ``x_min`` (their geometric centres), from one histogram
    with under- and overflow bins."""
    counts = np.asarray(counts, float)
    total = counts.sum()
    if not total > 0:
        raise AnalysisError("cut-off levels: an empty histogram")
    c = geometric_centres(edges)
    dens = counts[1:-1] / (total * np.diff(edges))
    keep = c >= x_min
    return np.log(c[keep]), c[keep] ** tau * dens[keep]


def crossings(logx: np.ndarray, y: np.ndarray, fractions) -> np.ndarray:
    """log X where ``y`` first falls below each fraction of its peak, on the large-X side of the peak,
    interpolated linearly in (log X, log y) between the last bin above and the first below."""
    if y.size < 3:
        raise AnalysisError("cut-off levels: fewer than 3 bins above the lower end")
    # the peak of a plateau is the largest of its noisy bins: read it on the mean of three neighbours
    smooth = np.convolve(y, np.ones(3) / 3, mode="same")
    smooth[[0, -1]] = y[[0, -1]]
    p = int(np.argmax(smooth))
    peak = smooth[p]
    out = []
    for q in np.atleast_1d(fractions):
        t = q * peak
        below = np.nonzero(y[p:] < t)[0]
        if below.size == 0:
            raise AnalysisError(f"cut-off levels: X^tau rho(X) does not fall to {q:.3g} of its peak within the "
                                f"histogram (its last bin is at X = {math.exp(logx[-1]):.3g})")
        j = p + int(below[0])
        y0, y1 = y[j - 1], y[j]
        # the cut-off falls by a decade or more between bins far out: interpolate log y, which is smooth
        # there (linear in y would place the level at the wrong fraction of the bin, differently at each L);
        # an empty bin below the level leaves only the linear form
        f = (math.log(y0 / t) / math.log(y0 / y1)) if y1 > 0 else (y0 - t) / (y0 - y1)
        out.append(logx[j - 1] + f * (logx[j] - logx[j - 1]))
    return np.array(out)


def _slope(logL: np.ndarray, y: np.ndarray) -> float:
    return float(np.polyfit(logL, y, 1)[0])


def level_positions(hists: list[np.ndarray], edges: list[np.ndarray], tau: float, x_min: float) -> dict:
    """Per level name (and per band level, "shoulder:i"), log X_q at each L (summed histograms)."""
    names = list(LEVELS) + [f"{b}:{i}" for b in BANDS for i in range(BAND_POINTS)]
    qs = list(LEVELS.values()) + [q for b in BANDS for q in band_levels(b)]
    per_L = [crossings(*scaled_curve(h, e, tau, x_min), qs) for h, e in zip(hists, edges)]
    return {n: np.array([p[i] for p in per_L]) for i, n in enumerate(names)}


def exponents_from_positions(pos: dict, logL: np.ndarray) -> dict:
    """The exponent of every level and band, over all sizes and by consecutive pair, and the shape test
    (the slope of log(X_far / X_near) against log L): flat {key: value}, keys "<name>" and "<name>@<i>"
    (pair i), "shape" and "shape@<i>"."""
    out = {}
    pairs = [(i, i + 1) for i in range(logL.size - 1)]

    def put(name, slope_all, pair_slope):
        out[name] = slope_all
        for i, (a, b) in enumerate(pairs):
            out[f"{name}@{i}"] = pair_slope(a, b)
    # a band's slope (the mean of its levels' slopes) is the slope of its levels' mean position
    ys = {n: pos[n] for n in LEVELS}
    ys.update({band: np.mean([pos[f"{band}:{i}"] for i in range(BAND_POINTS)], axis=0) for band in BANDS})
    far, near = SHAPE_LEVELS
    ys["shape"] = pos[far] - pos[near]
    for n, y in ys.items():
        put(n, _slope(logL, y), lambda a, b, y=y: (y[b] - y[a]) / (logL[b] - logL[a]))
        for i in range(logL.size):
            out[f"{n}#{i}"] = float(y[i])
    return out


def _widen_by_line_fit(e: Estimate, got: dict, key: str, logL: np.ndarray) -> None:
    """The bootstrap sees the counting noise of each L's position, not how far the positions miss a line
    (the interpolation between log bins moves a level by up to a fraction of a bin, differently at each L):
    the chi2/dof of the line with the bootstrap errors widens the interval (Estimate.apply_scale_factor), as
    for the moment ratios. Its per-L positions and errors are kept in ``extra``."""
    y = np.array([got[f"{key}#{i}"].value for i in range(logL.size)])
    sy = []
    for i in range(logL.size):
        r = got[f"{key}#{i}"].replicates
        r = r[np.isfinite(r)]
        sy.append(float(np.std(r, ddof=1)) if r.size > 1 else math.nan)
    e.apply_scale_factor("chi2/dof", line_chi2_dof(logL, y, np.array(sy)))
    e.extra.update({"log_position": y, "log_position_err": np.array(sy)})


def _values(d: dict, layout: list) -> list:
    return [d[k] for k in layout]


def level_estimates(hists: list[np.ndarray], edges: list[np.ndarray], Ls, tau: Estimate, x_min: float,
                    resampler: Resampler, keys: list[str], name: str, what: str) -> tuple[dict, dict]:
    """The exponent at every level and band (Estimates named ``name``), and the shape test (a dict), from
    the per-realisation histograms ``hists`` (one (n_real, bins + 2) array per L, sorted by L).

    One bootstrap over realisations for all of them (shared replicates, so differences between levels keep
    their correlations), with tau paired: replicate r uses tau's replicate r, which carries tau's interval
    into every level. Each estimate's extra holds its value by consecutive size pair, with intervals, and
    the exponent at tau's ends (``tau_moved``)."""
    Ls = np.asarray(Ls, float)
    if np.unique(Ls).size < 3:
        raise AnalysisError(f"cut-off levels need 3 or more sizes for a slope and its test, got L = "
                            f"{sorted(set(int(v) for v in Ls))}")
    if np.unique(Ls).size != Ls.size or np.any(np.diff(Ls) <= 0):
        raise AnalysisError(f"cut-off levels need one histogram per size, sorted by L, got L = "
                            f"{[int(v) for v in Ls]}")
    logL = np.log(Ls)
    edges = [np.asarray(e, float) for e in edges]

    def compute(idx, t):
        pos = level_positions([h[i].sum(axis=0) for h, i in zip(hists, idx)], edges, t, x_min)
        return exponents_from_positions(pos, logL)

    full = [np.arange(h.shape[0]) for h in hists]
    layout = list(compute(full, tau.value))
    groups = list(zip(keys, [h.shape[0] for h in hists]))
    src = "L = " + ",".join(str(int(v)) for v in Ls)
    reps = resampler.run(tuple(layout), lambda idx, t: _values(compute(idx, t), layout), groups,
                         paired=[tau], source=src)
    got = dict(zip(layout, reps))
    at_tau = {}
    for label, t in (("tau lo", tau.lo), ("tau hi", tau.hi)):
        try:
            at_tau[f"{label} = {t:.4g}"] = compute(full, t)
        except AnalysisError as exc:
            at_tau[f"{label} = {t:.4g}"] = str(exc)
    pairs = [[float(Ls[i]), float(Ls[i + 1])] for i in range(Ls.size - 1)]

    def by_pair(key):
        return [{"L": p, "value": got[f"{key}@{i}"].value, "ci": [got[f"{key}@{i}"].lo, got[f"{key}@{i}"].hi]}
                for i, p in enumerate(pairs)]
    out = {}
    for key in list(LEVELS) + list(BANDS):
        e = got[key]
        e.name = name
        if key in LEVELS:
            e.method = f"{what}_{key}: where {what}^tau rho({what}) falls to {key} of its peak, ~ L^{name}"
            e.extra["from"] = f"level {key}"
        else:
            hi, lo = BANDS[key]
            e.method = (f"collapse of the {key} alone: {what}^tau rho({what}) aligned along log {what} on the "
                        f"levels {hi:g} to {lo:g} of its peak, ~ L^{name}")
            e.extra["from"] = f"{key} collapse"
        e.window = {what: [x_min, None], "L": [float(Ls.min()), float(Ls.max())]}
        _widen_by_line_fit(e, got, key, logL)
        e.extra.update({"level": key, "tau": tau.value, "by_pair": by_pair(key),
                        "tau_moved": {k: (v[key] if isinstance(v, dict) else v) for k, v in at_tau.items()}})
        out[key] = e
    s = got["shape"]
    _widen_by_line_fit(s, got, "shape", logL)
    far, near = SHAPE_LEVELS
    shape = {"width": f"{what}_{far} / {what}_{near}", "L": Ls.tolist(),
             "log_width": [got[f"shape#{i}"].value for i in range(Ls.size)],
             "log_width_ci": [[got[f"shape#{i}"].lo, got[f"shape#{i}"].hi] for i in range(Ls.size)],
             "slope": s.value, "slope_ci": [s.lo, s.hi], "gof": s.gof, "by_pair": by_pair("shape"),
             "confidence": s.confidence,
             "drifts": not (s.lo <= 0.0 <= s.hi)}
    return out, shape
