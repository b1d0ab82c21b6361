"""Effective exponents against 1/L (issue 38): does a size series converge?

For each dimension, three panels:

* tau: from the overlap of each consecutive pair of fixed-stress sizes at Sigma_c (the rule of the paper's
  tau, ``exponents.tau.tau_from_overlap`` on the pair alone), plotted at 1/L of the larger size (the fit is on
  it); and the single-size tau of each L on one shared window S in [10, 100] (``tau_of_file``);
* d_f and z: the table's value of each level of the cut-off by consecutive size pair (the rows'
  ``extra['by_pair']``: levels 1/2, 1/e, 0.1, 0.01, and the moment ratios k = 1..4), at 1/sqrt(L1 L2).

Each series is also fitted by value = a + b / L (a correction-to-scaling form with exponent 1), weighted by its
errors; the extrapolation a is drawn, with its interval, only where the fit's chi2 is accepted (p >= 0.05 with
at least one degree of freedom). The JSON holds every point and every fit, accepted or not.

    python scripts/figure_effective_exponents.py \
        --table 2=docs/results/table_2d.json --tau 2=docs/results/tau_sigma_c_2d \
        --table 3=docs/results/table_3d.json --tau 3=docs/results/tau_sigma_c_3d \
        -o docs/results/effective_exponents.png --json docs/results/effective_exponents.json
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy import stats

from epm_mpi import store
from epm_mpi.analysis.common import AnalysisError, Window
from epm_mpi.analysis.exponents import tau as tau_mod
from epm_mpi.analysis.methods.bootstrap import Resampler
from epm_mpi.analysis.report import Options

SHARED_WINDOW = (10.0, 100.0)   # the single-size tau's window, shared by every L (docs/model.md's)
LEVELS = ("1/2", "1/e", "0.1", "0.01")
P_ACCEPT = 0.05


def _err(p: dict) -> float:
    if "err" in p and p["err"] is not None:
        return float(p["err"])
    lo, hi = p["ci"]
    return 0.5 * (float(hi) - float(lo)) / 1.96


def level_series(table_json: Path) -> dict:
    """name -> [(L1, L2, value, err)] of the d_f and z rows by size pair."""
    d = json.loads(Path(table_json).read_text())
    out = {}
    for r in d["tables"][0]["table"]:
        bp = (r.get("extra") or {}).get("by_pair")
        if r["name"] not in ("d_f", "z") or not bp:
            continue
        m = r["method"]
        X = "S" if r["name"] == "d_f" else "T"
        key = None
        for q in LEVELS:
            if m.startswith(f"{X}_{q}:"):
                key = f"{r['name']} level {q}"
        if m.startswith(f"<{X}^"):
            k = int(m[3]) - 1
            key = f"{r['name']} moments k={k}"
        if key is None:
            continue
        out[key] = [(p["L"][0], p["L"][1], float(p["value"]), _err(p)) for p in bp]
    return out


def tau_series(directory: Path, resampler: Resampler) -> tuple[dict, list[str]]:
    """('tau overlap' -> [(L_small, L_large, value, err)], 'tau single [10, 100]' -> [(L, L, value, err)]),
    and the pairs and sizes whose fit the rule refused, each with its reason."""
    files = [store.read_results(p) for p in sorted(Path(directory).glob("fixed_stress_L*_sigma*.h5"))]
    files.sort(key=lambda r: r["scene"].lattice.L)
    opt = Options()
    pairs, single, refused = [], [], []
    for a, b in zip(files, files[1:]):
        try:
            e = tau_mod.tau_from_overlap([a, b], opt, resampler)
        except AnalysisError as exc:
            refused.append(f"{directory}: tau overlap L={a['scene'].lattice.L}/{b['scene'].lattice.L}: {exc}")
            print(refused[-1], file=sys.stderr)
            continue
        pairs.append((a["scene"].lattice.L, b["scene"].lattice.L, e.value, 0.5 * (e.hi - e.lo) / 1.96))
    shared = Options(windows={"S": Window(*SHARED_WINDOW)})
    for r in files:
        L = r["scene"].lattice.L
        try:
            e = tau_mod.tau_of_file(r, shared, resampler)
        except AnalysisError as exc:
            refused.append(f"{directory}: tau single L={L}: {exc}")
            print(refused[-1], file=sys.stderr)
            continue
        single.append((L, L, e.value, 0.5 * (e.hi - e.lo) / 1.96))
    return ({"tau overlap (pair)": pairs, f"tau single size, S in [{SHARED_WINDOW[0]:g}, {SHARED_WINDOW[1]:g}]": single},
            refused)


def inverse_L(p, what: str) -> float:
    L1, L2 = p[0], p[1]
    return 1.0 / L2 if what.startswith("tau") else 1.0 / math.sqrt(L1 * L2)


def correction_fit(pts, what: str) -> dict:
    """value = a + b x with x = 1/L, weighted least squares; chi2, dof, p; a's 95% interval."""
    x = np.array([inverse_L(p, what) for p in pts])
    y = np.array([p[2] for p in pts])
    s = np.array([max(p[3], 1e-12) for p in pts])
    if x.size < 3:
        return {"points": int(x.size), "accepted": False, "why": "fewer than 3 points: no degree of freedom"}
    A = np.vstack([np.ones_like(x), x]).T / s[:, None]
    coef, *_ = np.linalg.lstsq(A, y / s, rcond=None)
    cov = np.linalg.inv(A.T @ A)
    chi2 = float((((y - (coef[0] + coef[1] * x)) / s) ** 2).sum())
    dof = int(x.size - 2)
    p = float(stats.chi2.sf(chi2, dof))
    ea = 1.96 * math.sqrt(cov[0, 0])
    return {"points": int(x.size), "a": float(coef[0]), "a_ci": [float(coef[0] - ea), float(coef[0] + ea)],
            "b": float(coef[1]), "chi2": chi2, "dof": dof, "p": p, "accepted": p >= P_ACCEPT,
            "why": "" if p >= P_ACCEPT else f"chi2 = {chi2:.3g} on {dof} dof (p = {p:.2g} < {P_ACCEPT})"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--table", action="append", default=[], metavar="D=JSON",
                    help="a table JSON (campaign fit --json) of dimension D, for the d_f and z levels by pair")
    ap.add_argument("--tau", action="append", default=[], metavar="D=DIR",
                    help="a directory of fixed-stress files at Sigma_c of dimension D, for tau by pair and size")
    ap.add_argument("-o", "--out", required=True, help="the PNG to write")
    ap.add_argument("--json", help="every point and fit, as JSON")
    ap.add_argument("--n-resamples", type=int, default=200, help="bootstrap replicates of the tau fits (default 200)")
    args = ap.parse_args(argv)
    series: dict[int, dict] = {}
    refused: list[str] = []
    resampler = Resampler(args.n_resamples)
    for spec in args.table:
        d, path = spec.split("=", 1)
        series.setdefault(int(d), {}).update(level_series(Path(path)))
    for spec in args.tau:
        d, path = spec.split("=", 1)
        taus, why = tau_series(Path(path), resampler)
        series.setdefault(int(d), {}).update(taus)
        refused += why
    if not series:
        ap.error("nothing to draw: give --table D=JSON and/or --tau D=DIR")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    dims = sorted(series)
    fig, axes = plt.subplots(len(dims), 3, figsize=(15, 4.6 * len(dims)), squeeze=False)
    out = {"window_single_tau": list(SHARED_WINDOW), "fit": "value = a + b/L, weighted; drawn if p >= 0.05",
           "x": "tau: 1/L of the larger size of the pair (single size: 1/L); d_f, z: 1/sqrt(L1 L2)", "series": {}}
    for row, d in enumerate(dims):
        for col, prefix in enumerate(("tau", "d_f", "z")):
            ax = axes[row, col]
            names = [n for n in series[d] if n.startswith(prefix)]
            for i, name in enumerate(names):
                pts = series[d][name]
                if not pts:
                    continue
                x = np.array([inverse_L(p, name) for p in pts])
                y = np.array([p[2] for p in pts])
                e = np.array([1.96 * p[3] for p in pts])
                ln = ax.errorbar(x, y, yerr=e, marker="o", ms=4, capsize=2, label=name)
                for p, xi, yi in zip(pts, x, y):
                    lab = f"{p[1]:g}" if p[0] == p[1] else f"{p[0]:g}/{p[1]:g}"
                    ax.annotate(lab, (xi, yi), textcoords="offset points", xytext=(3, 3), fontsize=6)
                fit = correction_fit(pts, name)
                out["series"][f"{d}D {name}"] = {"points": [list(p) for p in pts], "fit": fit}
                if fit.get("accepted"):
                    xs = np.linspace(0, x.max(), 50)
                    c = ln[0].get_color()
                    ax.plot(xs, fit["a"] + fit["b"] * xs, ls=":", color=c)
                    ax.errorbar([0], [fit["a"]], yerr=[[fit["a"] - fit["a_ci"][0]], [fit["a_ci"][1] - fit["a"]]],
                                marker="s", color=c, capsize=3)
            ax.set_xlim(left=0)
            ax.set_xlabel("1/L" if prefix == "tau" else "1/sqrt(L1 L2)")
            ax.set_title(f"{d}D {prefix}: effective exponents (95% intervals)", fontsize=9)
            if names:
                ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")
    out["refused"] = refused
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
        print(f"wrote {args.json}")
    for k, v in out["series"].items():
        f = v["fit"]
        tail = (f"a = {f['a']:.4g} [{f['a_ci'][0]:.4g}, {f['a_ci'][1]:.4g}] accepted" if f.get("accepted")
                else f"no extrapolation ({f['why']})")
        print(f"{k}: " + ", ".join(f"{p[1]:g}:{p[2]:.4g}" if p[0] == p[1] else f"{p[0]:g}/{p[1]:g}:{p[2]:.4g}"
                                   for p in v["points"]) + f"; {tail}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
