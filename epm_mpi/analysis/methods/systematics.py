"""Systematic intervals of an exponent fitted over several sizes (collapses, beta near Sigma_c).

With millions of avalanches the chi^2 of one global collapse measures the corrections to scaling, not the
uncertainty of the exponent (2D d_f: chi^2 per point 127 at d_f = 1.09, where the moment ratios give 1.08
and 1.12). What limits such an exponent is how it moves with the sizes and the window it is fitted on.
The rule (docs/analysis.md, "Systematic intervals"; fixed before it was computed on a table, its
convergence test changed once after, for synthetic cases, as said there):

1. Fit the exponent on the full set of sizes at the row's window (the row's value), on every consecutive
   pair (L_k, L_k+1) (the pairwise values p_1 .. p_m, m = n - 1), on the set without the smallest size and
   without the largest, and on the full set with the window scanned (``scan``: e.g. the lower end of a
   collapse window halved and doubled, the upper end of an HB window x0.7 and x1.4).
2. The systematic interval is the range of every value that could be fitted, extended beyond the largest
   pair by its last step |p_m - p_m-1| in the direction the pairs drift: the correction the largest pair
   still carries is at most that step when the steps shrink by half or more per step (a correction
   L^-omega with omega >= 1 between sizes a factor 2 apart).
3. Accepted when the interval is stated and the pairs converge: with 3 or more pairs, the last step is at
   most half the first (the convergence step 2 assumes), to within twice the combined statistical error of
   the two steps (each pair's
   error from ``PAIR_REPLICATES`` = 20 Poisson replicates of its histograms, or the errors of its flow
   points); with 2 pairs (3 sizes) one step cannot show convergence: accepted, "convergence untested".
   And the full-set value must lie within the range of the pairs (each +- two errors, + ``noise``, the
   row's statistical half-width): outside, the global fit is no compromise of the sizes it pools.
4. Refused, with the reason, when a consecutive pair cannot be fitted, when the steps grow, when the full
   set lies outside its pairs, or with fewer than 3 sizes (no pair to compare: the interval is the window
   scan alone and is stated, but nothing says the exponent has stopped moving with L).

The bootstrap interval and chi^2 stay beside (the row's ``extra``); the row's interval is the hull of the
systematic interval and the bootstrap interval before its chi^2 widening.

Why not the quality function of Houdayer and Hartmann (J. Phys. A 2004; the ``fssa`` package) and its
error rule (the range of the exponent over which the quality S, a chi^2 per point, rises by 1 above its
minimum): our collapse quality is that S (pairs of curves instead of a master curve); its minimum here is
26 to 250, and the S_min + 1 range measures the curvature of a minimum set by corrections to scaling,
not their size: on synthetic data with a correction (1 + a L^-omega) it does not cover the true d_f
(tests/test_systematics.py). :func:`quality_interval` computes it; the rows carry it in
``extra["quality_interval"]`` for comparison.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..common import AnalysisError

RULE = ("spread over consecutive size pairs, without the smallest, without the largest and the window scan, "
        "extended by the last pairwise step in the direction of the drift; accepted when the last pairwise step "
        "is at most half the first (within twice their errors) and the full set lies within its pairs")


@dataclass
class Systematic:
    """The spread of one exponent over size subsets and a window scan, and the verdict of the rule."""

    value: float
    lo: float
    hi: float
    pairs: list = field(default_factory=list)     # [(L1, L2, value or "no fit (...)")] in increasing L
    subsets: dict = field(default_factory=dict)   # "without L=..": value or "no fit (...)"
    scan: dict = field(default_factory=dict)      # scan name: value or "no fit (...)"
    accepted: bool = False
    reason: str = ""                              # why refused, or the note of an accepted one
    pair_errors: list = field(default_factory=list)  # statistical standard error of each pair's value

    def as_dict(self) -> dict:
        return {"interval": [self.lo, self.hi], "pairs": [[a, b, v] for a, b, v in self.pairs],
                "pair_errors": list(self.pair_errors),
                "subsets": dict(self.subsets), "scan": dict(self.scan), "accepted": self.accepted,
                "reason": self.reason, "rule": RULE}


def _try(fit, *args):
    try:
        v = float(fit(*args))
    except AnalysisError as exc:
        return f"no fit ({exc})"
    return v if math.isfinite(v) else "no fit (not finite)"


def systematic_interval(fit: Callable, Ls, value: float, noise: float, scan: dict | None = None,
                        fit_err: Callable | None = None) -> Systematic:
    """The rule of the module docstring. ``fit(sizes, scan_key)`` fits the exponent on the tuple of sizes
    ``sizes`` (scan_key None: the row's window; else a key of ``scan``) and raises AnalysisError when it
    cannot; ``value``: the full-set fit at the row's window; ``noise``: the row's statistical half-width;
    ``fit_err(sizes, value)``: the statistical standard error of the fit on ``sizes`` (None: ``noise``
    stands for every pair's)."""
    Ls = sorted({int(v) for v in Ls})
    n = len(Ls)
    out = Systematic(value=float(value), lo=float(value), hi=float(value))
    for key in scan or {}:
        out.scan[key] = _try(fit, tuple(Ls), key)
    if n >= 2:
        out.pairs = [(a, b, _try(fit, (a, b), None)) for a, b in zip(Ls[:-1], Ls[1:])]
    if n >= 4:  # with 3 sizes these are the two pairs
        out.subsets = {f"without L={Ls[0]}": _try(fit, tuple(Ls[1:]), None),
                       f"without L={Ls[-1]}": _try(fit, tuple(Ls[:-1]), None)}
    vals = [value] + [v for v in (*[p[2] for p in out.pairs], *out.subsets.values(), *out.scan.values())
                      if isinstance(v, float)]
    out.lo, out.hi = float(min(vals)), float(max(vals))
    if n < 3:
        out.reason = (f"{n} size{'s' if n != 1 else ''} (L = {','.join(map(str, Ls))}): no pair of sizes to "
                      f"compare with another, so nothing says the exponent has stopped moving with L (the "
                      f"interval is the window scan alone); add a size")
        return out
    bad = [(a, b, v) for a, b, v in out.pairs if not isinstance(v, float)]
    if bad:
        a, b, v = bad[0]
        out.reason = f"the pair L = {a},{b} gives {v}: the sizes cannot be compared"
        return out
    p = [v for _, _, v in out.pairs]
    err = []
    for a, b, v in out.pairs:
        e = _try(fit_err, (a, b), v) if fit_err is not None else noise
        err.append(e if isinstance(e, float) else noise)
    out.pair_errors = err
    steps = np.diff(p)
    last = float(steps[-1])
    if last > 0:
        out.hi = max(out.hi, p[-1] + abs(last))
    else:
        out.lo = min(out.lo, p[-1] - abs(last))
    pair_text = ", ".join(f"{v:.4g} ± {e:.2g} (L={a},{b})" for (a, b, v), e in zip(out.pairs, err))
    if len(steps) >= 2:
        # the steps' own statistical errors: a step whose growth is within them is noise, not divergence
        s_first, s_last = math.hypot(err[0], err[1]), math.hypot(err[-2], err[-1])
        allow = 2 * math.hypot(s_first, s_last)
        if abs(last) - 0.5 * abs(steps[0]) > allow:
            out.reason = (f"the pairwise values do not converge with L: {pair_text}; the last step {last:+.3g} is "
                          f"not half the first {steps[0]:+.3g} or less, to within twice their errors ({allow:.2g})")
            return out
    lo_p = min(v - 2 * e for v, e in zip(p, err))
    hi_p = max(v + 2 * e for v, e in zip(p, err))
    if not lo_p - noise <= value <= hi_p + noise:
        out.reason = (f"the full set ({value:.4g}) lies outside the range of its pairs ({pair_text}, two errors "
                      f"each): the global fit is no compromise of the sizes it pools")
        return out
    out.accepted = True
    out.reason = (f"pairs {pair_text}" + ("; convergence untested (3 sizes: one step)" if len(steps) < 2
                                          else "; the last step is at most half the first"))
    return out


def quality_interval(quality: Callable[[float], float], value: float, step: float, rise: float = 1.0,
                     max_steps: int = 400) -> tuple[float, float]:
    """Houdayer-Hartmann's error rule: the range of the exponent around its minimum ``value`` over which
    ``quality`` (a chi^2 per point) stays below its minimum + ``rise``, walked in steps of ``step`` and
    refined by bisection. For comparison only (module docstring)."""
    q0 = quality(value)
    ends = []
    for sgn in (-1.0, 1.0):
        a, b = value, None
        for k in range(1, max_steps + 1):
            x = value + sgn * k * step
            if quality(x) > q0 + rise:
                b = x
                break
            a = x
        if b is None:
            ends.append(a)
            continue
        for _ in range(30):
            m = 0.5 * (a + b)
            if quality(m) > q0 + rise:
                b = m
            else:
                a = m
        ends.append(0.5 * (a + b))
    return float(min(ends)), float(max(ends))


def noise(e) -> float:
    """The row ``e``'s statistical half-width: its bootstrap interval before the chi2 widening (what the rule
    compares the systematic steps with)."""
    lo, hi = e.gof.get("ci_unscaled", [e.lo, e.hi]) if e.gof else [e.lo, e.hi]
    return 0.5 * (hi - lo)


def widen_to_systematic(e, sysm: Systematic) -> None:
    """Give the row ``e`` (an Estimate) the systematic interval: its interval becomes the hull of
    ``sysm`` and its bootstrap interval before the chi^2 widening; the bootstrap (widened and not) stays in
    ``extra["bootstrap_ci"]``, the rule's verdict in ``extra["systematic"]``."""
    unscaled = e.gof.get("ci_unscaled", [e.lo, e.hi]) if e.gof else [e.lo, e.hi]
    e.extra["bootstrap_ci"] = [e.lo, e.hi]
    e.extra["bootstrap_ci_unscaled"] = list(unscaled)
    e.extra["systematic"] = sysm.as_dict()
    e.lo = float(min(sysm.lo, unscaled[0]))
    e.hi = float(max(sysm.hi, unscaled[1]))
    e.extra["interval_from"] = "systematic (size subsets and window scan) with the bootstrap"


# ---------------------------------------------------------------- the collapses
#: Replicates of a pair's fit for its statistical error (Poisson counts; the rule compares steps with them).
PAIR_REPLICATES = 20
#: The window scan of a collapse: the lower end of its S (or T) window halved and doubled.
COLLAPSE_SCAN = {"lower end /2": 0.5, "lower end x2": 2.0}


def collapse_systematic(hists: dict, edges: dict, window, value: float, noise: float, what: str = "S",
                        tau: float | None = None, scan: dict = COLLAPSE_SCAN) -> Systematic:
    """The rule for the rho(S, L) (or rho(T, L)) collapse: ``hists`` and ``edges`` map each L to its summed
    histogram and edges; ``tau`` fixed (the paper's collapse) or fitted with the exponent."""
    from . import collapse as col
    from ..common import Window

    def fit(sizes, key):
        w = window if key is None else Window(window.lo * scan[key], window.hi)
        if w.hi is not None and w.lo >= w.hi:
            raise AnalysisError(f"window {w} is empty")
        return col.fit_collapse([hists[L] for L in sizes], [edges[L] for L in sizes], list(sizes), w, tau=tau,
                                what=what)["exponent"]

    def fit_err(sizes, v):
        # Poisson replicates of the summed histograms, each fit started at the subset's value (no grid)
        rng = np.random.default_rng(list(sizes))
        start = (v,) if tau is not None else (v, col.fit_collapse([hists[L] for L in sizes], [edges[L] for L in sizes],
                                                                  list(sizes), window, what=what)["tau"])
        reps = []
        for _ in range(PAIR_REPLICATES):
            try:
                reps.append(col.fit_collapse([rng.poisson(hists[L]).astype(float) for L in sizes],
                                             [edges[L] for L in sizes], list(sizes), window, tau=tau, start=start,
                                             what=what)["exponent"])
            except AnalysisError:
                pass
        if len(reps) < PAIR_REPLICATES // 2:
            raise AnalysisError("the replicates of the pair do not fit")
        return float(np.std(reps, ddof=1))
    return systematic_interval(fit, list(hists), value, noise, scan, fit_err)


def collapse_quality_interval(hists: dict, edges: dict, window, value: float, what: str = "S",
                              tau: float | None = None) -> tuple[float, float]:
    """Houdayer-Hartmann's S_min + 1 range of the cut-off exponent (tau fixed, or tau at its best value
    ``tau``), for comparison with the systematic interval."""
    from . import collapse as col
    Ls = sorted(hists)
    curves = col._curves([hists[L] for L in Ls], [edges[L] for L in Ls], window, col.MIN_COUNT)
    logL = np.log(np.asarray(Ls, float))
    return quality_interval(lambda d: col.collapse_quality(curves, logL, d, tau), value, 1e-3)
