"""From a list of results dicts to every estimate of the table (what ``fit`` and ``plot`` run): the router.

Files are classified by the analysis role of their protocol (``registry.ANALYSIS_ROLES``) and size, and each
is sent to the estimates it feeds:

* extremal files (one per L and d): <Sigma>(L), deltaSigma(L), <DeltaSigma>(L) per file, nu and Sigma_c
  (:mod:`.exponents.critical_stress`); theta from <DeltaSigma>(L) (:mod:`.exponents.theta`); d_f and z from the
  collapses of S_counts and T_counts and from moment ratios (:mod:`.exponents.cutoff`);
* fixed-stress files: tau per file and from the overlap of the two largest sizes at each Sigma
  (:mod:`.exponents.tau`) and theta from P(x) per file (:mod:`.exponents.theta`); d_f from the rho(S, L)
  collapse of the extremal files with that tau fixed (:mod:`.exponents.cutoff`);
* files with ``flow_windows``: one flow-curve point each (:mod:`.exponents.flow_points`); beta at the largest
  L, near Sigma_c over every size and from the flow-curve collapse (:mod:`.exponents.beta`);
* then the scaling relations (:mod:`.output.relations`) and the rows measured the model paper's way (each
  exponent module's ``paper_row``, gathered by :func:`~.exponents.add_paper_rows`).

Each estimate is one function of its module returning an :class:`~.methods.bootstrap.Estimate` or a small dataclass
of them, or raising (:mod:`.report` says how a refusal is recorded). :func:`analyse` calls them in table
order through :func:`~.report.attempt` and keeps in :class:`~.report.Exponents` the estimates others read.

Add an estimate (checklist; ``docs/architecture.md`` says more): a function in the module of its exponent
returning an Estimate (its row names written out, so grep finds them), its call here or in that module's
``add_*`` section, a field of ``Exponents`` if another estimate reads it, and a test in
``tests/test_analysis_pipeline.py``.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from .. import registry
from .common import MICROSCOPIC, AnalysisError, label, n_realisations
from .exponents import add_paper_rows
from .exponents.beta import add_flow
from .exponents.critical_stress import ExtremalSizes, goodness_of_L_fits, nu_and_sigma_c, signal_statistics
from .exponents.cutoff import DURATION_AXIS, SIZE_AXIS, add_cutoff_exponent, add_cutoff_levels, add_d_f_tau_fixed
from .exponents.flow_points import rule_sigma_c
from .exponents.tau import add_tau_overlaps, tau_of_file
from .exponents.theta import theta_from_increment, theta_from_px
from .methods import flow as fl
from .methods.bootstrap import Resampler
from .methods.stationarity import stationarity_warnings
from .output.relations import add_predictions
from .report import Exponents, Options, Report, attempt

#: ``analyse``'s argument and result, and the windows an ``Options`` takes, are this module's public API.
__all__ = ["analyse", "Options", "Report", "WINDOW_NAMES", "FEW_REALISATIONS", "split_ensemble_warnings"]

WINDOW_NAMES = {
    "S": f"avalanche sizes [S_min, S_max] of the tau fit (default [{MICROSCOPIC:g}, L], refused when L < "
         f"{10 * MICROSCOPIC:g})",
    "x": "x range of the P(x) fits (default [1/N, 0.1])",
    "Scollapse": f"S range used in the rho(S, L) collapse (default [{MICROSCOPIC:g}, inf))",
    "Tcollapse": f"T range used in the rho(T, L) collapse (default [{MICROSCOPIC:g}, inf))",
    "L": "extremal sizes used in the fits against L (nu, Sigma_c, theta from <DeltaSigma>) and in the "
         "collapses (default all)",
    "flow": "Sigma - Sigma_c range of the Herschel-Bulkley fit at the largest L (default all Sigma > Sigma_c)",
    "Soverlap": f"S range of tau from the overlap of sizes: a given end bounds the rule's scan (default from "
                f"S = {MICROSCOPIC:g} up), both ends given: used as given",
    "flownear": f"Sigma - Sigma_c range of the Herschel-Bulkley fit near Sigma_c over every size (default "
                f"(0, {fl.NEAR_HI:g}])",
    "flowcollapse": f"Sigma - Sigma_c range of the flow-curve collapse (default (0, {fl.NEAR_HI:g}])",
}
FEW_REALISATIONS = 10  # below this, a warning that bootstrap intervals undercover


def _describe(res: dict) -> dict:
    scene = res["scene"]
    return {"path": label(res), "kind": scene.protocol.kind, "d": scene.lattice.d, "L": scene.lattice.L,
            "sigma": scene.protocol.sigma if scene.protocol.kind == "fixed_stress" else None,
            "n_real": n_realisations(res), "first_realisation": scene.run.first_realisation,
            "record": list(scene.record), "kernel": scene.model.kernel}


def split_ensemble_warnings(results: list[dict]) -> list[str]:
    """Files that are parts of one ensemble (same scene, other index ranges) would enter the fits as two
    systems of the same size; they belong merged into one file first."""
    from ..merge import ensemble_differences
    out, seen = [], set()
    for i, a in enumerate(results):
        for b in results[i + 1:]:
            if id(b) in seen or ensemble_differences(a["scene"], b["scene"]):
                continue
            seen.add(id(b))
            ra, rb = a["scene"].realisation_indices, b["scene"].realisation_indices
            out.append(f"{label(a)} (realisations {ra.start}..{ra.stop - 1}) and {label(b)} (realisations "
                       f"{rb.start}..{rb.stop - 1}) are parts of one ensemble: merge them first "
                       f"(python -m epm_mpi merge ... -o ALL.h5), or each enters the fits as a size of its own")
    return out


def _recorded_strain(res: dict) -> float:
    """Realisations x recorded strain of a file: the size of its ensemble."""
    sc = res["scene"]
    return len(sc.realisation_indices) * sc.run.strain


def _recorded_text(res: dict) -> str:
    sc = res["scene"]
    return f"{len(sc.realisation_indices)} realisations x {sc.run.strain:g} strain"


@dataclass
class _Files:
    extremal: list          # one per L, increasing L
    extremal_fit: list      # those inside --window L
    fixed_stress: list
    flow: list              # files with flow windows (the flow-curve points among them: is_flow_point)
    d: int | None           # the dimension of the extremal files


def _classify(results: list[dict], rep: Report, opt: Options) -> _Files:
    role = {id(r): registry.protocol(r["scene"].protocol.kind).analysis_role for r in results}
    ext = [r for r in results if role[id(r)] == "signal"]
    fxs = [r for r in results if role[id(r)] == "avalanches_at_sigma"]
    # every file with flow windows; which of them are flow-curve points is decided in add_flow, once Sigma_c is
    # known (is_flow_point)
    flows = [r for r in results if "flow_windows" in r.get("realisations", {})]
    for r in results:
        if role[id(r)] == "flow_only" and not any(r is f for f in flows):
            rep.warnings.append(f"{label(r)}: protocol {r['scene'].protocol.kind} files feed only the flow curve, "
                                "and this one recorded no flow windows: it is not used")
    dims = sorted({r["scene"].lattice.d for r in ext})
    if len(dims) > 1:
        rep.errors.append(f"extremal files mix d = {dims}: pass files of one dimension per fit")
        ext = [r for r in ext if r["scene"].lattice.d == dims[0]]
    by_L: dict[int, dict] = {}
    for r in ext:  # one ensemble a size: the one that recorded more strain (e.g. a tiling source's stub beside
        L = r["scene"].lattice.L  # the size's own ensemble, campaigns/extremal_3d_96.toml), and the reader told
        if L not in by_L:
            by_L[L] = r
            continue
        keep, drop = sorted((by_L[L], r), key=_recorded_strain, reverse=True)
        by_L[L] = keep
        rep.warnings.append(f"two extremal files at L = {L}: {label(keep)} ({_recorded_text(keep)}) is used, "
                            f"{label(drop)} ({_recorded_text(drop)}) is not (one ensemble a size; parts of one "
                            "ensemble are merged first: python -m epm_mpi merge)")
    ext = [by_L[L] for L in sorted(by_L)]
    Lwin = opt.window("L")
    ext_fit = [r for r in ext if (Lwin.lo is None or r["scene"].lattice.L >= Lwin.lo)
               and (Lwin.hi is None or r["scene"].lattice.L <= Lwin.hi)]
    return _Files(ext, ext_fit, fxs, flows, dims[0] if dims else None)


def analyse(results: list[dict], options: Options | None = None, resampler: Resampler | None = None) -> Report:
    """Every estimate the files allow, in table order; what cannot be estimated is listed, with why."""
    opt = options or Options()
    resampler = resampler or Resampler()
    rep = Report()
    if not results:
        raise AnalysisError("no result files given")
    for res in results:
        resampler.identify(label(res), res.get("attrs", {}).get("scene_toml"),
                           res.get("realisations", {}).get("index"))
        rep.files.append(_describe(res))
        rep.warnings.extend(stationarity_warnings(res, opt.z_max))
    rep.warnings.extend(split_ensemble_warnings(results))
    few = [f for f in rep.files if 0 < f["n_real"] < FEW_REALISATIONS]
    if few and not resampler.small_sample:
        rep.warnings.append(f"{len(few)} file(s) have fewer than {FEW_REALISATIONS} realisations (e.g. "
                            f"{few[0]['path']}: {few[0]['n_real']}): bootstrap intervals over so few realisations "
                            f"undercover (95% intervals cover ~78% at 4, ~91% at 8); run more realisations or "
                            f"pass --small-sample-correction")
    files = _classify(results, rep, opt)
    exps = Exponents()
    sizes = _extremal(rep, files, resampler, exps)
    if files.extremal_fit:
        add_cutoff_exponent(rep, files.extremal_fit, SIZE_AXIS, opt, resampler, exps)
        add_cutoff_exponent(rep, files.extremal_fit, DURATION_AXIS, opt, resampler, exps)
    _fixed_stress(rep, files.fixed_stress, opt, resampler, exps)
    if len({r["scene"].lattice.L for r in files.extremal_fit}) >= 2:
        add_d_f_tau_fixed(rep, files.extremal_fit, opt, resampler, exps)
        add_cutoff_levels(rep, files.extremal_fit, opt, resampler, exps)
    rep.data["flow_sigma_c"] = rule_sigma_c(opt, exps)[0]
    flow_rows = add_flow(rep, files.flow, sizes, opt, resampler, exps) if files.flow else []
    add_predictions(rep, resampler, exps, files.d, opt)
    add_paper_rows(rep, exps, opt)
    rep.rows.extend(flow_rows)
    return rep


def _extremal(rep: Report, files: _Files, resampler: Resampler, exps: Exponents) -> ExtremalSizes | None:
    """Per-L signal statistics; nu, Sigma_c and theta from <DeltaSigma> against L."""
    blocks = {}
    for r in files.extremal:
        sb = r.get("realisations", {}).get("signal_blocks")
        if sb is not None:  # enters the fits against L even when its own bootstrap is refused
            blocks[label(r)] = np.asarray(sb)
        stats = attempt(rep, f"stress signal of {label(r)}", partial(signal_statistics, r, resampler))
        if stats:
            rep.rows.extend(stats.rows())
    fit_files = [r for r in files.extremal_fit if label(r) in blocks]
    if not fit_files or files.d is None:
        return None
    keys = [label(r) for r in fit_files]
    sizes = ExtremalSizes(Ls=np.array([r["scene"].lattice.L for r in fit_files], float),
                          blocks=[blocks[k] for k in keys], keys=keys)
    critical = attempt(rep, "nu and Sigma_c", partial(nu_and_sigma_c, sizes, resampler))
    if critical:
        exps.nu, exps.sigma_c = critical.nu, critical.sigma_c
        rep.rows.extend([critical.nu, critical.sigma_c])
    theta = attempt(rep, "theta from <DeltaSigma>(L)", partial(theta_from_increment, sizes, files.d, resampler))
    if theta:
        exps.theta_increment = theta
        rep.rows.append(theta)
    rep.data["extremal"] = {"L": sizes.Ls, "files": keys}
    goodness_of_L_fits(rep, sizes.Ls, exps)
    return sizes


def _fixed_stress(rep: Report, files: list[dict], opt: Options, resampler: Resampler, exps: Exponents) -> None:
    """tau and theta from P(x) of each fixed-stress file, by L then Sigma."""
    for r in sorted(files, key=lambda r: (r["scene"].lattice.L, r["scene"].protocol.sigma)):
        key = label(r)
        has = set(r.get("realisations", {})) | set(r.get("ragged", {}))
        if has & {"S_counts", "aval_S"}:
            tau = attempt(rep, f"tau from {key}", partial(tau_of_file, r, opt, resampler))
            if tau:
                rep.rows.append(tau)
                exps.tau_per_file.append(tau)
        wx = opt.window("x").resolve(1.0 / r["scene"].N, 0.1)
        for form in (opt.px_forms if "px_counts" in has else ()):
            theta = attempt(rep, f"theta ({form}) from P(x) of {key}", partial(theta_from_px, r, form, resampler,
                                                                               wx if form != "loglog" else opt.window("x")))
            if theta:
                rep.rows.append(theta)
                exps.theta_px.append(theta)
    with_sizes = [r for r in files if (set(r.get("realisations", {})) | set(r.get("ragged", {})))
                  & {"S_counts", "aval_S"}]
    if with_sizes:
        add_tau_overlaps(rep, with_sizes, opt, resampler, exps)
