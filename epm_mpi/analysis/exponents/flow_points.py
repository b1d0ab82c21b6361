"""Which files are flow-curve points, and each point's Sigma and gamma_dot.

A file with ``flow_windows`` is a point (:func:`is_flow_point`: with a Sigma_c, every fixed-stress file
above it; :func:`flow_files` says which are left out and why); its stops and kicks are counted
(:func:`stops_and_kicks`), and its Sigma and gamma_dot bootstrapped over its realisations
(:func:`flow_point`: the rows that close the table); every point of every size in one :class:`FlowPoints`. beta
from these points is :mod:`.beta`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from ... import registry
from ...observables import FLOW_FIELDS
from ..common import AnalysisError, label, n_realisations
from ..methods.bootstrap import Estimate, Resampler
from ..report import Exponents, Options, Report

_FT = FLOW_FIELDS.index("time")
_FG = FLOW_FIELDS.index("dgamma")
_FI = FLOW_FIELDS.index("int_sigma_dt")


_AVALANCHES, _KICKS = 1, 2  # columns of the per-realisation "counts" = [events, avalanches, kicks, loads]


def sigma_and_rate(fw: np.ndarray, idx) -> tuple[float, float]:
    t = fw[idx].reshape(-1, fw.shape[-1]).sum(axis=0)
    if t[_FT] <= 0:
        raise AnalysisError("no recorded time in the flow windows")
    return t[_FI] / t[_FT], t[_FG] / t[_FT]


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


def stops_text(key: str, L: int, sigma: float, info: dict) -> str:
    """One flow point and its stops, for a warning."""
    def g(v):
        return "?" if v is None else f"{v:.3g}"
    flowed = info.get("flowing_fraction")
    n = info.get("n_real") or 0
    ended = "?" if flowed is None else str(int(round(flowed * n)))
    return (f"{key} (L={L}, Sigma={sigma:.5g}: {info.get('stops')} stops, {g(info.get('stops_per_strain'))} per "
            f"unit strain, {g(info.get('kicks_per_stop'))} kicks per stop, {ended}/{n} realisations flowed to "
            f"the end)")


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
    return sigma_and_rate(fw, idx[0])


def rule_sigma_c(opt: Options, exps: Exponents) -> tuple[float | None, str]:
    """The Sigma_c that decides which fixed-stress files are flow-curve points, and where it comes from."""
    if opt.sigma_c is not None:
        return float(opt.sigma_c), "given (--sigma-c)"
    if exps.sigma_c is not None:
        return float(exps.sigma_c.value), "the extremal extrapolation"
    return None, "none"


def _at_sigma(r: dict) -> bool:
    return registry.protocol(r["scene"].protocol.kind).analysis_role == "avalanches_at_sigma"


def flow_files(rep: Report, files: list[dict], opt: Options, exps: Exponents) -> list[dict]:
    """The files with flow windows that are flow-curve points (:func:`is_flow_point`), with warnings naming
    those left out and those kept although they stop."""
    sigma_c, how = rule_sigma_c(opt, exps)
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
        eg = stops_text(label(r), r["scene"].lattice.L, r["scene"].protocol.sigma, stops_and_kicks(r))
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
        return [stops_text(k, int(L), float(s), info)
                for k, L, s, info, m in zip(self.keys, self.Ls, sigma, self.stops, mask)
                if m and (info.get("stops") or 0) > 0]

    def points(self, idx) -> np.ndarray:
        """(n_points, 2): Sigma and gamma_dot from the resampled realisations ``idx`` of every file."""
        return np.array([sigma_and_rate(fw, i) for fw, i in zip(self.windows, idx)])

    def log_rate_errors(self, resampler: Resampler) -> np.ndarray:
        """Bootstrap standard deviation of log gamma_dot per point (nan where it cannot be formed)."""
        out = []
        for (key, n), fw in zip(self.groups, self.windows):
            reps = []
            for i in resampler.indices(key, n):
                g = sigma_and_rate(fw, i)[1]
                if g > 0:
                    reps.append(math.log(g))
            out.append(float(np.std(reps, ddof=1)) if len(reps) > 1 else math.nan)
        return np.array(out)
