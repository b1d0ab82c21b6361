"""tau from the overlap of sizes: fit rho(S) ~ S^-tau where rho(S, L) of two sizes agree within errors.

At one size no window of S is a plateau of the local slope (issue 22: 2D, L = 128 at Sigma_c, tau moves
from 1.31 to 1.17 as the window moves), so the model paper (Lin, Lerner, Rosso, Wyart, PNAS 2014) fixes
the stress at Sigma_c and fits tau where rho(S) of several sizes overlap: above the few-event regime and
below the cut-off of the smaller size. This module makes that a stated rule (docs/analysis.md, "tau from
the overlap of sizes"):

1. Common bins. The S edges of a scene start at 1e-2 for every N with the scene's bins per decade
   (``observables.scene_edges``), so the smaller file's edges are a prefix of the larger's; other edges
   are an error.
2. Densities rho = counts / (total * bin width), and the variance of log rho per bin from the bootstrap
   over realisations (the resampler's draws of each file: avalanches within a realisation are
   correlated, Poisson alone would understate the error), floored by the Poisson 1/count.
3. Candidate bins: lower edge >= ``S_floor`` (default ``MICROSCOPIC`` = 10: ten events, the few-event
   regime below it does not scale) and at least ``MIN_BIN_COUNT`` counts in *each* histogram (fewer and
   the pull is not Gaussian: the sparse tail would "agree" by its large errors alone).
4. pull = (log rho_large - log rho_small - log k) / sqrt(var_small + var_large). ``k`` is the relative
   normalisation, fitted (inverse-variance weighted mean of the log ratio over the window): normalised
   per avalanche, rho(S, L) depends on L through the cut-off by ~ (S_0/S_c)^(tau-1) (the avalanches
   beyond S_c are missing from the total), a few per cent between L = 128 and 256, which with 10^5
   avalanches would make the sizes "disagree" everywhere although their shapes coincide.
5. A run is a maximal range of consecutive candidate bins that contains no ``RUN_BREAK`` (3) consecutive
   bins with |pull| >= ``PULL_MAX``; a run neither starts nor ends on such a bin. Shorter stretches above
   ``PULL_MAX`` stay inside (5% of the bins of two agreeing curves exceed 2 by chance; a strict rule would
   cut the window at a random fluctuation in most data sets), counted in ``outliers_inside``.
6. The window is the run holding the most avalanches of the larger size (the bulk). ``k`` and the run
   are iterated to a fixed point, starting from ``k`` over the lowest decade of candidates.
7. Refused when the window spans less than ``MIN_SPAN`` (a decade).

tau is then the maximum-likelihood fit (``fits``) of the larger size's avalanches inside the window, with
the bootstrap over its realisations (the window held fixed: its own variation is what the scan of S_min
and S_max, reported beside the value, shows).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..common import MICROSCOPIC, AnalysisError, Refused, Window
from . import fits
from .bootstrap import Estimate, Resampler

PULL_MAX = 2.0         # |pull| below which two densities agree
#: Consecutive bins with |pull| >= PULL_MAX that end a run: a systematic departure (below its cut-off the
#: smaller size falls under the larger in every bin from there on), not a fluctuation. Two agreeing curves
#: exceed 2 in two neighbouring bins with probability ~0.25% per place (~6% somewhere among 25 bins, and
#: the window is then cut at random), in three ~0.01% per place.
RUN_BREAK = 3
MIN_BIN_COUNT = 10     # counts a bin needs in each histogram for its pull to count
MIN_SPAN = 10.0        # the window must span a decade
MAX_ITERATIONS = 50    # of the normalisation <-> window fixed point
#: Factors applied to the window ends in the reported scan (each end alone, and together).
SCAN_FACTORS = (0.5, 1.0, 2.0)


@dataclass
class SizeData:
    """One fixed-stress file as the overlap rule reads it."""

    L: int
    key: str                       # the resampler's key (file label)
    counts: np.ndarray             # (n_real, bins + 2) S histograms with underflow and overflow
    edges: np.ndarray
    samples: list | None = None    # raw per-realisation sizes (aval_S) when recorded: tau fitted from them

    @property
    def n_real(self) -> int:
        return int(self.counts.shape[0])


def common_bins(a: np.ndarray, b: np.ndarray) -> int:
    """Number of leading bins two edge arrays share (the edges must coincide there)."""
    n = min(a.size, b.size)
    if n < 2 or not np.allclose(a[:n], b[:n], rtol=1e-9, atol=0):
        raise AnalysisError("tau from the overlap of sizes: the S bin edges of the two files differ (other "
                            "bins per decade?); rho(S, L) can only be compared bin by bin on the same edges")
    return n - 1


def log_density(counts: np.ndarray, edges: np.ndarray, nb: int, idx: np.ndarray) -> tuple:
    """(log rho, variance of log rho, summed counts) on the first ``nb`` bins.

    The variance is the bootstrap one over the realisation draws ``idx`` (n_resamples, n_real), floored
    by the Poisson 1/count; nan / inf where a bin is empty."""
    counts = np.asarray(counts, float)
    w = np.diff(edges)[:nb]
    c = counts[:, 1:1 + nb].sum(axis=0)
    total = counts.sum()
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = c / (total * w)
        reps = np.stack([counts[i].sum(axis=0) for i in idx])
        rep_rho = reps[:, 1:1 + nb] / (reps.sum(axis=1, keepdims=True) * w)
        var_rel = np.var(rep_rho, axis=0, ddof=1) / rho ** 2
        var = np.where(c > 0, np.maximum(var_rel, 1.0 / np.maximum(c, 1)), np.inf)
        return np.log(rho), var, c


def _runs(cand: np.ndarray, bad: np.ndarray, min_break: int) -> list[tuple[int, int]]:
    """Runs [k0, k1) of candidate bins: a non-candidate bin, or ``min_break`` consecutive bad bins, end a run;
    runs are trimmed of bad bins at either end (rule 5 of the module doc)."""
    n = cand.size
    bad = bad & cand
    breaks = ~cand.copy()
    k = 0
    while k < n:  # mark every stretch of >= min_break consecutive bad bins
        j = k
        while j < n and bad[j]:
            j += 1
        if j - k >= min_break:
            breaks[k:j] = True
        k = max(j, k + 1)
    out, k = [], 0
    while k < n:
        if breaks[k]:
            k += 1
            continue
        j = k
        while j < n and not breaks[j]:
            j += 1
        a, b = k, j
        while a < b and bad[a]:
            a += 1
        while b > a and bad[b - 1]:
            b -= 1
        if b > a:
            out.append((a, b))
        k = j
    return out


def overlap_window(small: SizeData, large: SizeData, idx_small: np.ndarray, idx_large: np.ndarray,
                   window: Window = Window(), pull_max: float = PULL_MAX, min_count: int = MIN_BIN_COUNT,
                   free_norm: bool = True, run_break: int = RUN_BREAK) -> dict:
    """The window where rho(S) of ``small`` and ``large`` agree (the rule of the module doc).

    ``window``: a given lower end replaces S_floor, a given upper end caps the candidate bins; both ends
    given: that window is used as given (its pulls are still computed and returned). ``idx_*``: the
    resampler's realisation draws of each file, for the errors of the densities.
    Returns the window (bin indices and edges), the pulls of every candidate bin, the normalisation."""
    nb = common_bins(small.edges, large.edges)
    e = large.edges[:nb + 1]
    ys, vs, cs = log_density(small.counts, small.edges, nb, idx_small)
    yl, vl, cl = log_density(large.counts, large.edges, nb, idx_large)
    floor = MICROSCOPIC if window.lo is None else window.lo
    cap = math.inf if window.hi is None else window.hi
    cand = (e[:-1] >= floor * (1 - 1e-9)) & (e[1:] <= cap * (1 + 1e-9)) & (cs >= min_count) & (cl >= min_count)
    if not cand.any():
        raise Refused(f"tau from the overlap of L={small.L} and L={large.L}: no S bin from S = {floor:g} has "
                      f"{min_count} avalanches in both histograms; run more realisations, or set "
                      f"--window Soverlap=LO:HI")
    with np.errstate(invalid="ignore"):   # empty bins (log 0) are never candidates: zeroed, not nan
        d = np.where(cand, yl - ys, 0.0)
        v = np.where(cand, vs + vl, 1.0)
    wgt = np.where(cand, 1.0 / v, 0.0)

    def norm(mask):
        return float(np.sum(wgt * mask * d) / np.sum(wgt * mask)) if free_norm else 0.0

    def pulls(logk):
        return np.where(cand, (d - logk) / np.sqrt(v), np.nan)

    given = window.lo is not None and window.hi is not None
    if given:
        inside = cand.copy()
        if not inside.any():
            raise AnalysisError(f"--window Soverlap={window.lo:g}:{window.hi:g} holds no bin with {min_count} "
                                f"avalanches in both histograms")
        k0, k1 = int(np.flatnonzero(inside)[0]), int(np.flatnonzero(inside)[-1]) + 1
        logk, iterations, runs = norm(inside), 0, [(k0, k1)]
    else:
        first = e[np.flatnonzero(cand)[0]]
        mask = cand & (e[:-1] < MIN_SPAN * first)   # start: k over the lowest decade of candidates
        logk, run, iterations = norm(mask), None, 0
        while True:
            p = pulls(logk)
            runs = _runs(cand, np.abs(np.nan_to_num(p)) >= pull_max, run_break)
            if not runs:
                raise Refused(f"tau from the overlap of L={small.L} and L={large.L}: the densities disagree "
                              f"(|pull| >= {pull_max:g}) in every bin from S = {floor:g}; set --window Soverlap=LO:HI")
            new = max(runs, key=lambda r: cl[r[0]:r[1]].sum())
            iterations += 1
            if new == run or not free_norm:
                run = new
                break
            if iterations >= MAX_ITERATIONS:
                raise AnalysisError(f"tau from the overlap of L={small.L} and L={large.L}: the window and the "
                                    f"relative normalisation did not settle in {MAX_ITERATIONS} iterations")
            run = new
            m = np.zeros(nb, bool)
            m[run[0]:run[1]] = True
            logk = norm(m)
        k0, k1 = run
    p = pulls(logk)
    lo, hi = (float(window.lo), float(window.hi)) if given else (float(e[k0]), float(e[k1]))
    outliers = int(np.sum(np.abs(p[k0:k1]) >= pull_max))
    return {"k0": k0, "k1": k1, "lo": lo, "hi": hi, "span": hi / lo, "given": given, "log_norm": logk,
            "norm_ratio": math.exp(logk), "iterations": iterations, "outliers_inside": outliers,
            "runs": [[float(e[a]), float(e[b])] for a, b in runs],
            "pulls": [[float(e[k]), float(e[k + 1]), float(p[k])] for k in np.flatnonzero(cand)],
            "counts_in_window": [float(cs[k0:k1].sum()), float(cl[k0:k1].sum())]}


def _tau_point(data: SizeData, w: Window) -> float:
    if data.samples is not None:
        return fits.fit_tau_samples(np.concatenate(data.samples), w.lo, w.hi)
    return fits.fit_tau_binned(data.counts.sum(axis=0), data.edges, w)["tau"]


def window_scan(data: SizeData, lo: float, hi: float, factors=SCAN_FACTORS) -> tuple[list, dict]:
    """tau of ``data`` with the window ends moved by ``factors`` (each combination with lo < hi): the list of
    {"S": [lo, hi], "tau": value or "no fit (...)"} and the four single moves in the ``window_moved`` form."""
    scan, moved = [], {}
    names = {(0.5, 1.0): "S_min/2", (2.0, 1.0): "S_min x2", (1.0, 0.5): "S_max/2", (1.0, 2.0): "S_max x2"}
    for a in factors:
        for b in factors:
            lo2, hi2 = lo * a, hi * b
            if not lo2 < hi2 or (a, b) == (1.0, 1.0):
                continue
            try:
                t = _tau_point(data, Window(lo2, hi2))
            except AnalysisError as exc:
                t = f"no fit ({exc})"
            scan.append({"S": [lo2, hi2], "tau": t})
            if (a, b) in names:
                moved[names[(a, b)]] = t
    return scan, moved


def tau_overlap_estimate(small: SizeData, large: SizeData, resampler: Resampler, window: Window = Window(),
                         source: str = "", pull_max: float = PULL_MAX, min_count: int = MIN_BIN_COUNT,
                         free_norm: bool = True, run_break: int = RUN_BREAK) -> Estimate:
    """tau of ``large`` in the window where it agrees with ``small`` (module doc), bootstrapped over the
    realisations of ``large``; refused (naming ``--window Soverlap``) when that window spans less than a
    decade. The scan of the window ends, the pulls and the tau of ``small`` in the same window are in
    ``extra``."""
    if small.L == large.L:
        raise AnalysisError(f"tau from the overlap of sizes: both files have L = {large.L}")
    for s in (small, large):
        if s.n_real < resampler.min_realisations:
            raise AnalysisError(f"tau from the overlap: L={s.L} ({s.key}) has {s.n_real} realisation(s); the "
                                f"errors of rho(S) over realisations need at least {resampler.min_realisations}")
    ov = overlap_window(small, large, resampler.indices(small.key, small.n_real),
                        resampler.indices(large.key, large.n_real), window, pull_max, min_count, free_norm,
                        run_break)
    lo, hi = ov["lo"], ov["hi"]
    if not ov["given"] and ov["span"] < MIN_SPAN:
        raise Refused(f"rho(S) of L={small.L} and L={large.L} agree (|pull| < {pull_max:g}) only on S in "
                      f"[{lo:.3g}, {hi:.3g}], less than a factor {MIN_SPAN:g}: the cut-off of L={small.L} is too "
                      f"close to the few-event regime (S < {MICROSCOPIC:g}) for a power law to be seen between "
                      f"them; add a larger size at this Sigma, or set the window with --window "
                      f"Soverlap=LO:HI (used as given, its pulls reported); the single-size tau is reported "
                      f"beside")
    w = Window(lo, hi)
    if large.samples is not None:
        e = fits.tau_samples_estimate(large.samples, w, resampler, large.key, source=source)
    else:
        e = fits.tau_binned_estimate(large.counts, large.edges, w, resampler, large.key, source=source)
    rule = ("given (--window Soverlap)" if ov["given"] else
            f"|pull| < {pull_max:g} between L={small.L} and L={large.L} (ended by {run_break} consecutive bins "
            f"above), >= {min_count} counts per bin in each, S >= {MICROSCOPIC if window.lo is None else window.lo:g}, "
            f"the run with the bulk of L={large.L}")
    e.method = f"{e.method}; window: {rule}"
    e.window = {"S": e.window["S"]}
    held = None
    if free_norm and not ov["given"]:  # what the window would be with rho normalised per avalanche alone
        try:
            h = overlap_window(small, large, resampler.indices(small.key, small.n_real),
                               resampler.indices(large.key, large.n_real), window, pull_max, min_count, False,
                               run_break)
            held = [h["lo"], h["hi"]]
        except AnalysisError as exc:
            held = f"none ({exc})"
    scan, moved = window_scan(large, *e.window["S"])
    try:
        tau_small = _tau_point(small, Window(*e.window["S"]))
    except AnalysisError as exc:
        tau_small = f"no fit ({exc})"
    e.extra.update({
        "from": "overlap", "L": large.L, "L_pair": [small.L, large.L], "window_moved": moved,
        "window_scan": scan, "tau_smaller_L": tau_small, "window_rule": rule,
        "pull_errors": "bootstrap over realisations, floored by Poisson 1/count",
        "pull_max": pull_max, "min_bin_count": min_count, "free_norm": free_norm, "run_break": run_break,
        "pulls": ov["pulls"], "runs": ov["runs"], "norm_ratio": ov["norm_ratio"], "window_norm_held": held,
        "outliers_inside": ov["outliers_inside"], "counts_in_window": ov["counts_in_window"]})
    return e
