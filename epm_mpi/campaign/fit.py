"""``campaign fit``: the exponent table over a campaign's finished outputs (:func:`finished_outputs`,
:func:`table` with each row's finite-size drift, :func:`drop_smallest`), the stationarity verdict per member
(:func:`stationarity`), each row's core-hours (:func:`attach_core_hours`) and the text and Markdown forms
(:func:`format_fit_text`, :func:`format_fit_markdown`)."""
from __future__ import annotations

import math
import re
from pathlib import Path

from .. import registry
from .execute import equilibration_core_hours, output_core_hours, read_log
from .spec import Campaign, Run

# ---------------------------------------------------------------- fit
def finished_outputs(camp: Campaign, directory: Path) -> list[tuple[Run, Path]]:
    return [(r, directory / r.output) for r in camp.runs if (directory / r.output).exists()]


def missing_outputs(camp: Campaign, directory: Path) -> list[dict]:
    """The runs whose outputs the fit lacks: not run yet (or deleted), and those that wait for Sigma_c."""
    out = [{"campaign": camp.name, "label": r.label, "output": str(directory / r.output), "why": "not run yet"}
           for r in camp.runs if not (directory / r.output).exists()]
    out += [{"campaign": camp.name, "label": r.label, "output": str(directory / r.output),
             "why": f"waits for Sigma_c from {r.sigma_from}"} for r in getattr(camp, "waiting", ())]
    return out


TABLE_NAMES = ("Sigma_c", "nu", "theta", "tau", "d_f", "z", "beta", "tau (collapse)", "tau_T (collapse)")


def _row_key(e) -> tuple:
    kind = e.source.split(" ", 1)[0].rstrip(",")
    sig = re.search(r"Sigma=([0-9.eE+-]+)", e.source)
    return (e.name, e.extra.get("form"), e.extra.get("from"), kind, sig.group(1) if sig else None)


def _is_per_size(extra: dict, source: str) -> bool:
    """A row from one file (tau, theta from P(x) at one L), not a fit over sizes."""
    return "L" in extra and not source.startswith("extremal,")


def table(report, dropped) -> list[dict]:
    """The exponent rows of ``report`` with their finite-size drift.

    Global estimates (fits against L, collapses, beta): drift = value - the same estimate from ``dropped``
    (the analysis with every member's smallest size removed). Per-size estimates (tau and theta from one
    fixed-stress file): the row of the largest L; drift = value - the same estimate at the next smaller L."""
    rows = []
    prev = {}
    by_key = {}
    for e in report.rows:
        if e.name not in TABLE_NAMES:
            continue
        by_key.setdefault(_row_key(e), []).append(e)
    dmap = {}
    if dropped is not None:
        for e in dropped.rows:
            dmap.setdefault(_row_key(e), []).append(e)
    for key, es in by_key.items():
        if _is_per_size(es[0].extra, es[0].source):
            es = sorted(es, key=lambda e: e.extra["L"])
            e = es[-1]
            ref = es[-2] if len(es) >= 2 else None
            rule = f"value at L={ref.extra['L']}" if ref else "only one size"
        else:
            e = es[0]
            cand = dmap.get(key, [])
            ref = cand[0] if cand else None
            rule = "smallest size dropped" if ref else "not available with the smallest size dropped"
        d = e.to_dict()
        d["sizes"] = e.source
        drift = (e.value - ref.value) if ref is not None else math.nan
        d["drift"] = drift if math.isfinite(drift) else None
        d["drift_from"] = rule
        rows.append(d)
        prev[key] = e
    return rows


def stationarity(camp: Campaign, directory: Path, results: dict, z_max: float) -> list[dict]:
    """Per member: the verdict of the block-trend check (analysis.stationarity) over its finished outputs.

    Only a series of strain blocks can be checked (the extremal signal, flow windows): an output that
    records none (a fixed-stress run of S, T and P(x) histograms alone) is counted as unchecked, and a
    member with no checked output says so instead of passing a check it never had."""
    from ..analysis.methods.stationarity import check, stationarity_warnings
    out = []
    for m in camp.members():
        ws, n, unchecked = [], 0, 0
        for r in camp.runs:
            if r.member == m and r.output in results:
                n += 1
                unchecked += not check(results[r.output], z_max)
                ws.extend(stationarity_warnings(results[r.output], z_max))
        if n == 0:
            verdict = "no outputs"
        elif ws:
            verdict = "NOT stationary"
        elif unchecked == n:
            kind = next(r.scene.protocol.kind for r in camp.runs if r.member == m)
            series = [o for o in ("signal", "flow") if o in registry.protocol(kind).allowed_record]
            verdict = ("not checked: no output records a series of strain blocks (add "
                       + " or ".join(f'"{o}"' for o in series) + " to observables.record)")
        else:
            verdict = "stationary" + (f" ({n - unchecked} of {n} outputs checked; the others record no "
                                      "series of strain blocks)" if unchecked else "")
        out.append({"member": m, "outputs": n, "checked": n - unchecked, "verdict": verdict, "warnings": ws,
                    "equilibration": _shortcuts(camp, m, results)})
    return out


def _shortcuts(camp: Campaign, member: str, results: dict) -> list[str]:
    """The equilibration shortcuts of a member's branched outputs (branching.shortcuts), each with its sizes."""
    import json

    from ..branching import shortcuts
    seen: dict[str, list[int]] = {}
    for r in camp.runs:
        prov = results.get(r.output, {}).get("attrs", {}).get("branch_equilibration") if r.member == member else None
        if prov:
            for s in shortcuts(json.loads(prov) if isinstance(prov, str) else prov):
                seen.setdefault(s, []).append(r.L)
    return [f"{s} (L = {', '.join(map(str, sorted(set(Ls))))})" for s, Ls in seen.items()]


def drop_smallest(camp: Campaign, results: dict) -> list[dict]:
    """The results without each member's smallest size (every Sigma / fraction of that size)."""
    smallest = {}
    for r in camp.runs:
        if r.output in results:
            smallest[r.member] = min(smallest.get(r.member, r.L), r.L)
    return [results[r.output] for r in camp.runs if r.output in results and r.L != smallest[r.member]]


def attach_core_hours(rows: list[dict], camp: Campaign, directory: Path, results: dict, sigma_c=None) -> None:
    """Each table row's ``core_hours``: what the files behind it cost, from the campaign log.

    A per-file row (tau, theta from P(x) at one L and Sigma) costs its file; beta costs every flow file;
    every other row (fits against L, collapses, moment ratios) costs the files of the members whose protocol
    feeds the signal estimates (registry ``analysis_role = signal``). Each output costs
    :func:`output_core_hours`, so a chunked campaign still has a cost."""
    attach_core_hours_of(rows, [(camp, directory, results)], sigma_c)


def attach_core_hours_of(rows: list[dict], sources: list[tuple[Campaign, Path, dict]], sigma_c=None) -> None:
    """:func:`attach_core_hours` over the outputs of several campaigns fitted together (``campaign fit
    --with``): each source is (campaign, its directory, its results by output name). ``sigma_c``: the one
    the analysis decided flow points by (``Report.data["flow_sigma_c"]``), so beta costs the table's points."""
    from ..analysis.exponents.flow_points import is_flow_point
    files = []  # (run, its results, what it cost) of every finished output
    for camp, directory, results in sources:
        log = read_log(directory)["runs"]
        for r in camp.runs:
            if r.output in results:
                # a branched file costs its realisations and the equilibration they started from
                c = output_core_hours(log.get(r.output, {}), results[r.output])
                if r.branched:
                    c += equilibration_core_hours(r, directory) or 0.0
                files.append((r, results[r.output], c))

    def total(pick) -> float | None:
        c = [c for r, res, c in files if pick(r, res)]
        return None if not c or None in c else sum(c)

    for row in rows:
        m = re.search(r"L=(\d+) Sigma=([0-9.eE+-]+)", row["sizes"])
        if m and _is_per_size(row["extra"], row["sizes"]):
            # its file, or both files of a pair (tau from the overlap of two sizes), whether or not they are
            # also flow points: the files of S and P(x) at that L and Sigma
            Ls, sig = set(row["extra"].get("L_pair") or [int(m.group(1))]), float(m.group(2))
            row["core_hours"] = total(lambda r, res: r.L in Ls and _role(r) == "avalanches_at_sigma"
                                      and ({"S_counts", "px_counts"} & set(res["realisations"]))
                                      and math.isclose(r.scene.protocol.sigma, sig, rel_tol=1e-9))
        elif row["name"] == "beta":
            row["core_hours"] = total(lambda r, res: is_flow_point(res, sigma_c))
        else:
            row["core_hours"] = total(lambda r, res: _role(r) == "signal")


#: Why an exponent has no row measured the paper's way: its error or skipped message starts with this.
_PAPER_WHY = {"tau": "tau from the overlap of sizes", "d_f": "collapse of rho(S, L) with tau fixed",
              "z": "collapse of rho(T, L)", "beta": "flow-curve collapse", "theta": "theta (loglog) from P(x)",
              "nu": "nu and Sigma_c", "Sigma_c": "nu and Sigma_c"}
#: ... else, when the files lack what the method reads.
_PAPER_NEEDS = {"d_f": "extremal", "z": "extremal", "nu": "extremal", "Sigma_c": "extremal"}


def _same(row: dict, est: dict) -> bool:
    return all(row.get(k) == est.get(k) for k in ("name", "value", "source", "method"))


def paper_rows(rows: list[dict], fit: dict) -> list[dict]:
    """Per exponent, the row measured as the model paper measures it (``fit["by_exponent"]``, role "paper"),
    with the drift and core-hours of its campaign row; the other estimators of the exponent beside it; and,
    when it is missing, why (the first error or skipped message naming its method)."""
    out = []
    sc = next((b["estimate"]["value"] for b in fit["by_exponent"]
               if b["exponent"] == "Sigma_c" and b["role"] == "paper" and b["estimate"]), None)

    def nearest(messages: list[str]) -> str | None:
        """The message about the Sigma nearest Sigma_c (the first without a Sigma in it)."""
        def dist(m):
            g = re.search(r"Sigma=([0-9.eE+-]+)", m)
            return abs(float(g.group(1)) - sc) if g and sc is not None else math.inf
        return min(messages, key=dist) if messages else None
    for b in fit["by_exponent"]:
        if b["role"] == "paper":
            est = b["estimate"]
            row = next((r for r in rows if est is not None and _same(r, est)), None)
            why = None
            if est is None:
                why = nearest([m for m in fit["errors"] + fit["skipped"] if m.startswith(_PAPER_WHY[b["exponent"]])])
                need = _PAPER_NEEDS.get(b["exponent"])
                if why is None and need and not any(f["kind"] == need for f in fit["files"]):
                    why = f"no {need} files"
            out.append({"exponent": b["exponent"], "method": b["method"], "status": b["status"], "estimate": est,
                        "drift": row["drift"] if row else None, "drift_from": row["drift_from"] if row else None,
                        "core_hours": row.get("core_hours") if row else None, "why": why, "others": []})
        elif out and out[-1]["exponent"] == b["exponent"] and b["estimate"] is not None:
            out[-1]["others"].append({"role": b["role"], "status": b["status"], "method": b["method"],
                                      "estimate": b["estimate"]})
    for p in out:  # of the estimates from one file, those at the largest L (the full table has every size)
        per = [o for o in p["others"] if o["role"] == "other" and _is_per_size(o["estimate"]["extra"],
                                                                               o["estimate"]["source"])]
        if per:
            e = p["estimate"]
            Lmax = max([o["estimate"]["extra"]["L"] for o in per]
                       + ([e["extra"]["L"]] if e is not None and "L" in e["extra"] else []))
            p["others"] = [o for o in p["others"] if o not in per or o["estimate"]["extra"]["L"] == Lmax]
    return out


def _paper_markdown(paper: list[dict]) -> list[str]:
    f = lambda v: "-" if v is None else f"{v:.4g}"  # noqa: E731
    out = ["### As the paper measures it", "",
           "| exponent | value | 95% CI | status | method | window | data | drift | core-h | other estimators |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for p in paper:
        e = p["estimate"]
        others = "; ".join(
            (o["estimate"]["name"] + (f" [{o['estimate']['extra']['from']}" + (
                f", {o['estimate']['extra']['form']}" if o["estimate"]["extra"].get("form") else "") + "]"
                if o["estimate"]["extra"].get("from") else "") if o["role"] == "other" else o["method"])
            + f" {f(o['estimate']['value'])} [{f(o['estimate']['ci'][0])}, {f(o['estimate']['ci'][1])}]"
            + ("" if o["status"] == "accepted" else f" ({o['status']})")
            + (f" ({o['estimate']['source']})" if o["role"] == "other" and "L=" in o["estimate"]["source"]
               and "Sigma=" in o["estimate"]["source"] else "")
            for o in p["others"] if o["estimate"] is not None) or "-"
        if e is None:
            out.append(f"| {p['exponent']} | - | - | {p['status']} | {p['method']} | - | "
                       f"{(p['why'] or '-').replace('|', '/')} | - | - | {others} |")
            continue
        win = "; ".join(f"{k}={v}" for k, v in e["window"].items()) or "-"
        ch = p["core_hours"]
        drift = f(p["drift"]) + (f" ({p['drift_from']})" if p["drift_from"] else "")
        out.append(f"| {p['exponent']} | {f(e['value'])} | [{f(e['ci'][0])}, {f(e['ci'][1])}] | {p['status']} | "
                   f"{p['method']} | {win} | {e['source']} | {drift} | {'-' if ch is None else f'{ch:.2f}'} | "
                   f"{others} |")
    return out + [""]


def _role(r: Run) -> str:
    return registry.protocol(r.scene.protocol.kind).analysis_role


def _quality(row: dict) -> str:
    g = row.get("gof") or {}
    if not g or g.get("value") is None:
        return "-"
    return f"{g['statistic']} = {g['value']:.3g}" + (f", CI x{g['scale']:.3g}" if g.get("scale", 1.0) > 1 else "")


def format_fit_markdown(name: str, parts: list[dict], missing: list[dict] = ()) -> str:
    out = [f"# campaign {name}: exponent table", ""]
    if missing:
        out += ["**Missing outputs**", ""] + [f"- {m['label']} -> {m['output']}: {m['why']}" for m in missing] + [""]
    for p in parts:
        out += [f"## {p['d']}D", ""]
        if p.get("paper"):
            out += _paper_markdown(p["paper"]) + ["### Every row", ""]
        out += ["| quantity | value | 95% CI | ± | fit quality | drift | drift from | window | "
                "data | n_real | core-h |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in p["table"]:
            f = lambda v: "-" if v is None else f"{v:.4g}"  # noqa: E731
            win = "; ".join(f"{k}={v}" for k, v in r["window"].items()) or "-"
            extra = f" ({r['extra']['form']})" if r["extra"].get("form") else ""
            extra += f" [{r['extra']['from']}]" if r["extra"].get("from") else ""
            half = (r["ci"][1] - r["ci"][0]) / 2 if None not in r["ci"] else None
            ch = r.get("core_hours")
            out.append(f"| {r['name']}{extra} | {f(r['value'])} | [{f(r['ci'][0])}, {f(r['ci'][1])}] | {f(half)} | "
                       f"{_quality(r)} | {f(r['drift'])} | {r['drift_from']} | {win} | {r['sizes']} | {r['n_real']} | "
                       f"{'-' if ch is None else f'{ch:.2f}'} |")
        out += ["", "**Scaling relations**", ""]
        for s in p["fit"]["scaling_relations"]:
            pr, me = s["predicted"], s["measured"]
            f = lambda v: "-" if v is None else f"{v:.4g}"  # noqa: E731
            out.append(f"- {s['relation']}: predicted {f(pr['value'])} [{f(pr['ci'][0])}, {f(pr['ci'][1])}], "
                       + (f"measured {f(me['value'])} [{f(me['ci'][0])}, {f(me['ci'][1])}]" if me else "not measured"))
        out += ["", "**Stationarity per member**", ""]
        for s in p["stationarity"]:
            out.append(f"- {s['member']}: {s['verdict']} ({s['outputs']} outputs)")
            out += [f"  - {w}" for w in s["warnings"]] + [f"  - {e}" for e in s.get("equilibration", [])]
        for title, key in (("Warnings", "warnings"), ("Errors", "errors")):
            if p["fit"][key]:
                out += ["", f"**{title}**", ""] + [f"- {w}" for w in p["fit"][key]]
        out.append("")
    return "\n".join(out)


def format_fit_text(name: str, parts: list[dict], missing: list[dict] = (), width: int | None = None) -> str:
    """The text of ``campaign fit``: the outputs it lacks, then per dimension the table (wrapped to ``width``;
    None: one line a row), stationarity, the estimates refused (also marked in the table) or failed, each
    with its reason, the warnings and what was skipped; every message once."""
    from ..analysis.output.table import bullets, grid
    out = [f"campaign {name}"]
    if missing:
        out += ["", f"missing outputs ({len(missing)}; `campaign plan` lists them, `campaign run` makes them):"]
        out += bullets([f"{m['label']} -> {m['output']}: {m['why']}" for m in missing], width)
    for p in parts:
        out.append(f"\n{p['d']}D ({len(p['fit']['files'])} files)")
        head = ("quantity", "value", "CI", "drift", "drift from", "data")
        f = lambda v: "-" if v is None else f"{v:.4g}"  # noqa: E731
        body = [(r["name"] + (f" ({r['extra']['form']})" if r["extra"].get("form") else "")
                 + (" (refused)" if r["extra"].get("refused") else ""), f(r["value"]),
                 f"[{f(r['ci'][0])}, {f(r['ci'][1])}]", f(r["drift"]), r["drift_from"], r["sizes"])
                for r in p["table"]]
        if body:
            out += grid(head, body, width)
        else:
            out.append("no estimates: every one failed (the reasons below)")
        out.append("stationarity:")
        said = {w for s in p["stationarity"] for w in s["warnings"]}  # the fit warns of these too
        for s in p["stationarity"]:
            out.append(f"  {s['member']}: {s['verdict']}")
            out += bullets(list(s["warnings"]) + list(s.get("equilibration", [])), width, 4)
        # a refused estimate is in the table marked (refused) and here with its reason, as a failed one
        for title, items in (("refused or failed, with the reason", p["fit"]["errors"]),
                             ("warnings", [w for w in p["fit"]["warnings"] if w not in said]),
                             ("skipped", p["fit"]["skipped"])):
            if items:
                out.append(f"{title}:")
                out += bullets(items, width)
    return "\n".join(out) + "\n"
