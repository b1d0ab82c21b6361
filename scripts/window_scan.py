"""What changes when a fit window moves: each estimate of `fit` under the default windows and under each
moved window, as a Markdown table (value, change, change in units of the default interval's half-width).

    python scripts/window_scan.py docs/results/table_3d/*.h5 [--n-resamples 100] [--move S=20: --move x=:0.05 ...]

The windows are moved one at a time, from the stated default rule (docs/results.md, "How the windows are
chosen"); every fit runs through the CLI (`python -m epm_mpi fit ... --json`), so this measures exactly what
a user of `fit` gets. A change well inside the interval says the number does not depend on the window;
a change of several half-widths says the window is part of the result and must be quoted with it.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys

#: The default moves: each bound of each window, one at a time, by about a factor 2.
MOVES = ["S=5:", "S=20:", "x=:0.05", "x=:0.2", "x=1e-4:", "flow=0.03:", "flow=:0.15"]
#: The estimates of the table, as `fit --json` names them.
TABLE = ("Sigma_c", "nu", "theta", "tau", "d_f", "z", "beta")


def fit(files: list[str], windows: list[str], n_resamples: int) -> dict:
    cmd = [sys.executable, "-m", "epm_mpi", "fit", *files, "--json", "--n-resamples", str(n_resamples)]
    for w in windows:
        cmd += ["--window", w]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode not in (0, 1) or not out.stdout.strip():
        raise SystemExit(f"fit failed ({out.returncode}) for windows {windows}:\n{out.stderr}")
    return json.loads(out.stdout)


def keyed(report: dict) -> dict[tuple[str, str], dict]:
    """(name [method tag], source) -> estimate, for the table's estimates."""
    out = {}
    for e in report["estimates"]:
        if e["name"] in TABLE or e["name"].split(" ")[0] in TABLE:
            x = e.get("extra", {})
            tag = " ".join(str(x[k]) for k in ("from", "form") if x.get(k))
            out[(f"{e['name']} [{tag}]" if tag else e["name"], e["source"])] = e
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+")
    ap.add_argument("--move", action="append", help="a moved window NAME=LO:HI (repeatable; default: "
                    + " ".join(MOVES) + "); dropping the smallest L is the table's drift column already")
    ap.add_argument("--n-resamples", type=int, default=100)
    a = ap.parse_args(argv)
    base = fit(a.files, [], a.n_resamples)
    ref = keyed(base)
    rows = []
    for w in a.move or MOVES:
        got = keyed(fit(a.files, [w], a.n_resamples))
        for k, e in ref.items():
            g = got.get(k)
            half = (e["ci"][1] - e["ci"][0]) / 2 if e.get("ci") and None not in e["ci"] else float("nan")
            if g is None:
                rows.append((k[0], k[1], w, e["value"], None, None))
            elif g["value"] != e["value"] or g.get("window") != e.get("window"):
                rows.append((k[0], k[1], w, e["value"], g["value"], (g["value"] - e["value"]) / half if half else None))
    print("| estimate | data | moved window | default value | moved value | change / half-width |")
    print("|---|---|---|---|---|---|")
    for name, src, w, v0, v1, r in rows:
        moved = "refused or not made" if v1 is None else f"{v1:.4g}"
        rr = "-" if r is None else f"{r:+.1f}"
        print(f"| {name} | {src} | `{w}` | {v0:.4g} | {moved} | {rr} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
