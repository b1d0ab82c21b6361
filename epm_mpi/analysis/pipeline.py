"""From a list of results dicts to every estimate of the table (what ``fit`` and ``plot`` run).

Files are classified by protocol and size:

* extremal files (one per L and d): <Sigma>(L), deltaSigma(L), <DeltaSigma>(L)
  per file; nu and Sigma_c; theta from <DeltaSigma>(L); d_f and z from the
  collapses of S_counts and T_counts;
* fixed-stress files: tau (raw ``aval_S`` samples if recorded, else the S
  histogram) and theta from P(x), per file; tau from the overlap of the two
  largest sizes at each Sigma (the model paper's tau); d_f from the rho(S, L)
  collapse of the extremal files with that tau fixed (the paper's d_f);
* files with ``flow_windows``: one flow-curve point (Sigma, gamma_dot) each (:func:`is_flow_point`: with
  a Sigma_c, every fixed-stress file above it, its stops and kicks counted, :func:`stops_and_kicks`);
  beta from the Herschel-Bulkley fit at the largest L, given Sigma_c; beta
  near Sigma_c over every size (the paper's beta) and from the flow-curve
  collapse with nu and Sigma_c from the extremal fit.

``Report.paper`` names, per exponent, the row measured the paper's way
(``PAPER_METHODS``); the table puts it first (``table.by_exponent``).

Each estimate is one function (``signal_statistics``, ``nu_and_sigma_c``,
``theta_from_increment``, ``collapse``, ``moment_ratios``, ``tau_of_file``,
``tau_from_overlap``, ``collapse_tau_fixed``, ``theta_from_px``,
``beta_of_flow``, ``beta_near_sigma_c``, ``flow_collapse``, ``flow_point``,
``scaling_relations``)
returning an :class:`~.bootstrap.Estimate` (value, interval, window, sizes,
method, failed replicates) or a small dataclass of them. It refuses by
raising: :class:`NotApplicable` when its data are absent (*skipped*: listed,
not an error), :class:`Refused` or :class:`AnalysisError` when they are
present but unusable (window outside the data, too few realisations, a fit
that does not describe them: listed under *errors* with the reason). A
refused collapse carries its estimates (``Refused.shown``): ``_try`` puts
them in the table marked refused, and nothing reads them.
:func:`analyse` calls them in table order through ``_try``, which records
the refusals, and keeps in :class:`Exponents` the estimates others read.

Add an estimate (checklist; ``docs/architecture.md`` says more): a function
here returning an Estimate (its row names written out, so grep finds them),
a call in :func:`analyse` or one of its sections, a field of ``Exponents`` if
another estimate reads it, and a test in ``tests/test_analysis_pipeline.py``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial
from typing import Callable

import numpy as np

from .. import registry
from ..observables import FLOW_FIELDS, bin_counts, signal_stats
from . import collapse as col
from . import fits
from . import flow as fl
from . import overlap as ov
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
    "flow": "Sigma - Sigma_c range of the Herschel-Bulkley fit at the largest L (default all Sigma > Sigma_c)",
    "Soverlap": f"S range of tau from the overlap of sizes: a given end bounds the rule's scan (default from "
                f"S = {MICROSCOPIC:g} up), both ends given: used as given",
    "flownear": f"Sigma - Sigma_c range of the Herschel-Bulkley fit near Sigma_c over every size (default "
                f"(0, {fl.NEAR_HI:g}])",
    "flowcollapse": f"Sigma - Sigma_c range of the flow-curve collapse (default (0, {fl.NEAR_HI:g}])",
}
FEW_REALISATIONS = 10  # below this, a warning that bootstrap intervals undercover
#: (Sigma - Sigma_c) L^(1/nu) below which beta near Sigma_c warns of finite-size rounding: the scaling
#: variable of order one is where the size of the system, not the distance to Sigma_c, sets the rate.
ROUNDING_X = 1.0
MAX_COLLAPSE_CHI2 = 10.0  # chi2 per overlapping point above which a collapse is refused (default)
POOR_FIT = 4.0         # chi2/dof of a fit against L above which it is flagged
TAU_MIN_SPAN = 10.0    # the default tau window must span a decade, else tau is refused
#: What each duration histogram measures (said in the rows of z).
DURATIONS = {"T_onset_counts": "T from the onset (load) to the last yield",
             "T_counts": "T from the first yield to the last"}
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

    paper: dict = field(default_factory=dict)          # exponent -> its estimate by the paper's method (or why none)

    def get(self, name: str, source_contains: str = "", include_refused: bool = False) -> Estimate | None:
        """The first row called ``name`` (whose source contains ``source_contains``); refused rows, shown in the
        table with their value and chi2, are not results and are skipped unless ``include_refused``."""
        for e in self.rows:
            if e.name == name and source_contains in e.source and (include_refused or not e.refused):
                return e
        return None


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


def _try(report: Report, what: str, fn, shown: list | None = None):
    """``fn()``, or None with the reason recorded. A refusal carrying estimates (``Refused.shown``: a
    collapse whose chi2 is too large) puts them in the table marked refused, and in ``shown`` if given."""
    try:
        return fn()
    except Refused as exc:
        report.errors.append(f"{what}: refused: {exc}")
        for e in exc.shown:
            e.mark_refused(str(exc))
            report.rows.append(e)
            if shown is not None:
                shown.append(e)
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


# ---------------------------------------------------------------- which files are flow-curve points
_AVALANCHES, _KICKS = 1, 2  # columns of the per-realisation "counts" = [events, avalanches, kicks, loads]


def _flowing_fraction(res: dict) -> float:
    """Mean of ``flowing`` over the realisations (a file without the array counts as flowing)."""
    return float(np.mean(np.asarray(res.get("realisations", {}).get("flowing", [[1]]), float)))


def is_flow_point(result: dict, sigma_c=None) -> bool:
    """Whether a results file is a flow-curve point: the rule of :func:`analyse` (``campaign fit`` costs beta
    by it). ``sigma_c``: the Sigma_c of the analysis (a number, an Estimate, or None), i.e. ``--sigma-c`` or
    else the extremal extrapolation (``Report.data["flow_sigma_c"]`` holds the one ``analyse`` used).

    It needs ``flow_windows``. A protocol that never rests (fixed rate) always is one. A fixed-stress file,
    with a Sigma_c, iff its Sigma > Sigma_c: near Sigma_c a finite system stops now and then and is kicked
    on, which costs no time, so its gamma_dot is the rate of that intermittent flow; its stops and kicks are
    reported (:func:`stops_and_kicks`), not a criterion. Without a Sigma_c (and for any other protocol that
    rests), iff most realisations flowed to the end (mean ``flowing`` >= 0.5): a file whose realisations rest
    between avalanches (fixed stress at or below Sigma_c) records flow windows for the stationarity check of
    its recorded part only."""
    if "flow_windows" not in result.get("realisations", {}):
        return False
    spec = registry.protocol(result["scene"].protocol.kind)
    if not spec.rests:
        return True
    if sigma_c is not None and spec.analysis_role == "avalanches_at_sigma":
        return float(result["scene"].protocol.sigma) > float(getattr(sigma_c, "value", sigma_c))
    return _flowing_fraction(result) >= 0.5


def stops_and_kicks(res: dict) -> dict:
    """The stops and kicks of a file's recorded part, from its per-realisation ``counts`` (summed over the
    realisations; the flow-curve rows carry them in ``extra``).

    At fixed stress an avalanche ends when no site is unstable: the system stops, and kicks restart it; no
    time passes at rest or during the kicks (the clock runs only while a site is unstable), so gamma_dot =
    strain per site / time is the rate of the intermittent flow. Keys: ``stops`` (avalanches that ended, at
    rest, in the recorded part), ``kicks``, ``recorded_strain`` (strain per site, summed; ``totals``, else the
    flow windows), ``stops_per_strain``, ``kicks_per_stop``, ``realisations_stopped`` (with at least one
    stop), ``flowing_fraction`` (realisations that flowed to the end), ``n_real``; None where the file lacks
    the array (``stops_note`` says so)."""
    real = res.get("realisations", {})
    out = {"stops": None, "kicks": None, "recorded_strain": None, "stops_per_strain": None, "kicks_per_stop": None,
           "realisations_stopped": None, "flowing_fraction": _flowing_fraction(res) if "flowing" in real else None,
           "n_real": n_realisations(res)}
    if "counts" not in real:
        out["stops_note"] = "no 'counts' recorded: stops and kicks unknown"
        return out
    c = np.asarray(real["counts"], dtype=np.int64).reshape(-1, 4)
    stops, kicks = int(c[:, _AVALANCHES].sum()), int(c[:, _KICKS].sum())
    if "totals" in real:
        strain = float(np.asarray(real["totals"], float).reshape(-1, 3)[:, 0].sum())
    elif "flow_windows" in real:
        fw = np.asarray(real["flow_windows"], float)
        strain = float(fw[..., _FG].sum())
    else:
        strain = math.nan
    out.update({"stops": stops, "kicks": kicks, "recorded_strain": strain,
                "stops_per_strain": stops / strain if strain > 0 else None,
                "kicks_per_stop": kicks / stops if stops else None,
                "realisations_stopped": int(np.count_nonzero(c[:, _AVALANCHES]))})
    return out


def _stops_text(key: str, L: int, sigma: float, info: dict) -> str:
    """One flow point and its stops, for a warning."""
    def g(v):
        return "?" if v is None else f"{v:.3g}"
    flowed = info.get("flowing_fraction")
    n = info.get("n_real") or 0
    ended = "?" if flowed is None else str(int(round(flowed * n)))
    return (f"{key} (L={L}, Sigma={sigma:.5g}: {info.get('stops')} stops, {g(info.get('stops_per_strain'))} per "
            f"unit strain, {g(info.get('kicks_per_stop'))} kicks per stop, {ended}/{n} realisations flowed to "
            f"the end)")


# ---------------------------------------------------------------- typed results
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
class ExtremalSizes:
    """The extremal files fitted against L: their sizes and signal blocks, in increasing L."""

    Ls: np.ndarray
    blocks: list            # signal_blocks (n_real, blocks, fields), per file
    keys: list              # file labels (the resampler's keys)

    @property
    def groups(self) -> list[tuple[str, int]]:
        return list(zip(self.keys, [b.shape[0] for b in self.blocks]))

    def nu_sigma_c(self, idx) -> tuple[float, float]:
        """(nu, Sigma_c) from the resampled realisations ``idx`` of every file."""
        st = [_sig_stats(b, i) for b, i in zip(self.blocks, idx)]
        f = col.fit_nu_sigma_c(self.Ls, [x["sigma_mean"] for x in st], [x["sigma_std"] for x in st])
        return f["nu"], f["sigma_c"]


@dataclass
class SignalStatistics:
    """<Sigma>, deltaSigma and <DeltaSigma> of one extremal file."""

    sigma_mean: Estimate
    sigma_std: Estimate
    mean_increment: Estimate

    def rows(self) -> list[Estimate]:
        return [self.sigma_mean, self.sigma_std, self.mean_increment]


@dataclass
class CriticalStress:
    """nu and Sigma_c from one fit of the extremal signal against L (sharing replicates)."""

    nu: Estimate
    sigma_c: Estimate


@dataclass
class Collapse:
    """The cut-off exponent (d_f or z) and tau of an accepted rho(X, L) collapse."""

    exponent: Estimate
    tau: Estimate


@dataclass
class MomentRatios:
    """The cut-off exponent from <X^2>/<X> and from <X^3>/<X^2> against L."""

    second_over_first: Estimate
    third_over_second: Estimate


@dataclass
class Exponents:
    """The estimates other estimates read (beta, the goodness of fits, the scaling relations); None: none."""

    nu: Estimate | None = None
    sigma_c: Estimate | None = None
    theta_increment: Estimate | None = None  # theta from <DeltaSigma>(L)
    d_f: Estimate | None = None              # the collapse if accepted, else <S^3>/<S^2>
    d_f_tau: Estimate | None = None          # tau of the rho(S, L) collapse
    z: Estimate | None = None
    beta: Estimate | None = None
    tau_per_file: list = field(default_factory=list)   # tau of each fixed-stress file
    theta_px: list = field(default_factory=list)       # theta from P(x), each file and form
    tau: Estimate | None = None              # tau from the overlap of the two largest sizes, Sigma nearest Sigma_c
    d_f_tau_fixed: Estimate | None = None    # d_f of the rho(S, L) collapse with tau fixed to the fixed-stress tau
    beta_near: Estimate | None = None        # beta from Herschel-Bulkley near Sigma_c, every size
    beta_collapse: Estimate | None = None    # beta from the flow-curve collapse


# ---------------------------------------------------------------- the estimates
def signal_statistics(res: dict, resampler: Resampler) -> SignalStatistics:
    """<Sigma>, deltaSigma and <DeltaSigma> of one extremal file, bootstrapped over its realisations."""
    sb = need(res, "signal_blocks", "the extremal stress signal")
    L = res["scene"].lattice.L
    out = resampler.run(("<Sigma>", "deltaSigma", "<DeltaSigma>"), partial(_signal_point, sb),
                        [(label(res), sb.shape[0])], method="extremal stress signal, strain-weighted",
                        source=f"extremal L={L}")
    for e in out:
        e.extra["L"] = L
    return SignalStatistics(*out)


def _signal_point(sb: np.ndarray, idx) -> list[float]:
    st = _sig_stats(sb, idx[0])
    return [st["sigma_mean"], st["sigma_std"], st["mean_increment"]]


def nu_and_sigma_c(sizes: ExtremalSizes, resampler: Resampler) -> CriticalStress:
    """nu from deltaSigma(L) ~ L^(-1/nu), Sigma_c from the linear extrapolation of <Sigma> in deltaSigma."""
    Ls = sizes.Ls
    if np.unique(Ls).size < 2:
        raise NotApplicable(f"extremal files at one size only (L = {sorted(set(Ls.astype(int).tolist()))}); "
                            f"nu and Sigma_c need at least 2")
    nu, sigma_c = resampler.run(
        ("nu", "Sigma_c"), sizes.nu_sigma_c, sizes.groups,
        method="deltaSigma ~ L^(-1/nu); <Sigma> = Sigma_c + k deltaSigma (linear extrapolation)",
        window={"L": [float(Ls.min()), float(Ls.max())]},
        source="extremal, L = " + ",".join(str(int(v)) for v in Ls))
    return CriticalStress(nu=nu, sigma_c=sigma_c)


def theta_from_increment(sizes: ExtremalSizes, d: int, resampler: Resampler) -> Estimate:
    """theta from <DeltaSigma>(L) ~ L^(-d/(1+theta))."""
    if np.unique(sizes.Ls).size < 2:
        raise NotApplicable("theta from <DeltaSigma>(L) needs extremal files at 2 or more sizes")
    e = fits.theta_increment_estimate(list(sizes.Ls), [fits.increment_sums(b) for b in sizes.blocks], d,
                                      resampler, sizes.keys)
    e.name = "theta"
    e.extra["from"] = "increment"
    return e


def counts_of(axis: CollapseAxis, files: list[dict]) -> str:
    """The histogram an axis reads: for T, the duration from the onset to the end when every file has it
    (older files: from the first yield to the last)."""
    if axis is DURATION_AXIS and all("T_onset_counts" in r.get("realisations", {}) for r in files):
        return "T_onset_counts"
    return axis.counts


def _data_of(axis: CollapseAxis, counts: str) -> str:
    return f"{counts}: {DURATIONS[counts]}" if axis is DURATION_AXIS else counts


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
    if q > opt.max_collapse_chi2:  # shown in the table, marked refused (_try), never used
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


def moment_ratios(files: list[dict], axis: CollapseAxis, resampler: Resampler) -> MomentRatios:
    """The cut-off exponent as the slope of <X^(k+1)>/<X^k> against L (k = 1, 2), from the raw samples
    when recorded, else from the histogram."""
    what, counts, sym = axis.what, counts_of(axis, files), axis.exponent
    raw = RAGGED_OF[counts]
    sums = []
    for r in files:
        if raw in r.get("ragged", {}):
            sums.append(col.moment_sums_from_samples(r["ragged"][raw]))
        else:
            sums.append(col.moment_sums_from_counts(need(r, counts, f"{sym} from moment ratios"), r["edges"][what]))
    Ls = [r["scene"].lattice.L for r in files]
    if len(set(Ls)) < 2:
        raise NotApplicable(f"{sym} from moment ratios needs extremal files at 2 or more sizes, got L = {Ls}")
    used = raw if all(raw in r.get("ragged", {}) for r in files) else counts
    out = []
    for k in (1, 2):
        e = col.moment_ratio_estimate(sums, Ls, k, resampler, [label(r) for r in files], name=sym, what=what)
        e.source += f" ({used}" + (f": {DURATIONS[counts]})" if axis is DURATION_AXIS else ")")
        out.append(e)
    return MomentRatios(*out)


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
    src = _fixed_stress_source(res)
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
    # the second, named estimate of tau: the paper's compares sizes (tau_from_overlap)
    e.extra["from"] = "single size"
    return e


def theta_from_px(res: dict, form: str, resampler: Resampler, window: Window) -> Estimate:
    """theta from P(x) of one fixed-stress file, fitted as ``form`` (power: x^theta; offset: P0 + c x^theta)."""
    e = fits.theta_px_estimate(need(res, "px_counts", "theta from P(x)"), res["edges"]["x"], window, resampler,
                               label(res), form=form, source=_fixed_stress_source(res))
    e.extra["L"] = res["scene"].lattice.L
    e.extra["sigma"] = res["scene"].protocol.sigma
    e.extra["from"] = "px"
    e.extra["path"] = label(res)
    return e


def _fixed_stress_source(res: dict) -> str:
    scene = res["scene"]
    return f"fixed_stress L={scene.lattice.L} Sigma={scene.protocol.sigma:g}"


# ---------------------------------------------------------------- tau from the overlap of sizes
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


def _tau_overlaps(rep: Report, files: list[dict], opt: Options, resampler: Resampler, exps: Exponents) -> None:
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
        e = _try(rep, f"tau from the overlap of sizes at Sigma={sigma:g}",
                 partial(tau_from_overlap, group, opt, resampler))
        if e:
            rep.rows.append(e)
            rows.append(e)
    if rows:
        ref = exps.sigma_c.value if exps.sigma_c is not None else opt.sigma_c
        # without Sigma_c: the largest Sigma, the nearest to Sigma_c from below where avalanches stop
        exps.tau = (min(rows, key=lambda e: abs(e.extra["sigma"] - ref)) if ref is not None
                    else max(rows, key=lambda e: e.extra["sigma"]))


def _tau_for_collapse(exps: Exponents, opt: Options) -> Estimate | None:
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


def _paper_d_f(rep: Report, files: list[dict], opt: Options, resampler: Resampler, exps: Exponents) -> None:
    """The collapse with tau fixed: the d_f of the scaling relations when accepted."""
    tau = _tau_for_collapse(exps, opt)
    if tau is None:
        rep.skipped.append("collapse of rho(S, L) with tau fixed: no fixed-stress tau")
        return
    shown: list = []
    e = _try(rep, "collapse of rho(S, L) with tau fixed",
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


@dataclass
class FlowCurve:
    """The flow-curve points at the largest L, and the extremal fit Sigma_c may come from."""

    windows: list           # flow_windows (n_real, windows, fields) of each point at the largest L
    keys: list              # their file labels
    L: int
    sigma_c_mode: str       # given | extremal | free
    sigma_c_given: float | None
    extremal: ExtremalSizes | None  # with sigma_c_mode = extremal
    window: Window                  # the window in Sigma - Sigma_c (reported; the point estimate's)
    fit_window: Window | None = None  # the replicates' (the points already chosen by ``window``), if other

    def points(self, idx) -> np.ndarray:
        return np.array([_flow_point(fw, i) for fw, i in zip(self.windows, idx)])

    def groups(self) -> list[tuple[str, int]]:
        ext = self.extremal.groups if self.sigma_c_mode == "extremal" else []
        return ext + [(k, fw.shape[0]) for k, fw in zip(self.keys, self.windows)]

    def beta(self, idx) -> float:
        """beta from resampled realisations: the extremal files' first (Sigma_c refitted), then the points."""
        if self.sigma_c_mode == "extremal":
            n_e = len(self.extremal.groups)
            _, sigma_c = self.extremal.nu_sigma_c(idx[:n_e])
            p = self.points(idx[n_e:])
        else:
            sigma_c = self.sigma_c_given if self.sigma_c_mode == "given" else None
            p = self.points(idx)
        return col.fit_herschel_bulkley(p[:, 0], p[:, 1], sigma_c, self.fit_window or self.window)["beta"]


def beta_of_flow(curve: FlowCurve, sigma_c: Estimate | None, resampler: Resampler) -> Estimate:
    """beta from the Herschel-Bulkley fit gamma_dot = A (Sigma - Sigma_c)^beta at the largest L."""
    wf = curve.window
    e = resampler.run("beta", curve.beta, curve.groups(),
                      method=f"Herschel-Bulkley gamma_dot = A (Sigma - Sigma_c)^beta, log-log LSQ, Sigma_c "
                             f"{curve.sigma_c_mode}",
                      window={"Sigma-Sigma_c": [wf.lo, wf.hi]},
                      source=f"flow curve L={curve.L}, {len(curve.windows)} points")
    p = curve.points([np.arange(fw.shape[0]) for fw in curve.windows])
    if curve.sigma_c_mode == "given":
        sigma_c_point = curve.sigma_c_given
    else:
        sigma_c_point = sigma_c.value if curve.sigma_c_mode == "extremal" else None
    e.extra.update(col.fit_herschel_bulkley(p[:, 0], p[:, 1], sigma_c_point, wf))
    e.extra["from"] = "HB, largest L"  # the first beta of the package; the paper's is beta_near_sigma_c
    e.window = {"Sigma-Sigma_c": [wf.lo, wf.hi], "points used": e.extra["used"]}
    return e


def flow_point(key: str, L: int, fw: np.ndarray, resampler: Resampler, stops: dict | None = None) -> list[Estimate]:
    """Sigma and gamma_dot of one flow file, bootstrapped over its realisations; ``stops``
    (:func:`stops_and_kicks` of the file) goes into both rows' ``extra``."""
    out = resampler.run(("Sigma (flow)", "gamma_dot"), partial(_flow_point_of_first, fw), [(key, fw.shape[0])],
                        method="flow windows: integral Sigma dt / time, strain / time (no time passes at rest "
                               "or during kicks)", source=f"flow L={L} {key}")
    for e in out:
        e.extra["L"] = L
        e.extra.update(stops or {})
    return out


def _flow_point_of_first(fw: np.ndarray, idx) -> tuple[float, float]:
    return _flow_point(fw, idx[0])


@dataclass
class FlowPoints:
    """Every flow-curve point (one file each) of every size: what beta near Sigma_c and the collapse read."""

    windows: list           # flow_windows (n_real, windows, fields) per point
    keys: list              # file labels
    Ls: np.ndarray          # the size of each point
    stops: list = field(default_factory=list)  # stops_and_kicks of each point (empty: unknown)

    @property
    def groups(self) -> list[tuple[str, int]]:
        return [(k, fw.shape[0]) for k, fw in zip(self.keys, self.windows)]

    def stopped(self, mask, sigma) -> list[str]:
        """The points selected by ``mask`` whose realisations stopped in their recorded part, described."""
        return [_stops_text(k, int(L), float(s), info)
                for k, L, s, info, m in zip(self.keys, self.Ls, sigma, self.stops, mask)
                if m and (info.get("stops") or 0) > 0]

    def points(self, idx) -> np.ndarray:
        """(n_points, 2): Sigma and gamma_dot from the resampled realisations ``idx`` of every file."""
        return np.array([_flow_point(fw, i) for fw, i in zip(self.windows, idx)])

    def log_rate_errors(self, resampler: Resampler) -> np.ndarray:
        """Bootstrap standard deviation of log gamma_dot per point (nan where it cannot be formed)."""
        out = []
        for (key, n), fw in zip(self.groups, self.windows):
            reps = []
            for i in resampler.indices(key, n):
                g = _flow_point(fw, i)[1]
                if g > 0:
                    reps.append(math.log(g))
            out.append(float(np.std(reps, ddof=1)) if len(reps) > 1 else math.nan)
        return np.array(out)


def _sigma_c_input(sigma_c) -> tuple[list, float, str]:
    """(paired estimates, point value, how) of a Sigma_c given by hand (a number) or fitted (an Estimate)."""
    if isinstance(sigma_c, Estimate):
        return [sigma_c], sigma_c.value, "from the extremal extrapolation (replicate by replicate)"
    return [], float(sigma_c), "given (--sigma-c)"


def unresolved_width(sigma_c) -> float | None:
    """Closer to Sigma_c than the width of its interval, Sigma - Sigma_c is not resolved (not even its sign):
    such a point (a fixed-stress run "at Sigma_c", one of the tau runs) is no Herschel-Bulkley point, whose
    log(Sigma - Sigma_c) it would dominate. The lower end of the HB windows by default; None for a Sigma_c
    given by hand (taken as exact)."""
    if isinstance(sigma_c, Estimate) and sigma_c.lo is not None and sigma_c.hi is not None \
            and math.isfinite(sigma_c.hi - sigma_c.lo):
        return float(sigma_c.hi - sigma_c.lo)
    return None


def _hb_window(given: Window, sigma_c, hi: float | None) -> tuple[Window, str]:
    """An HB window with its default ends (lower: :func:`unresolved_width`), and the rule in words."""
    lo = unresolved_width(sigma_c) if given.lo is None else None
    w = given.resolve(lo, hi)
    words = [f"Sigma - Sigma_c >= {lo:.3g} (the width of Sigma_c's interval: nearer, Sigma - Sigma_c is not "
             "resolved)" if lo is not None else None,
             None if given.hi is not None or hi is None else f"Sigma - Sigma_c <= {hi:g}"]
    words = [x for x in words if x]
    return w, ("given, " if given.lo is not None or given.hi is not None else "") + \
        ("default: " + "; ".join(words) if words else "as given")


def beta_near_sigma_c(points: FlowPoints, sigma_c, opt: Options, resampler: Resampler,
                      nu: Estimate | None = None) -> Estimate:
    """beta from Sigma = Sigma_c + A gamma_dot^(1/beta) on the points of every size with Sigma - Sigma_c in
    --window flownear (default (0, 0.05]); ``sigma_c`` an Estimate (its replicates are used) or a number.
    With the scan of the upper end, beta per size, and (given ``nu``) the smallest (Sigma - Sigma_c) L^(1/nu)
    used: finite-size rounding bends the curve where it is of order 1."""
    given = opt.window("flownear")
    w, rule = _hb_window(given, sigma_c, fl.NEAR_HI)
    paired, sc0, how = _sigma_c_input(sigma_c)
    err = points.log_rate_errors(resampler)
    p = points.points([np.arange(fw.shape[0]) for fw in points.windows])
    try:
        point = fl.fit_hb_near(p[:, 0], p[:, 1], sc0, w, err)
    except AnalysisError as exc:
        if given.hi is None:
            raise Refused(f"{exc}; run flow points closer to Sigma_c, or widen the window with --window "
                          f"flownear=:HI (far from Sigma_c the curve bends: see the scan)") from None
        raise

    used = point["mask"]

    def stat(idx, *sc):
        # the points of the estimate in every replicate: with Sigma_c resampled, a window end would let a
        # point next to Sigma_c in and out, and its log(Sigma - Sigma_c) would swing the fit
        q = points.points(idx)[used]
        return fl.fit_hb_near(q[:, 0], q[:, 1], sc[0] if sc else sc0, Window())["beta"]

    Ls = sorted({int(v) for v in points.Ls})
    e = resampler.run("beta", stat, points.groups, paired=paired,
                      method=f"Herschel-Bulkley Sigma = Sigma_c + A gamma_dot^(1/beta) near Sigma_c, LSQ of "
                             f"log(Sigma - Sigma_c) on log gamma_dot over every size; Sigma_c {how}",
                      window={"Sigma-Sigma_c": [w.lo, w.hi]},
                      source=f"flow L={','.join(map(str, Ls))}, {point['n']} of {len(points.keys)} points")
    e.apply_scale_factor("chi2/dof", point["chi2_dof"])
    scan, moved = fl.hb_window_scan(p[:, 0], p[:, 1], sc0, w)
    per_L = {}
    for L in Ls:
        m = points.Ls == L
        try:
            per_L[str(L)] = fl.fit_hb_near(p[m, 0], p[m, 1], sc0, w)["beta"]
        except AnalysisError as exc:
            per_L[str(L)] = f"no fit ({exc})"
    e.window = {"Sigma-Sigma_c": [w.lo, w.hi], "points used": point["used"]}
    e.extra.update({"from": "HB near Sigma_c", "A": point["A"], "A_sigma": point["A_sigma"], "sigma_c": sc0,
                    "n": point["n"], "used": point["used"], "window_rule": rule, "window_scan": scan,
                    "window_moved": moved, "beta_per_L": per_L, "sigma_c_from": how,
                    "stopped_points": points.stopped(point["mask"], p[:, 0])})
    if nu is not None:
        used = point["mask"]
        e.extra["x_min"] = float(np.min((p[used, 0] - sc0) * points.Ls[used] ** (1 / nu.value)))
    return e


def flow_collapse(points: FlowPoints, nu: Estimate, sigma_c, opt: Options, resampler: Resampler) -> Estimate:
    """beta from the collapse gamma_dot L^(beta/nu) vs (Sigma - Sigma_c) L^(1/nu) of every size, nu (and
    Sigma_c, an Estimate or a number) from the extremal fit, replicate by replicate: the interval carries
    theirs. With beta refitted at the ends of the intervals of nu and Sigma_c (``extra``). Refused above
    --max-collapse-chi2, and then shown marked refused."""
    if np.unique(points.Ls).size < 2:
        raise NotApplicable(f"the flow-curve collapse needs flow points at 2 or more sizes, got L = "
                            f"{sorted({int(v) for v in points.Ls})}")
    given = opt.window("flowcollapse")
    w, rule = _hb_window(given, sigma_c, fl.NEAR_HI)
    paired_sc, sc0, how = _sigma_c_input(sigma_c)
    var = points.log_rate_errors(resampler) ** 2
    p = points.points([np.arange(fw.shape[0]) for fw in points.windows])
    # a point without an error cannot be weighed: left out (its rate set to nan)
    rate = np.where(np.isfinite(var) & (var > 0), p[:, 1], np.nan)
    point = fl.fit_flow_collapse(points.Ls, p[:, 0], rate, var, sc0, nu.value, w)
    # the points of the estimate in every replicate (as beta near Sigma_c): the rest get no rate
    rate = np.where(fl.flow_curve_mask(points.Ls, p[:, 0], np.nan_to_num(rate), sc0, w), rate, np.nan)

    def stat(idx, nu_r, *sc):
        q = points.points(idx)
        return fl.fit_flow_collapse(points.Ls, q[:, 0], np.where(np.isfinite(rate), q[:, 1], np.nan), var,
                                    sc[0] if sc else sc0, nu_r, Window(), start=(point["beta"],))["beta"]

    Ls = sorted({int(v) for v in points.Ls})
    e = resampler.run("beta", stat, points.groups, paired=[nu] + paired_sc,
                      method=f"collapse gamma_dot L^(beta/nu) vs (Sigma - Sigma_c) L^(1/nu), nu = {nu.value:.4g} "
                             f"[{nu.lo:.4g}, {nu.hi:.4g}] from the extremal fit and Sigma_c {how}, "
                             f"min chi2/pt = {point['quality']:.3g}",
                      window={"Sigma-Sigma_c": [w.lo, w.hi]},
                      source=f"flow L={','.join(map(str, Ls))}, {point['n_points']} points")
    q = point["quality"]
    e.apply_scale_factor("chi2/pt", q)
    moved = {}
    ends = [(f"nu lo = {nu.lo:.4g}", nu.lo, sc0), (f"nu hi = {nu.hi:.4g}", nu.hi, sc0)]
    if paired_sc:
        ends += [(f"Sigma_c lo = {sigma_c.lo:.5g}", nu.value, sigma_c.lo),
                 (f"Sigma_c hi = {sigma_c.hi:.5g}", nu.value, sigma_c.hi)]
    for k, nu_v, sc_v in ends:
        try:
            moved[k] = fl.fit_flow_collapse(points.Ls, p[:, 0], rate, var, sc_v, nu_v, w)["beta"]
        except AnalysisError as exc:
            moved[k] = f"no fit ({exc})"
    e.extra.update({"from": "flow collapse", "quality": q, "window_rule": rule, "nu": nu.value, "sigma_c": sc0, "sigma_c_from": how,
                    "n_points": point["n_points"], "window_moved": moved,
                    "stopped_points": points.stopped(fl.flow_curve_mask(points.Ls, p[:, 0], rate, sc0, w), p[:, 0])})
    if q > opt.max_collapse_chi2:
        raise Refused(f"the flow-curve collapse gives beta = {e.value:.4g} at chi2 per overlapping point {q:.3g} > "
                      f"{opt.max_collapse_chi2:g} (--max-collapse-chi2): the curves do not collapse with nu = "
                      f"{nu.value:.4g} and Sigma_c = {sc0:.4g}; narrow --window flowcollapse=:HI (the curve bends "
                      f"far from Sigma_c) or drop the smallest L", shown=[e])
    return e


# ---------------------------------------------------------------- the table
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
    # every file with flow windows; which of them are flow-curve points is decided in _flow, once Sigma_c is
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
        _cutoff_exponent(rep, files.extremal_fit, SIZE_AXIS, opt, resampler, exps)
        _cutoff_exponent(rep, files.extremal_fit, DURATION_AXIS, opt, resampler, exps)
    _fixed_stress(rep, files.fixed_stress, opt, resampler, exps)
    if len({r["scene"].lattice.L for r in files.extremal_fit}) >= 2:
        _paper_d_f(rep, files.extremal_fit, opt, resampler, exps)
    rep.data["flow_sigma_c"] = _rule_sigma_c(opt, exps)[0]
    flow_rows = _flow(rep, files.flow, sizes, opt, resampler, exps) if files.flow else []
    _predictions(rep, resampler, exps, files.d, opt)
    _paper_rows(rep, exps, opt)
    rep.rows.extend(flow_rows)
    return rep


#: Each exponent as the model paper (Lin, Lerner, Rosso, Wyart, PNAS 2014; SPEC §4) measures it.
PAPER_METHODS = {
    "theta": "P(x) ~ x^theta at fixed stress, largest L (offset form first)",
    "tau": "fixed stress at Sigma_c: ML fit where rho(S) of the two largest sizes overlap",
    "d_f": "collapse of rho(S, L) (extremal) with tau fixed to the fixed-stress tau",
    "z": "collapse of rho(T, L) (extremal)",
    "nu": "deltaSigma(L) ~ L^(-1/nu) (extremal)",
    "Sigma_c": "<Sigma>(L) extrapolated to deltaSigma -> 0 (extremal)",
    "beta": "Herschel-Bulkley Sigma = Sigma_c + A gamma_dot^(1/beta) near Sigma_c, several sizes",
}


def _paper_rows(rep: Report, exps: Exponents, opt: Options) -> None:
    """``rep.paper``: per exponent, the row measured the paper's way (accepted, or shown refused), or None."""
    z = next((e for e in rep.rows if e.name == "z" and e.extra.get("from", "").startswith("collapse")), None)
    # theta the paper's way is P(x) whatever --theta-from picks for the tau relation
    found = {"theta": _pick_theta(exps, Options(theta_from="px")) if exps.theta_px else None, "tau": exps.tau, "z": z,
             "nu": exps.nu, "Sigma_c": exps.sigma_c}
    for k in PAPER_METHODS:
        if k not in rep.paper or rep.paper[k] is None:
            rep.paper[k] = found.get(k)


def _extremal(rep: Report, files: _Files, resampler: Resampler, exps: Exponents) -> ExtremalSizes | None:
    """Per-L signal statistics; nu, Sigma_c and theta from <DeltaSigma> against L."""
    blocks = {}
    for r in files.extremal:
        sb = r.get("realisations", {}).get("signal_blocks")
        if sb is not None:  # enters the fits against L even when its own bootstrap is refused
            blocks[label(r)] = np.asarray(sb)
        stats = _try(rep, f"stress signal of {label(r)}", partial(signal_statistics, r, resampler))
        if stats:
            rep.rows.extend(stats.rows())
    fit_files = [r for r in files.extremal_fit if label(r) in blocks]
    if not fit_files or files.d is None:
        return None
    keys = [label(r) for r in fit_files]
    sizes = ExtremalSizes(Ls=np.array([r["scene"].lattice.L for r in fit_files], float),
                          blocks=[blocks[k] for k in keys], keys=keys)
    critical = _try(rep, "nu and Sigma_c", partial(nu_and_sigma_c, sizes, resampler))
    if critical:
        exps.nu, exps.sigma_c = critical.nu, critical.sigma_c
        rep.rows.extend([critical.nu, critical.sigma_c])
    theta = _try(rep, "theta from <DeltaSigma>(L)", partial(theta_from_increment, sizes, files.d, resampler))
    if theta:
        exps.theta_increment = theta
        rep.rows.append(theta)
    rep.data["extremal"] = {"L": sizes.Ls, "files": keys}
    _goodness_of_L_fits(rep, sizes.Ls, exps)
    return sizes


def _cutoff_exponent(rep: Report, files: list[dict], axis: CollapseAxis, opt: Options, resampler: Resampler,
                     exps: Exponents) -> None:
    """d_f (or z): the collapse, and the moment ratios, which stand in when the collapse is refused."""
    what, sym = axis.what, axis.exponent
    c = _try(rep, f"collapse of rho({what}, L)", partial(collapse, files, axis, opt, resampler))
    if c:
        rep.rows.extend([c.exponent, c.tau])
    mom = _try(rep, f"{sym} from moment ratios of rho({what}, L)", partial(moment_ratios, files, axis, resampler))
    if mom:
        rep.rows.extend([mom.second_over_first, mom.third_over_second])
    best = c.exponent if c else (mom.third_over_second if mom else None)
    if axis is SIZE_AXIS:
        exps.d_f, exps.d_f_tau = best, c.tau if c else None
    else:
        exps.z = best
    if c and mom:
        m = mom.third_over_second
        if abs(c.exponent.value - m.value) > math.hypot(c.exponent.err, m.err):
            e = c.exponent
            rep.warnings.append(
                f"{sym}: the rho({what}, L) collapse ({e.value:.4g} [{e.lo:.4g}, {e.hi:.4g}]) and the moment "
                f"ratio <{what}^3>/<{what}^2> ({m.value:.4g} [{m.lo:.4g}, {m.hi:.4g}]) disagree beyond their "
                f"intervals: at least one is not yet in its scaling regime; raise --window {axis.window}=LO: or "
                f"drop the smallest L (--window L=LO:)")


def _fixed_stress(rep: Report, files: list[dict], opt: Options, resampler: Resampler, exps: Exponents) -> None:
    """tau and theta from P(x) of each fixed-stress file, by L then Sigma."""
    for r in sorted(files, key=lambda r: (r["scene"].lattice.L, r["scene"].protocol.sigma)):
        key = label(r)
        has = set(r.get("realisations", {})) | set(r.get("ragged", {}))
        if has & {"S_counts", "aval_S"}:
            tau = _try(rep, f"tau from {key}", partial(tau_of_file, r, opt, resampler))
            if tau:
                rep.rows.append(tau)
                exps.tau_per_file.append(tau)
        wx = opt.window("x").resolve(1.0 / r["scene"].N, 0.1)
        for form in (opt.px_forms if "px_counts" in has else ()):
            theta = _try(rep, f"theta ({form}) from P(x) of {key}", partial(theta_from_px, r, form, resampler, wx))
            if theta:
                rep.rows.append(theta)
                exps.theta_px.append(theta)
    with_sizes = [r for r in files if (set(r.get("realisations", {})) | set(r.get("ragged", {})))
                  & {"S_counts", "aval_S"}]
    if with_sizes:
        _tau_overlaps(rep, with_sizes, opt, resampler, exps)


def _rule_sigma_c(opt: Options, exps: Exponents) -> tuple[float | None, str]:
    """The Sigma_c that decides which fixed-stress files are flow-curve points, and where it comes from."""
    if opt.sigma_c is not None:
        return float(opt.sigma_c), "given (--sigma-c)"
    if exps.sigma_c is not None:
        return float(exps.sigma_c.value), "the extremal extrapolation"
    return None, "none"


def _at_sigma(r: dict) -> bool:
    return registry.protocol(r["scene"].protocol.kind).analysis_role == "avalanches_at_sigma"


def _flow_files(rep: Report, files: list[dict], opt: Options, exps: Exponents) -> list[dict]:
    """The files with flow windows that are flow-curve points (:func:`is_flow_point`), with warnings naming
    those left out and those kept although they stop."""
    sigma_c, how = _rule_sigma_c(opt, exps)
    keep = [r for r in files if is_flow_point(r, sigma_c)]
    out = [r for r in files if not any(r is k for k in keep)]
    below = [r for r in out if sigma_c is not None and _at_sigma(r)]
    quiet = [r for r in out if not any(r is b for b in below)]
    if below:
        r = below[0]
        rep.warnings.append(
            f"{len(below)} file(s) record flow windows at fixed stress Sigma <= Sigma_c = {sigma_c:.5g} ({how}), "
            f"e.g. {label(r)} (L={r['scene'].lattice.L}, Sigma={r['scene'].protocol.sigma:.5g}, "
            f"{stops_and_kicks(r)['stops']} stops): their windows check stationarity and are not flow-curve "
            f"points")
    if quiet:
        r = quiet[0]
        rep.warnings.append(
            f"{len(quiet)} file(s) record flow windows but do not flow (most realisations rest between "
            f"avalanches, e.g. {label(r)}: {_flowing_fraction(r):.2g} of its realisations flowed to the end): "
            + ("with no Sigma_c (no --sigma-c, no extremal files) " if sigma_c is None else "")
            + "their windows check stationarity and are not flow-curve points"
            + ("; with a Sigma_c every fixed-stress file above it is one, stops and all" if sigma_c is None
               else ""))
    if sigma_c is None:
        return keep
    resting = [r for r in keep if _at_sigma(r) and "flowing" in r["realisations"] and _flowing_fraction(r) < 0.5]
    if resting:
        r = resting[0]
        eg = _stops_text(label(r), r["scene"].lattice.L, r["scene"].protocol.sigma, stops_and_kicks(r))
        rep.warnings.append(
            f"{len(resting)} flow-curve point(s) above Sigma_c = {sigma_c:.5g} ({how}) stop in most realisations, "
            f"e.g. {eg}: kept (Sigma > Sigma_c); no time passes at rest or during the kicks, so gamma_dot is the "
            f"rate of the kicked, intermittent flow (stops and kicks in the rows' extra)")
    if exps.sigma_c is not None and opt.sigma_c is None:
        lo, hi = exps.sigma_c.lo, exps.sigma_c.hi
        near = [r for r in files if _at_sigma(r) and lo <= r["scene"].protocol.sigma <= hi]
        if near:
            rep.warnings.append(
                f"{len(near)} fixed-stress file(s) with flow windows lie inside the interval of Sigma_c "
                f"[{lo:.5g}, {hi:.5g}] (e.g. {label(near[0])} at Sigma={near[0]['scene'].protocol.sigma:.5g}): "
                f"whether each is a flow-curve point is decided by the value {sigma_c:.5g}; give --sigma-c to "
                f"decide otherwise")
    return keep


def _warn_stopped(rep: Report, e: Estimate | None, what: str, n_used, consequence: str) -> None:
    """A warning naming the points a flow fit used whose realisations stopped (``extra["stopped_points"]``):
    the first three with their stops and kicks, the others by file."""
    names = e.extra.get("stopped_points") if e is not None else None
    if names:
        shown = "; ".join(names[:3]) + ("; also " + ", ".join(n.split(" (L=")[0] for n in names[3:])
                                        if len(names) > 3 else "")
        rep.warnings.append(f"{what}: {len(names)} of its {n_used} points stopped in their recorded part and were "
                            f"kicked on (no time passes at rest: gamma_dot is the rate of the intermittent flow): "
                            f"{shown}; {consequence}")


def _flow(rep: Report, files: list[dict], sizes: ExtremalSizes | None, opt: Options, resampler: Resampler,
          exps: Exponents) -> list[Estimate]:
    """beta at the largest L; the flow-curve points of every file (returned: they close the table)."""
    files = _flow_files(rep, files, opt, exps)
    if not files:
        return []
    stops = {label(r): stops_and_kicks(r) for r in files}
    pts = [(label(r), r["scene"].lattice.L, need(r, "flow_windows", "the flow curve")) for r in files]
    # the largest L with a curve (2 points or more): a lone point at a larger L (a run at Sigma_c, above the
    # extrapolated Sigma_c by less than its error) makes no curve
    per_L = {L: sum(1 for p in pts if p[1] == L) for L in {p[1] for p in pts}}
    Lmax = max((L for L, n in per_L.items() if n >= 2), default=max(per_L))
    use = [p for p in pts if p[1] == Lmax]
    if opt.sigma_c is not None:
        mode = "given"
    elif exps.sigma_c is not None:
        mode = "extremal"
    else:
        mode = "free"
    window = _hb_window(opt.window("flow"), exps.sigma_c if opt.sigma_c is None else None, None)[0]
    fit_window = None
    if mode != "free":
        # the points inside the window at the point estimate of Sigma_c, in every replicate (as beta near
        # Sigma_c: a replicate's Sigma_c must not move points next to it in and out)
        sc = opt.sigma_c if mode == "given" else exps.sigma_c.value
        inside = fl.flow_curve_mask(np.zeros(len(use)), np.array([_flow_point(fw, np.arange(fw.shape[0]))[0]
                                                                  for _, _, fw in use]), np.ones(len(use)), sc,
                                    window)
        use = [p for p, keep in zip(use, inside) if keep] or use
        fit_window = Window()
    curve = FlowCurve(windows=[fw for _, _, fw in use], keys=[k for k, _, _ in use], L=Lmax, sigma_c_mode=mode,
                      sigma_c_given=opt.sigma_c, extremal=sizes, window=window, fit_window=fit_window)
    beta = _try(rep, "beta", partial(beta_of_flow, curve, exps.sigma_c, resampler))
    if beta:
        exps.beta = beta
        rep.rows.append(beta)
    _beta_near(rep, pts, stops, opt, resampler, exps)
    allp, flow_rows = [], []
    for k, L, fw in sorted(pts, key=lambda p: (p[1], p[0])):
        try:
            s_, g_ = _flow_point(fw, np.arange(fw.shape[0]))
            allp.append((L, s_, g_))
            flow_rows.extend(flow_point(k, L, fw, resampler, stops[k]))
        except AnalysisError as exc:
            rep.errors.append(f"flow point of {k}: {exc}")
    rep.data["flow"] = np.array(allp, float).reshape(-1, 3)
    rep.data["flow_rows"] = flow_rows
    return flow_rows


def _beta_near(rep: Report, pts: list, stops: dict, opt: Options, resampler: Resampler, exps: Exponents) -> None:
    """beta near Sigma_c (the paper's row) and from the flow-curve collapse, over every size."""
    points = FlowPoints(windows=[fw for _, _, fw in pts], keys=[k for k, _, _ in pts],
                        Ls=np.array([L for _, L, _ in pts], float), stops=[stops[k] for k, _, _ in pts])
    sigma_c = opt.sigma_c if opt.sigma_c is not None else exps.sigma_c
    if sigma_c is None:
        rep.skipped.append("beta near Sigma_c and the flow-curve collapse: no Sigma_c (give extremal files or "
                           "--sigma-c)")
        return
    near = _try(rep, "beta near Sigma_c", partial(beta_near_sigma_c, points, sigma_c, opt, resampler, exps.nu))
    if near:
        rep.rows.append(near)
        exps.beta_near = near
        x = near.extra.get("x_min")
        if x is not None and x < ROUNDING_X:
            rep.warnings.append(f"beta near Sigma_c: its window reaches (Sigma - Sigma_c) L^(1/nu) = {x:.3g} (< "
                                f"{ROUNDING_X:g}), where a finite system's flow curve is rounded off and "
                                f"Herschel-Bulkley does not hold: raise the lower end (--window flownear=LO:) or "
                                f"compare with the flow-curve collapse, which describes the rounding")
    _warn_stopped(rep, near, "beta near Sigma_c", near.extra.get("n") if near else 0,
                  "Herschel-Bulkley assumes steady flow: where a point is intermittent because of the system's "
                  "size ((Sigma - Sigma_c) L^(1/nu) of order 1, the rounding warning), the flow-curve collapse "
                  "describes it")
    rep.paper["beta"] = near
    if exps.nu is None:
        rep.skipped.append("flow-curve collapse: no nu (it takes nu from the extremal files)")
        return
    shown: list = []
    c = _try(rep, "flow-curve collapse", partial(flow_collapse, points, exps.nu, sigma_c, opt, resampler), shown)
    ce = c or (shown[0] if shown else None)
    _warn_stopped(rep, ce, "beta [flow collapse]", ce.extra.get("n_points") if ce else 0,
                  "kept: where a finite system stops, its kicked flow is carried by system-spanning avalanches "
                  "and gamma_dot L^(beta/nu) stays finite, as the collapse assumes (docs/analysis.md, Flow "
                  "points near Sigma_c)")
    if c:
        rep.rows.append(c)
        exps.beta_collapse = c


def _goodness_of_L_fits(rep: Report, Ls: np.ndarray, exps: Exponents) -> None:
    """The chi2/dof of each fit against L, with the bootstrap errors of the per-L values; recorded in the
    estimate, which is widened by sqrt(chi2/dof) when above 1, and a warning above POOR_FIT."""
    per = {}
    for e in rep.rows:
        if e.name in ("<Sigma>", "deltaSigma", "<DeltaSigma>") and e.replicates is not None:
            per.setdefault(e.name, {})[e.extra.get("L")] = (e.value, float(np.nanstd(e.replicates, ddof=1)))
    need_ = [per.get(k, {}) for k in ("<Sigma>", "deltaSigma", "<DeltaSigma>")]
    if any(set(int(v) for v in Ls) - set(m) for m in need_):
        return

    def val(k, i):
        return np.array([per[k][int(L)][i] for L in Ls])

    def logs(k):
        return np.log(val(k, 0)), val(k, 1) / val(k, 0)

    lnL = np.log(Ls)
    checks = (("nu: deltaSigma(L) ~ L^(-1/nu)", exps.nu, lnL, *logs("deltaSigma")),
              ("Sigma_c: <Sigma> linear in deltaSigma", exps.sigma_c, val("deltaSigma", 0), val("<Sigma>", 0),
               val("<Sigma>", 1)),
              ("theta: <DeltaSigma>(L) ~ L^(-d/(1+theta))", exps.theta_increment, lnL, *logs("<DeltaSigma>")))
    for what, estimate, x, y, sy in checks:
        c = fits.line_chi2_dof(x, y, sy)
        rep.data.setdefault("chi2_dof", {})[what.split(":")[0]] = c
        if estimate is not None:
            estimate.apply_scale_factor("chi2/dof", c)
        if math.isfinite(c) and c > POOR_FIT:
            rep.warnings.append(f"{what} misses the points by more than their errors over L = "
                                f"{','.join(str(int(v)) for v in Ls)} (chi2/dof = {c:.3g}): corrections to scaling; "
                                f"its interval is widened by sqrt(chi2/dof) = {math.sqrt(c):.3g}; "
                                f"drop the smallest L (--window L={int(Ls[1])}:)")


def _pick_theta(exps: Exponents, opt: Options) -> Estimate | None:
    """theta for the tau relation: from P(x) at the largest L and the Sigma nearest Sigma_c (the largest Sigma
    without one; offset form first), else from <DeltaSigma>."""
    px = exps.theta_px
    if opt.theta_from in ("auto", "px") and px:
        Lmax = max(e.extra["L"] for e in px)
        best = [e for e in px if e.extra["L"] == Lmax]
        ref = exps.sigma_c.value if exps.sigma_c is not None else opt.sigma_c
        sig = lambda e: float(e.extra.get("sigma", math.nan))  # noqa: E731
        near = min(abs(sig(e) - ref) if ref is not None else -sig(e) for e in best)
        best = [e for e in best if (abs(sig(e) - ref) if ref is not None else -sig(e)) == near] or best
        for form in ("offset", "power"):
            for e in best:
                if e.extra.get("form") == form:
                    return e
    if opt.theta_from in ("auto", "increment"):
        return exps.theta_increment
    return None


@dataclass(frozen=True)
class ScalingRelation:
    """One relation between exponents: what it predicts, from which inputs, and what it is compared with."""

    relation: str
    predicted: str           # the row name of the prediction
    inputs: tuple            # (name, Estimate | None) of each input, in the order ``func`` takes them
    func: Callable
    measured: Estimate | None


def scaling_relations(exps: Exponents, d: int, opt: Options) -> list[ScalingRelation]:
    theta = _pick_theta(exps, opt)
    taus = exps.tau_per_file
    tau_measured = exps.tau or (_tau_for_collapse(exps, opt) if taus else exps.d_f_tau)
    beta_measured = exps.beta_near or exps.beta
    return [
        ScalingRelation("tau = 2 - theta/(theta+1) d/d_f", "tau (predicted)", (("theta", theta), ("d_f", exps.d_f)),
                        partial(_tau_relation, d=d), tau_measured),
        ScalingRelation("beta = 1 + z/(d-d_f)", "beta (predicted)", (("z", exps.z), ("d_f", exps.d_f)),
                        partial(_beta_relation, d=d), beta_measured),
        ScalingRelation("nu = 1/(d-d_f)", "nu (predicted)", (("d_f", exps.d_f),), partial(_nu_relation, d=d), exps.nu),
    ]


def _tau_relation(theta, d_f, d):
    return col.tau_prediction(theta, d_f, d)


def _beta_relation(z, d_f, d):
    return col.beta_prediction(z, d_f, d)


def _nu_relation(d_f, d):
    return col.nu_prediction(d_f, d)


def _predictions(rep: Report, resampler: Resampler, exps: Exponents, d, opt: Options) -> None:
    if d is None:
        d_all = sorted({f["d"] for f in rep.files})
        d = d_all[0] if d_all else None
    if d is None:
        return
    for rel in scaling_relations(exps, d, opt):
        missing = [name for name, e in rel.inputs if e is None]
        if missing:
            rep.skipped.append(f"prediction {rel.relation}: no estimate of {', '.join(missing)}")
            continue
        inputs = [e for _, e in rel.inputs]
        try:
            p = resampler.derived(rel.predicted, rel.func, inputs, method=rel.relation)
        except AnalysisError as exc:
            rep.errors.append(f"prediction {rel.relation}: {exc}")
            continue
        p.source = ", ".join(f"{i.name}" + (f" ({i.extra['from']})" if i.extra.get("from") else "")
                             + f" [{i.source}]" for i in inputs)
        rep.predictions.append((rel.relation, p, rel.measured))
