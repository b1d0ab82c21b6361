"""The speed/accuracy trade at the level of the exponent table: interval widths against core-hours.

    python scripts/table_trade.py CAMPAIGN.toml [--dir DIR] [--fractions 0.25,0.5,1] [fit options...]

Fits the campaign's finished outputs on the first quarter, half and all of each file's realisations
(the first k of each file, at least 3, the fewest a bootstrap interval takes; so each subset is the
ensemble a shorter campaign would have produced) and prints, per estimate, the row `campaign fit` puts
first in its table (for a per-size estimate such as tau: the largest L), its value and 95% half-width,
with the core-hours that subset cost (the fraction
of each file's measured core-hours: its sessions in DIR/campaign_log.json, else the engine wall times in
the file, as `campaign report` counts them). Prints the machine; asserts nothing.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

from epm_mpi import campaign as cp
from epm_mpi import store
from epm_mpi.analysis.common import parse_window
from epm_mpi.analysis.pipeline import Options, analyse
from epm_mpi.bench import machine

NAMES = ("Sigma_c", "nu", "theta", "tau", "d_f", "z", "beta")


def subset(res: dict, m: int) -> dict:
    """The results of the first m realisations of a results file."""
    out = dict(res)
    out["realisations"] = {k: v[:m] for k, v in res["realisations"].items()}
    out["ragged"] = {k: v[:m] for k, v in res.get("ragged", {}).items()}
    sc = res["scene"]
    out["scene"] = dataclasses.replace(sc, run=dataclasses.replace(sc.run, realisations=m))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("campaign")
    ap.add_argument("--dir", default=None)
    ap.add_argument("--fractions", default="0.25,0.5,1")
    ap.add_argument("--window", action="append", default=[], help="as for fit: NAME=LO:HI")
    a = ap.parse_args(argv)
    camp = cp.load(a.campaign)
    directory = Path(a.dir) if a.dir else camp.default_dir()
    done = cp.finished_outputs(camp, directory)
    log = cp.read_log(directory)
    results, hours = [], []
    for run, path in done:
        results.append(store.read_results(path))
        hours.append(cp.output_core_hours(log["runs"].get(run.output, {}), results[-1]))
    opt = Options(windows=dict(parse_window(w) for w in a.window))
    print(f"machine: {machine()}")
    print(f"campaign {camp.name}: {len(results)} finished outputs in {directory}")
    print("| fraction | core-h | " + " | ".join(NAMES) + " |")
    print("|---" * (len(NAMES) + 2) + "|")
    for f in (float(x) for x in a.fractions.split(",")):
        n = [len(r["realisations"]["counts"]) for r in results]
        m = [min(k, max(3, math.ceil(f * k))) for k in n]
        sub = [subset(r, mi) for r, mi in zip(results, m)]
        spent = sum(h * mi / k for h, mi, k in zip(hours, m, n))
        rows = cp.table(analyse(sub, opt), None)
        cells = []
        for n in NAMES:
            e = next((r for r in rows if r["name"] == n and r["value"] is not None), None)
            cells.append("-" if e is None else f"{e['value']:.4g} ± {(e['ci'][1] - e['ci'][0]) / 2:.2g}")
        print(f"| {f:g} | {spent:.3g} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
