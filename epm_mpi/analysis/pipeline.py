"""From a list of results dicts to every estimate of the table (what ``fit`` and ``plot`` run).

Files are classified by protocol and size:

* extremal files (one per L and d): <Sigma>(L), deltaSigma(L), <DeltaSigma>(L)
  per file; nu and Sigma_c; theta from <DeltaSigma>(L); d_f and z from the
  collapses of S_counts and T_counts;
* fixed-stress files: tau (raw ``aval_S`` samples if recorded, else the S
  histogram) and theta from P(x), per file;
* files with ``flow_windows``: one flow-curve point (Sigma, gamma_dot) each;
  beta from the Herschel-Bulkley fit at the largest L, given Sigma_c.

An estimator whose data are absent is *skipped* (listed, not an error); one
whose data are present but unusable (window outside the data, too few
realisations, ...) is listed under *errors* with the reason.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import registry
from ..observables import FLOW_FIELDS, signal_stats
from . import collapse as col
from . import fits
from .bootstrap import Estimate, Resampler
from .common import (MICROSCOPIC, AnalysisError, NotApplicable, Refused, Window, label, n_realisations, need,
                     need_ragged)
from .stationarity import stationarity_warnings

WINDOW_NAMES = {
    "S": f"avalanche sizes [S_min, S_max] of the tau fit (default [{MICROSCOPIC:g}, L], refused when L < "
         f"{10 * MICROSCOPIC:g})",
    "x": "x range of the P(x) fits (default [1/N, 0.1])",
    "Scollapse": f"S range used in the rho(S, L) collapse (default [{MICROSCOPIC:g}, inf))",
    "Tcollapse": f"T range used in the rho(T, L) collapse (default [{MICROSCOPIC:g}, inf))",
    "L": "extremal sizes used in the fits against L (nu, Sigma_c, theta from <DeltaSigma>) and in the "
         "collapses (default all)",
    "flow": "Sigma - Sigma_c range of the Herschel-Bulkley fit (default all Sigma > Sigma_c)",
}
FEW_REALISATIONS = 10  # below this, a warning that bootstrap intervals undercover
MAX_COLLAPSE_CHI2 = 10.0  # chi2 per overlapping point above which a collapse is refused (default)
POOR_FIT = 4.0         # chi2/dof of a fit against L above which it is flagged
TAU_MIN_SPAN = 10.0    # the default tau window must span a decade, else tau is refused
#: What each duration histogram measures (said in the rows of z).
DURATIONS = {"T_onset_counts": "T from the onset (load) to the last yield",
             "T_counts": "T from the first yield to the last"}
#: The raw per-avalanche column holding the same quantity as a histogram (moments from it when recorded).
RAGGED_OF = {"S_counts": "aval_S", "T_onset_counts": "aval_T_onset", "T_counts": "aval_T"}
_FT = FLOW_FIELDS.index("time")
_FG = FLOW_FIELDS.index("dgamma")
_FI = FLOW_FIELDS.index("int_sigma_dt")


@dataclass
class Options:
    windows: dict = field(default_factory=dict)       # name -> Window
    px_forms: tuple = ("offset", "power")
    sigma_c: float | None = None                     # given Sigma_c for beta (None: from extremal, else free)
    theta_from: str = "auto"                         # auto | px | increment (for the tau prediction)
    z_max: float = 3.0                               # stationarity threshold (sigma)
    max_collapse_chi2: float = MAX_COLLAPSE_CHI2      # a collapse worse than this is refused

    def window(self, name: str) -> Window:
        return self.windows.get(name, Window())


@dataclass
class Report:
    rows: list = field(default_factory=list)          # Estimate
    predictions: list = field(default_factory=list)   # (relation, predicted Estimate, measured Estimate | None)
    warnings: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    errors: list = field(default_factory=list)
    files: list = field(default_factory=list)
    data: dict = field(default_factory=dict)          # what the plots need

    def get(self, name: str, source_contains: str = "") -> Estimate | None:
        for e in self.rows:
            if e.name == name and source_contains in e.source:
                return e
        return None


def _describe(res: dict) -> dict:
    sc = res["scene"]
    return {"path": label(res), "kind": sc.protocol.kind, "d": sc.lattice.d, "L": sc.lattice.L,
            "sigma": sc.protocol.sigma if sc.protocol.kind == "fixed_stress" else None,
            "n_real": n_realisations(res), "first_realisation": sc.run.first_realisation,
            "record": list(sc.record), "kernel": sc.model.kernel}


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


def _try(report: Report, what: str, fn):
    try:
        return fn()
    except Refused as exc:
        report.errors.append(f"{what}: refused: {exc}")
    except NotApplicable as exc:
        report.skipped.append(f"{what}: {exc}")
    except AnalysisError as exc:
        report.errors.append(f"{what}: {exc}")
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:  # numerical failure: say so, go on
        report.errors.append(f"{what}: numerical failure ({type(exc).__name__}: {exc})")
    return None


def _sig_stats(sb: np.ndarray, idx) -> dict:
    blocks = sb[idx].reshape(-1, sb.shape[-1])
    st = signal_stats(blocks)
    if not math.isfinite(st["sigma_mean"]):
        raise AnalysisError("no avalanche in the recorded stress signal")
    return st


def _flow_point(fw: np.ndarray, idx) -> tuple[float, float]:
    t = fw[idx].reshape(-1, fw.shape[-1]).sum(axis=0)
    if t[_FT] <= 0:
        raise AnalysisError("no recorded time in the flow windows")
    return t[_FI] / t[_FT], t[_FG] / t[_FT]


def analyse(results: list[dict], options: Options | None = None, resampler: Resampler | None = None) -> Report:
    opt = options or Options()
    rs = resampler or Resampler()
    rep = Report()
    if not results:
        raise AnalysisError("no result files given")
    for res in results:
        rep.files.append(_describe(res))
        rep.warnings.extend(stationarity_warnings(res, opt.z_max))
    rep.warnings.extend(split_ensemble_warnings(results))
    few = [f for f in rep.files if 0 < f["n_real"] < FEW_REALISATIONS]
    if few and not rs.small_sample:
        rep.warnings.append(f"{len(few)} file(s) have fewer than {FEW_REALISATIONS} realisations (e.g. "
                            f"{few[0]['path']}: {few[0]['n_real']}): bootstrap intervals over so few realisations "
                            f"undercover (95% intervals cover ~78% at 4, ~91% at 8); run more realisations or "
                            f"pass --small-sample-correction")

    role = {id(r): registry.protocol(r["scene"].protocol.kind).analysis_role for r in results}
    ext = [r for r in results if role[id(r)] == "signal"]
    fxs = [r for r in results if role[id(r)] == "avalanches_at_sigma"]
    flows = [r for r in results if "flow_windows" in r.get("realisations", {})]
    for r in results:
        if role[id(r)] == "flow_only" and r not in flows:
            rep.warnings.append(f"{label(r)}: protocol {r['scene'].protocol.kind} files feed only the flow curve, "
                                "and this one recorded no flow windows: it is not used")
    # --- extremal: per-L signal statistics ---
    dims = sorted({r["scene"].lattice.d for r in ext})
    if len(dims) > 1:
        rep.errors.append(f"extremal files mix d = {dims}: pass files of one dimension per fit")
        ext = [r for r in ext if r["scene"].lattice.d == dims[0]]
    seen = {}
    for r in ext:
        L = r["scene"].lattice.L
        if L in seen:
            rep.errors.append(f"two extremal files at L = {L} ({seen[L]} and {label(r)}): the second is ignored")
        else:
            seen[L] = label(r)
    ext = sorted([r for r in ext if seen.get(r["scene"].lattice.L) == label(r)], key=lambda r: r["scene"].lattice.L)
    Lwin = opt.window("L")
    ext_fit = [r for r in ext if (Lwin.lo is None or r["scene"].lattice.L >= Lwin.lo)
               and (Lwin.hi is None or r["scene"].lattice.L <= Lwin.hi)]
    sig = {}
    for r in ext:
        L = r["scene"].lattice.L

        def per_file(r=r, L=L):
            sb = need(r, "signal_blocks", "the extremal stress signal")
            sig[label(r)] = sb
            return rs.run(("<Sigma>", "deltaSigma", "<DeltaSigma>"),
                          lambda idx: [_sig_stats(sb, idx[0])[k] for k in
                                       ("sigma_mean", "sigma_std", "mean_increment")],
                          [(label(r), sb.shape[0])], method="extremal stress signal, strain-weighted",
                          source=f"extremal L={L}")
        out = _try(rep, f"stress signal of {label(r)}", per_file)
        if out:
            for e in out:
                e.extra["L"] = L
            rep.rows.extend(out)
    d = dims[0] if dims else None
    est = {}
    fit_files = [r for r in ext_fit if label(r) in sig]
    if len(fit_files) >= 1 and d is not None:
        Ls = np.array([r["scene"].lattice.L for r in fit_files], float)
        sbs = [sig[label(r)] for r in fit_files]
        keys = [label(r) for r in fit_files]
        groups = list(zip(keys, [s.shape[0] for s in sbs]))

        def nu_sc(idx):
            st = [_sig_stats(s, i) for s, i in zip(sbs, idx)]
            f = col.fit_nu_sigma_c(Ls, [x["sigma_mean"] for x in st], [x["sigma_std"] for x in st])
            return f["nu"], f["sigma_c"]

        def run_nu():
            if np.unique(Ls).size < 2:
                raise NotApplicable(f"extremal files at one size only (L = {sorted(set(Ls.astype(int).tolist()))}); "
                                    f"nu and Sigma_c need at least 2")
            return rs.run(("nu", "Sigma_c"), nu_sc, groups,
                          method="deltaSigma ~ L^(-1/nu); <Sigma> = Sigma_c + k deltaSigma (linear extrapolation)",
                          window={"L": [float(Ls.min()), float(Ls.max())]},
                          source="extremal, L = " + ",".join(str(int(v)) for v in Ls))
        out = _try(rep, "nu and Sigma_c", run_nu)
        if out:
            est["nu"], est["Sigma_c"] = out
            rep.rows.extend(out)

        def run_theta_inc():
            if np.unique(Ls).size < 2:
                raise NotApplicable("theta from <DeltaSigma>(L) needs extremal files at 2 or more sizes")
            return fits.theta_increment_estimate(list(Ls), [fits.increment_sums(s) for s in sbs], d, rs, keys)
        e = _try(rep, "theta from <DeltaSigma>(L)", run_theta_inc)
        if e:
            e.name = "theta"
            e.extra["from"] = "increment"
            est["theta_inc"] = e
            rep.rows.append(e)
        rep.data["extremal"] = {"L": Ls, "files": keys}
        _goodness_of_L_fits(rep, Ls, d, est)

    # --- d_f and z: collapses and moment ratios ---
    for what, key, names, wname in (("S", "S_counts", ("d_f", "tau (collapse)"), "Scollapse"),
                                    ("T", "T_counts", ("z", "tau_T (collapse)"), "Tcollapse")):
        if not ext_fit:
            break
        if what == "T" and all("T_onset_counts" in r.get("realisations", {}) for r in ext_fit):
            key = "T_onset_counts"  # the duration from the onset to the end (older files: first to last yield)
        data = f"{key}: {DURATIONS[key]}" if what == "T" else key
        sym = names[0]

        def run_col(what=what, key=key, names=names, wname=wname, data=data):
            hs = [need(r, key, f"the rho({what}, L) collapse") for r in ext_fit]
            Ls_ = [r["scene"].lattice.L for r in ext_fit]
            if len(set(Ls_)) < 2:
                raise NotApplicable(f"rho({what}, L) collapse needs extremal files at 2 or more sizes, got L = {Ls_}")
            w = opt.window(wname).resolve(MICROSCOPIC, None) if opt.window(wname).lo is None else opt.window(wname)
            edges = [r["edges"][what] for r in ext_fit]
            out = col.collapse_estimate(hs, edges, Ls_, rs, [label(r) for r in ext_fit],
                                        window=w, what=what, names=names)
            q = out[0].extra["quality"]
            if q > opt.max_collapse_chi2:
                raise Refused(f"the rho({what}, L) collapse gives {names[0]} = {out[0].value:.4g} at chi2 per "
                              f"overlapping point {q:.3g} > {opt.max_collapse_chi2:g} (--max-collapse-chi2): the "
                              f"curves do not collapse within their errors and the minimum may be spurious; "
                              f"raise the lower end of --window {wname}={w.lo:g}: or drop the smallest L "
                              f"(--window L={int(sorted(set(Ls_))[1])}:); {names[0]} from moment ratios is "
                              f"reported instead")
            moved = {}
            lo2 = 2 * w.lo
            if w.hi is None or lo2 < w.hi:
                try:
                    moved[f"{what}_min x2"] = col.fit_collapse([h.sum(axis=0) for h in hs], edges, Ls_,
                                                               Window(lo2, w.hi), what=what)["exponent"]
                except AnalysisError as exc:
                    moved[f"{what}_min x2"] = f"no fit ({exc})"
            for e in out:
                e.apply_scale_factor("chi2/pt", q)
                e.extra["from"] = "collapse"
                e.source += f" ({data})"
            out[0].extra["window_moved"] = moved
            return out
        out = _try(rep, f"collapse of rho({what}, L)", run_col)
        if out:
            est[names[0]] = out[0]
            est[names[0] + "_tau"] = out[1]
            rep.rows.extend(out)

        def run_mom(what=what, key=key, data=data, sym=sym):
            rag = RAGGED_OF[key]
            sums = []
            for r in ext_fit:
                if rag in r.get("ragged", {}):
                    sums.append(col.moment_sums_from_samples(r["ragged"][rag]))
                else:
                    sums.append(col.moment_sums_from_counts(need(r, key, f"{sym} from moment ratios"),
                                                            r["edges"][what]))
            Ls_ = [r["scene"].lattice.L for r in ext_fit]
            if len(set(Ls_)) < 2:
                raise NotApplicable(f"{sym} from moment ratios needs extremal files at 2 or more sizes, "
                                    f"got L = {Ls_}")
            used = rag if all(rag in r.get("ragged", {}) for r in ext_fit) else key
            out = []
            for k in (1, 2):
                e = col.moment_ratio_estimate(sums, Ls_, k, rs, [label(r) for r in ext_fit], name=sym, what=what)
                e.source += f" ({used}" + (f": {DURATIONS[key]})" if what == "T" else ")")
                out.append(e)
            return out
        mom = _try(rep, f"{sym} from moment ratios of rho({what}, L)", run_mom)
        if mom:
            rep.rows.extend(mom)
            est.setdefault(sym, mom[-1])  # the collapse if accepted, else <X^3>/<X^2>
            c = out[0] if out else None
            m = mom[-1]
            if c is not None and abs(c.value - m.value) > math.hypot(c.err, m.err):
                rep.warnings.append(
                    f"{sym}: the rho({what}, L) collapse ({c.value:.4g} [{c.lo:.4g}, {c.hi:.4g}]) and the moment "
                    f"ratio <{what}^3>/<{what}^2> ({m.value:.4g} [{m.lo:.4g}, {m.hi:.4g}]) disagree beyond their "
                    f"intervals: at least one is not yet in its scaling regime; raise --window {wname}=LO: or "
                    f"drop the smallest L (--window L=LO:)")

    # --- fixed stress: tau, theta from P(x) ---
    for r in sorted(fxs, key=lambda r: (r["scene"].lattice.L, r["scene"].protocol.sigma)):
        sc = r["scene"]
        src = f"fixed_stress L={sc.lattice.L} Sigma={sc.protocol.sigma:g}"
        key = label(r)

        def run_tau(r=r, src=src, key=key, L=sc.lattice.L):
            given = opt.window("S")
            if given.lo is None and (given.hi if given.hi is not None else L) < TAU_MIN_SPAN * MICROSCOPIC:
                raise Refused(f"the default tau window [S_min, S_max] = [{MICROSCOPIC:g}, "
                              f"{given.hi if given.hi is not None else L:g}] spans less than a factor "
                              f"{TAU_MIN_SPAN:g} (S_min = {MICROSCOPIC:g}: ten events; S_max = L); set it from "
                              f"the rho(S) figure with --window S=LO:HI, LO above the one-event regime (S ~ 1) "
                              f"and HI below the cut-off")
            wS = given.resolve(MICROSCOPIC, float(L))
            raw = "aval_S" in r.get("ragged", {})
            if raw:
                samples = need_ragged(r, "aval_S", "tau")
                e = fits.tau_samples_estimate(samples, wS, rs, key, source=src)
                point = lambda w: fits.fit_tau_samples(np.concatenate(samples), w.lo, w.hi)  # noqa: E731
            else:
                counts = need(r, "S_counts", "tau")
                e = fits.tau_binned_estimate(counts, r["edges"]["S"], wS, rs, key, source=src)
                point = lambda w: fits.fit_tau_binned(counts.sum(axis=0), r["edges"]["S"], w)["tau"]  # noqa: E731
            e.extra["S_min rule"] = "given" if given.lo is not None else f"default: {MICROSCOPIC:g} (ten events)"
            moved = {}
            for lab, f in (("S_min/2", 0.5), ("S_min x2", 2.0)):
                try:
                    moved[lab] = point(Window(wS.lo * f, wS.hi))
                except AnalysisError as exc:
                    moved[lab] = f"no fit ({exc})"
            e.extra["window_moved"] = moved
            return e
        has = set(r.get("realisations", {})) | set(r.get("ragged", {}))
        e = _try(rep, f"tau from {key}", run_tau) if has & {"S_counts", "aval_S"} else None
        if e:
            e.extra["L"] = sc.lattice.L
            rep.rows.append(e)
            est.setdefault("tau_list", []).append(e)
        wx = opt.window("x").resolve(1.0 / sc.N, 0.1)
        for form in (opt.px_forms if "px_counts" in has else ()):
            def run_px(r=r, src=src, key=key, form=form, wx=wx):
                return fits.theta_px_estimate(need(r, "px_counts", "theta from P(x)"), r["edges"]["x"], wx, rs, key,
                                              form=form, source=src)
            e = _try(rep, f"theta ({form}) from P(x) of {key}", run_px)
            if e:
                e.extra["L"] = sc.lattice.L
                e.extra["from"] = "px"
                e.extra["path"] = key
                rep.rows.append(e)
                est.setdefault("theta_px", []).append(e)

    # --- flow curve: beta ---
    if flows:
        pts = []
        for r in flows:
            fw = need(r, "flow_windows", "the flow curve")
            pts.append((label(r), r["scene"].lattice.L, fw))
        Lmax = max(p[1] for p in pts)
        use = [p for p in pts if p[1] == Lmax]
        wf = opt.window("flow")
        ext_groups = [(label(r), sig[label(r)].shape[0]) for r in fit_files] if fit_files else []

        def flow_pts(idx):
            return np.array([_flow_point(fw, i) for (_, _, fw), i in zip(use, idx)])

        if opt.sigma_c is not None:
            sc_mode = "given"
        elif "Sigma_c" in est:
            sc_mode = "extremal"
        else:
            sc_mode = "free"

        def beta_stat(idx):
            if sc_mode == "extremal":
                n_e = len(ext_groups)
                _, sc_ = nu_sc(idx[:n_e])
                p = flow_pts(idx[n_e:])
            else:
                sc_ = opt.sigma_c if sc_mode == "given" else None
                p = flow_pts(idx)
            return col.fit_herschel_bulkley(p[:, 0], p[:, 1], sc_, wf)["beta"]

        def run_beta():
            groups = (ext_groups if sc_mode == "extremal" else []) + [(k, fw.shape[0]) for k, _, fw in use]
            e = rs.run("beta", beta_stat, groups,
                       method=f"Herschel-Bulkley gamma_dot = A (Sigma - Sigma_c)^beta, log-log LSQ, Sigma_c {sc_mode}",
                       window={"Sigma-Sigma_c": [wf.lo, wf.hi]}, source=f"flow curve L={Lmax}, {len(use)} points")
            p = flow_pts([np.arange(fw.shape[0]) for _, _, fw in use])
            scv = opt.sigma_c if sc_mode == "given" else (est["Sigma_c"].value if sc_mode == "extremal" else None)
            e.extra.update(col.fit_herschel_bulkley(p[:, 0], p[:, 1], scv, wf))
            e.window = {"Sigma-Sigma_c": [wf.lo, wf.hi], "points used": e.extra["used"]}
            return e
        e = _try(rep, "beta", run_beta)
        if e:
            est["beta"] = e
            rep.rows.append(e)
        allp = []
        flow_rows = []
        for k, L, fw in sorted(pts, key=lambda p: (p[1], p[0])):
            try:
                s_, g_ = _flow_point(fw, np.arange(fw.shape[0]))
                allp.append((L, s_, g_))
                out = rs.run(("Sigma (flow)", "gamma_dot"), lambda idx, fw=fw: _flow_point(fw, idx[0]),
                             [(k, fw.shape[0])], method="flow windows: integral Sigma dt / time, strain / time",
                             source=f"flow L={L} {k}")
                for e in out:
                    e.extra["L"] = L
                flow_rows.extend(out)
            except AnalysisError as exc:
                rep.errors.append(f"flow point of {k}: {exc}")
        rep.data["flow"] = np.array(allp, float).reshape(-1, 3)
        rep.data["flow_rows"] = flow_rows

    # --- scaling relations ---
    _predictions(rep, rs, est, d, opt)
    rep.rows.extend(rep.data.get("flow_rows", []))
    return rep


def _goodness_of_L_fits(rep: Report, Ls: np.ndarray, d, est: dict) -> None:
    """The chi2/dof of each fit against L, with the bootstrap errors of the per-L values; recorded in the
    estimate, which is widened by sqrt(chi2/dof) when above 1, and a warning above POOR_FIT."""
    per = {}
    for e in rep.rows:
        if e.name in ("<Sigma>", "deltaSigma", "<DeltaSigma>") and e.replicates is not None:
            per.setdefault(e.name, {})[e.extra.get("L")] = (e.value, float(np.nanstd(e.replicates, ddof=1)))
    need_ = [per.get(k, {}) for k in ("<Sigma>", "deltaSigma", "<DeltaSigma>")]
    if any(set(int(v) for v in Ls) - set(m) for m in need_):
        return
    val = lambda k, i: np.array([per[k][int(L)][i] for L in Ls])  # noqa: E731
    lnL = np.log(Ls)
    logs = lambda k: (np.log(val(k, 0)), val(k, 1) / val(k, 0))  # noqa: E731
    checks = (("nu: deltaSigma(L) ~ L^(-1/nu)", ("nu",), lnL, *logs("deltaSigma")),
              ("Sigma_c: <Sigma> linear in deltaSigma", ("Sigma_c",), val("deltaSigma", 0), val("<Sigma>", 0),
               val("<Sigma>", 1)),
              ("theta: <DeltaSigma>(L) ~ L^(-d/(1+theta))", ("theta_inc",), lnL, *logs("<DeltaSigma>")))
    for what, keys, x, y, sy in checks:
        c = fits.line_chi2_dof(x, y, sy)
        rep.data.setdefault("chi2_dof", {})[what.split(":")[0]] = c
        for k in keys:
            if k in est:
                est[k].apply_scale_factor("chi2/dof", c)
        if math.isfinite(c) and c > POOR_FIT:
            rep.warnings.append(f"{what} misses the points by more than their errors over L = "
                                f"{','.join(str(int(v)) for v in Ls)} (chi2/dof = {c:.3g}): corrections to scaling; "
                                f"its interval is widened by sqrt(chi2/dof) = {math.sqrt(c):.3g}; "
                                f"drop the smallest L (--window L={int(Ls[1])}:)")


def _pick_theta(est: dict, opt: Options):
    px = est.get("theta_px", [])
    if opt.theta_from in ("auto", "px") and px:
        Lmax = max(e.extra["L"] for e in px)
        best = [e for e in px if e.extra["L"] == Lmax]
        for form in ("offset", "power"):
            for e in best:
                if e.extra.get("form") == form:
                    return e
    if opt.theta_from in ("auto", "increment"):
        return est.get("theta_inc")
    return None


def _predictions(rep: Report, rs: Resampler, est: dict, d, opt: Options) -> None:
    if d is None:
        d_all = sorted({f["d"] for f in rep.files})
        d = d_all[0] if d_all else None
    if d is None:
        return
    theta = _pick_theta(est, opt)
    d_f, z = est.get("d_f"), est.get("z")
    taus = est.get("tau_list", [])
    tau_meas = max(taus, key=lambda e: e.extra["L"]) if taus else est.get("d_f_tau")
    todo = [
        ("tau = 2 - theta/(theta+1) d/d_f", "tau", ("theta", "d_f"), (theta, d_f),
         lambda t, f: col.tau_prediction(t, f, d), tau_meas),
        ("beta = 1 + z/(d-d_f)", "beta", ("z", "d_f"), (z, d_f),
         lambda zz, f: col.beta_prediction(zz, f, d), est.get("beta")),
        ("nu = 1/(d-d_f)", "nu", ("d_f",), (d_f,), lambda f: col.nu_prediction(f, d), est.get("nu")),
    ]
    for rel, name, in_names, inputs, func, meas in todo:
        missing = [n for n, i in zip(in_names, inputs) if i is None]
        if missing:
            rep.skipped.append(f"prediction {rel}: no estimate of {', '.join(missing)}")
            continue
        try:
            p = rs.derived(name + " (predicted)", func, inputs, method=rel)
        except AnalysisError as exc:
            rep.errors.append(f"prediction {rel}: {exc}")
            continue
        p.source = ", ".join(f"{i.name}" + (f" ({i.extra['from']})" if i.extra.get("from") else "")
                             + f" [{i.source}]" for i in inputs)
        rep.predictions.append((rel, p, meas))
