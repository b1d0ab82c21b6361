"""What a fast path changes in the exponents, beside what it saves: the same estimates from two sets of
results files that differ only in one engine setting (float32 against float64, auto against exact).

    python scripts/fast_path_trade.py --exact A.h5 B.h5 ... --fast A32.h5 B32.h5 ... [--log DIR ...] [--window ...]

Both sets are fitted alike (`analysis.pipeline.analyse`, default windows unless --window is given); each
estimate the two share is printed with its 95% interval, the difference and the difference in units of the
combined half-widths (|diff| / sqrt(h_exact^2 + h_fast^2) above ~1 is a change the intervals resolve), and
the core-hours of each set (its sessions in the campaign logs, `--log` directories holding
campaign_log.json, else the engine wall times in the files, as `campaign report` counts them). The
realisations of the two sets are different random histories (float32 rounding changes every avalanche
after the first few), so the comparison is statistical. Prints the machine; asserts nothing.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from epm_mpi import campaign as cp
from epm_mpi import store
from epm_mpi.analysis.common import parse_window
from epm_mpi.analysis.pipeline import Options, analyse
from epm_mpi.bench import machine


def _key(e) -> tuple:
    x = e.extra
    L = x.get("L")  # one size for a per-file estimate; a fit over sizes lists them (not part of the key)
    return (e.name, x.get("from"), x.get("form"), int(L) if isinstance(L, (int, float)) else None)


def _label(key) -> str:
    name, frm, form, L, nth = key
    tags = " ".join(str(t) for t in (frm, form) if t)
    return name + (f" [{tags}]" if tags else "") + (f" L={L}" if L is not None else "") + (f" #{nth + 1}" if nth else "")


def core_hours(sets: list[tuple[str, dict]], logs: list[Path]) -> float:
    runs = {}
    for d in logs:
        runs.update(cp.read_log(d)["runs"])
    return sum(cp.output_core_hours(runs.get(Path(p).name, {}), res) for p, res in sets)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--exact", nargs="+", required=True)
    ap.add_argument("--fast", nargs="+", required=True)
    ap.add_argument("--log", action="append", default=[], help="directory with a campaign_log.json")
    ap.add_argument("--window", action="append", default=[], help="as for fit: NAME=LO:HI")
    ap.add_argument("--names", default="Sigma_c,nu,theta,tau,d_f,z,beta,gamma_dot")
    a = ap.parse_args(argv)
    names = set(a.names.split(","))
    opt = Options(windows=dict(parse_window(w) for w in a.window))
    sets = [[(p, store.read_results(p)) for p in files] for files in (a.exact, a.fast)]
    reps = [analyse([res for _, res in s], opt) for s in sets]
    rows = []
    for r in reps:  # repeated keys (one gamma_dot per flow file) are told apart by their order
        seen: dict = {}
        out = {}
        for e in r.rows:
            if e.name in names and e.value is not None:
                k = _key(e)
                seen[k] = seen.get(k, -1) + 1
                out[k + (seen[k],)] = e
        rows.append(out)
    print(f"machine: {machine()}")
    logs = [Path(d) for d in a.log]
    print(f"core-hours: exact {core_hours(sets[0], logs):.3g}, fast {core_hours(sets[1], logs):.3g}")
    print("| estimate | exact [95% CI] | fast [95% CI] | fast - exact | / combined half-width |")
    print("|---|---|---|---|---|")
    for k, e in rows[0].items():
        f = rows[1].get(k)
        if f is None:
            continue
        he, hf = (e.hi - e.lo) / 2, (f.hi - f.lo) / 2
        z = abs(f.value - e.value) / math.hypot(he, hf) if math.hypot(he, hf) > 0 else math.nan
        print(f"| {_label(k)} | {e.value:.4g} [{e.lo:.4g}, {e.hi:.4g}] | {f.value:.4g} [{f.lo:.4g}, {f.hi:.4g}] | "
              f"{f.value - e.value:+.3g} | {z:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
