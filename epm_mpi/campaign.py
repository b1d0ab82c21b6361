"""Campaigns: many scenes (sizes L, Sigma or fractions, protocols) from one TOML file.

A campaign file holds a base scene and members; every member expands into
runs (one per size and per Sigma / fraction), each a full scene validated by
:func:`epm_mpi.scene.validate` before anything runs. The file format is in
docs/campaigns.md. Each run writes ``DIR/<member>_L<L>[_sigma<S>|_fraction<f>].h5``.

``campaign run`` runs the members one after another, each with every rank
(``ensemble.run_to_file``): a finished output is skipped (after checking that
it holds the same scene), an interrupted run resumes from its checkpoint, and
``DIR/campaign_log.json`` records wall time and core-hours per run session.
"""
from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import re
import socket
import time
import tomllib
from pathlib import Path

from . import registry
from . import scene as _scene

LOG_NAME = "campaign_log.json"
TOP_KEYS = ("campaign", "base", "members")
CAMPAIGN_KEYS = ("name", "description")
MEMBER_KEYS = ("name", "protocol", "sizes", "sigma", "fraction", "realisations", "warmup_strain", "strain",
               "scene")
#: Scene settings the member keys set; a scene table may not set them too.
OWNED = {("lattice", "L"): "sizes", ("protocol", "kind"): "protocol", ("protocol", "sigma"): "sigma",
         ("protocol", "fraction"): "fraction", ("run", "realisations"): "realisations",
         ("run", "warmup_strain"): "warmup_strain", ("run", "strain"): "strain",
         ("run", "first_realisation"): "campaign jobs (chunks)"}
RULES = ("a*L**b",)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")


class CampaignError(ValueError):
    """A campaign file value that cannot be run: ``field`` names it (e.g. ``members[2].sizes``)."""

    def __init__(self, field_name: str, value, allowed: str):
        self.field = field_name
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field_name} = {value!r} is not allowed: {allowed}")


@dataclasses.dataclass
class Run:
    member: str
    index: int            # member index in the file
    L: int
    param: tuple | None   # ("sigma", value) | ("fraction", value) | None
    scene: _scene.Scene
    output: str           # file name inside the campaign directory

    @property
    def label(self) -> str:
        s = self.scene
        extra = f" {self.param[0]}={self.param[1]:g}" if self.param else ""
        return f"{self.member}: {s.lattice.d}D {s.protocol.kind} L={self.L}{extra}"

    @property
    def stem(self) -> str:
        return self.output[:-3]

    @property
    def total_strain(self) -> float:
        return self.scene.run.warmup_strain + self.scene.run.strain


@dataclasses.dataclass
class Campaign:
    name: str
    path: Path
    description: str
    runs: list

    def members(self) -> list[str]:
        out = []
        for r in self.runs:
            if r.member not in out:
                out.append(r.member)
        return out

    def default_dir(self) -> Path:
        return Path.cwd() / self.name


# ---------------------------------------------------------------- parsing
def _num_name(v: float) -> str:
    return repr(float(v))  # shortest round-trip repr: distinct values give distinct names


def _per_size(where: str, value, sizes: list[int], integer: bool) -> dict:
    """{L: value} from a number, a table keyed by L or (strains only) a rule in L."""
    what = "an integer" if integer else "a number"
    forms = (f"{what} (every size), a table keyed by L (e.g. {{16 = ..., 32 = ...}})"
             + ("" if integer else ", or a rule {rule = \"a*L**b\", a = ..., b = ...}"))

    def scalar(v, field_):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not float(v).is_integer()):
            raise CampaignError(field_, v, forms if field_ == where else what)
        return int(v) if integer else float(v)

    if isinstance(value, dict) and "rule" in value:
        if integer:
            raise CampaignError(where, value, f"{what} or a table keyed by L (a rule is for strains only)")
        if value["rule"] not in RULES:
            raise CampaignError(f"{where}.rule", value["rule"], "one of " + ", ".join(f'"{r}"' for r in RULES))
        unknown = set(value) - {"rule", "a", "b"}
        if unknown:
            raise CampaignError(f"{where}.{sorted(unknown)[0]}", value[sorted(unknown)[0]],
                                "a rule has the keys rule, a, b")
        for k in ("a", "b"):
            if k not in value:
                raise CampaignError(f"{where}.{k}", None, "a number (the rule a*L**b needs a and b)")
            scalar(value[k], f"{where}.{k}")
        return {L: float(value["a"]) * L ** float(value["b"]) for L in sizes}
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            try:
                L = int(k)
            except ValueError:
                raise CampaignError(f"{where}.{k}", v, f"keys are sizes from members' sizes {sizes}") from None
            if L not in sizes:
                raise CampaignError(f"{where}.{k}", v, f"keys are the member's sizes {sizes}")
            out[L] = scalar(v, f"{where}.{k}")
        missing = [L for L in sizes if L not in out]
        if missing:
            raise CampaignError(f"{where}.{missing[0]}", None, f"a value for every size {sizes} (missing {missing})")
        return out
    v = scalar(value, where)
    return {L: v for L in sizes}


def _merge(base: dict, over: dict) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for sec, vals in over.items():
        if isinstance(vals, dict) and isinstance(out.get(sec), dict):
            out[sec].update(vals)
        else:
            out[sec] = vals
    return out


def _refuse_owned(where: str, d: dict) -> None:
    for (sec, key), owner in OWNED.items():
        if isinstance(d.get(sec), dict) and key in d[sec]:
            raise CampaignError(f"{where}.{sec}.{key}", d[sec][key],
                                f"not settable here: the member key '{owner}' sets it" if "jobs" not in owner
                                else "not settable in a campaign: `campaign jobs` sets it for chunks")


def parse(d: dict, path: Path) -> Campaign:
    """Expand and validate a campaign dict (TOML layout); :class:`CampaignError` on the first bad value."""
    for k in d:
        if k not in TOP_KEYS:
            raise CampaignError(k, d[k], f"unknown key; a campaign file has {', '.join(TOP_KEYS)}")
    head = d.get("campaign", {})
    if not isinstance(head, dict):
        raise CampaignError("campaign", head, "a table (name, description)")
    for k in head:
        if k not in CAMPAIGN_KEYS:
            raise CampaignError(f"campaign.{k}", head[k], f"unknown key; [campaign] has {', '.join(CAMPAIGN_KEYS)}")
    name = head.get("name", path.stem)
    if not isinstance(name, str) or not _NAME.match(name):
        raise CampaignError("campaign.name", name, "letters, digits, '_' and '-' (it names the directory)")
    base = d.get("base", {})
    if not isinstance(base, dict):
        raise CampaignError("base", base, "a scene table (lattice, model, protocol, run, observables, engine)")
    _refuse_owned("base", base)
    try:
        _scene.scene_from_dict(base)
    except _scene.SceneError as exc:
        raise CampaignError(f"base.{exc.field}", exc.value, exc.allowed) from None
    members = d.get("members")
    if not isinstance(members, list) or not members or not all(isinstance(m, dict) for m in members):
        raise CampaignError("members", members, "a non-empty array of tables ([[members]])")
    runs, names, outputs = [], set(), set()
    for i, m in enumerate(members):
        w = f"members[{i}]"
        for k in m:
            if k not in MEMBER_KEYS:
                raise CampaignError(f"{w}.{k}", m[k], f"unknown key; a member has {', '.join(MEMBER_KEYS)}")
        mname = m.get("name")
        if not isinstance(mname, str) or not _NAME.match(mname):
            raise CampaignError(f"{w}.name", mname, "letters, digits, '_' and '-' (it names the output files)")
        if mname in names:
            raise CampaignError(f"{w}.name", mname, "a name no other member has")
        names.add(mname)
        kind = m.get("protocol")
        if kind not in _scene.PROTOCOLS:
            raise CampaignError(f"{w}.protocol", kind, "one of " + ", ".join(_scene.PROTOCOLS))
        sizes = m.get("sizes")
        if (not isinstance(sizes, list) or not sizes
                or not all(isinstance(L, int) and not isinstance(L, bool) and L >= 2 for L in sizes)):
            raise CampaignError(f"{w}.sizes", sizes, "a non-empty list of integers L >= 2")
        if len(set(sizes)) != len(sizes):
            raise CampaignError(f"{w}.sizes", sizes, "each size at most once")
        params = [None]
        for pname, allowed_kind in (("sigma", "fixed_stress"), ("fraction", "fixed_rate")):
            if pname not in m:
                if kind == allowed_kind == "fixed_stress":
                    raise CampaignError(f"{w}.sigma", None, "a list of Sigma values (a fixed_stress member needs it)")
                continue
            if kind != allowed_kind:
                raise CampaignError(f"{w}.{pname}", m[pname], f"only for protocol = \"{allowed_kind}\" members")
            vals = m[pname]
            if (not isinstance(vals, list) or not vals
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)):
                raise CampaignError(f"{w}.{pname}", vals, "a non-empty list of numbers")
            if len(set(map(float, vals))) != len(vals):
                raise CampaignError(f"{w}.{pname}", vals, "each value at most once")
            params = [(pname, float(v)) for v in vals]
        per = {}
        for key, integer in (("realisations", True), ("warmup_strain", False), ("strain", False)):
            if key not in m:
                raise CampaignError(f"{w}.{key}", None, "required (a value per size: " +
                                    ("an integer or a table keyed by L)" if integer else
                                     "a number, a table keyed by L or a rule in L)"))
            per[key] = _per_size(f"{w}.{key}", m[key], sizes, integer)
        over = m.get("scene", {})
        if not isinstance(over, dict):
            raise CampaignError(f"{w}.scene", over, "a scene table (lattice, model, protocol, ...)")
        _refuse_owned(f"{w}.scene", over)
        tmpl = _merge(base, over)
        for L in sizes:
            for prm in params:
                sd = _merge(tmpl, {"lattice": {"L": L}, "protocol": {"kind": kind},
                                   "run": {"realisations": per["realisations"][L],
                                           "warmup_strain": per["warmup_strain"][L], "strain": per["strain"][L]}})
                if prm is not None:
                    sd = _merge(sd, {"protocol": {prm[0]: prm[1]}})
                at = f"{w} (L={L}" + (f", {prm[0]}={prm[1]:g}" if prm else "") + ")"
                try:
                    scene = _scene.scene_from_dict(sd)
                except _scene.SceneError as exc:
                    raise CampaignError(f"{at}: {exc.field}", exc.value, exc.allowed) from None
                out = f"{mname}_L{L}" + (f"_{prm[0]}{_num_name(prm[1])}" if prm else "") + ".h5"
                if out in outputs:
                    raise CampaignError(f"{w}.name", mname, f"output names must be distinct ({out} twice)")
                outputs.add(out)
                runs.append(Run(mname, i, L, prm, scene, out))
    desc = head.get("description", "")
    return Campaign(name, path, desc if isinstance(desc, str) else str(desc), runs)


def load(path) -> Campaign:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise CampaignError("campaign file", str(p), f"a readable file ({exc.strerror})") from None
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError("campaign file", str(p), f"valid TOML ({exc})") from None
    return parse(d, p)


# ---------------------------------------------------------------- status and log
def status(run: Run, directory: Path) -> str:
    """done | partial (k/R realisations checkpointed) | to do | mismatch (the output holds another scene)."""
    from . import restart
    out = directory / run.output
    if out.exists():
        return "done" if not output_mismatch(run, out) else "mismatch"
    ck = restart.default_dir(out)
    if restart.Checkpoint.exists(ck):
        try:
            st = restart.Checkpoint.resume(ck, run.scene).status()
        except restart.CheckpointError:
            return "mismatch"
        return f"partial ({len(st['done'])}/{run.scene.run.realisations} done, {len(st['partial'])} in progress)"
    return "to do"


def output_mismatch(run: Run, out: Path) -> list[str]:
    """Differences between the scene in an existing output and the run's (empty: the same run)."""
    from . import restart, store
    try:
        res = store.read_results(out)
    except store.ResultsError as exc:
        return [str(exc)]
    return restart.scene_differences(res["scene"], run.scene)


def read_log(directory: Path) -> dict:
    p = directory / LOG_NAME
    if p.exists():
        try:
            d = json.loads(p.read_text())
            if isinstance(d, dict) and isinstance(d.get("runs"), dict):
                return d
        except (OSError, ValueError):
            pass
    return {"runs": {}}


def write_log(directory: Path, data: dict) -> None:
    p = directory / LOG_NAME
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
    os.replace(tmp, p)


def _close_killed_sessions(entry: dict, ckdir: Path) -> None:
    """A session still 'running' when a new one starts was killed: bound its wall time by its last checkpoint."""
    for s in entry.get("sessions", []):
        if s.get("outcome") == "running":
            s["outcome"] = "killed"
            last = max((f.stat().st_mtime for f in ckdir.glob("*")), default=None) if ckdir.exists() else None
            if last is not None and last >= s["start_epoch"]:
                s["wall"] = last - s["start_epoch"]
                s["core_hours"] = s["wall"] * s["ranks"] / 3600.0
                s["note"] = "killed; wall time up to its last checkpoint"
            else:
                s["note"] = "killed; wall time unknown"


def session_state(s: dict) -> str:
    """A logged session's outcome; one still logged 'running' is 'running' while its root process lives
    (on this host), and 'killed' once it does not (a kill leaves no chance to log it)."""
    if s.get("outcome") != "running":
        return s.get("outcome", "unknown")
    if s.get("host") != socket.gethostname() or "pid" not in s:
        return "running elsewhere, or killed" if "host" in s else "killed"
    try:
        os.kill(int(s["pid"]), 0)
    except ProcessLookupError:
        return "killed"
    except PermissionError:  # alive, another user's
        pass
    return "running"


def actual_core_hours(entry: dict) -> float:
    return sum(s.get("core_hours", 0.0) or 0.0 for s in entry.get("sessions", []))


def output_core_hours(entry: dict, res: dict | None) -> float:
    """What one output cost: its logged sessions; for an output with none (run by the job scripts, or
    merged from chunks run elsewhere) its realisations' engine wall times from the results file ``res``
    (a lower bound: start-up and writing are not in them); 0 when neither is known."""
    if entry.get("sessions") or res is None:
        return actual_core_hours(entry)
    return float(res["realisations"]["wall_time"].sum()) / 3600


# ---------------------------------------------------------------- run
class MismatchError(ValueError):
    pass


def run_campaign(camp: Campaign, directory: Path, comm, checkpoint_interval: float = 60.0, log=None,
                 max_L: int | None = None) -> None:
    """Run every run not yet done, members in file order, each with all ranks of ``comm``.

    ``max_L``: only the runs with L <= max_L (the cheap part first; a later call without it does the rest).

    Raises MismatchError (before any work) when an output or checkpoint holds another scene, and
    ensemble.Interrupted when a signal stopped the run (the checkpoint is kept)."""
    from . import ensemble, restart
    root = comm.rank == 0
    plan = None
    if root:
        try:
            directory.mkdir(parents=True, exist_ok=True)
            plan = []
            for r in camp.runs:
                st = status(r, directory)
                if st == "mismatch":
                    out = directory / r.output
                    why = output_mismatch(r, out) if out.exists() else ["its checkpoint belongs to another scene"]
                    raise MismatchError(f"{out}: holds another scene than the campaign's run {r.label} "
                                        f"({'; '.join(why[:3])}); move it away or fix the campaign file")
                plan.append(st)
            plan = ("ok", plan)
        except (MismatchError, OSError) as exc:
            plan = ("error", str(exc))
    plan = comm.bcast(plan, root=0)
    if plan[0] != "ok":
        raise MismatchError(plan[1])
    for r, st in zip(camp.runs, plan[1]):
        out = directory / r.output
        if st == "done":
            if root and log:
                log(f"{r.label}: {out.name} done, skipped")
            continue
        if max_L is not None and r.scene.lattice.L > max_L:
            if root and log:
                log(f"{r.label}: held back (L > --max-L {max_L})")
            continue
        ckdir = restart.default_dir(out)
        resume = comm.bcast(restart.Checkpoint.exists(ckdir) if root else None, root=0)
        start = time.time()
        if root:
            data = read_log(directory)
            entry = data["runs"].setdefault(r.output, {"member": r.member, "label": r.label, "sessions": []})
            _close_killed_sessions(entry, ckdir)
            entry["sessions"].append({"start": _iso(start), "start_epoch": start, "ranks": comm.size,
                                      "outcome": "running", "resumed": bool(resume),
                                      "host": socket.gethostname(), "pid": os.getpid()})
            write_log(directory, data)
            if log:
                log(f"{r.label}: {'resuming' if resume else 'running'} -> {out}")
        outcome = "failed"
        try:
            ensemble.run_to_file(r.scene, out, comm, restart=resume, checkpoint_interval=checkpoint_interval,
                                 meta={"scene_source": f"campaign {camp.name}: {r.label}"})
            outcome = "done"
        except ensemble.Interrupted:
            outcome = "interrupted"
            raise
        finally:
            if root:
                wall = time.time() - start
                data = read_log(directory)
                s = data["runs"][r.output]["sessions"][-1]
                s.update(outcome=outcome, wall=wall, core_hours=wall * comm.size / 3600.0)
                write_log(directory, data)


def _iso(t: float) -> str:
    return datetime.datetime.fromtimestamp(t).astimezone().isoformat(timespec="seconds")


# ---------------------------------------------------------------- plan
def families(camp: Campaign) -> dict:
    """(member, param) -> [runs]: runs that differ only in L share a cost model."""
    fam = {}
    for r in camp.runs:
        fam.setdefault((r.member, r.param), []).append(r)
    return fam


def estimates(camp: Campaign, cache, force: bool = False, log=None) -> dict:
    """output -> {'events', 'core_hours', 'measured'} from the calibrated cost model."""
    from . import cost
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
    from .cost import format_hours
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


# ---------------------------------------------------------------- report
def report_rows(camp: Campaign, directory: Path, est: dict) -> list[dict]:
    """Per member: estimated and actual core-hours, and, over its finished runs, that ratio split in two:
    ``events_over_estimate`` (the recorded events in the files against the model's events for the recorded
    strain: the model's physics) and ``time_per_event_over_estimate`` (the rest: the machine's load, the
    extrapolation of the per-event cost in N, and the kicks per event, which the short calibration runs,
    close to their initial state, represent worst). A cluster user reads which of the two to correct."""
    from . import store
    data = read_log(directory)
    per = {}
    for r in camp.runs:
        m = per.setdefault(r.member, {"member": r.member, "runs": 0, "done": 0, "estimate_core_hours": 0.0,
                                      "actual_core_hours": 0.0, "sessions": 0, "killed_sessions": 0,
                                      "running_sessions": 0,
                                      "_finished": dict.fromkeys(("events_estimate", "events", "hours_estimate",
                                                                  "hours"), 0.0)})
        m["runs"] += 1
        m["estimate_core_hours"] += est[r.output]["core_hours"]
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
    from .cost import format_hours
    ratio = lambda x: f"{x:.2f}" if x is not None else "-"  # noqa: E731
    head = ("member", "runs done", "estimated", "actual", "actual/est.", "events act./est.",
            "time/event act./est.", "sessions")
    body = [(m["member"], f"{m['done']}/{m['runs']}", format_hours(m["estimate_core_hours"]),
             format_hours(m["actual_core_hours"]), ratio(m["actual_over_estimate"]),
             ratio(m["events_over_estimate"]), ratio(m["time_per_event_over_estimate"]),
             str(m["sessions"]) + (f" ({m['killed_sessions']} killed)" if m["killed_sessions"] else "")
             + (f" ({m['running_sessions']} running)" if m["running_sessions"] else ""))
            for m in rows]
    w = [max(len(x) for x in col) for col in zip(head, *body)]
    fmt = lambda t: "  ".join(x.ljust(n) for x, n in zip(t, w)).rstrip()  # noqa: E731
    return "\n".join([fmt(head), fmt(tuple("-" * n for n in w))] + [fmt(b) for b in body]) + "\n"


# ---------------------------------------------------------------- jobs
SCHEDULERS = ("slurm", "pbs")


def chunks(realisations: int, size: int) -> list[tuple[int, int]]:
    """(first index, count) of each chunk; one chunk when size <= 0 or the run is small enough."""
    if size <= 0 or realisations <= size:
        return [(0, realisations)]
    return [(k, min(size, realisations - k)) for k in range(0, realisations, size)]


def chunk_output(run: Run, first: int, count: int) -> str:
    return f"chunks/{run.stem}.r{first:06d}-{first + count - 1:06d}.h5"


def job_tasks(camp: Campaign, chunk: int) -> tuple[list[dict], list[dict]]:
    """(array tasks, merges): a task runs one run or one chunk; a merge joins a chunked run's parts."""
    tasks, merges = [], []
    for r in camp.runs:
        parts = chunks(r.scene.run.realisations, chunk)
        scene_file = f"scenes/{r.stem}.toml"
        if len(parts) == 1:
            tasks.append({"run": r, "scene": scene_file, "output": r.output, "sets": []})
            continue
        outs = []
        for first, count in parts:
            o = chunk_output(r, first, count)
            outs.append(o)
            tasks.append({"run": r, "scene": scene_file, "output": o,
                          "sets": [f"run.first_realisation={first}", f"run.realisations={count}"]})
        merges.append({"run": r, "parts": outs, "output": r.output})
    return tasks, merges


def _q(s: str) -> str:
    import shlex
    return shlex.quote(s)


def write_jobs(camp: Campaign, directory: Path, scheduler: str, ntasks: int, walltime: str, chunk: int,
               python: str = "python") -> list[Path]:
    """Write DIR/scenes/*.toml, DIR/jobs/{array,merge}.<scheduler>.sh and DIR/jobs/submit_<scheduler>.sh."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "scenes").mkdir(exist_ok=True)
    (directory / "jobs").mkdir(exist_ok=True)
    tasks, merges = job_tasks(camp, chunk)
    if any(t["sets"] for t in tasks):
        (directory / "chunks").mkdir(exist_ok=True)
    written = []
    for r in camp.runs:
        p = directory / "scenes" / f"{r.stem}.toml"
        p.write_text(f"# campaign {camp.name}: {r.label}\n" + r.scene.to_toml())
    slurm = scheduler == "slurm"
    launch = "srun --kill-on-bad-exit=1" if slurm else "mpiexec"
    cases = []
    for i, t in enumerate(tasks):
        sets = "".join(f" --set {s}" for s in t["sets"])
        cases.append(f"  {i}) SCENE={_q(t['scene'])}; OUT={_q(t['output'])}; SETS={_q(sets.strip())} ;;"
                     f"  # {t['run'].label}"
                     + (f", realisations {t['sets'][0].split('=')[1]}..+{t['sets'][1].split('=')[1]}" if t["sets"]
                        else ""))
    n = len(tasks)
    if slurm:
        head = ["#!/bin/bash",
                f"# campaign {camp.name}: one array task per run (or chunk of realisations), {n} tasks.",
                "# Signals as jobs/slurm_ensemble.sh: SIGUSR1 to every rank 5 minutes before the limit (checkpoint,",
                "# go on), SIGTERM at the limit (checkpoint, exit 3). Resubmit this script: finished outputs are",
                "# skipped, interrupted ones resume from OUT.checkpoint with --restart.",
                f"#SBATCH --job-name=epm-{camp.name}",
                f"#SBATCH --array=0-{n - 1}",
                f"#SBATCH --ntasks={ntasks}",
                f"#SBATCH --time={walltime}",
                "#SBATCH --signal=USR1@300",
                "#SBATCH --output=jobs/epm-%A_%a.log",
                "set -euo pipefail",
                'cd "${SLURM_SUBMIT_DIR:-.}"',
                "TASK=${SLURM_ARRAY_TASK_ID:?not an array task}"]
    else:
        head = ["#!/bin/bash",
                f"# campaign {camp.name}: one array task per run (or chunk of realisations), {n} tasks (PBS Pro -J;",
                "# Torque: qsub -t and PBS_ARRAYID). As jobs/pbs_ensemble.sh: SIGTERM at the walltime (checkpoint,",
                "# exit 3), periodic checkpoints bound what the later SIGKILL loses. Resubmit: finished outputs are",
                "# skipped, interrupted ones resume from OUT.checkpoint with --restart.",
                f"#PBS -N epm-{camp.name}",
                f"#PBS -J 0-{n - 1}",
                f"#PBS -l select=1:ncpus={ntasks}:mpiprocs={ntasks}",
                f"#PBS -l walltime={walltime}",
                "set -euo pipefail",
                'cd "${PBS_O_WORKDIR:-.}"',
                "TASK=${PBS_ARRAY_INDEX:-${PBS_ARRAYID:?not an array task}}"]
    body = head + [
        "# the campaign directory: outputs, scenes/ and chunks/ are relative to it",
        f"cd {_q(str(directory.resolve()))}",
        "export NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR:-$PWD/.numba_cache}",
        'case "$TASK" in'] + cases + [
        '  *) echo "no task $TASK" >&2; exit 2 ;;',
        "esac",
        'if [ -e "$OUT" ]; then echo "$OUT exists: task $TASK done"; exit 0; fi',
        'RESTART=""',
        '[ -e "$OUT.checkpoint/info.json" ] && RESTART="--restart"',
        f'{launch} {python} -m epm_mpi run "$SCENE" -o "$OUT" --quiet --checkpoint-interval 600 $RESTART $SETS "$@"',
        ""]
    arr = directory / "jobs" / f"array.{scheduler}.sh"
    arr.write_text("\n".join(body))
    written.append(arr)
    if merges:
        if slurm:
            mhead = ["#!/bin/bash", f"# campaign {camp.name}: merge the chunks of chunked runs (after the array job)",
                     f"#SBATCH --job-name=epm-{camp.name}-merge", "#SBATCH --ntasks=1", "#SBATCH --time=01:00:00",
                     "#SBATCH --output=jobs/epm-merge-%j.log", "set -euo pipefail"]
        else:
            mhead = ["#!/bin/bash", f"# campaign {camp.name}: merge the chunks of chunked runs (after the array job)",
                     f"#PBS -N epm-{camp.name}-merge", "#PBS -l select=1:ncpus=1", "#PBS -l walltime=01:00:00",
                     "set -euo pipefail"]
        mbody = mhead + [f"cd {_q(str(directory.resolve()))}"]
        for m in merges:
            parts = " ".join(_q(p) for p in m["parts"])
            mbody.append(f"[ -e {_q(m['output'])} ] || {python} -m epm_mpi merge {parts} -o {_q(m['output'])}")
        mbody.append("")
        mp = directory / "jobs" / f"merge.{scheduler}.sh"
        mp.write_text("\n".join(mbody))
        written.append(mp)
    if slurm:
        sub = ["#!/bin/bash", "set -euo pipefail", f"cd {_q(str(directory.resolve()))}",
               f"jid=$(sbatch --parsable jobs/array.{scheduler}.sh)", 'echo "array job $jid"']
        if merges:
            sub += [f"sbatch --dependency=afterok:$jid jobs/merge.{scheduler}.sh"]
    else:
        sub = ["#!/bin/bash", "set -euo pipefail", f"cd {_q(str(directory.resolve()))}",
               f"jid=$(qsub jobs/array.{scheduler}.sh)", 'echo "array job $jid"']
        if merges:
            sub += [f"qsub -W depend=afterok:$jid jobs/merge.{scheduler}.sh"]
    sp = directory / "jobs" / f"submit_{scheduler}.sh"
    sp.write_text("\n".join(sub) + "\n")
    written.append(sp)
    for p in written:
        p.chmod(0o755)
    return written


# ---------------------------------------------------------------- fit
def finished_outputs(camp: Campaign, directory: Path) -> list[tuple[Run, Path]]:
    return [(r, directory / r.output) for r in camp.runs if (directory / r.output).exists()]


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
    from .analysis.stationarity import check, stationarity_warnings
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
        out.append({"member": m, "outputs": n, "checked": n - unchecked, "verdict": verdict, "warnings": ws})
    return out


def drop_smallest(camp: Campaign, results: dict) -> list[dict]:
    """The results without each member's smallest size (every Sigma / fraction of that size)."""
    smallest = {}
    for r in camp.runs:
        if r.output in results:
            smallest[r.member] = min(smallest.get(r.member, r.L), r.L)
    return [results[r.output] for r in camp.runs if r.output in results and r.L != smallest[r.member]]


def attach_core_hours(rows: list[dict], camp: Campaign, directory: Path, results: dict) -> None:
    """Each table row's ``core_hours``: what the files behind it cost, from the campaign log.

    A per-file row (tau, theta from P(x) at one L and Sigma) costs its file; beta costs every flow file;
    every other row (fits against L, collapses, moment ratios) costs the files of the members whose protocol
    feeds the signal estimates (registry ``analysis_role = signal``). Each output costs
    :func:`output_core_hours`, so a chunked campaign still has a cost."""
    runs = {r.output: r for r in camp.runs if r.output in results}
    log = read_log(directory)["runs"]
    cost = {o: output_core_hours(log.get(o, {}), results[o]) for o in runs}

    def total(pick) -> float | None:
        c = [cost[o] for o, r in runs.items() if pick(r)]
        return None if not c or None in c else sum(c)

    for row in rows:
        m = re.search(r"L=(\d+) Sigma=([0-9.eE+-]+)", row["sizes"])
        if m and _is_per_size(row["extra"], row["sizes"]):
            L, sig = int(m.group(1)), float(m.group(2))
            row["core_hours"] = total(lambda r: r.L == L and _role(r) == "avalanches_at_sigma"
                                      and "flow" not in r.scene.record
                                      and math.isclose(r.scene.protocol.sigma, sig, rel_tol=1e-9))
        elif row["name"] == "beta":
            row["core_hours"] = total(lambda r: "flow" in r.scene.record)
        else:
            row["core_hours"] = total(lambda r: _role(r) == "signal")


def _role(r: Run) -> str:
    return registry.protocol(r.scene.protocol.kind).analysis_role


def _quality(row: dict) -> str:
    g = row.get("gof") or {}
    if not g or g.get("value") is None:
        return "-"
    return f"{g['statistic']} = {g['value']:.3g}" + (f", CI x{g['scale']:.3g}" if g.get("scale", 1.0) > 1 else "")


def format_fit_markdown(name: str, parts: list[dict]) -> str:
    out = [f"# campaign {name}: exponent table", ""]
    for p in parts:
        out += [f"## {p['d']}D", "", "| quantity | value | 95% CI | ± | fit quality | drift | drift from | window | "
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
            out += [f"  - {w}" for w in s["warnings"]]
        for title, key in (("Warnings", "warnings"), ("Errors", "errors")):
            if p["fit"][key]:
                out += ["", f"**{title}**", ""] + [f"- {w}" for w in p["fit"][key]]
        out.append("")
    return "\n".join(out)


def format_fit_text(name: str, parts: list[dict]) -> str:
    out = [f"campaign {name}"]
    for p in parts:
        out.append(f"\n{p['d']}D ({len(p['fit']['files'])} files)")
        head = ("quantity", "value", "CI", "drift", "drift from", "data")
        f = lambda v: "-" if v is None else f"{v:.4g}"  # noqa: E731
        body = [(r["name"] + (f" ({r['extra']['form']})" if r["extra"].get("form") else ""), f(r["value"]),
                 f"[{f(r['ci'][0])}, {f(r['ci'][1])}]", f(r["drift"]), r["drift_from"], r["sizes"])
                for r in p["table"]]
        w = [max(len(x) for x in col) for col in zip(head, *body)]
        fmt = lambda t: "  ".join(x.ljust(n) for x, n in zip(t, w)).rstrip()  # noqa: E731
        out += [fmt(head), fmt(tuple("-" * n for n in w))] + [fmt(b) for b in body]
        out.append("stationarity:")
        for s in p["stationarity"]:
            out.append(f"  {s['member']}: {s['verdict']}" + "".join(f"\n    - {w}" for w in s["warnings"]))
    return "\n".join(out) + "\n"
