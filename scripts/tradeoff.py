"""The speed/accuracy trade, measured on the same scenes (docs/performance.md).

Two 2D scenes: extremal dynamics (near threshold: <Sigma>, deltaSigma, <S>,
P(x) slope at small x) and a flowing fixed-stress scene (strain rate). Each is
run with the exact event-driven engine in float64 (the reference) and with
every fast path; for each the table gives the wall time per unit strain per
realisation and the deviation from the reference of every observable, with
its statistical error (over realisations), so a real deviation can be told
from noise.

    python scripts/tradeoff.py [--L 32] [--realisations 6] [--strain 40]
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from epm_mpi.observables import density, scene_edges, signal_stats
from epm_mpi.protocols import run_realisation
from epm_mpi.scene import scene_from_dict

VARIANTS = [
    ("exact float64 (reference)", ["engine.dynamics=exact"]),
    ("exact float32", ["engine.dynamics=exact", "engine.precision=float32"]),
    ("stepped dt=0.5 (FFT)", ["engine.dynamics=stepped", "engine.dt=0.5"]),
    ("stepped dt=0.1 (FFT)", ["engine.dynamics=stepped", "engine.dt=0.1"]),
    ("stepped dt=0.02 (FFT)", ["engine.dynamics=stepped", "engine.dt=0.02"]),
    ("auto dt=0.1", ["engine.dynamics=auto", "engine.dt=0.1"]),
    ("auto dt=0.02", ["engine.dynamics=auto", "engine.dt=0.02"]),
]


def px_slope(o, sc, lo=3e-3, hi=0.1):
    e = scene_edges(sc)["x"]
    p = density(o["px_counts"], e)
    x = np.sqrt(e[1:] * e[:-1])
    sel = (x > lo) & (x < hi) & (p > 0)
    return np.polyfit(np.log(x[sel]), np.log(p[sel]), 1)[0] if sel.sum() > 2 else math.nan


def measure(base, extra, n, kind):
    sc = scene_from_dict({}, base + extra)
    vals, wall, strain = [], 0.0, 0.0
    for i in range(n):
        t = time.perf_counter()
        o = run_realisation(sc, i)
        wall += time.perf_counter() - t
        strain += o["totals"][0]
        if kind == "extremal":
            st = signal_stats(o["signal_blocks"])
            b = o["signal_blocks"].sum(axis=0)
            vals.append([st["sigma_mean"], st["sigma_std"], b[8] / b[0] * sc.N, px_slope(o, sc)])
        else:
            w = o["flow_windows"]
            vals.append([w[:, 1].sum() / w[:, 0].sum()])
    return np.array(vals), wall / strain


def fmt(ref, v, k):
    d = v[:, k].mean() - ref[:, k].mean()
    err = math.sqrt(v[:, k].var(ddof=1) / len(v) + ref[:, k].var(ddof=1) / len(ref))
    flag = " **" if abs(d) > 3 * err else ""
    return f"{d:+.2e} ± {err:.1e}{flag}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--L", type=int, default=32)
    ap.add_argument("--realisations", type=int, default=6)
    ap.add_argument("--strain", type=float, default=40.0)
    ap.add_argument("--warmup", type=float, default=20.0)
    ap.add_argument("--flow-sigma", type=float, default=0.6)
    a = ap.parse_args(argv)
    from bench_engine import machine
    common = [f"lattice.L={a.L}", f"run.warmup_strain={a.warmup}", f"run.strain={a.strain}"]
    ext = common + ["observables.record=S,signal,px"]
    flow = common + ["protocol.kind=fixed_stress", f"protocol.sigma={a.flow_sigma}", "observables.record=flow"]
    print(f"machine: {machine()}")
    print(f"2D eshelby L={a.L}, {a.realisations} realisations, warm-up {a.warmup}, recorded strain {a.strain}; "
          f"deviation from the reference ± its 1-sigma error (** beyond 3 sigma)\n")
    print("| variant | s / strain (extremal) | d<Sigma> | d deltaSigma | d<S> | d theta_loglog | "
          "s / strain (flow) | d gamma_dot |")
    print("|---|---|---|---|---|---|---|---|")
    ref_e = ref_f = None
    for name, extra in VARIANTS:
        ve, te = measure(ext, extra, a.realisations, "extremal")
        vf, tf = measure(flow, extra, a.realisations, "flow")
        if ref_e is None:
            ref_e, ref_f = ve, vf
            print(f"| {name} | {te:.3g} | {ve[:, 0].mean():.4f} | {ve[:, 1].mean():.4f} | {ve[:, 2].mean():.3g} | "
                  f"{ve[:, 3].mean():.3f} | {tf:.3g} | {vf[:, 0].mean():.4f} |", flush=True)
            continue
        print(f"| {name} | {te:.3g} | {fmt(ref_e, ve, 0)} | {fmt(ref_e, ve, 1)} | {fmt(ref_e, ve, 2)} | "
              f"{fmt(ref_e, ve, 3)} | {tf:.3g} | {fmt(ref_f, vf, 0)} |", flush=True)
    print("\n(reference row: absolute values; s / strain: wall seconds per unit strain per realisation)")


if __name__ == "__main__":
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent))
    main()
