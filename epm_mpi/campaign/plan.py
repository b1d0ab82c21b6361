"""``campaign plan``: the cost of every run from the calibrated cost model (:func:`estimates`, per
family of runs that differ only in L) and the plan table (:func:`plan_rows`, :func:`format_plan`)."""
from __future__ import annotations

from pathlib import Path

from .execute import status
from .spec import Campaign

# ---------------------------------------------------------------- plan
def families(camp: Campaign) -> dict:
    """(member, param) -> [runs]: runs that differ only in L share a cost model."""
    fam = {}
    for r in camp.runs:
        fam.setdefault((r.member, r.param), []).append(r)
    return fam


def estimates(camp: Campaign, cache, force: bool = False, log=None) -> dict:
    """output -> {'events', 'core_hours', 'measured'} from the calibrated cost model."""
    from .. import cost
    out = {}
    for runs in families(camp).values():
        model = cost.model_for(runs[0].scene, [r.L for r in runs], cache, force=force, log=log)
        for r in runs:
            out[r.output] = model.estimate(r.L, r.scene.run.realisations, r.total_strain)
    cache.save()
    return out


def plan_rows(camp: Campaign, directory: Path, est: dict) -> list[dict]:
    rows = []
    for r in camp.runs:
        e = est[r.output]
        rows.append({"member": r.member, "label": r.label, "output": str(directory / r.output),
                     "realisations": r.scene.run.realisations, "warmup_strain": r.scene.run.warmup_strain,
                     "strain": r.scene.run.strain, "events": e["events"], "core_hours": e["core_hours"],
                     "calibrated_size": e["measured"],
                     "status": status(r, directory) if directory.exists() else "to do"})
    return rows


def format_plan(camp: Campaign, directory: Path, rows: list[dict], cache_file) -> str:
    from ..cost import format_hours
    lines = [f"campaign {camp.name}: {len(rows)} runs in {directory}",
             f"cost model: {cache_file} (events per strain per site and seconds per event measured on this "
             f"machine; '*' = extrapolated in L, see docs/campaigns.md)", ""]
    head = ("run", "output", "real.", "warm-up+strain", "est. events", "est. cost", "status")
    body = [(r["label"], Path(r["output"]).name, str(r["realisations"]),
             f"{r['warmup_strain']:g}+{r['strain']:g}", f"{r['events']:.3g}",
             format_hours(r["core_hours"]) + ("" if r["calibrated_size"] else " *"), r["status"]) for r in rows]
    w = [max(len(x) for x in col) for col in zip(head, *body)]
    fmt = lambda t: "  ".join(x.ljust(n) for x, n in zip(t, w)).rstrip()  # noqa: E731
    lines += [fmt(head), fmt(tuple("-" * n for n in w))] + [fmt(b) for b in body]
    tot_ev = sum(r["events"] for r in rows)
    tot_h = sum(r["core_hours"] for r in rows)
    left = sum(r["core_hours"] for r in rows if r["status"] != "done")
    lines += ["", f"total: {tot_ev:.3g} events, {format_hours(tot_h)} ({format_hours(left)} not done yet); "
                  f"wall time ~ cost / ranks"]
    return "\n".join(lines) + "\n"
