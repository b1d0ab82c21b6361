"""Benchmark the exact engine: extremal dynamics in the stationary state.

Prints, per lattice, events per second and site updates per second
(events x N), and the same rate for a bare loop that only adds the shifted
propagator to the stress field (no dynamics, no bookkeeping) timed in the
same run: the ratio engine / bare is the figure to compare between machines,
since absolute rates on shared machines drift by up to 2x.

    python scripts/bench_engine.py [--sizes 2:64,2:128,2:256,3:16,3:32,3:64] [--repeats 5]
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np

from epm_mpi.engine import core
from epm_mpi.protocols import Realisation
from epm_mpi.scene import scene_from_dict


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
    sc = scene_from_dict({}, [f"lattice.d={d}", f"lattice.L={L}", f"engine.precision={precision}",
                              f"run.warmup_strain={warmup}", "run.strain=1e9", "observables.record=S"])
    r = Realisation(sc, 0)
    N = sc.N
    while r.stage == "warmup":
        r.advance()
    n_ev = events or max(2000, int(4e8 / N))
    rng = np.random.default_rng(1)
    sites = rng.integers(0, N, n_ev)
    s_bare = r.s.copy()
    core.bare_loop(s_bare, r.Gd, *r.shape3, sites[:2], 1e-9)
    eng, bare = [], []
    for _ in range(repeats):
        e0 = r.ic[core.EVENTS]
        t = time.perf_counter()
        r.advance(max_events=n_ev)
        dt = time.perf_counter() - t
        eng.append((r.ic[core.EVENTS] - e0) / dt)
        t = time.perf_counter()
        core.bare_loop(s_bare, r.Gd, *r.shape3, sites, 1e-9)
        bare.append(n_ev / (time.perf_counter() - t))
    ev = statistics.median(eng)
    bv = statistics.median(bare)
    return {"d": d, "L": L, "N": N, "precision": precision, "events_per_s": ev, "updates_per_s": ev * N,
            "bare_updates_per_s": bv * N, "ratio": ev / bv}


def bench_flow(L: int, d: int, fraction: float, dt: float, strain: float, repeats: int) -> list:
    """Wall time per unit strain in a flowing fixed-rate scene: exact vs time-stepped paths."""
    rows = []
    variants = [("exact", ["engine.dynamics=exact"]),
                (f"stepped dt={dt}, direct updates", ["engine.dynamics=auto", f"engine.dt={dt}",
                                                      "engine.fft_threshold=100000000"]),
                (f"stepped dt={dt}, FFT batch", ["engine.dynamics=stepped", f"engine.dt={dt}"]),
                (f"auto dt={dt}", ["engine.dynamics=auto", f"engine.dt={dt}"])]
    for name, extra in variants:
        sc = scene_from_dict({}, [f"lattice.d={d}", f"lattice.L={L}", "protocol.kind=fixed_rate",
                                  f"protocol.fraction={fraction}", "run.warmup_strain=0.2",
                                  f"run.strain={strain}", "observables.record=flow"] + extra)
        times = []
        for rep in range(repeats):
            r = Realisation(sc, rep)
            while r.stage == "warmup":
                r.advance()
            g0, t = r.strain, time.perf_counter()
            r.run()
            times.append((time.perf_counter() - t) / (r.strain - g0))
        rows.append((name, statistics.median(times), getattr(r, "fft_threshold", None)))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="2:64,2:128,2:256,3:16,3:32,3:64")
    ap.add_argument("--precision", default="float64,float32")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--events", type=int, default=None, help="events per timed repeat (default ~4e8/N)")
    ap.add_argument("--warmup", type=float, default=5.0, help="warm-up strain before timing")
    ap.add_argument("--flow", default="2:256", help="flowing fixed-rate lattices for the FFT comparison ('' = none)")
    ap.add_argument("--flow-fraction", type=float, default=0.01)
    ap.add_argument("--flow-strain", type=float, default=0.05)
    ap.add_argument("--dt", type=float, default=0.1)
    a = ap.parse_args(argv)
    print(f"machine: {machine()}")
    print(f"extremal dynamics, eshelby kernel, stationary state after warm-up strain {a.warmup}; "
          f"median of {a.repeats} repeats")
    print(f"| d | L | N | precision | events/s | site updates/s | bare loop updates/s | engine/bare |")
    print(f"|---|---|---|---|---|---|---|---|")
    for item in filter(None, a.sizes.split(",")):
        d, L = map(int, item.split(":"))
        for prec in a.precision.split(","):
            b = bench(d, L, prec, a.repeats, a.events, a.warmup)
            print(f"| {d} | {L} | {b['N']} | {prec} | {b['events_per_s']:.3g} | {b['updates_per_s']:.3g} | "
                  f"{b['bare_updates_per_s']:.3g} | {b['ratio']:.2f} |", flush=True)
    for item in filter(None, a.flow.split(",")):
        d, L = map(int, item.split(":"))
        print(f"\nflowing fixed-rate scene, d={d}, L={L}, {a.flow_fraction:.0%} of sites held unstable, float64; "
              f"median of {a.repeats} realisations")
        print("| path | wall s per unit strain | speed-up vs exact | FFT threshold (yields/step) |")
        print("|---|---|---|---|")
        rows = bench_flow(L, d, a.flow_fraction, a.dt, a.flow_strain, a.repeats)
        t_exact = rows[0][1]
        for name, t, thr in rows:
            print(f"| {name} | {t:.3g} | {t_exact / t:.1f}x | {thr if thr is not None else '-'} |", flush=True)


if __name__ == "__main__":
    main()
