"""Study record: docs/model.md, "Is Sigma_c the critical point of the kicked fixed-stress dynamics?" (issue 38
item 4), measured 2026-12-22; results in docs/results/sigma_c_question_2d.json (the command: docs/results.md,
Regenerate).

On one window shared by every size, S in [10, 100], the fixed-stress tau at Sigma_c with random propagator
kicks (A = 1) rises with L (1.298, 1.405, 1.470 at L = 128, 256, 512). That window is far below every
cut-off, where a critical distribution should not move with L. Two runs ask why:

* the same window at L = 512 for two stresses just below Sigma_c (campaigns/sigma_c_question_2d.toml,
  member "below"): if the rise with L were the distance to a threshold of this protocol that differs from
  the extremal Sigma_c, tau on [10, 100] at L = 512 would move with Sigma as it moves with L;
* the paper's second kick, at the weakest site (member "weakest"), at Sigma_c, L = 128, 256, 512: the paper
  finds the same tau by both kicks; if the weakest-site tau on [10, 100] does not move with L, the random
  kicks are what moves it.

Each file's tau is the package's estimator (analysis.exponents.tau.tau_of_file: the binned ML fit on the
window, its interval a bootstrap over realisations); each row also gives <S> over the recorded avalanches
and the realisations. Series are given as rows in file order; ``--group NAME FILE...`` names each series.

    python scripts/study_model_sigma_c_question.py \
        --group "propagator A=1, Sigma_c" docs/results/tau_sigma_c_2d/fixed_stress_L{128,256,512}_sigmaSigma_c.h5 \
        --group "below Sigma_c, L=512" docs/results/sigma_c_question_2d/below_L512_sigma0.51{5,8}.h5 \
        --group "weakest kick, Sigma_c" docs/results/sigma_c_question_2d/weakest_L{128,256,512}_sigmaSigma_c.h5 \
        --json docs/results/sigma_c_question_2d.json
"""
from __future__ import annotations

import argparse
import json
import platform
import sys

import numpy as np

from epm_mpi import store
from epm_mpi.analysis.common import AnalysisError, Window, geometric_centres
from epm_mpi.analysis.exponents import tau as tau_mod
from epm_mpi.analysis.methods.bootstrap import Resampler
from epm_mpi.analysis.report import Options
from epm_mpi.observables import density

#: the window shared by every size (docs/model.md's, and the effective-exponent figure's)
SHARED_WINDOW = (10.0, 100.0)


def row(r: dict, resampler: Resampler) -> dict:
    """tau on the shared window, with its interval, and what the run was (``r``: store.read_results of one
    file): L, Sigma, kick, A, <S>."""
    path = str(r["path"])
    sc = r["scene"]
    real = r["realisations"]
    counts = np.asarray(real["counts"], float).sum(axis=0)  # events, avalanches, kicks, loads
    out = {"file": path, "L": int(sc.lattice.L), "sigma": float(sc.protocol.sigma), "kick": sc.protocol.kick,
           "A": float(sc.protocol.A), "realisations": int(np.asarray(real["counts"]).shape[0]),
           "avalanches": int(counts[1]), "mean_S": float(counts[0] / max(counts[1], 1.0))}
    try:
        e = tau_mod.tau_of_file(r, Options(windows={"S": Window(*SHARED_WINDOW)}), resampler)
    except AnalysisError as exc:  # said in the row, never dropped
        out.update(tau=None, ci=None, refused=str(exc))
        return out
    out.update(tau=float(e.value), ci=[float(e.lo), float(e.hi)])
    return out


def overlap_pairs(results: list[dict], resampler: Resampler) -> list[dict]:
    """tau by the paper's rule (exponents.tau.tau_from_overlap) for each consecutive pair of sizes within each
    series of one Sigma, kick and A among ``results`` (files of other series in between do not break a pair)."""
    series: dict = {}
    for r in results:
        p = r["scene"].protocol
        series.setdefault((float(p.sigma), p.kick, float(p.A)), []).append(r)
    out = []
    for rs in series.values():
        rs.sort(key=lambda r: r["scene"].lattice.L)
        for a, b in zip(rs, rs[1:]):
            if a["scene"].lattice.L == b["scene"].lattice.L:
                continue
            x = {"L": [int(a["scene"].lattice.L), int(b["scene"].lattice.L)], "sigma": float(a["scene"].protocol.sigma),
                 "kick": a["scene"].protocol.kick, "files": [str(a["path"]), str(b["path"])]}
            try:
                e = tau_mod.tau_from_overlap([a, b], Options(), resampler)
                x.update(tau=float(e.value), ci=[float(e.lo), float(e.hi)])
            except AnalysisError as exc:
                x.update(tau=None, ci=None, refused=str(exc))
            out.append(x)
    return out


def figure(groups: list[dict], out: str, tau_ref: float = 1.3) -> None:
    """One panel per series: S^tau_ref rho(S) of each file (pooled realisations, log bins), the shared window
    shaded, so that a change of slope on it between sizes or stresses is seen, not only fitted."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 3.6), squeeze=False)
    for ax, g in zip(axes[0], groups):
        for x, r in zip(g["rows"], g["results"]):
            e = np.asarray(r["edges"]["S"], float)
            rho = density(np.asarray(r["realisations"]["S_counts"], float).sum(axis=0), e)
            mid = geometric_centres(e)
            keep = rho > 0
            lab = f"L = {x['L']}, Sigma = {x['sigma']:.4f}" + (f": tau {x['tau']:.2f}" if x["tau"] is not None else "")
            ax.loglog(mid[keep], mid[keep] ** tau_ref * rho[keep], "o-", ms=2.5, lw=1, label=lab)
        ax.axvspan(*SHARED_WINDOW, color="0.9", zorder=0)
        ax.set_xlabel("S")
        ax.set_ylabel(f"S^{tau_ref:g} rho(S)")
        ax.set_title(g["name"], fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--group", nargs="+", action="append", required=True, metavar=("NAME", "FILE"),
                    help="a series: its name, then its results files")
    ap.add_argument("--n-resamples", type=int, default=200, help="bootstrap replicates per fit (default 200)")
    ap.add_argument("--json", default=None, metavar="FILE")
    ap.add_argument("--figure", default=None, metavar="PNG", help="S^1.3 rho(S) of every file, a panel per series")
    args = ap.parse_args(argv)
    for g in args.group:
        if len(g) < 2:
            ap.error(f"--group {g[0]!r}: give the series' name, then at least one results file")
    resampler = Resampler(args.n_resamples)
    groups = []
    print(f"tau on S in [{SHARED_WINDOW[0]:g}, {SHARED_WINDOW[1]:g}] (tau_of_file; 95% bootstrap over realisations)")
    print("| series | L | Sigma | kick | A | realisations | avalanches | <S> (events per avalanche) | tau |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, *files in args.group:
        results = [store.read_results(f) for f in files]  # each file read once: rows, pairs and figure
        rows = [row(r, resampler) for r in results]
        for x in rows:
            t = (f"{x['tau']:.3f} [{x['ci'][0]:.3f}, {x['ci'][1]:.3f}]" if x["tau"] is not None
                 else f"refused: {x['refused']}")
            print(f"| {name} | {x['L']} | {x['sigma']:.4f} | {x['kick']} | {x['A']:g} | {x['realisations']} | "
                  f"{x['avalanches']} | {x['mean_S']:.1f} | {t} |")
        pairs = overlap_pairs(results, resampler)
        for x in pairs:
            t = (f"{x['tau']:.3f} [{x['ci'][0]:.3f}, {x['ci'][1]:.3f}]" if x["tau"] is not None
                 else f"refused: {x['refused']}")
            print(f"| {name}: overlap of L = {x['L'][0]}/{x['L'][1]} (the paper's rule) | | | | | | | | {t} |")
        groups.append({"name": name, "rows": rows, "overlap": pairs, "results": results})
    if args.figure:
        figure(groups, args.figure)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"window": list(SHARED_WINDOW), "n_resamples": args.n_resamples,
                       "machine": f"{platform.processor() or platform.machine()}, Python {platform.python_version()}",
                       "groups": [{k: v for k, v in g.items() if k != "results"} for g in groups]}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
