"""Study record: docs/performance.md, "A production segment on both paths" (issue 34, the last item of its
"done"), measured 2026-12-24; result in docs/results/production_cost_3d64.json.

What one production run costs per unit strain on the deferred far field against the direct path, at the same
L, from the production run's own stationary state:

    python scripts/study_performance_production_cost.py [STATE.h5] [--strain 1.0] [--repeats 2] [--json OUT.json]

STATE.h5 (default: the 3D extremal L = 64 equilibration of campaigns/extremal_3d_large.toml, the size of the
cut-off issue) is branched as `campaign run` branches it (its own scene: kernel, eps, protocol, seed), and each
repeat runs ``--strain`` units of plastic strain per site, recorded, with no decorrelation strain, once on
``engine.far_field = direct`` and once on ``deferred``, the two alternated and from the same realisation index
(so the same random stream: the two trajectories are the same process, and their event counts must agree).
The figure is the wall time per unit strain the realisation itself logs (Realisation.wall, what the campaign
log sums), with the events per unit strain beside it. Run it on a quiet machine (timings on a shared one
move by 5-25%, docs/performance.md 1b); nothing here is asserted.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from epm_mpi import bench, branching, store
from epm_mpi.engine import core
from epm_mpi.protocols import Realisation
from epm_mpi.scene import scene_from_dict

DEFAULT_STATE = "docs/results/extremal_3d_large/equilibration/extremal_L64.state.h5"


def segment(path: str, eq, branch, far_field: str, strain: float, index: int) -> dict:
    """One recorded segment of ``strain`` from the equilibrated state ``branch`` (of scene ``eq``, read from
    ``path``) on one path: wall, events, strain."""
    scene = scene_from_dict(eq.to_dict(), [f"run.branch_from={path}", "run.decorrelation_strain=0",
                                           f"run.strain={strain}", "run.realisations=1",
                                           f"engine.far_field={far_field}"])
    r = Realisation(scene, index, branch=branch)
    e0 = int(r.state.int_scalars[core.EVENTS])
    t = time.perf_counter()
    r.run()
    wall = time.perf_counter() - t
    events = int(r.state.int_scalars[core.EVENTS]) - e0
    return {"path": far_field, "deferred": r.far is not None, "wall": r.wall, "wall_outer": wall,
            "events": events, "strain": strain, "s_per_strain": r.wall / strain,
            "events_per_strain_site": events / strain / r.N}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[1], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("state", nargs="?", default=DEFAULT_STATE)
    ap.add_argument("--strain", type=float, default=1.0, help="recorded strain per site of each segment")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--json", default="", help="write the record here")
    a = ap.parse_args(argv)
    if not Path(a.state).exists():
        print(f"state: {a.state!r} does not exist (a state file of `equilibrate` or `campaign run`)", file=sys.stderr)
        return 2
    if a.strain <= 0 or a.repeats < 1:
        print(f"--strain must be > 0 (got {a.strain}) and --repeats >= 1 (got {a.repeats})", file=sys.stderr)
        return 2
    st = store.read_state_file(a.state)["scene"]
    # the state file read and checked once (branching.load: the branch every segment starts from)
    branch = branching.load(scene_from_dict(st.to_dict(), [f"run.branch_from={a.state}", "run.realisations=1"]))
    rows = []
    segment(a.state, st, branch, "deferred", min(a.strain, 0.01), 10 ** 6)  # compiles both paths, untimed
    segment(a.state, st, branch, "direct", min(a.strain, 0.01), 10 ** 6)
    for k in range(a.repeats):
        pair = [segment(a.state, st, branch, p, a.strain, k) for p in (("direct", "deferred") if k % 2 == 0
                                                         else ("deferred", "direct"))]
        for row in pair:
            row["repeat"] = k
            rows.append(row)
            print(f"repeat {k} {row['path']:8s} {row['s_per_strain']:8.2f} s per strain, "
                  f"{row['events_per_strain_site']:.3f} events per strain per site", flush=True)
    by = {p: [r for r in rows if r["path"] == p] for p in ("direct", "deferred")}
    same = all(d["events"] == f["events"] for d, f in zip(by["direct"], by["deferred"]))
    ratios = [d["s_per_strain"] / f["s_per_strain"] for d, f in zip(by["direct"], by["deferred"])]
    out = {"machine": bench.machine(), "date": time.strftime("%Y-%m-%d %H:%M"), "state": a.state,
           "d": st.lattice.d, "L": st.lattice.L, "protocol": st.protocol.kind, "strain_per_segment": a.strain,
           "direct_s_per_strain": statistics.median(r["s_per_strain"] for r in by["direct"]),
           "deferred_s_per_strain": statistics.median(r["s_per_strain"] for r in by["deferred"]),
           "ratio_median": statistics.median(ratios), "ratios": ratios, "same_event_counts": same, "rows": rows}
    print(f"{st.lattice.d}D L = {st.lattice.L} {st.protocol.kind}: direct {out['direct_s_per_strain']:.2f} s per "
          f"strain, deferred {out['deferred_s_per_strain']:.2f}; direct/deferred {out['ratio_median']:.2f} "
          f"(each repeat: {', '.join(f'{x:.2f}' for x in ratios)}); same event counts: {same}")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
