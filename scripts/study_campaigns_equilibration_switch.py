"""Study record: docs/campaigns.md, "Independence, measured", Cheaper equilibration (issue 21), measured 2026-12-17;
results in docs/results/branching/switch_*.

Cheaper equilibration, where it holds (issue 21): equilibrate with a cheap engine, record exact.

    python scripts/study_campaigns_equilibration_switch.py --L 64 --sigma 0.60 [--realisations 8]
        [--decorrelation 0,0.5,2] [--settings exact,auto,stepped,float32] [--strain 20] [--windows 10]
        [--seed 0] [--dir DIR] [--json OUT.json]

The scene is the flow member: 2D fixed stress at ``--sigma`` (above Sigma_c ~ 0.522 it flows), recording
``flow`` in ``--windows`` strain windows over ``run.strain = --strain``. For every setting in ``--settings``
the same scene (same ``run.seed``, so the same fresh field and equilibration stream) is equilibrated by
:func:`epm_mpi.branching.equilibrate` with the default :class:`~epm_mpi.branching.Rule` and that engine
setting:

* ``exact``    exact dynamics, float64 (the reference);
* ``auto``     ``engine.dynamics = auto`` (time-stepped, ``engine.dt``);
* ``stepped``  ``engine.dynamics = stepped``;
* ``float32``  ``engine.precision = float32``, exact dynamics;
* ``control``  (not in the default list) exact float64 again, but equilibrated from ``run.seed + 1``: a
  second, independent exact state. Its branches differ from the reference only by the state, so its
  verdicts show how often the test fails when nothing is cheaper (the false-alarm rate of the test).

Each equilibration's wall seconds (``record["wall"]``, after a short untimed run of the same engine
setting so that no JIT compilation or FFT planning is timed), its process CPU seconds, strain, events and
verdict are recorded, and its state file is written (``DIR/state_<setting>.h5``). From every stationary
state, ``--realisations`` R realisations are branched with exact float64 dynamics (the default engine)
for each decorrelation strain d in ``--decorrelation`` and record ``run.strain`` with flow windows
(``DIR/branch_<setting>_d<d>.h5``, written by :func:`epm_mpi.ensemble.run_to_file`, one process). The k-th d
of the grid uses realisation indices k R .. k R + R - 1 (``run.first_realisation``), the same for every
setting: with one set of indices for every d, the branches at d would be those at 0 shifted by d (one
random stream, one state), and the rows of the grid would not be independent measurements.

Per (setting, d) and per window: the strain rate dgamma / time and the flow stress int_sigma_dt / time of
each realisation, their mean over the R realisations and its standard error (std, ddof = 1, / sqrt R); the
difference from the exact-equilibration branches at the same d in units of the combined error
sqrt(se_a^2 + se_b^2), per window and over all windows (each realisation's totals over the windows). A
(setting, d) *agrees* when every window of both observables is within ``Z_AGREE`` = 2 combined errors;
"the strain needed after the switch" of a setting is the smallest d of the grid from which on it agrees
(at that d and every larger d of the grid); none when it agrees at no such d. The cost saving is the ratio
of the equilibration wall times, exact / setting (CPU-time ratio alongside: the machine may be loaded).

Caveats, printed with the table: with W windows and two observables the chance that at least one of
2 W independent normal deviates exceeds 2 is 1 - 0.9545^(2 W) (about 60 % for W = 10): a single excursion is
not evidence, which the ``control`` setting calibrates. The R branches of one state share that state, so
their standard error does not contain the state-to-state spread; a difference of states shows up as a
disagreement at small d, which is what the grid of d measures. At fixed stress the kernel conserves Sigma,
so the flow stress of a window is Sigma up to rounding: its standard error is about the float64 rounding of
Sigma, and a float32 equilibration hands its branches a field whose mean is the float32 rounding of Sigma.
A flow-stress difference below ``STRESS_TOL`` (absolute, stress units) therefore counts as agreement (the
combined error is floored at STRESS_TOL / Z_AGREE); the raw difference is reported.

Functions a test can call: :func:`base_scene`, :func:`setting_scene`, :func:`equilibrate_setting`,
:func:`branch_setting`, :func:`window_observables`, :func:`ensemble_stats`, :func:`compare`,
:func:`switch_strain`, :func:`study`, :func:`format_table`.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from epm_mpi import branching, store
from epm_mpi.ensemble import run_to_file
from epm_mpi.observables import FLOW_FIELDS
from epm_mpi.scene import scene_from_dict

#: engine overrides (and equilibration seed offset) of each setting
SETTINGS = {"exact": ({}, 0), "auto": ({"dynamics": "auto"}, 0), "stepped": ({"dynamics": "stepped"}, 0),
            "float32": ({"precision": "float32"}, 0), "control": ({}, 1)}
DEFAULT_SETTINGS = ("exact", "auto", "stepped", "float32")
DEFAULT_DECORRELATION = (0.0, 0.5, 2.0)
#: agreement: every window within this many combined errors
Z_AGREE = 2.0
#: flow-stress differences below this (stress units) agree: Sigma is conserved, see the module docstring
STRESS_TOL = 1e-6
#: strain per site of the untimed equilibration (20 tiny blocks) that compiles / plans each engine setting and
#: imports what the rule uses before the timed one
JIT_WARM_STRAIN = 0.05
OBSERVABLES = ("strain rate", "flow stress")
_T, _DG, _INT = (FLOW_FIELDS.index(k) for k in ("time", "dgamma", "int_sigma_dt"))


# ----------------------------------------------------------------------------------------------- scenes
def base_scene(L: int, sigma: float, strain: float = 20.0, windows: int = 10, seed: int = 0, d: int = 2):
    """The flow member at (L, sigma): fixed stress, flow windows, exact float64."""
    return scene_from_dict({"lattice": {"d": d, "L": L},
                            "protocol": {"kind": "fixed_stress", "sigma": float(sigma)},
                            "run": {"realisations": 1, "seed": seed, "strain": float(strain)},
                            "observables": {"record": ["flow"], "flow_windows": windows}})


def setting_scene(base, setting: str):
    """The equilibration scene of ``setting``: ``base`` with its engine overrides and seed offset."""
    engine, dseed = SETTINGS[setting]
    return base.replace(engine=dataclasses.replace(base.engine, **engine),
                        run=dataclasses.replace(base.run, seed=base.run.seed + dseed))


def machine() -> dict:
    """The machine (epm_mpi.cost.machine) and its load now: timings here are wall times."""
    from epm_mpi.cost import machine as cost_machine
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = math.nan
    return {**cost_machine(), "load_1min": load}


# ------------------------------------------------------------------------------------------ equilibrate
def _warm(scene) -> None:
    """Compile / plan the engine of ``scene`` and import what the rule uses (untimed): a throw-away
    equilibration of a few tiny blocks, through every code path of :func:`branching.equilibrate`. (When this
    was measured the rule imported its trend statistic, and scipy, at its first test, so this imported
    epm_mpi.analysis.stationarity first; the rule now reads epm_mpi.trend, numpy only, at import.)"""
    tiny = branching.Rule(block=JIT_WARM_STRAIN / 20, min_blocks=20, sub_blocks=10, max_strain=JIT_WARM_STRAIN,
                          min_strain_per_L=0.0)
    branching.equilibrate(scene, tiny)


def equilibrate_setting(base, setting: str, directory, rule: branching.Rule | None = None) -> dict:
    """Equilibrate ``setting`` of ``base`` and write DIR/state_<setting>.h5; its cost and verdict."""
    scene = setting_scene(base, setting)
    _warm(scene)
    c0 = time.process_time()
    real, record = branching.equilibrate(scene, rule or branching.Rule())
    cpu = time.process_time() - c0
    path = Path(directory) / f"state_{setting}.h5"
    if path.exists():
        path.unlink()
    digest = branching.write_state(path, scene, real, record)
    return {"setting": setting, "path": str(path), "digest": digest, "wall": record["wall"], "cpu": cpu,
            "field": np.asarray(real.state.stress, np.float64).copy(),  # (popped by study: not JSON)
            "strain": record["strain"], "events": record["events"], "stationary": record["stationary"],
            "at_rest": record["at_rest"], "last_check": (record["checks"] or [None])[-1],
            "engine": dataclasses.asdict(scene.engine), "seed": scene.run.seed}


def branch_setting(base, state_path, d: float, realisations: int, output, first: int = 0) -> str:
    """R realisations (indices first ..) branched from ``state_path`` with exact float64 dynamics and
    decorrelation d."""
    scene = base.replace(run=dataclasses.replace(base.run, realisations=realisations, first_realisation=first,
                                                 branch_from=str(state_path), decorrelation_strain=float(d)))
    out = Path(output)
    run_to_file(scene, out, overwrite=True, checkpoint_dir=out.parent / (out.stem + ".ckpt"))
    return str(out)


# ---------------------------------------------------------------------------------------------- analysis
def window_observables(res: dict) -> dict:
    """observable -> (R, W + 1) per realisation: the W windows, then all windows together."""
    w = np.asarray(res["realisations"]["flow_windows"], float)  # (R, W, 4)
    tot = w.sum(axis=1, keepdims=True)
    w = np.concatenate([w, tot], axis=1)
    t = w[..., _T]
    with np.errstate(invalid="ignore", divide="ignore"):
        return {"strain rate": w[..., _DG] / t, "flow stress": w[..., _INT] / t}


def ensemble_stats(x: np.ndarray) -> dict:
    """Mean over realisations (axis 0) and its standard error."""
    n = x.shape[0]
    mean = x.mean(axis=0)
    se = x.std(axis=0, ddof=1) / math.sqrt(n) if n > 1 else np.full_like(mean, math.nan)
    return {"mean": mean, "se": se}


def compare(a: dict, ref: dict, floor: float = 0.0) -> dict:
    """Per window (and over all windows, the last entry) difference a - ref, combined error, |z|."""
    diff = a["mean"] - ref["mean"]
    err = np.maximum(np.sqrt(a["se"] ** 2 + ref["se"] ** 2), floor)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(diff == 0, 0.0, diff / err)
    return {"diff": diff, "err": err, "z": z, "max_abs_z": float(np.max(np.abs(z[:-1]))), "z_all": float(z[-1])}


def field_distance(field: np.ndarray, ref: np.ndarray) -> float:
    """rms(field - ref) / rms(ref - its mean): 0 for the reference's own state, about sqrt 2 for an
    unrelated stationary field."""
    ref = np.asarray(ref, float).ravel()
    return float(np.sqrt(np.mean((np.asarray(field, float).ravel() - ref) ** 2)) / np.std(ref))


def switch_strain(verdicts: dict) -> float | None:
    """The smallest d from which on (that d and every larger one of the grid) the setting agrees; None."""
    ds = sorted(verdicts)
    for k, d in enumerate(ds):
        if all(verdicts[e] for e in ds[k:]):
            return d
    return None


def study(base, settings, decorrelation, realisations, directory, rule=None, log=print) -> dict:
    """Equilibrate every setting, branch, compare with the exact equilibration's branches; everything."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    settings = list(dict.fromkeys(["exact", *settings]))  # the reference first, once
    out = {"machine": machine(), "scene_toml": base.to_toml(), "realisations": realisations,
           "decorrelation": list(decorrelation), "z_agree": Z_AGREE, "stress_tol": STRESS_TOL,
           "directory": str(directory), "settings": {},
           "scene": (f"{base.lattice.d}D fixed_stress L={base.lattice.L} Sigma={base.protocol.sigma:g} "
                     f"seed={base.run.seed}; branches record run.strain={base.run.strain:g} in "
                     f"{base.observables.flow_windows} flow windows")}
    stats, ref_field = {}, None
    for s in settings:
        eq = equilibrate_setting(base, s, directory, rule)
        field = eq.pop("field")
        ref_field = field if ref_field is None else ref_field
        eq["field_distance"] = field_distance(field, ref_field)
        log(f"[{s}] equilibrated: {'stationary' if eq['stationary'] else 'NOT stationary'} at strain "
            f"{eq['strain']:.4g}, {eq['wall']:.3g} s wall, {eq['cpu']:.3g} s CPU")
        entry = {"equilibration": eq, "branches": {}}
        out["settings"][s] = entry
        if not eq["stationary"]:
            continue  # run.branch_from refuses it
        for kd, d in enumerate(decorrelation):
            t0 = time.perf_counter()
            path = branch_setting(base, eq["path"], d, realisations, directory / f"branch_{s}_d{d:g}.h5",
                                  first=kd * realisations)
            obs = window_observables(store.read_results(path))
            stats[(s, d)] = {name: ensemble_stats(v) for name, v in obs.items()}
            entry["branches"][f"{d:g}"] = {"path": path, "wall": time.perf_counter() - t0,
                                           "per_window": {k: {"mean": v["mean"][:-1].tolist(),
                                                              "se": v["se"][:-1].tolist(),
                                                              "all_mean": float(v["mean"][-1]),
                                                              "all_se": float(v["se"][-1])}
                                                          for k, v in stats[(s, d)].items()}}
            log(f"[{s}] d = {d:g}: {realisations} branches, {time.perf_counter() - t0:.1f} s")
    ref_eq = out["settings"]["exact"]["equilibration"]
    for s, entry in out["settings"].items():
        eq = entry["equilibration"]
        eq["speedup_wall"] = ref_eq["wall"] / eq["wall"] if eq["wall"] > 0 else math.nan
        eq["speedup_cpu"] = ref_eq["cpu"] / eq["cpu"] if eq["cpu"] > 0 else math.nan
        verdicts = {}
        for d in decorrelation:
            key = f"{d:g}"
            if (s, d) not in stats or ("exact", d) not in stats:
                continue
            cmp_ = {k: compare(stats[(s, d)][k], stats[("exact", d)][k],
                               floor=STRESS_TOL / Z_AGREE if k == "flow stress" else 0.0) for k in OBSERVABLES}
            agree = all(c["max_abs_z"] <= Z_AGREE for c in cmp_.values())
            verdicts[d] = agree
            entry["branches"][key]["compare"] = {
                k: {"diff": c["diff"][:-1].tolist(), "err": c["err"][:-1].tolist(), "z": c["z"][:-1].tolist(),
                    "max_abs_z": c["max_abs_z"], "z_all": c["z_all"], "diff_all": float(c["diff"][-1])}
                for k, c in cmp_.items()}
            entry["branches"][key]["agrees"] = agree
        entry["switch_strain"] = switch_strain(verdicts) if verdicts else None
        entry["reference"] = s == "exact"
    return out


# ------------------------------------------------------------------------------------------------ output
def format_table(out: dict) -> str:
    m = out["machine"]
    ds = out["decorrelation"]
    windows = None
    lines = [f"machine: {m['cpu']}, {m['cores']} cores (1-min load {m['load_1min']:.2f} at the end)",
             f"scene: {out['scene']}",
             f"{out['realisations']} branches per (setting, d), recorded with exact float64 dynamics; "
             f"agreement: every window within {out['z_agree']:g} combined errors (strain rate and flow stress)", ""]
    head = (f"{'setting':8s} {'eq. wall':>9s} {'eq. CPU':>8s} {'strain':>7s} {'verdict':>10s} {'speed-up':>14s} "
            f"{'dist':>5s}")
    for d in ds:
        head += f" | d={d:<4g} {'max|z| rate,stress':>18s} {'z_all':>6s} {'':5s}"
    lines.append(head)
    lines.append("-" * len(head))
    for s, e in out["settings"].items():
        eq = e["equilibration"]
        row = (f"{s:8s} {eq['wall']:8.3g}s {eq['cpu']:7.3g}s {eq['strain']:7.3g} "
               f"{'stationary' if eq['stationary'] else 'NOT stat.':>10s} "
               f"{eq['speedup_wall']:5.2f}x ({eq['speedup_cpu']:4.2f}x) {eq['field_distance']:5.3f}")
        for d in ds:
            b = e["branches"].get(f"{d:g}", {})
            c = b.get("compare")
            if c is None:
                row += f" | {'(no branches)':>32s}"
                continue
            windows = len(c["strain rate"]["z"])
            zr, zs = c["strain rate"]["max_abs_z"], c["flow stress"]["max_abs_z"]
            ok = "ref" if e["reference"] else ("agree" if b["agrees"] else "DIFF")
            row += f" | {'':6s} {zr:8.2f}, {zs:8.2f} {c['strain rate']['z_all']:+6.2f} {ok:5s}"
        lines.append(row)
    lines.append("")
    lines.append("speed-up: exact equilibration wall / this one's (CPU-time ratio in brackets); dist: rms distance "
                 "of the state's stress field from the exact state's, in units of its std (0: the same state, "
                 "~1.4: unrelated); max|z|: largest |difference| / combined error over the windows (strain rate, "
                 "flow stress); z_all: strain-rate difference over all windows, in combined errors")
    for s, e in out["settings"].items():
        if e["reference"]:
            continue
        sw = e["switch_strain"]
        eq = e["equilibration"]
        if not eq["stationary"]:
            lines.append(f"{s}: its equilibration did not pass the rule; no branches")
        elif sw is None:
            lines.append(f"{s}: disagrees with the all-exact run at the largest d of the grid: no switch strain "
                         f"found up to d = {max(ds):g}")
        else:
            lines.append(f"{s}: the recorded observables equal those of an all-exact run from d = {sw:g} on "
                         f"(the strain needed after the switch, on this grid); equilibration speed-up "
                         f"{eq['speedup_wall']:.2f}x in wall time ({eq['speedup_cpu']:.2f}x in CPU)")
    if windows:
        p = 1 - 0.9545 ** (2 * windows)
        lines.append(f"note: {windows} windows x 2 observables: P(some |z| > {out['z_agree']:g}) = {p:.0%} by chance "
                     f"alone for independent normal deviates (fewer for correlated windows, more with "
                     f"R = {out['realisations']}: the errors are estimated from {out['realisations'] - 1} degrees of "
                     f"freedom); the 'control' setting (a second exact state, seed + 1) calibrates it")
    walls = [e["equilibration"]["wall"] for e in out["settings"].values()]
    if walls and min(walls) < 1.0:
        lines.append(f"note: the shortest equilibration took {min(walls):.3g} s: at this size the speed-ups are "
                     f"overhead and timing noise, not the engines (measure at the lattice size that matters)")
    return "\n".join(lines)


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--L", type=int, required=True)
    ap.add_argument("--sigma", type=float, default=0.60, help="fixed stress (above Sigma_c ~ 0.522: flowing)")
    ap.add_argument("--realisations", type=int, default=8, help="branches per (setting, d)")
    ap.add_argument("--decorrelation", type=_floats, default=list(DEFAULT_DECORRELATION),
                    help="decorrelation strains d, comma separated (default 0,0.5,2)")
    ap.add_argument("--settings", default=",".join(DEFAULT_SETTINGS),
                    help=f"equilibration settings from {', '.join(SETTINGS)} (exact is always run)")
    ap.add_argument("--strain", type=float, default=20.0, help="run.strain recorded by each branch")
    ap.add_argument("--windows", type=int, default=10, help="observables.flow_windows")
    ap.add_argument("--seed", type=int, default=0, help="run.seed")
    ap.add_argument("--dir", default=None, help="state files and results (default: a new temp dir, kept)")
    ap.add_argument("--json", default=None, help="write everything to OUT.json")
    a = ap.parse_args(argv)
    settings = [s.strip() for s in a.settings.split(",") if s.strip()]
    bad = [s for s in settings if s not in SETTINGS]
    if bad:
        ap.error(f"unknown setting(s) {', '.join(bad)}; choose from {', '.join(SETTINGS)}")
    if a.realisations < 2:
        ap.error("--realisations: at least 2 (a standard error needs two)")
    if not a.decorrelation or any(d < 0 for d in a.decorrelation):
        ap.error("--decorrelation: strains >= 0")
    logging.basicConfig(level=logging.WARNING)
    directory = Path(a.dir) if a.dir else Path(tempfile.mkdtemp(prefix="equilibration_switch_"))
    base = base_scene(a.L, a.sigma, a.strain, a.windows, a.seed)
    t0 = time.perf_counter()
    out = study(base, settings, sorted(set(a.decorrelation)), a.realisations, directory,
                log=lambda msg: print(msg, file=sys.stderr, flush=True))
    out["machine"] = machine()
    out["total_wall"] = time.perf_counter() - t0
    print(format_table(out))
    print(f"files in {directory}; total {out['total_wall']:.0f} s")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
