"""Benchmarks: every fast path with its measured cost, and what it changes.

    python -m epm_mpi bench [--engine] [--fft] [--tradeoff] [--ensemble] [options]

(no section flag: --engine --fft). Every table starts with the machine it ran
on. Absolute rates on shared machines drift by up to 2x between runs, so the
engine section also times, side by side in the same run, a bare loop that only
adds the shifted propagator to the stress field: the engine/bare ratio is the
figure to compare. Nothing here is asserted by a test.

Add a fast path (docs/architecture.md): its setting in scene.py, its switch in protocols.py, its
table here measured side by side with the exact path, its effect on the numbers in a test.

* --engine   exact engine, extremal dynamics in the stationary state: events/s
             and site updates/s (events x N), 2D L = 64..256, 3D L = 16..64; then the
             direct and the deferred far field (engine.far_field) side by side from the
             same stationary states: events/s and the deferred path's site updates per
             event, 2D L = 64..1024, 3D L = 16..64, fixed stress and extremal.
* --fft      flowing fixed-rate scene: wall time per unit strain of the exact
             engine, of time-stepped direct updates, FFT batches, and auto.
* --tradeoff the speed/accuracy table: each fast path against the exact
             float64 reference on the same scenes, deviations with errors.
* --kicks    fixed stress near Sigma_c: kicks per avalanche, and the wall time
             of the kick phase against the avalanche it starts, for the paper's
             rule (a new centre per kick) and the same-centre variant.
* --ensemble weak scaling of `mpirun -n NP` against 1 rank.
"""
from __future__ import annotations

import argparse
import hashlib
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numba as nb
import numpy as np
from llvmlite import ir
from numba.core import cgutils
from numba.extending import intrinsic

from .engine import core
from .observables import density, scene_edges, signal_stats
from .protocols import Realisation, run_realisation
from .scene import scene_from_dict


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, Python {platform.python_version()}"


def bench(d: int, L: int, precision: str, repeats: int, events: int | None, warmup: float) -> dict:
    scene = scene_from_dict({}, [f"lattice.d={d}", f"lattice.L={L}", f"engine.precision={precision}",
                              f"run.warmup_strain={warmup}", "run.strain=1e9", "observables.record=S"])
    r = Realisation(scene, 0)
    N = scene.N
    while r.stage == "warmup":
        r.advance()
    n_ev = events or max(2000, int(4e8 / N))
    rng = np.random.default_rng(1)
    sites = rng.integers(0, N, n_ev)
    s_bare = r.state.stress.copy()
    G, shape = r.params.propagator, r.params.shape
    core.bare_loop(s_bare, G, *shape, sites[:2], 1e-9)
    eng, bare = [], []
    ic = r.state.int_scalars
    for _ in range(repeats):
        e0 = ic[core.EVENTS]
        t = time.perf_counter()
        r.advance(max_events=n_ev)
        dt = time.perf_counter() - t
        eng.append((ic[core.EVENTS] - e0) / dt)
        t = time.perf_counter()
        core.bare_loop(s_bare, G, *shape, sites, 1e-9)
        bare.append(n_ev / (time.perf_counter() - t))
    ev = statistics.median(eng)
    bv = statistics.median(bare)
    # the ratio of each engine repeat to the bare loop timed right after it: slow drifts of a shared
    # machine cancel in the pair, so its median is steadier than the ratio of the two medians
    ratio = statistics.median(e / b for e, b in zip(eng, bare))
    return {"d": d, "L": L, "N": N, "precision": precision, "events_per_s": ev, "updates_per_s": ev * N,
            "bare_updates_per_s": bv * N, "ratio": ratio}


def bench_flow(L: int, d: int, fraction: float, dts: list, strain: float, repeats: int,
               precision: str = "float64") -> list:
    """Wall time per unit strain in a flowing fixed-rate scene: exact vs time-stepped paths at each dt."""
    rows = []
    variants = [("exact", ["engine.dynamics=exact"])]
    for dt in dts:
        variants += [(f"stepped dt={dt}, direct updates", ["engine.dynamics=auto", f"engine.dt={dt}",
                                                           "engine.fft_threshold=100000000"]),
                     (f"stepped dt={dt}, FFT batch", ["engine.dynamics=stepped", f"engine.dt={dt}"]),
                     (f"auto dt={dt}", ["engine.dynamics=auto", f"engine.dt={dt}"])]
    for name, extra in variants:
        scene = scene_from_dict({}, [f"lattice.d={d}", f"lattice.L={L}", "protocol.kind=fixed_rate",
                                  f"protocol.fraction={fraction}", "run.warmup_strain=0.2",
                                  f"run.strain={strain}", "observables.record=flow",
                                  f"engine.precision={precision}"] + extra)
        times = []
        for rep in range(repeats):
            r = Realisation(scene, rep)
            while r.stage == "warmup":
                r.advance()
            g0, t = r.strain, time.perf_counter()
            r.run()
            times.append((time.perf_counter() - t) / (r.strain - g0))
        rows.append((name, statistics.median(times), r.params.fft_threshold if r.dynamics != "exact" else None,
                     hashlib.sha1(r.state.stress.tobytes()).hexdigest()))
    return rows


VARIANTS = [
    ("exact float64 (reference)", ["engine.dynamics=exact"]),
    ("exact float32", ["engine.dynamics=exact", "engine.precision=float32"]),
    ("stepped dt=0.5 (FFT)", ["engine.dynamics=stepped", "engine.dt=0.5"]),
    ("stepped dt=0.1 (FFT)", ["engine.dynamics=stepped", "engine.dt=0.1"]),
    ("stepped dt=0.02 (FFT)", ["engine.dynamics=stepped", "engine.dt=0.02"]),
    ("auto dt=0.1", ["engine.dynamics=auto", "engine.dt=0.1"]),
    ("auto dt=0.02", ["engine.dynamics=auto", "engine.dt=0.02"]),
]


def px_slope(o, scene, lo=3e-3, hi=0.1):
    e = scene_edges(scene)["x"]
    p = density(o["px_counts"], e)
    x = np.sqrt(e[1:] * e[:-1])
    sel = (x > lo) & (x < hi) & (p > 0)
    return np.polyfit(np.log(x[sel]), np.log(p[sel]), 1)[0] if sel.sum() > 2 else math.nan


def measure_variant(base, extra, n, kind):
    scene = scene_from_dict({}, base + extra)
    # compile (or load from numba's cache) every specialisation first: compiling is not the variant's cost
    run_realisation(scene_from_dict({}, base + extra + ["run.warmup_strain=0.01", "run.strain=0.01"]), 0)
    vals, wall, strain = [], 0.0, 0.0
    for i in range(n):
        t = time.perf_counter()
        o = run_realisation(scene, i)
        wall += time.perf_counter() - t
        strain += o["totals"][0]
        if kind == "extremal":
            st = signal_stats(o["signal_blocks"])
            b = o["signal_blocks"].sum(axis=0)
            vals.append([st["sigma_mean"], st["sigma_std"], b[8] / b[0] * scene.N, px_slope(o, scene)])
        else:
            w = o["flow_windows"]
            vals.append([w[:, 1].sum() / w[:, 0].sum()])
    return np.array(vals), wall / strain


def fmt(ref, v, k):
    d = v[:, k].mean() - ref[:, k].mean()
    err = math.sqrt(v[:, k].var(ddof=1) / len(v) + ref[:, k].var(ddof=1) / len(ref))
    flag = " **" if abs(d) > 3 * err else ""
    return f"{d:+.2e} ± {err:.1e}{flag}"


def mpirun() -> str:
    here = Path(sys.executable).parent / "mpirun"
    return str(here) if here.exists() else (shutil.which("mpirun") or "mpirun")


def run_cli(np_: int, realisations: int, extra: list[str], workdir: str) -> float:
    out = Path(workdir) / f"bench_{np_}_{time.time_ns()}.h5"
    cmd = [mpirun(), "-n", str(np_), sys.executable, "-m", "epm_mpi", "run", "--quiet", "-o", str(out),
           "--set", f"run.realisations={realisations}"]
    for item in extra:
        cmd += ["--set", item]
    t = time.perf_counter()
    env = dict(os.environ)
    # the child runs in a scratch folder: make this copy of epm_mpi importable there too
    src = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [src, env.get("PYTHONPATH", "")]))
    subprocess.run(cmd, check=True, cwd=workdir, env=env)
    dt = time.perf_counter() - t
    out.unlink(missing_ok=True)
    return dt


@intrinsic
def _cycles(typingctx):
    """The CPU's cycle counter: timing inside a compiled loop, where perf_counter is not available."""
    def codegen(context, builder, signature, args):
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.IntType(64), []),
                                            "llvm.readcyclecounter")
        return builder.call(fn, [])
    return nb.types.int64(), codegen


@nb.njit(cache=True)
def _kick_phases(s, gpl, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, A, same_centre,
                 eps, out):
    """Per avalanche: kicks, events, cycles of the kick phase, cycles of the avalanche (the engine's exact events).

    The engine's own kick functions and event; only the avalanche bookkeeping
    (histogram rows) is left out, the same for both rules. The arguments are
    the engine's, by its short names (engine/core.py); the caller flushes the
    deferred updates afterwards (the deferral invariant, engine/layout.py).
    """
    trace = np.zeros(0, np.int64)
    for a in range(out.shape[0]):
        c0 = _cycles()
        if same_centre:
            nk = core.same_centre_kicks(s, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, A,
                                        1 << 40)
        else:
            nk = core.random_kicks(s, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, A, False,
                                   1 << 40)
        c1 = _cycles()
        e0 = ic[core.EVENTS]
        g0 = sc[core.GAMMA]
        while ic[core.NUNST] > 0:
            n = ic[core.NUNST]
            sc[core.TIME] += -math.log1p(-rng.random()) / n
            site = core.fenwick_select(tree, int(rng.random() * n))
            dg = (s[site] + 1.0 - sc[core.THR]) + eps * (2.0 * rng.random() - 1.0)
            core._plastic_event(s, gpl, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, site,
                                dg, False, False, trace)
        c2 = _cycles()
        out[a, 0] = nk
        out[a, 1] = ic[core.EVENTS] - e0
        out[a, 2] = c1 - c0
        out[a, 3] = c2 - c1
        out[a, 4] = sc[core.GAMMA] - g0


def bench_kicks(d: int, L: int, sigma: float, A: float, rule: str, avalanches: int, warmup: float,
                repeats: int) -> dict:
    """Kick phase against avalanche at fixed stress, stationary state, one realisation.

    ``repeats`` runs of ``avalanches`` restarts each; each time is the median over the
    runs of its per-avalanche mean (a run the shared machine paused is an outlier).
    """
    scene = scene_from_dict({}, [f"lattice.d={d}", f"lattice.L={L}", "protocol.kind=fixed_stress",
                              f"protocol.sigma={sigma}", f"protocol.A={A}", f"protocol.kick={rule}",
                              f"run.warmup_strain={warmup}", "run.strain=1e9", "observables.record=S"])
    r = Realisation(scene, 0)
    while r.stage == "warmup":
        r.advance()
    e = r.state
    args = (e.stress, e.plastic_strain, e.unstable, e.fenwick, e.row_counts, e.row_bounds, r.params.propagator,
            *r.params.shape, e.scalars, e.int_scalars, e.rng, float(A), rule == "propagator_same_centre",
            float(scene.model.eps))
    _kick_phases(*args, np.zeros((1, 5)))  # compile
    runs = []
    for _ in range(repeats):
        out = np.zeros((avalanches, 5))
        t = time.perf_counter()
        _kick_phases(*args, out)
        wall = time.perf_counter() - t
        hz = out[:, 2:4].sum() / wall
        runs.append({"kicks": out[:, 0].mean(), "events": out[:, 1].mean(), "S": out[:, 4].mean(),
                     "t_kick": out[:, 2].mean() / hz, "t_aval": out[:, 3].mean() / hz,
                     "per_kick": out[:, 2].sum() / out[:, 0].sum() / hz,
                     "per_event": out[:, 3].sum() / max(out[:, 1].sum(), 1) / hz})
    core.flush_rows(e.stress, r.params.propagator, e.row_bounds, e.row_counts, e.scalars[core.THR], -np.inf)
    res = {k: statistics.median(run[k] for run in runs) for k in runs[0]}
    res["frac"] = res["t_kick"] / (res["t_kick"] + res["t_aval"])
    return res


def section_kicks(a):
    print(f"\n## fixed stress: the kick phase against the avalanche it starts; stationary state after warm-up "
          f"strain {a.kick_warmup}; {a.kick_avalanches} restarts per run, median of {a.repeats} runs (one "
          f"realisation); wall times from the cycle counter, scaled by the run's wall clock")
    print("| d | L | Sigma | A | rule | kicks / avalanche | events / avalanche | <S> | kick phase s | avalanche s | "
          "kick share of wall | s per kick / s per event |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for item in filter(None, a.kick_sizes.split(",")):
        d, L = map(int, item.split(":"))
        sigma = a.kick_sigma2 if d == 2 else a.kick_sigma3
        for A in (float(x) for x in a.kick_A.split(",")):
            for rule in a.kick_rules.split(","):
                b = bench_kicks(d, L, sigma, A, rule, a.kick_avalanches, a.kick_warmup, a.repeats)
                print(f"| {d} | {L} | {sigma} | {A:g} | {rule} | {b['kicks']:.3g} | {b['events']:.3g} | "
                      f"{b['S']:.3g} | {b['t_kick']:.3g} | {b['t_aval']:.3g} | {b['frac']:.0%} | "
                      f"{b['per_kick'] / b['per_event']:.2f} |", flush=True)


def section_engine(a):
    if not any(filter(None, a.sizes.split(","))):
        return  # no lattice asked for: no table
    print(f"\n## exact engine: extremal dynamics, eshelby kernel, stationary state after warm-up strain "
          f"{a.warmup}; median of {a.repeats} repeats")
    print("| d | L | N | precision | events/s | site updates/s | bare loop updates/s | engine/bare |")
    print("|---|---|---|---|---|---|---|---|")
    for item in filter(None, a.sizes.split(",")):
        d, L = map(int, item.split(":"))
        for prec in a.precision.split(","):
            b = bench(d, L, prec, a.repeats, a.events, a.warmup)
            print(f"| {d} | {L} | {b['N']} | {prec} | {b['events_per_s']:.3g} | {b['updates_per_s']:.3g} | "
                  f"{b['bare_updates_per_s']:.3g} | {b['ratio']:.2f} |", flush=True)


# Stationary states the far-field table starts from (docs/results, written by `equilibrate`): per (d, protocol),
# the state files of each L; a larger L tiles the largest one whose L divides it (branching.tile_arrays' rule)
# and then settles for a few events per site on the deferred path before anything is timed.
FAR_STATES = {
    (2, "fixed_stress"): ["tau_sigma_c_2d/equilibration/fixed_stress_L{L}_sigmaSigma_c.state.h5"],
    (2, "extremal"): ["table_2d_branched/equilibration/extremal_L{L}.state.h5"],
    (3, "fixed_stress"): ["independence_3d/equilibration/fixed_stress_L{L}_sigma0.5.state.h5",
                          "branching/states_3d/fixed_stress_L{L}_sigma0.5.state.h5"],
    (3, "extremal"): ["independence_3d/equilibration/extremal_L{L}.state.h5"],
}
# fixed rate starts from the extremal states (the lattice near Sigma_c) and flows from there during the settling
FAR_STATES[(2, "fixed_rate")], FAR_STATES[(3, "fixed_rate")] = FAR_STATES[(2, "extremal")], FAR_STATES[(3, "extremal")]


def _far_source(d: int, L: int, kind: str):
    """(path, L of the file) of the stationary state to tile up to L (the largest L' dividing L)."""
    root = Path(__file__).resolve().parents[1] / "docs" / "results"
    best = None
    for Ls in range(L, 7, -1):
        if L % Ls:
            continue
        for pat in FAR_STATES[(d, kind)]:
            p = root / pat.format(L=Ls)
            if p.exists():
                return p, Ls
    return best


def _far_realisation(d: int, L: int, kind: str, far_field: str, precision: str = "float64"):
    """A Realisation of L holding the stationary state (tiled), or None when no state file exists."""
    from . import store
    from .engine import interface
    src = _far_source(d, L, kind)
    if src is None:
        return None, None
    path, Ls = src
    st = store.read_state_file(path)
    A, s0 = st["arrays"], st["scene"]
    reps = L // Ls
    scene = scene_from_dict({}, [f"lattice.d={d}", f"lattice.L={L}", f"protocol.kind={kind}",
                                 f"protocol.sigma={s0.protocol.sigma}", "run.warmup_strain=0", "run.strain=1e9",
                                 "observables.record=S", f"engine.far_field={far_field}",
                                 f"engine.precision={precision}"])
    r = Realisation(scene, 0)
    e = r.state

    def tile(x):
        return np.ascontiguousarray(np.tile(np.asarray(x).reshape((Ls,) * d), (reps,) * d).reshape(-1))
    e.stress[:] = tile(A["s"])
    e.plastic_strain[:] = tile(A["gpl"])
    e.scalars[:] = A["sc"]
    e.int_scalars[:] = A["ic"]
    e.int_scalars[core.NBUF] = 0
    e.row_counts[...] = 0
    e.int_scalars[core.NUNST] = interface.rebuild_unstable(e, float(e.scalars[core.THR]))
    e.int_scalars[core.IN_AVALANCHE] = 1 if e.int_scalars[core.NUNST] else 0
    return r, f"{path.parent.parent.name}/{path.name}" + (f" tiled {reps}^{d}" if reps > 1 else "")


def _restorer(st):
    """A function putting the engine state ``st`` (arrays and random stream) back to what it is now, so that
    the paths or thread counts compared start from the same state; row bounds unknown, as after a restart."""
    import copy
    snap = {k: v.copy() for k, v in vars(st).items() if isinstance(v, np.ndarray)}
    rng0 = copy.deepcopy(st.rng.bit_generator.state)

    def restore():
        for k, v in snap.items():
            getattr(st, k)[...] = v
        st.rng.bit_generator.state = copy.deepcopy(rng0)
        st.row_bounds[core.RB_BOUND] = np.inf
    return restore


def bench_far(d: int, L: int, kind: str, repeats: int, events: int | None, settle: float,
              precision: str = "float64") -> dict | None:
    """Events/s of the direct and the deferred path from the same state and random stream, side by side."""
    from .engine import farfield, interface
    r, source = _far_realisation(d, L, kind, "deferred", precision)
    if r is None:
        return None
    N = r.N
    st = r.state
    tol = 1e-10 if precision == "float64" else 1e-4  # float32: the paths' float32 roundings differ from the first flush
    # at least 8000 events: every engine call ends with a flush (the field is current between calls), and a
    # batch is ~1000 events at 2D L = 1024, so 3000 events (the floor before) paid one flush in three for that
    # end rather than the ~1 in 2000 of a production chunk (engine.chunk_events)
    n_ev = events or int(min(20000, max(8000, 2e9 / N)))

    def run(far, n):
        st.int_scalars[core.NBUF] = 0
        kw = dict(rest_target=1e300, limit_target=1e300, max_events=n)
        t = time.perf_counter()
        if far is None:
            interface.run_chunk(st, r.params, r.buffers, **kw)
        else:
            farfield.run_chunk(st, r.params, r.buffers, far, **kw)
        return time.perf_counter() - t
    far = r.far
    run(far, max(200, int(settle * N)))  # a tiled state settles; a stationary one just warms the caches
    restore = _restorer(st)
    restore()
    run(None, 50)  # compile
    td, tf, same, work, catch, prof, flushes = [], [], True, [], [], [], []
    hz = cycle_rate()
    for _ in range(repeats):
        restore()
        td.append(run(None, n_ev))
        ref = st.stress.copy()
        ev_ref = int(st.int_scalars[core.EVENTS])
        restore()
        far.clear_counters()
        tf.append(run(far, n_ev))
        same &= ev_ref == int(st.int_scalars[core.EVENTS]) and float(np.abs(st.stress - ref).max()) < tol
        work.append(far.fi[farfield.F_TOTAL_WORK] / n_ev)
        catch.append(far.fi[farfield.F_CATCHUPS] / n_ev)
        flushes.append(far.fi[farfield.F_FLUSHES])
        us = {k: 1e6 * far.fi[farfield.F_CYC + i] / hz / n_ev for i, k in enumerate(farfield.PHASES)}
        us["FFT"] = 1e6 * far.fft_seconds / n_ev
        us["rest"] = 1e6 * tf[-1] / n_ev - sum(us.values())
        prof.append(us)
    mem = far.table_bytes()
    return {"d": d, "L": L, "N": N, "kind": kind, "source": source, "events": n_ev,
            "direct": n_ev / statistics.median(td), "deferred": n_ev / statistics.median(tf),
            "ratio": statistics.median(a / b for a, b in zip(td, tf)), "work": statistics.median(work),
            "catchups": statistics.median(catch), "same": same, "sigma": r.sigma(),
            "profile": {k: statistics.median(p[k] for p in prof) for k in prof[0]},
            "direct_us": 1e6 * statistics.median(td) / n_ev, "batch": n_ev / max(statistics.median(flushes), 1),
            "tables_MB": mem["tables"] / 2 ** 20, "old_tables_MB": 48 * N / 2 ** 20}


def cycle_rate() -> float:
    """Cycles per second of the counter the deferred path's phase profile reads (farfield._cycles)."""
    from .engine import farfield
    c0, t0 = _read_cycles(), time.perf_counter()
    time.sleep(0.05)
    return (_read_cycles() - c0) / (time.perf_counter() - t0)


def _read_cycles() -> int:
    from .engine import farfield
    global _READ
    if _READ is None:
        import numba as nb
        _READ = nb.njit(lambda: farfield._cycles())
    return int(_READ())


_READ = None


def section_far(a):
    if not any(filter(None, a.far_sizes.split(","))):
        return  # no lattice asked for: no table
    print(f"\n## exact engine, direct against deferred far field (engine.far_field), eshelby, {a.far_precision}, "
          f"stationary states; median of {a.repeats} paired repeats, each path from the same state and random stream"
          + ("; 'same run': equal event counts, stresses within 1e-4 (float32)" if a.far_precision == "float32"
             else ""))
    print("| d | L | N | protocol | Sigma | events | direct events/s | deferred events/s | deferred/direct | "
          "site updates/event (deferred) | /N | catch-ups/event | events/batch | tables MB (before) | same run | "
          "start |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    profiles = []
    for item in filter(None, a.far_sizes.split(",")):
        d, L = map(int, item.split(":"))
        for kind in a.far_protocols.split(","):
            b = bench_far(d, L, kind, a.repeats, a.far_events, a.far_settle, a.far_precision)
            if b is None:
                print(f"| {d} | {L} | {L ** d} | {kind} | - | no state file to start from |")
                continue
            print(f"| {d} | {L} | {b['N']} | {kind} | {b['sigma']:.4f} | {b['events']} | {b['direct']:.3g} | "
                  f"{b['deferred']:.3g} | {b['ratio']:.2f} | {b['work']:.3g} | {b['work'] / b['N']:.3f} | "
                  f"{b['catchups']:.2f} | {b['batch']:.0f} | {b['tables_MB']:.2f} ({b['old_tables_MB']:.1f}) | "
                  f"{'yes' if b['same'] else 'NO'} | {b['source']} |", flush=True)
            profiles.append(b)
    if not profiles:
        return
    keys = list(profiles[0]["profile"])
    print(f"\n### where the deferred path's time goes: us per event, median of the {a.repeats} repeats "
          "(cycle counter per phase; the FFT pair by wall clock; rest = the Gillespie step, kicks and the driver)")
    print("| d | L | protocol | direct us/event | deferred us/event | " + " | ".join(keys) + " |")
    print("|---" * (5 + len(keys)) + "|")
    for b in profiles:
        p = b["profile"]
        print(f"| {b['d']} | {b['L']} | {b['kind']} | {b['direct_us']:.1f} | {b['direct_us'] / b['ratio']:.1f} | "
              + " | ".join(f"{p[k]:.2f}" for k in keys) + " |", flush=True)


def bench_threads(d: int, L: int, kind: str, repeats: int, events: int | None, settle: float, threads: int):
    """Events/s of one realisation on 1 and on ``threads`` threads (engine.threads), direct and deferred path,
    the four runs of a repeat one after the other from the same state and random stream."""
    from .engine import farfield, interface
    r, source = _far_realisation(d, L, kind, "deferred")
    if r is None:
        return None
    N, st = r.N, r.state
    n_ev = events or int(min(20000, max(2000, 1e9 / N)))
    fars = {1: r.far, threads: farfield.FarField(r.params.propagator, r.params.shape, r.dtype, threads=threads)}

    def run(path, th, n):
        st.int_scalars[core.NBUF] = 0
        kw = dict(rest_target=1e300, limit_target=1e300, max_events=n)
        t = time.perf_counter()
        if path == "direct":
            interface.run_chunk(st, r.params.replace(threads=th), r.buffers, **kw)
        else:
            farfield.run_chunk(st, r.params, r.buffers, fars[th], **kw)
        return time.perf_counter() - t
    run("deferred", 1, max(200, int(settle * N)))
    restore = _restorer(st)
    variants = [(p, th) for p in ("direct", "deferred") for th in (1, threads)]
    for v in variants:  # compile (the threaded copies: uncached) and plan
        restore()
        run(*v, 50)
    times = {v: [] for v in variants}
    bitwise, same = True, True
    for _ in range(repeats):
        end = {}
        for v in variants:
            restore()
            times[v].append(run(*v, n_ev))
            end[v] = st.stress.copy()
        bitwise &= bool(np.array_equal(end[("direct", 1)], end[("direct", threads)]))
        same &= float(np.abs(end[("deferred", threads)] - end[("direct", 1)]).max()) < 1e-10
    med = {v: statistics.median(x) for v, x in times.items()}

    def ratio(p):
        return statistics.median(a / b for a, b in zip(times[(p, 1)], times[(p, threads)]))
    return {"d": d, "L": L, "N": N, "kind": kind, "source": source, "events": n_ev,
            **{f"{p}_{th}": n_ev / med[(p, th)] for p, th in variants}, "direct_ratio": ratio("direct"),
            "deferred_ratio": ratio("deferred"), "bitwise": bitwise, "same": same}


def section_threads(a):
    T = a.thread_count
    print(f"\n## one realisation on 1 and {T} threads (engine.threads), exact dynamics, eshelby, float64, stationary "
          f"states; median of {a.repeats} repeats, the four runs of each from the same state and random stream "
          f"(direct: event rows shared among numba threads from "
          f"{core.PARALLEL_MIN_SITES} sites; deferred: FFTW threads in the flushes)")
    print(f"| d | L | N | protocol | events | direct 1 thr. ev/s | direct {T} thr. ev/s | direct {T}/1 | "
          f"deferred 1 thr. ev/s | deferred {T} thr. ev/s | deferred {T}/1 | direct bitwise | deferred same run |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for item in filter(None, a.thread_sizes.split(",")):
        d, L = map(int, item.split(":"))
        for kind in a.far_protocols.split(","):
            b = bench_threads(d, L, kind, a.repeats, a.far_events, a.far_settle, T)
            if b is None:
                print(f"| {d} | {L} | {L ** d} | {kind} | - | no state file to start from |")
                continue
            print(f"| {d} | {L} | {b['N']} | {kind} | {b['events']} | {b['direct_1']:.3g} | {b[f'direct_{T}']:.3g} | "
                  f"{b['direct_ratio']:.2f} | {b['deferred_1']:.3g} | {b[f'deferred_{T}']:.3g} | "
                  f"{b['deferred_ratio']:.2f} | {'yes' if b['bitwise'] else 'NO'} | {'yes' if b['same'] else 'NO'} |",
                  flush=True)
    print(f"numba threading layer: {_layer()}")


def _layer() -> str:
    import numba
    try:
        return numba.threading_layer()
    except ValueError:  # not chosen until a parallel function has run
        return "not yet chosen"


def section_flow(a):
    for item, prec in ((i, p) for i in filter(None, a.flow.split(",")) for p in a.fft_precision.split(",")):
        d, L = map(int, item.split(":"))
        print(f"\n## flowing fixed-rate scene, d={d}, L={L}, {a.flow_fraction:.0%} of sites held unstable, "
              f"{prec} (every path); median of {a.repeats} realisations, {a.flow_strain} strain each")
        print("| path | wall s per unit strain | speed-up vs exact | FFT threshold (yields/step) |")
        print("|---|---|---|---|")
        rows = bench_flow(L, d, a.flow_fraction, [float(x) for x in a.dt.split(",")], a.flow_strain, a.repeats,
                          prec)
        t_exact = rows[0][1]
        for name, t, thr, _ in rows:
            print(f"| {name} | {t:.3g} | {t_exact / t:.1f}x | {thr if thr is not None else '-'} |", flush=True)
        # auto ends in the state of one of its two paths when every step chose it: then any difference
        # of their times is the machine's, not the cost model's
        final = {name: h for name, _, _, h in rows}
        for dt in a.dt.split(","):
            auto = final[f"auto dt={float(dt)}"]
            for path in ("FFT batch", "direct updates"):
                if auto == final[f"stepped dt={float(dt)}, {path}"]:
                    print(f"auto dt={float(dt)}: bitwise the '{path}' run (every step took that path)")


def section_tradeoff(a):
    common = [f"lattice.L={a.tradeoff_L}", f"run.warmup_strain={a.tradeoff_warmup}",
              f"run.strain={a.tradeoff_strain}"]
    ext = common + ["observables.record=S,signal,px"]
    flow = common + ["protocol.kind=fixed_stress", f"protocol.sigma={a.flow_sigma}", "observables.record=flow"]
    print(f"\n## speed/accuracy trade: 2D eshelby L={a.tradeoff_L}, {a.realisations} realisations, warm-up "
          f"{a.tradeoff_warmup}, recorded strain {a.tradeoff_strain}; extremal scene and fixed stress "
          f"Sigma={a.flow_sigma} (flowing); deviation from the reference ± its 1-sigma error "
          f"(** beyond 3 sigma)")
    print("| variant | s / strain (extremal) | d<Sigma> | d deltaSigma | d<S> | d theta_loglog | "
          "s / strain (flow) | d gamma_dot |")
    print("|---|---|---|---|---|---|---|---|")
    ref_e = ref_f = None
    for name, extra in VARIANTS:
        ve, te = measure_variant(ext, extra, a.realisations, "extremal")
        vf, tf = measure_variant(flow, extra, a.realisations, "flow")
        if ref_e is None:
            ref_e, ref_f = ve, vf
            print(f"| {name} | {te:.3g} | {ve[:, 0].mean():.4f} | {ve[:, 1].mean():.4f} | {ve[:, 2].mean():.3g} | "
                  f"{ve[:, 3].mean():.3f} | {tf:.3g} | {vf[:, 0].mean():.4f} |", flush=True)
            continue
        print(f"| {name} | {te:.3g} | {fmt(ref_e, ve, 0)} | {fmt(ref_e, ve, 1)} | {fmt(ref_e, ve, 2)} | "
              f"{fmt(ref_e, ve, 3)} | {tf:.3g} | {fmt(ref_f, vf, 0)} |", flush=True)
    print("(reference row: absolute values; s / strain: wall seconds per unit strain per realisation; "
          "theta_loglog: log-log slope of P(x) on [3e-3, 0.1])")


def section_ensemble(a):
    extra = a.set or ["lattice.L=64", "run.warmup_strain=20", "run.strain=400"]
    print(f"\n## ensemble weak scaling: {' '.join(extra)}; {a.per_rank} realisations per rank; "
          f"median of {a.repeats}")
    with tempfile.TemporaryDirectory() as wd:
        run_cli(1, 1, extra[:1] + ["run.strain=0.1", "run.warmup_strain=0"], wd)  # numba cache warm
        t1, tn = [], []
        for _ in range(a.repeats):
            t1.append(run_cli(1, a.per_rank, extra, wd))
            tn.append(run_cli(a.np, a.np * a.per_rank, extra, wd))
    m1, mn = statistics.median(t1), statistics.median(tn)
    r1, rn = a.per_rank / m1 * 3600, a.np * a.per_rank / mn * 3600
    print("| ranks | realisations | wall s (median) | realisations per hour |")
    print("|---|---|---|---|")
    print(f"| 1 | {a.per_rank} | {m1:.2f} | {r1:.0f} |")
    print(f"| {a.np} | {a.np * a.per_rank} | {mn:.2f} | {rn:.0f} |")
    print(f"weak-scaling throughput ratio {a.np} ranks / 1 rank: {rn / r1:.2f} (ideal {a.np})")


SECTION_HELP = {
    "engine": "tables 1 and 1b: the exact engine against its bare loop; direct against deferred far field, with "
              "the deferred path's phase profile and table memory",
    "fft": "table 2: stepped dynamics, direct against FFT batch updates",
    "tradeoff": "table 3: what each fast path does to the observables",
    "kicks": "table 6: the fixed-stress kick rules",
    "ensemble": "table 4: a two-rank ensemble run through the CLI",
    "threads": "table 1c: one realisation on 1 and on --thread-count threads",
}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m epm_mpi bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_argument_group("sections (none given: --engine --fft)")
    for name in ("engine", "fft", "tradeoff", "kicks", "ensemble", "threads"):
        g.add_argument(f"--{name}", action="store_true", help=SECTION_HELP[name])
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats per row; the tables quote medians "
                    "(default 5)")
    e = ap.add_argument_group("--engine")
    e.add_argument("--sizes", default="2:64,2:128,2:256,3:16,3:32,3:64", help="d:L,... lattices")
    e.add_argument("--precision", default="float64,float32", help="stress precisions of the engine table, "
                   "comma-separated (default float64,float32)")
    e.add_argument("--events", type=int, default=None, help="events per timed repeat (default ~4e8/N)")
    e.add_argument("--warmup", type=float, default=5.0, help="warm-up strain before timing")
    e.add_argument("--far-sizes", default="2:64,2:128,2:256,2:512,2:1024,3:16,3:32,3:48,3:64",
                   help="d:L,... lattices of the direct/deferred far-field table (empty: no table)")
    e.add_argument("--far-protocols", default="fixed_stress,extremal,fixed_rate",
                   help="protocols of the far-field table, comma-separated (default all three)")
    e.add_argument("--far-precision", default="float64", choices=("float64", "float32"),
                   help="stress precision of the far-field table (default float64)")
    e.add_argument("--far-events", type=int, default=None, help="events per timed repeat (default 2e9/N in "
                   "[8000, 20000])")
    e.add_argument("--far-settle", type=float, default=0.05, help="strain per site run on the deferred path "
                   "before timing (a tiled start settles)")
    h = ap.add_argument_group("--threads")
    h.add_argument("--thread-count", type=int, default=2, help="threads against 1")
    h.add_argument("--thread-sizes", default="2:256,2:512,2:1024,3:32,3:48,3:64", help="d:L,... lattices")
    f = ap.add_argument_group("--fft")
    f.add_argument("--fft-lattices", default="2:256", help="d:L,... flowing lattices")
    f.add_argument("--flow-fraction", type=float, default=0.01, help="fixed-rate unstable fraction of the flowing "
                   "lattices (default 0.01)")
    f.add_argument("--flow-strain", type=float, default=0.05, help="strain timed per repeat (default 0.05)")
    f.add_argument("--dt", default="0.1,0.2,0.5", help="time steps dt,...")
    f.add_argument("--fft-precision", default="float64", help="float64,float32: one table each")
    t = ap.add_argument_group("--tradeoff")
    t.add_argument("--tradeoff-L", type=int, default=64, help="2D lattice of the speed/accuracy table (default 64)")
    t.add_argument("--realisations", type=int, default=8, help="realisations per variant (default 8)")
    t.add_argument("--tradeoff-strain", type=float, default=60.0, help="recorded strain per realisation "
                   "(default 60)")
    t.add_argument("--tradeoff-warmup", type=float, default=30.0, help="warm-up strain per realisation "
                   "(default 30)")
    t.add_argument("--flow-sigma", type=float, default=0.6, help="Sigma of the flow-rate rows (default 0.6)")
    k = ap.add_argument_group("--kicks")
    k.add_argument("--kick-sizes", default="2:64,2:128,2:256,3:16,3:32", help="d:L,... lattices")
    k.add_argument("--kick-A", default="1,0.1", help="kick amplitudes A,...")
    k.add_argument("--kick-rules", default="propagator,propagator_same_centre",
                   help="protocol.kick rules compared, comma-separated")
    k.add_argument("--kick-sigma2", type=float, default=0.5, help="Sigma of the 2D rows")
    k.add_argument("--kick-sigma3", type=float, default=0.48, help="Sigma of the 3D rows")
    k.add_argument("--kick-avalanches", type=int, default=200, help="avalanches timed per row (default 200)")
    k.add_argument("--kick-warmup", type=float, default=5.0, help="warm-up strain before timing (default 5)")
    m = ap.add_argument_group("--ensemble")
    m.add_argument("--np", type=int, default=2, help="MPI ranks of the ensemble run (default 2)")
    m.add_argument("--per-rank", type=int, default=2, help="realisations per rank (default 2)")
    m.add_argument("--set", action="append", default=None, help="scene overrides of the ensemble scene")
    return ap


def main(argv=None) -> int:
    a = parser().parse_args(argv)
    if not (a.engine or a.fft or a.tradeoff or a.kicks or a.ensemble or a.threads):
        a.engine = a.fft = True
    a.flow = a.fft_lattices
    print(f"machine: {machine()}")
    if a.engine:
        section_engine(a)
        section_far(a)
    if a.fft:
        section_flow(a)
    if a.tradeoff:
        section_tradeoff(a)
    if a.kicks:
        section_kicks(a)
    if a.ensemble:
        section_ensemble(a)
    if a.threads:
        section_threads(a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
