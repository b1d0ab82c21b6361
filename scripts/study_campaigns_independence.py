"""Study record: docs/campaigns.md, "Independence, measured", (b) Branched against independent realisations, and
"Branching" (why 3/4 and ln S) (issue 21), measured 2026-12-17; results in
docs/results/branching/independence_*.json (the 3D runs: campaigns/independence_3d.toml).

Are branched realisations as independent as fresh ones? (issue 21, "Independence, measured", part (b))

    python scripts/study_campaigns_independence.py BRANCHED.h5 INDEPENDENT.h5 [BRANCHED2.h5 INDEPENDENT2.h5 ...]
        [--json OUT.json] [--px-window 1e-3 0.1]

Each pair is one scene run twice: realisations branched from one equilibrated state (``run.branch_from``)
and independent realisations (a fresh field and a warm-up each). Per realisation it computes the
observables the table rests on -- extremal: <Sigma>, deltaSigma (std of the stress signal), <S> and
<DeltaSigma>; fixed stress: <S>, the strain rate (recorded strain over recorded time) and the P(x) slope
(theta of x^theta by maximum likelihood on --px-window) -- and compares their between-realisation
variances: the ratio var(branched) / var(independent), the F-test probability of a ratio that small or
smaller if both came from one distribution (p_low: small means the branches are *more alike*, what a shared
slow variable would do), the two-sided F-test probability, and a bootstrap 90% interval of the ratio over
realisations. It also gives the difference of the means in units of its standard error: a branch state
that is not stationary shifts every branch alike. The observables, the pairs and the table are
:mod:`epm_mpi.analysis.ensembles`'s (shared with study_campaigns_shortcuts.py); the test is this study's.
"""
from __future__ import annotations

import argparse
import json
import math
import platform
import sys

import numpy as np
from scipy import stats

from epm_mpi.analysis import ensembles


def compare(b: np.ndarray, f: np.ndarray, rng: np.random.Generator, n_boot: int = 2000) -> dict:
    b, f = b[np.isfinite(b)], f[np.isfinite(f)]
    vb, vf = np.var(b, ddof=1), np.var(f, ddof=1)
    ratio = vb / vf
    d1, d2 = b.size - 1, f.size - 1
    p_low = float(stats.f.cdf(ratio, d1, d2))
    p_two = float(2 * min(p_low, 1 - p_low))
    boots = []
    for _ in range(n_boot):
        bb, ff = rng.choice(b, b.size), rng.choice(f, f.size)
        vf_ = np.var(ff, ddof=1)
        if vf_ > 0:
            boots.append(np.var(bb, ddof=1) / vf_)
    lo, hi = np.percentile(boots, [5, 95])
    se = math.sqrt(vb / b.size + vf / f.size)
    return {"n_branched": int(b.size), "n_independent": int(f.size), "mean_branched": float(b.mean()),
            "mean_independent": float(f.mean()), "mean_diff_sigma": float((b.mean() - f.mean()) / se) if se else 0.0,
            "var_ratio": float(ratio), "ratio_90": [float(lo), float(hi)], "p_low": p_low, "p_two_sided": p_two}


COLUMNS = [("var ratio", 9, lambda r: f"{r['var_ratio']:.3f}"),
           ("90% (boot.)", 16, lambda r: f"[{r['ratio_90'][0]:6.2f}, {r['ratio_90'][1]:6.2f}]"),
           ("p_low", 7, lambda r: f"{r['p_low']:.3f}"), ("p_2side", 7, lambda r: f"{r['p_two_sided']:.3f}"),
           ("mean diff/se", 12, lambda r: f"{r['mean_diff_sigma']:+.2f}")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+", help="pairs: BRANCHED.h5 INDEPENDENT.h5 ...")
    ap.add_argument("--json", default=None)
    ap.add_argument("--px-window", nargs=2, type=float, default=(1e-3, 0.1), metavar=("XMIN", "XMAX"))
    ap.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    a = ap.parse_args(argv)
    if len(a.files) % 2:
        ap.error("files come in pairs (branched, independent)")
    rng = np.random.default_rng(a.seed)
    out = {"machine": platform.processor() or platform.machine(), "px_window": list(a.px_window), "pairs": []}
    for p in ensembles.pairs(a.files, lambda res: ensembles.per_realisation(res, a.px_window)):
        if not p.res_first["attrs"].get("branch_digest") or p.res_second["attrs"].get("branch_digest"):
            print(f"{p.first} must be branched and {p.second} not", file=sys.stderr)
            return 2
        name = ensembles.scene_name(p.res_first["scene"])
        rows = ensembles.compared(p.first_obs, p.second_obs, lambda b, f: compare(b, f, rng))
        out["pairs"].append({"name": name, "branched": p.first, "independent": p.second, "observables": rows})
        n = rows[next(iter(rows))]
        print(f"\n{name}: {p.first} ({n['n_branched']} branched) vs {p.second} ({n['n_independent']} independent)")
        print("\n".join(ensembles.table_lines(rows, COLUMNS)))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
