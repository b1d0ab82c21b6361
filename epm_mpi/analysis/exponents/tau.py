"""tau, from the fixed-stress files: per file in a window of S (:func:`tau_of_file`: maximum likelihood on the
raw sizes when recorded, else on the histogram), and from the overlap of the two largest sizes at one Sigma
(:func:`tau_from_overlap`, the model paper's tau: the rule is :mod:`..methods.overlap`); which tau the collapse with
tau fixed takes (:func:`tau_for_collapse`).
"""
from __future__ import annotations

import math
from functools import partial

import numpy as np

from ...observables import bin_counts
from ..common import (MICROSCOPIC, AnalysisError, NotApplicable, Refused, Window, fixed_stress_source, label, need,
                      need_ragged)
from ..methods import fits
from ..methods import overlap as ov
from ..methods.bootstrap import Estimate, Resampler
from ..report import Exponents, Options, Report, attempt

#: tau as the model paper measures it.
PAPER = {"tau": "fixed stress at Sigma_c: ML fit where rho(S) of the two largest sizes overlap"}

TAU_MIN_SPAN = 10.0    # the default tau window must span a decade, else tau is refused


def tau_of_file(res: dict, opt: Options, resampler: Resampler) -> Estimate:
    """tau of one fixed-stress file in [S_min, S_max] (default [MICROSCOPIC, L]), from the raw sizes when
    recorded (maximum likelihood), else from the histogram; with the fit at S_min moved by 2 either way."""
    scene = res["scene"]
    L = scene.lattice.L
    key = label(res)
    given = opt.window("S")
    if given.lo is None and (given.hi if given.hi is not None else L) < TAU_MIN_SPAN * MICROSCOPIC:
        raise Refused(f"the default tau window [S_min, S_max] = [{MICROSCOPIC:g}, "
                      f"{given.hi if given.hi is not None else L:g}] spans less than a factor "
                      f"{TAU_MIN_SPAN:g} (S_min = {MICROSCOPIC:g}: ten events; S_max = L); set it from "
                      f"the rho(S) figure with --window S=LO:HI, LO above the one-event regime (S ~ 1) "
                      f"and HI below the cut-off")
    wS = given.resolve(MICROSCOPIC, float(L))
    src = fixed_stress_source(res)
    if "aval_S" in res.get("ragged", {}):
        samples = need_ragged(res, "aval_S", "tau")
        e = fits.tau_samples_estimate(samples, wS, resampler, key, source=src)
        pooled = np.concatenate(samples)

        def tau_in(w: Window) -> float:
            return fits.fit_tau_samples(pooled, w.lo, w.hi)
    else:
        counts = need(res, "S_counts", "tau")
        e = fits.tau_binned_estimate(counts, res["edges"]["S"], wS, resampler, key, source=src)
        total, edges = counts.sum(axis=0), res["edges"]["S"]

        def tau_in(w: Window) -> float:
            return fits.fit_tau_binned(total, edges, w)["tau"]
    e.extra["S_min rule"] = "given" if given.lo is not None else f"default: {MICROSCOPIC:g} (ten events)"
    moved = {}
    for name, factor in (("S_min/2", 0.5), ("S_min x2", 2.0)):
        try:
            moved[name] = tau_in(Window(wS.lo * factor, wS.hi))
        except AnalysisError as exc:
            moved[name] = f"no fit ({exc})"
    e.extra["window_moved"] = moved
    e.extra["L"] = L
    e.extra["sigma"] = scene.protocol.sigma
    e.extra["A"] = scene.protocol.A  # the kick amplitude (tau depends on it near Sigma_c: docs/model.md)
    # the second, named estimate of tau: the paper's compares sizes (tau_from_overlap)
    e.extra["from"] = "single size"
    return e


def _size_data(res: dict) -> ov.SizeData:
    """A fixed-stress file as the overlap rule reads it: its S histograms (binned from aval_S when only the
    raw sizes were recorded) and the raw sizes, from which tau is then fitted."""
    key, L = label(res), res["scene"].lattice.L
    edges = np.asarray(res["edges"]["S"], float)
    raw = res.get("ragged", {}).get("aval_S")
    samples = [np.asarray(x, float) for x in raw] if raw is not None else None
    if "S_counts" in res.get("realisations", {}):
        counts = np.asarray(res["realisations"]["S_counts"], float)
    elif samples is not None:
        counts = np.stack([bin_counts(x, edges) for x in samples]).astype(float)
    else:
        raise NotApplicable(f"{key}: no S_counts or aval_S recorded (needed for tau)")
    return ov.SizeData(L=L, key=key, counts=counts, edges=edges, samples=samples)


def same_sigma_groups(files: list[dict]) -> list[tuple[float, list[dict]]]:
    """Fixed-stress files grouped by Sigma (equal to 1e-6 relative), in increasing Sigma, each group by L."""
    groups: list[tuple[float, list[dict]]] = []
    for r in sorted(files, key=lambda r: (r["scene"].protocol.sigma, r["scene"].lattice.L)):
        sigma = r["scene"].protocol.sigma
        if groups and math.isclose(groups[-1][0], sigma, rel_tol=1e-6):
            groups[-1][1].append(r)
        else:
            groups.append((sigma, [r]))
    return groups


def tau_from_overlap(files: list[dict], opt: Options, resampler: Resampler) -> Estimate:
    """tau at one Sigma where rho(S, L) of the two largest sizes among ``files`` agree (``overlap``: the rule),
    fitted on the larger. Refused with one size, or when the overlap spans less than a decade."""
    sigma = files[0]["scene"].protocol.sigma
    if not all(math.isclose(r["scene"].protocol.sigma, sigma, rel_tol=1e-6) for r in files):
        raise AnalysisError("tau from the overlap of sizes compares files at one Sigma, got Sigma = "
                            f"{sorted({r['scene'].protocol.sigma for r in files})}")
    by_L: dict[int, dict] = {}
    for r in files:
        L = r["scene"].lattice.L
        if L in by_L:
            raise AnalysisError(f"two fixed-stress files at L = {L}, Sigma = {sigma:g} ({label(by_L[L])} and "
                                f"{label(r)}): merge them first (python -m epm_mpi merge ... -o ALL.h5)")
        by_L[L] = r
    Ls = sorted(by_L)
    if len(Ls) < 2:
        raise Refused(f"tau from the overlap of sizes at Sigma = {sigma:g}: fixed-stress files at one size only "
                      f"(L = {Ls[0]}); the rule compares rho(S, L) of the two largest sizes: add a fixed-stress "
                      f"run at another L at this Sigma (the single-size tau is reported beside)")
    small, large = by_L[Ls[-2]], by_L[Ls[-1]]
    e = ov.tau_overlap_estimate(_size_data(small), _size_data(large), resampler, opt.window("Soverlap"),
                                source=f"fixed_stress L={Ls[-1]} Sigma={sigma:g}, in the overlap with L={Ls[-2]}")
    e.extra.update({"sigma": sigma, "path": label(large)})
    return e


def add_tau_overlaps(rep: Report, files: list[dict], opt: Options, resampler: Resampler, exps: Exponents) -> None:
    """tau from the overlap of sizes at every Sigma with 2 or more sizes. The two largest sizes give the row
    (an error when it cannot be given); each pair below gives one more row, for the drift with L (a warning
    when it cannot). The paper's tau is that of the Sigma nearest Sigma_c."""
    rows = []
    for sigma, group in same_sigma_groups(files):
        Ls = sorted({r["scene"].lattice.L for r in group})
        if len(Ls) < 2:
            rep.skipped.append(f"tau from the overlap of sizes at Sigma={sigma:g}: one size only (L={Ls[0]}); "
                               f"add fixed-stress files at another L at this Sigma")
            continue
        for k in range(2, len(Ls)):
            sub = [r for r in group if r["scene"].lattice.L <= Ls[k - 1]]
            try:
                rep.rows.append(tau_from_overlap(sub, opt, resampler))
            except AnalysisError as exc:
                rep.warnings.append(f"tau from the overlap of L={Ls[k - 2]} and L={Ls[k - 1]} at Sigma={sigma:g} "
                                    f"(a pair below the two largest, for the drift with L): {exc}")
        e = attempt(rep, f"tau from the overlap of sizes at Sigma={sigma:g}",
                 partial(tau_from_overlap, group, opt, resampler))
        if e:
            rep.rows.append(e)
            rows.append(e)
    if rows:
        ref = exps.sigma_c.value if exps.sigma_c is not None else opt.sigma_c
        # without Sigma_c: the largest Sigma, the nearest to Sigma_c from below where avalanches stop
        exps.tau = (min(rows, key=lambda e: abs(e.extra["sigma"] - ref)) if ref is not None
                    else max(rows, key=lambda e: e.extra["sigma"]))


def tau_for_collapse(exps: Exponents, opt: Options) -> Estimate | None:
    """The fixed-stress tau the paper's collapse fixes: from the overlap of sizes, else the single-size tau of
    the largest L at the Sigma nearest Sigma_c (largest Sigma without Sigma_c)."""
    if exps.tau is not None:
        return exps.tau
    if not exps.tau_per_file:
        return None
    ref = exps.sigma_c.value if exps.sigma_c is not None else opt.sigma_c

    def key(e):
        sig = float(e.extra.get("sigma", math.nan))
        return (abs(sig - ref) if ref is not None else -sig, -e.extra["L"])
    return min(exps.tau_per_file, key=key)


def paper_row(exps: Exponents) -> dict:
    """The paper's tau: from the overlap of the two largest sizes, Sigma nearest Sigma_c."""
    return {"tau": exps.tau}
