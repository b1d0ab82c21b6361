"""``campaign report``: estimated against actual core-hours per member (:func:`report_rows`,
:func:`format_report`), the ratio split into the model's events and the machine's time per event."""
from __future__ import annotations

from pathlib import Path

from .execute import equilibration_core_hours, output_core_hours, read_log, session_state
from .status import status
from .spec import Campaign

# ---------------------------------------------------------------- report
def report_rows(camp: Campaign, directory: Path, est: dict) -> list[dict]:
    """Per member: estimated and actual core-hours, and, over its finished runs, that ratio split in two:
    ``events_over_estimate`` (the recorded events in the files against the model's events for the recorded
    strain: the model's physics) and ``time_per_event_over_estimate`` (the rest: the machine's load, the
    extrapolation of the per-event cost in N, and the kicks per event, which the short calibration runs,
    close to their initial state, represent worst). A cluster user reads which of the two to correct."""
    from .. import store
    data = read_log(directory)
    per = {}
    for r in camp.runs:
        m = per.setdefault(r.member, {"member": r.member, "runs": 0, "done": 0, "estimate_core_hours": 0.0,
                                      "actual_core_hours": 0.0, "sessions": 0, "killed_sessions": 0,
                                      "running_sessions": 0, "equilibration_estimate": 0.0,
                                      "equilibration_actual": 0.0,
                                      "_finished": dict.fromkeys(("events_estimate", "events", "hours_estimate",
                                                                  "hours"), 0.0)})
        m["runs"] += 1
        m["estimate_core_hours"] += est[r.output]["core_hours"]
        if r.branched:  # the equilibration is part of what the member costs
            eq_est, eq_act = est[r.state_file]["core_hours"], equilibration_core_hours(r, directory) or 0.0
            m["estimate_core_hours"] += eq_est
            m["actual_core_hours"] += eq_act
            m["equilibration_estimate"] += eq_est
            m["equilibration_actual"] += eq_act
        entry = data["runs"].get(r.output, {})
        done = status(r, directory) == "done"
        res = store.read_results(directory / r.output) if done else None
        spent = output_core_hours(entry, res)
        m["actual_core_hours"] += spent
        m["sessions"] += len(entry.get("sessions", []))
        states = [session_state(s) for s in entry.get("sessions", [])]
        m["killed_sessions"] += sum(st == "killed" for st in states)
        m["running_sessions"] += sum(st.startswith("running") for st in states)
        if done:
            m["done"] += 1
            recorded = r.scene.run.strain / r.total_strain  # the files count the recorded part only
            fin = m["_finished"]
            fin["events_estimate"] += est[r.output]["events"] * recorded
            fin["events"] += int(res["realisations"]["events"].sum())
            fin["hours_estimate"] += est[r.output]["core_hours"]
            fin["hours"] += spent
    for m in per.values():
        a, e = m["actual_core_hours"], m["estimate_core_hours"]
        m["actual_over_estimate"] = a / e if e > 0 and m["done"] == m["runs"] else None
        fin = m.pop("_finished")
        ev_est, ev, h_est, h = fin["events_estimate"], fin["events"], fin["hours_estimate"], fin["hours"]
        m["events_over_estimate"] = ev / ev_est if ev_est > 0 and ev > 0 else None
        m["time_per_event_over_estimate"] = ((h / ev) / (h_est / ev_est)
                                             if m["events_over_estimate"] and h_est > 0 and h > 0 else None)
    return list(per.values())


def format_report(rows: list[dict]) -> str:
    from ..cost import format_hours
    ratio = lambda x: f"{x:.2f}" if x is not None else "-"  # noqa: E731
    head = ("member", "runs done", "estimated", "actual", "of which equilibration est./act.", "actual/est.",
            "events act./est.", "time/event act./est.", "sessions")
    body = [(m["member"], f"{m['done']}/{m['runs']}", format_hours(m["estimate_core_hours"]),
             format_hours(m["actual_core_hours"]),
             (f"{format_hours(m['equilibration_estimate'])} / {format_hours(m['equilibration_actual'])}"
              if m["equilibration_estimate"] else "-"), ratio(m["actual_over_estimate"]),
             ratio(m["events_over_estimate"]), ratio(m["time_per_event_over_estimate"]),
             str(m["sessions"]) + (f" ({m['killed_sessions']} killed)" if m["killed_sessions"] else "")
             + (f" ({m['running_sessions']} running)" if m["running_sessions"] else ""))
            for m in rows]
    w = [max(len(x) for x in col) for col in zip(head, *body)]
    fmt = lambda t: "  ".join(x.ljust(n) for x, n in zip(t, w)).rstrip()  # noqa: E731
    tot = sum(m["actual_core_hours"] for m in rows), sum(m["estimate_core_hours"] for m in rows)
    return "\n".join([fmt(head), fmt(tuple("-" * n for n in w))] + [fmt(b) for b in body]
                     + ["", f"total: {format_hours(tot[0])} actual, {format_hours(tot[1])} estimated"]) + "\n"
