"""Study record: docs/model.md, "What the kick amplitude A changes", tau at Sigma_c, A = 0.1 beside A = 1 (issue 22),
measured 2026-12-17; results in docs/results/kick_amplitude_2d.json (the command: docs/results.md, Regenerate).

What the kick amplitude A changes at Sigma_c (SPEC §2(a); issue 22): tau, <S> and kicks per avalanche at
A = 1 and A = 0.1, per size, each pair of amplitudes fitted on the same window.

SPEC §2(a): the paper reports that tau at Sigma_c does not depend on A; smaller A triggers smaller avalanches,
so the small-S part of rho(S) and <S> are not required to agree. The quantity to compare is tau on a common
window, and the question is whether the gap closes with L. Each file's tau is the package's binned ML fit
(epm_mpi.analysis.methods.fits.fit_tau_binned); intervals are percentile bootstraps over realisations, the two
amplitudes resampled independently (they are independent runs), the gap from paired replicates.

    python scripts/study_model_kick_amplitude.py --pair 128 A1.h5 A01.h5 --pair 256 A1.h5 A01.h5 [--json OUT.json]
"""
from __future__ import annotations

import argparse
import json
import platform
import sys

import numpy as np

from epm_mpi import store
from epm_mpi.analysis.common import Window
from epm_mpi.analysis.methods.fits import fit_tau_binned

#: The windows compared: the single-size rule's [10, L] and one shared by every size, [10, 100].
S_MIN, SHARED_HI = 10.0, 100.0


def _file(path: str) -> dict:
    res = store.read_results(path)
    real = res["realisations"]
    return {"path": path, "A": float(res["scene"].protocol.A), "L": int(res["scene"].lattice.L),
            "sigma": float(res["scene"].protocol.sigma), "S_counts": np.asarray(real["S_counts"], float),
            "counts": np.asarray(real["counts"], float), "edges": np.asarray(res["edges"]["S"], float)}


def _tau(f: dict, idx: np.ndarray, window: Window) -> float:
    return fit_tau_binned(f["S_counts"][idx].sum(axis=0), f["edges"], window)["tau"]


def _ci(x: np.ndarray, conf: float) -> list[float]:
    q = (1 - conf) / 2
    return [float(np.quantile(x, q)), float(np.quantile(x, 1 - q))]


def compare(a1: dict, a01: dict, window: Window, n_boot: int, conf: float, rng) -> dict:
    """tau at both amplitudes on ``window`` and their gap, with percentile bootstrap intervals."""
    t1 = _tau(a1, np.arange(a1["S_counts"].shape[0]), window)
    t01 = _tau(a01, np.arange(a01["S_counts"].shape[0]), window)
    r1 = np.array([_tau(a1, rng.integers(0, a1["S_counts"].shape[0], a1["S_counts"].shape[0]), window)
                   for _ in range(n_boot)])
    r01 = np.array([_tau(a01, rng.integers(0, a01["S_counts"].shape[0], a01["S_counts"].shape[0]), window)
                    for _ in range(n_boot)])
    return {"window": [window.lo, window.hi], "tau_A1": t1, "ci_A1": _ci(r1, conf), "tau_A01": t01,
            "ci_A01": _ci(r01, conf), "gap": t01 - t1, "ci_gap": _ci(r01 - r1, conf)}


def moments(f: dict) -> dict:
    """<S> over the recorded avalanches and kicks per avalanche (counts = [events, avalanches, kicks, loads])."""
    c = f["counts"].sum(axis=0)
    mid = np.sqrt(f["edges"][:-1] * f["edges"][1:])
    n = f["S_counts"].sum(axis=0)[1:-1]
    return {"avalanches": int(c[1]), "kicks_per_avalanche": float(c[2] / c[1]),
            "mean_S_binned": float((n * mid).sum() / n.sum())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pair", nargs=3, action="append", required=True, metavar=("L", "A1.h5", "A01.h5"))
    ap.add_argument("--n-boot", type=int, default=500)
    ap.add_argument("--confidence", type=float, default=0.95)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, metavar="FILE")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    rows = []
    for L, p1, p01 in args.pair:
        a1, a01 = _file(p1), _file(p01)
        for f, want in ((a1, 1.0), (a01, 0.1)):
            if f["L"] != int(L) or not np.isclose(f["A"], want):
                sys.exit(f"{f['path']}: L = {f['L']}, A = {f['A']}; expected L = {L}, A = {want}")
        if not np.isclose(a1["sigma"], a01["sigma"]):
            sys.exit(f"{p1} and {p01} are at different Sigma ({a1['sigma']}, {a01['sigma']})")
        wins = [Window(S_MIN, float(L)), Window(S_MIN, SHARED_HI)]
        rows.append({"L": int(L), "sigma": a1["sigma"], "n_real": [a1["S_counts"].shape[0], a01["S_counts"].shape[0]],
                     "files": [p1, p01], "A1": moments(a1), "A01": moments(a01),
                     "windows": [compare(a1, a01, w, args.n_boot, args.confidence, rng) for w in wins]})
    machine = f"{platform.processor() or platform.machine()}, python {platform.python_version()}"
    print(f"kick amplitude at Sigma_c ({machine}); {args.confidence:.0%} percentile bootstrap, {args.n_boot} "
          "replicates over realisations")
    print("| L | S window | tau (A = 1) | tau (A = 0.1) | gap | <S> A=1 / 0.1 | kicks per avalanche A=1 / 0.1 |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        for w in r["windows"]:
            f = lambda v, ci: f"{v:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]"  # noqa: E731
            print(f"| {r['L']} | [{w['window'][0]:g}, {w['window'][1]:g}] | {f(w['tau_A1'], w['ci_A1'])} | "
                  f"{f(w['tau_A01'], w['ci_A01'])} | {f(w['gap'], w['ci_gap'])} | "
                  f"{r['A1']['mean_S_binned']:.1f} / {r['A01']['mean_S_binned']:.1f} | "
                  f"{r['A1']['kicks_per_avalanche']:.2f} / {r['A01']['kicks_per_avalanche']:.2f} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"machine": machine, "confidence": args.confidence, "n_boot": args.n_boot, "rows": rows},
                      fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
