"""Study record: docs/campaigns.md, "Cheaper equilibrations" (issue 28), measured 2026-12-21; results in
docs/results/shortcuts_2d/ and docs/results/shortcuts_2d.json.

Does an equilibration shortcut bias its branches? (issue 28 (2))

    python scripts/study_campaigns_shortcuts.py CONTROL.h5 SHORTCUT.h5 [CONTROL2.h5 SHORTCUT2.h5 ...]
        [--json OUT.json] [--px-window 1e-3 0.1]

Each pair is one scene branched twice, with the same seed and realisation indices: from an exact, fresh-field
equilibration (the control) and from an equilibration with a shortcut (approximate dynamics, float32, a tiled
start; the shortcut file's ``branch_equilibration`` says which). Per realisation it computes the observables
the table rests on (``epm_mpi.analysis.ensembles``, shared with study_campaigns_independence.py: <S>, the
strain rate, the P(x) slope on --px-window; and <ln S> from the realisation's S histogram, bin centres
geometric) and compares them: the
difference of the means in units of its standard error (Welch), its two-sided t-test p, and the F-test of the
variance ratio (two-sided p). The equilibrations' cost comes from the state files' records when they are
there (their strain and wall), else from the results files' provenance. A shortcut *holds* at a size when no
observable's means differ by more than ``Z_HOLD`` = 2.5 standard errors and no F-test has p < 0.01 (with 4
observables the chance that one of 4 independent normal deviates exceeds 2.5 is 5 %).
"""
from __future__ import annotations

import argparse
import json
import math
import platform
import sys
from pathlib import Path

import numpy as np
from scipy import stats

from epm_mpi import branching, store
from epm_mpi.analysis import ensembles

Z_HOLD = 2.5
P_F = 0.01


def per_realisation(res: dict, px_window) -> dict:
    out = ensembles.per_realisation(res, px_window)
    out["<ln S>"] = ensembles.mean_log_size(res)
    return out


def compare(a: np.ndarray, b: np.ndarray) -> dict:
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    se = math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
    t = stats.ttest_ind(b, a, equal_var=False)
    ratio = b.var(ddof=1) / a.var(ddof=1)
    pf = stats.f.cdf(ratio, b.size - 1, a.size - 1)
    return {"mean_control": float(a.mean()), "mean_shortcut": float(b.mean()),
            "diff_over_se": float((b.mean() - a.mean()) / se) if se else 0.0, "t_p": float(t.pvalue),
            "var_ratio": float(ratio), "F_p": float(2 * min(pf, 1 - pf)), "n": [int(a.size), int(b.size)]}


COLUMNS = [("control", 11, lambda r: f"{r['mean_control']:.5g}"), ("shortcut", 11, lambda r: f"{r['mean_shortcut']:.5g}"),
           ("diff/se", 8, lambda r: f"{r['diff_over_se']:+.2f}"), ("t p", 6, lambda r: f"{r['t_p']:.3f}"),
           ("var ratio", 9, lambda r: f"{r['var_ratio']:.3f}"), ("F p", 6, lambda r: f"{r['F_p']:.3f}")]


def equilibration(path: str, res: dict) -> dict:
    prov = json.loads(res["attrs"]["branch_equilibration"])
    out = {"strain": prov.get("strain"), "wall": prov.get("wall"), "events": prov.get("events"),
           "shortcuts": branching.shortcuts(prov), "start": prov.get("start", {"kind": "fresh"})}
    st = Path(prov.get("path", ""))
    if st.exists():
        rec = store.read_state_file(st)["record"]
        out.update(strain=rec["strain"], wall=rec["wall"], events=rec["events"],
                   strain_from_start=rec["strain"] - (rec.get("start", {}).get("source_strain") or 0.0))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[1])
    ap.add_argument("files", nargs="+", help="pairs: CONTROL.h5 SHORTCUT.h5 ...")
    ap.add_argument("--json", default=None)
    ap.add_argument("--px-window", nargs=2, type=float, default=(1e-3, 0.1), metavar=("XMIN", "XMAX"))
    a = ap.parse_args(argv)
    if len(a.files) % 2:
        ap.error("files come in pairs (control, shortcut)")
    out = {"machine": platform.processor() or platform.machine(), "px_window": list(a.px_window),
           "z_hold": Z_HOLD, "p_f": P_F, "pairs": []}
    for p in ensembles.pairs(a.files, lambda res: per_realisation(res, a.px_window)):
        rows = ensembles.compared(p.first_obs, p.second_obs, compare)
        holds = all(abs(r["diff_over_se"]) <= Z_HOLD and r["F_p"] >= P_F for r in rows.values())
        eq_c, eq_s = equilibration(p.first, p.res_first), equilibration(p.second, p.res_second)
        name = ensembles.scene_name(p.res_second["scene"])
        out["pairs"].append({"name": name, "control": p.first, "shortcut": p.second, "observables": rows,
                             "holds": holds, "equilibration_control": eq_c, "equilibration_shortcut": eq_s})
        print(f"\n{name}: {p.second} ({', '.join(eq_s['shortcuts']) or 'no shortcut'}) against {p.first}")
        for lab, e in (("control", eq_c), ("shortcut", eq_s)):
            print(f"  equilibration {lab}: strain {e['strain']:.1f}"
                  + (f" ({e['strain_from_start']:.1f} from its start)" if e.get("strain_from_start") is not None
                     and e["start"].get("kind") == "tiled" else "")
                  + (f", wall {e['wall']:.0f} s" if e.get("wall") is not None else ""))
        print("\n".join(ensembles.table_lines(rows, COLUMNS, name_width=12)))
        print(f"  holds: {holds} (|diff/se| <= {Z_HOLD} and F p >= {P_F} for every observable)")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
