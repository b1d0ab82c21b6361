"""Weak scaling of the MPI ensemble: realisations per hour on 1 rank and on n ranks.

Runs ``mpirun -n 1`` with R realisations and ``mpirun -n NP`` with NP x R
realisations of the same scene (each realisation the same work), alternating,
and prints the median wall times and the throughput ratio (ideal: NP).

    python scripts/bench_ensemble.py [--np 2] [--per-rank 2] [--repeats 3] [--set lattice.L=64 ...]
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def mpirun() -> str:
    here = Path(sys.executable).parent / "mpirun"
    return str(here) if here.exists() else (shutil.which("mpirun") or "mpirun")


def run(np_: int, realisations: int, extra: list[str], workdir: str) -> float:
    out = Path(workdir) / f"bench_{np_}_{time.time_ns()}.h5"
    cmd = [mpirun(), "-n", str(np_), sys.executable, "-m", "epm_mpi", "run", "--quiet", "-o", str(out),
           "--set", f"run.realisations={realisations}"]
    for item in extra:
        cmd += ["--set", item]
    t = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=workdir, env=dict(os.environ))
    dt = time.perf_counter() - t
    out.unlink(missing_ok=True)
    return dt


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--np", type=int, default=2)
    ap.add_argument("--per-rank", type=int, default=2, help="realisations per rank")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--set", action="append", default=None,
                    help="scene overrides (default: L=64 extremal, warm-up 20, strain 60)")
    a = ap.parse_args(argv)
    extra = a.set or ["lattice.L=64", "run.warmup_strain=20", "run.strain=60"]
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_engine import machine
    print(f"machine: {machine()}")
    print(f"scene overrides: {' '.join(extra)}; {a.per_rank} realisations per rank; median of {a.repeats}")
    with tempfile.TemporaryDirectory() as wd:
        run(1, 1, extra[:1] + ["run.strain=0.1", "run.warmup_strain=0"], wd)  # numba cache warm
        t1, tn = [], []
        for _ in range(a.repeats):
            t1.append(run(1, a.per_rank, extra, wd))
            tn.append(run(a.np, a.np * a.per_rank, extra, wd))
    m1, mn = statistics.median(t1), statistics.median(tn)
    r1, rn = a.per_rank / m1 * 3600, a.np * a.per_rank / mn * 3600
    print("| ranks | realisations | wall s (median) | realisations per hour |")
    print("|---|---|---|---|")
    print(f"| 1 | {a.per_rank} | {m1:.2f} | {r1:.0f} |")
    print(f"| {a.np} | {a.np * a.per_rank} | {mn:.2f} | {rn:.0f} |")
    print(f"weak-scaling throughput ratio {a.np} ranks / 1 rank: {rn / r1:.2f} (ideal {a.np})")


if __name__ == "__main__":
    main()
