"""d_f and z, the exponents of the cut-offs of rho(S, L) and rho(T, L), from the extremal files.

One :class:`CollapseAxis` per variable (:data:`SIZE_AXIS`: d_f, :data:`DURATION_AXIS`: z). Per axis, the
collapse with tau free (:func:`collapse`, refused above ``--max-collapse-chi2``) and the moment ratios
<X^(k+1)>/<X^k> against L (:func:`moment_ratios`), which stand in when the collapse is refused
(:func:`add_cutoff_exponent`); and d_f from the rho(S, L) collapse with tau fixed to the fixed-stress tau
(:func:`collapse_tau_fixed`, the model paper's d_f; :func:`add_d_f_tau_fixed`). The collapse itself is
:mod:`..methods.collapse` and :mod:`..methods.moments`; the rule that accepts a collapse
(:func:`collapse_verdict`: the systematic interval of :mod:`..methods.systematics`) and the paper's rows
(``PAPER``, :func:`paper_row`) are here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import numpy as np

from ..common import MICROSCOPIC, AnalysisError, NotApplicable, Refused, Window, label, need
from ..methods import collapse as col
from ...observables import signal_moment_sums
from ..methods import levels as lv
from ..methods import moments
from ..methods.bootstrap import Estimate, Resampler
from ..methods.systematics import collapse_quality_interval, collapse_systematic, noise, widen_to_systematic
from ..report import Exponents, Options, Report, attempt
from .tau import tau_for_collapse

#: d_f and z as the model paper measures them.
PAPER = {"d_f": "collapse of rho(S, L) (extremal) with tau fixed to the fixed-stress tau",
         "z": "collapse of rho(T, L) (extremal)"}

#: What each duration histogram measures (said in the rows of z).
DURATIONS = {"T_onset_counts": "T from the onset (load) to the last yield",
             "T_counts": "T from the first yield to the last"}


@dataclass(frozen=True)
class CollapseAxis:
    """What the rho(S, L) or rho(T, L) analysis is called and reads: one per axis, no name is built."""

    what: str                 # "S" or "T": the variable and the key of its edges
    counts: str               # its histogram (T: replaced by T_onset_counts when every file has it)
    exponent: str             # the row name of the cut-off exponent: d_f or z
    tau_name: str             # the row name of the collapse's tau
    window: str               # the --window of the collapse
    min_doubled: str          # the key, in window_moved, of the collapse refitted with the lower end doubled


SIZE_AXIS = CollapseAxis("S", "S_counts", "d_f", "tau (collapse)", "Scollapse", "S_min x2")
DURATION_AXIS = CollapseAxis("T", "T_counts", "z", "tau_T (collapse)", "Tcollapse", "T_min x2")


@dataclass
class Collapse:
    """The cut-off exponent (d_f or z) and tau of an accepted rho(X, L) collapse."""

    exponent: Estimate
    tau: Estimate


def counts_of(axis: CollapseAxis, files: list[dict]) -> str:
    """The histogram an axis reads: for T, the duration from the onset to the end when every file has it
    (older files: from the first yield to the last)."""
    if axis is DURATION_AXIS and all("T_onset_counts" in r.get("realisations", {}) for r in files):
        return "T_onset_counts"
    return axis.counts


def _data_of(axis: CollapseAxis, counts: str) -> str:
    return f"{counts}: {DURATIONS[counts]}" if axis is DURATION_AXIS else counts


def collapse_verdict(e: Estimate, hists: list, edges: list, Ls: list, window: Window, what: str,
                     tau: float | None) -> str | None:
    """The systematic-interval rule (docs/analysis.md, "Systematic intervals") for a rho(S, L) / rho(T, L)
    collapse row ``e`` fitted on the per-realisation histograms ``hists`` (one per L); ``tau`` fixed, or None
    (fitted with the exponent: each subset refits it). States the interval in ``e``; the refusal reason, or
    None when the rule accepts."""
    by_L = {int(L): np.asarray(h, float).sum(axis=0) for L, h in zip(Ls, hists)}
    ed = {int(L): np.asarray(x, float) for L, x in zip(Ls, edges)}
    sysm = collapse_systematic(by_L, ed, window, e.value, noise(e), what=what, tau=tau)
    widen_to_systematic(e, sysm)
    if tau is not None:
        try:
            e.extra["quality_interval"] = list(collapse_quality_interval(by_L, ed, window, e.value, what, tau))
        except Exception:  # noqa: BLE001 - a comparison only, never a reason to lose the row
            pass
    return None if sysm.accepted else f"systematic-interval rule: {sysm.reason}"


def collapse(files: list[dict], axis: CollapseAxis, opt: Options, resampler: Resampler) -> Collapse:
    """The rho(X, L) collapse: the cut-off exponent and tau; refused above --max-collapse-chi2."""
    what, counts = axis.what, counts_of(axis, files)
    hs = [need(r, counts, f"the rho({what}, L) collapse") for r in files]
    Ls = [r["scene"].lattice.L for r in files]
    if len(set(Ls)) < 2:
        raise NotApplicable(f"rho({what}, L) collapse needs extremal files at 2 or more sizes, got L = {Ls}")
    given = opt.window(axis.window)
    w = given.resolve(MICROSCOPIC, None) if given.lo is None else given
    edges = [r["edges"][what] for r in files]
    exponent, tau = col.collapse_estimate(hs, edges, Ls, resampler, [label(r) for r in files], window=w,
                                          what=what, names=(axis.exponent, axis.tau_name))
    q = exponent.extra["quality"]
    for e in (exponent, tau):
        e.apply_scale_factor("chi2/pt", q)
        e.extra["from"] = "collapse"
        e.source += f" ({_data_of(axis, counts)})"
    # the systematic interval (size subsets, window scan) and its verdict: docs/analysis.md
    why = collapse_verdict(exponent, hs, edges, Ls, w, what, None)
    if why:
        raise Refused(f"the rho({what}, L) collapse gives {axis.exponent} = {exponent.value:.4g}: {why}; raise the "
                      f"lower end of --window {axis.window}={w.lo:g}: or drop the smallest L (--window "
                      f"L={int(sorted(set(Ls))[1])}:); {axis.exponent} from moment ratios is reported instead",
                      shown=[exponent, tau])
    if q > opt.max_collapse_chi2:  # shown in the table, marked refused (attempt), never used
        raise Refused(f"the rho({what}, L) collapse gives {axis.exponent} = {exponent.value:.4g} at chi2 per "
                      f"overlapping point {q:.3g} > {opt.max_collapse_chi2:g} (--max-collapse-chi2): the "
                      f"curves do not collapse within their errors and the minimum may be spurious; "
                      f"raise the lower end of --window {axis.window}={w.lo:g}: or drop the smallest L "
                      f"(--window L={int(sorted(set(Ls))[1])}:); {axis.exponent} from moment ratios is "
                      f"reported instead", shown=[exponent, tau])
    moved = {}
    lo2 = 2 * w.lo
    if w.hi is None or lo2 < w.hi:
        try:
            moved[axis.min_doubled] = col.fit_collapse([h.sum(axis=0) for h in hs], edges, Ls,
                                                       Window(lo2, w.hi), what=what)["exponent"]
        except AnalysisError as exc:
            moved[axis.min_doubled] = f"no fit ({exc})"
    exponent.extra["window_moved"] = moved
    return Collapse(exponent=exponent, tau=tau)


#: The raw per-avalanche column holding the same quantity as a histogram (moments from it when recorded).
RAGGED_OF = {"S_counts": "aval_S", "T_onset_counts": "aval_T_onset", "T_counts": "aval_T"}
#: The histograms whose variable the signal blocks sum the powers of (observables.SIGNAL_FIELDS: S, and T
#: from the onset).
SIGNAL_OF = {"S_counts": "S", "T_onset_counts": "T"}


def moment_sums(r: dict, axis: CollapseAxis, counts: str) -> tuple[np.ndarray, str]:
    """Per realisation, the sums of X^0 .. X^5, and where they come from: the raw samples when recorded, the
    exact sums of the signal blocks, else (older files) the histogram, every avalanche at its bin's centre."""
    raw = RAGGED_OF[counts]
    if raw in r.get("ragged", {}):
        return moments.moment_sums_from_samples(r["ragged"][raw]), raw
    hist = need(r, counts, f"{axis.exponent} from moment ratios")
    sb = r.get("realisations", {}).get("signal_blocks")
    got = signal_moment_sums(sb, SIGNAL_OF[counts]) if counts in SIGNAL_OF and sb is not None else None
    # both count every recorded avalanche once: blocks that count others were not written by the run
    if got is not None and np.array_equal(got[:, 0], np.asarray(hist).sum(axis=1)):
        return got, "signal_blocks"
    why = "an older file, without the exact sums" if got is None else "the signal blocks count other avalanches"
    return moments.moment_sums_from_counts(hist, r["edges"][axis.what]), f"{counts}, binned: {why} of {axis.what}^j"


def moment_ratios(files: list[dict], axis: CollapseAxis, resampler: Resampler) -> list[Estimate]:
    """The cut-off exponent as the slope of <X^(k+1)>/<X^k> against L, k = 1..4 (each ratio reads the
    cut-off further out), by size pair (``extra['by_pair']``) and over all sizes."""
    what, counts, sym = axis.what, counts_of(axis, files), axis.exponent
    got = [moment_sums(r, axis, counts) for r in files]
    if len({u.split(",")[0] for _, u in got}) > 1:
        # the bin-centre error is nearly one factor at every L and cancels in the slope only if every size
        # carries it: exact sums at some sizes and binned ones at others would bend the line
        got = [(moments.moment_sums_from_counts(need(r, counts, f"{sym} from moment ratios"), r["edges"][what]),
                f"{counts}, binned at every size: some files lack the exact sums of {what}^j") for r in files]
    Ls = [r["scene"].lattice.L for r in files]
    if len(set(Ls)) < 2:
        raise NotApplicable(f"{sym} from moment ratios needs extremal files at 2 or more sizes, got L = {Ls}")
    used = ", ".join(sorted({u for _, u in got}))
    out = []
    for k in moments.MOMENT_KS:
        e = moments.moment_ratio_estimate([g for g, _ in got], Ls, k, resampler, [label(r) for r in files],
                                          name=sym, what=what)
        e.source += f" ({_data_of(axis, counts)}; moments from {used})"
        e.extra["level"] = f"moments k={k}"
        out.append(e)
    return out


def collapse_tau_fixed(files: list[dict], tau: Estimate, opt: Options, resampler: Resampler) -> Estimate:
    """d_f from the rho(S, L) collapse of the extremal files with tau fixed to the fixed-stress ``tau`` (the
    paper's collapse); refused above --max-collapse-chi2, and then shown marked refused."""
    axis = SIZE_AXIS
    hs = [need(r, axis.counts, "the rho(S, L) collapse") for r in files]
    Ls = [r["scene"].lattice.L for r in files]
    if len(set(Ls)) < 2:
        raise NotApplicable(f"rho(S, L) collapse needs extremal files at 2 or more sizes, got L = {Ls}")
    given = opt.window(axis.window)
    w = given.resolve(MICROSCOPIC, None) if given.lo is None else given
    edges = [r["edges"]["S"] for r in files]
    e = col.collapse_estimate_tau_fixed(hs, edges, Ls, resampler, [label(r) for r in files], tau, window=w,
                                        what="S", name=axis.exponent)
    q = e.extra["quality"]
    e.apply_scale_factor("chi2/pt", q)
    e.extra["from"] = "collapse, tau fixed"
    e.extra["tau_from"] = f"tau [{tau.extra.get('from', '')}] {tau.source}"
    e.source += f" ({axis.counts}; tau from {tau.source})"
    why = collapse_verdict(e, hs, edges, Ls, w, "S", tau.value)
    if why:
        raise Refused(f"the rho(S, L) collapse with tau fixed to {tau.value:.4g} gives d_f = {e.value:.4g}: {why}; "
                      f"raise the lower end of --window {axis.window}={w.lo:g}: or drop the smallest L (--window "
                      f"L={int(sorted(set(Ls))[1])}:)", shown=[e])
    if q > opt.max_collapse_chi2:
        raise Refused(f"the rho(S, L) collapse with tau fixed to {tau.value:.4g} gives d_f = {e.value:.4g} at chi2 "
                      f"per overlapping point {q:.3g} > {opt.max_collapse_chi2:g} (--max-collapse-chi2): the "
                      f"curves do not collapse with this tau; raise the lower end of --window "
                      f"{axis.window}={w.lo:g}: or drop the smallest L (--window L={int(sorted(set(Ls))[1])}:)",
                      shown=[e])
    summed = [h.sum(axis=0) for h in hs]
    moved, tau_moved = {}, {}
    if w.hi is None or 2 * w.lo < w.hi:
        try:
            moved[axis.min_doubled] = col.fit_collapse(summed, edges, Ls, Window(2 * w.lo, w.hi), tau=tau.value,
                                                       what="S")["exponent"]
        except AnalysisError as exc:
            moved[axis.min_doubled] = f"no fit ({exc})"
    for name, t in (("tau lo", tau.lo), ("tau hi", tau.hi)):  # what the uncertainty of tau does to d_f
        try:
            tau_moved[f"{name} = {t:.4g}"] = col.fit_collapse(summed, edges, Ls, w, tau=t, what="S")["exponent"]
        except AnalysisError as exc:
            tau_moved[f"{name} = {t:.4g}"] = f"no fit ({exc})"
    e.extra["window_moved"] = {**moved, **tau_moved}
    return e


def add_cutoff_exponent(rep: Report, files: list[dict], axis: CollapseAxis, opt: Options, resampler: Resampler,
                     exps: Exponents) -> None:
    """d_f (or z): the collapse, and the moment ratios, which stand in when the collapse is refused."""
    what, sym = axis.what, axis.exponent
    c = attempt(rep, f"collapse of rho({what}, L)", partial(collapse, files, axis, opt, resampler))
    if c:
        rep.rows.extend([c.exponent, c.tau])
    mom = attempt(rep, f"{sym} from moment ratios of rho({what}, L)", partial(moment_ratios, files, axis, resampler))
    if mom:
        rep.rows.extend(mom)
    best = c.exponent if c else (mom[1] if mom else None)
    if axis is SIZE_AXIS:
        exps.d_f, exps.d_f_tau = best, c.tau if c else None
    else:
        exps.z = best
    if c and mom:
        m = mom[1]
        if abs(c.exponent.value - m.value) > math.hypot(c.exponent.err, m.err):
            e = c.exponent
            rep.warnings.append(
                f"{sym}: the rho({what}, L) collapse ({e.value:.4g} [{e.lo:.4g}, {e.hi:.4g}]) and the moment "
                f"ratio <{what}^3>/<{what}^2> ({m.value:.4g} [{m.lo:.4g}, {m.hi:.4g}]) disagree beyond their "
                f"intervals: at least one is not yet in its scaling regime; raise --window {axis.window}=LO: or "
                f"drop the smallest L (--window L=LO:)")


def add_d_f_tau_fixed(rep: Report, files: list[dict], opt: Options, resampler: Resampler, exps: Exponents) -> None:
    """The collapse with tau fixed: the d_f of the scaling relations when accepted."""
    tau = tau_for_collapse(exps, opt)
    if tau is None:
        rep.skipped.append("collapse of rho(S, L) with tau fixed: no fixed-stress tau")
        return
    shown: list = []
    e = attempt(rep, "collapse of rho(S, L) with tau fixed",
             partial(collapse_tau_fixed, files, tau, opt, resampler), shown)
    if e:
        rep.rows.append(e)
        exps.d_f_tau_fixed = exps.d_f = e
    rep.paper["d_f"] = e or (shown[0] if shown else None)
    m = next((x for x in rep.rows if x.name == "d_f" and x.extra.get("from") == "moments k=2"), None)
    if e and m and abs(e.value - m.value) > math.hypot(e.err, m.err):
        rep.warnings.append(f"d_f: the rho(S, L) collapse with tau fixed ({e.value:.4g} [{e.lo:.4g}, {e.hi:.4g}]) "
                            f"and the moment ratio <S^3>/<S^2> ({m.value:.4g} [{m.lo:.4g}, {m.hi:.4g}]) disagree "
                            f"beyond their intervals: the tau of fixed stress may not be the tau of the extremal "
                            f"files, or a size is not yet in its scaling regime")


#: What the paper row of each axis reads, said in its row: the model paper collapses the cut-off by eye.
READS = ("the paper collapses the cut-off by eye; the chi2 collapse over every bin above the window's lower end "
         "stands in for it, and which level that reads is measured, not assumed")


def levels_by_axis(files: list[dict], axis: CollapseAxis, tau: Estimate, opt: Options,
                   resampler: Resampler) -> tuple[dict, dict]:
    """The exponent of ``axis`` at every level of its cut-off (:mod:`..methods.levels`), and the shape test,
    with ``tau`` (varied over its interval by the paired bootstrap)."""
    counts = counts_of(axis, files)
    fs = sorted(files, key=lambda r: r["scene"].lattice.L)
    if len({r["scene"].lattice.L for r in fs}) < 3:
        raise NotApplicable(f"the levels of the cut-off of rho({axis.what}, L) need extremal files at 3 or more "
                            f"sizes (a slope and the test of its shape)")
    hs = [need(r, counts, f"the levels of the cut-off of rho({axis.what}, L)") for r in fs]
    given = opt.window(axis.window)
    lo = MICROSCOPIC if given.lo is None else given.lo
    est, shape = lv.level_estimates(hs, [r["edges"][axis.what] for r in fs], [r["scene"].lattice.L for r in fs],
                                    tau, lo, resampler, [label(r) for r in fs], axis.exponent, axis.what)
    for e in est.values():
        e.source += f" ({_data_of(axis, counts)}; tau = {tau.value:.4g} [{tau.extra.get('from', '')}])"
    return est, shape


def apply_levels(row: Estimate, level_rows: list[Estimate], shape: dict, axis: CollapseAxis) -> None:
    """The rule of the cut-off's paper row (docs/analysis.md, "The cut-off by level"): it carries the
    estimate at every level and the shape test; when the shape drifts with L, its status says so and its
    interval is widened to hold every level's estimate (the row's own interval is kept as
    ``ci_before_levels``)."""
    sym, what = axis.exponent, axis.what
    lv_d = {(e.extra.get("level") or e.extra["from"]): [e.value, e.lo, e.hi] for e in level_rows}
    near = min(level_rows, key=lambda e: abs(e.value - row.value))
    row.extra["levels"] = lv_d
    row.extra["shape_test"] = shape
    row.extra["level_read"] = (f"{READS}; its value is nearest the {near.extra.get('level') or near.extra['from']} "
                               f"estimate ({near.value:.4g})")
    if not shape["drifts"]:
        return
    vals = [e.value for e in level_rows]
    row.extra["ci_before_levels"] = [row.lo, row.hi]
    row.lo, row.hi = min(row.lo, *vals), max(row.hi, *vals)
    lo, hi = shape["slope_ci"]
    row.extra["status"] = (f"the cut-off changes shape with L: {sym} depends on the level read "
                           f"({shape['width']} ~ L^{shape['slope']:.3g} [{lo:.3g}, {hi:.3g}]; {sym} from "
                           f"{min(vals):.4g} to {max(vals):.4g} over the levels, the interval spans them)")


def _tau_of_T(rep: Report) -> Estimate | None:
    return next((e for e in rep.rows if e.name == DURATION_AXIS.tau_name), None)


def add_cutoff_levels(rep: Report, files: list[dict], opt: Options, resampler: Resampler, exps: Exponents) -> None:
    """d_f and z at every level of their cut-offs, the shape test, and the rule on their paper rows. tau of
    S: the fixed-stress tau the paper's collapse fixes (else the rho(S, L) collapse's); of T: the rho(T, L)
    collapse's."""
    paper = {"d_f": rep.paper.get("d_f"), **paper_row(rep)}
    for axis, tau in ((SIZE_AXIS, tau_for_collapse(exps, opt) or exps.d_f_tau), (DURATION_AXIS, _tau_of_T(rep))):
        sym, what = axis.exponent, axis.what
        if tau is None or tau.replicates is None:
            rep.skipped.append(f"{sym} by level of the cut-off: no tau for {what}^tau rho({what})")
            continue
        got = attempt(rep, f"{sym} by level of the cut-off of rho({what}, L)",
                      partial(levels_by_axis, files, axis, tau, opt, resampler))
        if not got:
            continue
        est, shape = got
        moms = [e for e in rep.rows if e.name == sym and str(e.extra.get("from", "")).startswith("moments k=")]
        level_rows = moms + list(est.values())
        rep.rows.extend(est.values())
        exps.cutoff_levels[sym] = level_rows
        rep.data.setdefault("cutoff_levels", {})[sym] = {"shape": shape, "tau": tau.value, "levels": {
            e.extra["level"]: e.value for e in est.values()}}
        if paper.get(sym) is not None:
            apply_levels(paper[sym], level_rows, shape, axis)


def paper_row(rep: Report) -> dict:
    """The paper's z: the rho(T, L) collapse (its d_f, the collapse with tau fixed, is set by
    :func:`add_d_f_tau_fixed`, refused or not)."""
    return {"z": next((e for e in rep.rows if e.name == "z" and e.extra.get("from", "").startswith("collapse")),
                      None)}
