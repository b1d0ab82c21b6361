"""``campaign plan``: the cost of every run from the calibrated cost model (:func:`estimates`, per
family of runs that differ only in L) and the plan table (:func:`plan_rows`, :func:`format_plan`)."""
from __future__ import annotations

from pathlib import Path

from ..branching import decorrelation_strain
from .status import equilibration_status, status
from .spec import Campaign

# ---------------------------------------------------------------- plan
def families(camp: Campaign) -> dict:
    """(member, param) -> [runs]: runs that differ only in L share a cost model."""
    fam = {}
    for r in camp.runs:
        fam.setdefault((r.member, r.param), []).append(r)
    return fam


def _equilibration_progress(state_file: Path) -> str | None:
    """'in progress (strain S saved, T s)' when an equilibration checkpoint of ``state_file`` exists."""
    from ..branching import EquilibrationCheckpoint, checkpoint_path
    ck = EquilibrationCheckpoint(checkpoint_path(state_file))
    if not ck.exists():
        return None
    try:
        p = ck.progress()
    except ValueError:
        return "in progress (checkpoint unreadable)"
    return f"in progress (strain {p['strain']:.4g} saved, {p['wall']:.0f} s)"


def equilibration_strain(r) -> float:
    """The strain a branched run's equilibration is priced at: the member's warm-up from a fresh field; from a
    tiled start the rule's floor from that start (min_strain_per_L L or min_blocks blocks), where the measured
    tiled equilibrations stopped (docs/campaigns.md, "Cheaper equilibrations"). The rule decides the actual."""
    if r.tile_from is None:
        return r.scene.run.warmup_strain
    return max(r.rule.min_strain_per_L * r.L, r.rule.min_blocks * r.rule.block_strain(r.L))


def estimates(camp: Campaign, cache, force: bool = False, log=None) -> dict:
    """output -> {'events', 'core_hours', 'measured'} from the calibrated cost model. A branched run also
    has its equilibration (key: its state file; one realisation, the member's warm-up strain as the estimate
    of the strain the rule will need) and ``independent_core_hours``, what its realisations would cost with
    a warm-up each."""
    from .. import cost
    out = {}
    for runs in families(camp).values():
        model = cost.model_for(runs[0].scene, [r.L for r in runs], cache, force=force, log=log)
        for r in runs:
            R, warm = r.scene.run.realisations, r.scene.run.warmup_strain
            out[r.output] = model.estimate(r.L, R, r.total_strain)
            if r.branched:
                out[r.state_file] = model.estimate(r.L, 1, equilibration_strain(r))
                out[r.output]["independent_core_hours"] = model.estimate(r.L, R, warm + r.scene.run.strain)[
                    "core_hours"]
    cache.save()
    return out


def plan_rows(camp: Campaign, directory: Path, est: dict) -> list[dict]:
    """One row per run, and before each branched run the row of its equilibration (``stage``). A run whose
    Sigma waits for Sigma_c (``camp.waiting``) has a row of stage ``waiting``, status "waiting for Sigma_c
    (extremal member M)" and no estimate (events and core_hours None): its Sigma, which sets its cost, is
    not known yet."""
    rows = []
    for r in sorted(camp.runs + camp.waiting, key=lambda r: r.pos):
        if r.waiting:
            rows.append({"member": r.member, "stage": "waiting", "label": r.label,
                         "output": str(directory / r.output),
                         "realisations": r.scene.run.realisations,
                         "warmup_strain": decorrelation_strain(r.scene) if r.branched else r.scene.run.warmup_strain,
                         "strain": r.scene.run.strain, "events": None, "core_hours": None,
                         "independent_core_hours": None, "calibrated_size": None,
                         "status": f"waiting for Sigma_c (extremal member {r.sigma_from})"})
            continue
        e = est[r.output]
        run_status = status(r, directory) if directory.exists() else "to do"
        if r.branched:
            q = est[r.state_file]
            eq = equilibration_status(r, directory) if directory.exists() else "to do"
            if eq == "to do" and run_status == "done":
                # `campaign run` skips a finished output without its state (a clone without the state files)
                eq = "done (not kept; its output is)"
            elif eq == "to do":
                eq = _equilibration_progress(directory / r.state_file) or eq
            rows.append({"member": r.member, "stage": "equilibration", "label": r.label + " (equilibration)",
                         "output": str(directory / r.state_file), "realisations": 1,
                         "warmup_strain": equilibration_strain(r), "strain": 0.0, "events": q["events"],
                         "core_hours": q["core_hours"], "calibrated_size": q["measured"], "status": eq})
        warm = decorrelation_strain(r.scene) if r.branched else r.scene.run.warmup_strain
        rows.append({"member": r.member, "stage": "branches" if r.branched else "independent", "label": r.label,
                     "output": str(directory / r.output),
                     "realisations": r.scene.run.realisations, "warmup_strain": warm,
                     "strain": r.scene.run.strain, "events": e["events"], "core_hours": e["core_hours"],
                     "independent_core_hours": e.get("independent_core_hours", e["core_hours"]),
                     "calibrated_size": e["measured"], "status": run_status})
    return rows


def format_plan(camp: Campaign, directory: Path, rows: list[dict], cache_file) -> str:
    from ..cost import format_hours
    lines = [f"campaign {camp.name}: {len(rows)} runs in {directory}",
             f"cost model: {cache_file} (events per strain per site and seconds per event measured on this "
             f"machine; '*' = extrapolated in L, see docs/campaigns.md)", ""]
    head = ("run", "output", "real.", "warm-up+strain", "est. events", "est. cost", "status")
    body = [(r["label"], Path(r["output"]).name, str(r["realisations"]),
             f"{r['warmup_strain']:g}+{r['strain']:g}", "-" if r["events"] is None else f"{r['events']:.3g}",
             "-" if r["core_hours"] is None else
             format_hours(r["core_hours"]) + ("" if r["calibrated_size"] else " *"), r["status"]) for r in rows]
    w = [max(len(x) for x in col) for col in zip(head, *body)]
    fmt = lambda t: "  ".join(x.ljust(n) for x, n in zip(t, w)).rstrip()  # noqa: E731
    lines += [fmt(head), fmt(tuple("-" * n for n in w))] + [fmt(b) for b in body]
    costed = [r for r in rows if r["core_hours"] is not None]
    tot_ev = sum(r["events"] for r in costed)
    tot_h = sum(r["core_hours"] for r in costed)
    left = sum(r["core_hours"] for r in costed if not r["status"].startswith("done"))
    lines += ["", f"total: {tot_ev:.3g} events, {format_hours(tot_h)} ({format_hours(left)} not done yet); "
                  f"wall time ~ cost / ranks"]
    waiting = [r for r in rows if r.get("stage") == "waiting"]
    if waiting:
        src = ", ".join(sorted({r["status"].split("member ", 1)[1].rstrip(")") for r in waiting}))
        lines += [f"{len(waiting)} runs wait for Sigma_c, fitted from the extremal member {src} once its outputs "
                  f"are done (`campaign run` does so once it has run them): not in the total; their output names "
                  f"are final"]
    eq = [r for r in rows if r.get("stage") == "equilibration"]
    if eq:
        br = [r for r in rows if r.get("stage") == "branches"]
        eq_h, br_h = sum(r["core_hours"] for r in eq), sum(r["core_hours"] for r in br)
        indep = sum(r["independent_core_hours"] for r in br)
        lines += [f"branched runs: {len(eq)} equilibrations {format_hours(eq_h)} (one rank each, side by side "
                  f"over the ranks) + branches {format_hours(br_h)} = {format_hours(eq_h + br_h)}, against "
                  f"{format_hours(indep)} with a warm-up per realisation (saves {format_hours(indep - eq_h - br_h)}; "
                  f"the equilibrations' strain is the member's warm-up, or from a tiled start the rule's floor; the rule "
                  f"decides the actual)"]
    return "\n".join(lines) + "\n"
