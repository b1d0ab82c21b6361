"""``campaign run`` and its log: :func:`run_campaign` runs every run not yet done, members in file order,
each with every rank (what is done: :mod:`.status`);
``DIR/campaign_log.json`` (:func:`read_log`, :func:`write_log`, :func:`session_state`) records wall time and
core-hours per run session, and :func:`output_core_hours` says what one output cost."""
from __future__ import annotations

import datetime
import json
import os
import socket
import time
from pathlib import Path

from .spec import EQUILIBRATION_DIR, Campaign, CampaignError, Run
from .status import output_mismatch, status

LOG_NAME = "campaign_log.json"


# ---------------------------------------------------------------- the log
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


def _resolve(camp: Campaign, directory: Path, comm, log=None) -> Campaign:
    """``sigma_c.resolve`` on the root (it reads and fits the files, and writes the record), its values
    broadcast so that every rank resolves alike; a CampaignError is raised on every rank."""
    from . import sigma_c
    if not camp.waiting:
        return camp
    got = None
    if comm.rank == 0:
        try:
            got = ("ok", sigma_c.values(camp, directory, log=log))
        except CampaignError as exc:
            got = ("error", (exc.field, exc.value, exc.allowed))
    got = comm.bcast(got, root=0)
    if got[0] != "ok":
        raise CampaignError(*got[1])
    return sigma_c.apply(camp, got[1])


def run_campaign(camp: Campaign, directory: Path, comm, checkpoint_interval: float = 60.0, log=None,
                 max_L: int | None = None) -> Campaign:
    """Run every run not yet done, members in file order, each with all ranks of ``comm``.

    Runs whose Sigma is relative to a Sigma_c still to be fitted (``camp.waiting``) run last: once the
    extremal member they take it from is done, Sigma_c is fitted (``sigma_c.resolve``, recorded in
    DIR/sigma_c.json) and they run. Returns the campaign as resolved at the end (its ``waiting``: what is
    still held back, e.g. by ``max_L``).

    ``max_L``: only the runs with L <= max_L (the cheap part first; a later call without it does the rest).

    Raises MismatchError (before any work; for the runs resolved after the fit, before any of theirs) when an
    output or checkpoint holds another scene, CampaignError when Sigma_c cannot be fitted or its record does
    not match the outputs, and ensemble.Interrupted when a signal stopped the run (the checkpoint is kept)."""
    root = comm.rank == 0
    camp = _resolve(camp, directory, comm, log)
    _run_runs(camp, camp.runs, directory, comm, checkpoint_interval, log, max_L)
    if camp.waiting:
        done = {r.output for r in camp.runs}
        camp = _resolve(camp, directory, comm, log)
        new = [r for r in camp.runs if r.output not in done]
        if new:
            _run_runs(camp, new, directory, comm, checkpoint_interval, log, max_L)
        if root and log:
            for r in camp.waiting:
                log(f"{r.label}: held back, waiting for Sigma_c (extremal member {r.sigma_from} not done)")
    return camp


def _run_runs(camp: Campaign, runs: list, directory: Path, comm, checkpoint_interval: float, log,
              max_L: int | None) -> None:
    from .. import ensemble, restart
    root = comm.rank == 0
    plan = None
    if root:
        try:
            directory.mkdir(parents=True, exist_ok=True)
            plan = []
            for r in runs:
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
    todo = [r for r, st in zip(runs, plan[1]) if st == "to do (equilibration first)"
            and (max_L is None or r.scene.lattice.L <= max_L)]
    if todo:
        run_equilibrations(camp, directory, todo, comm, log, checkpoint_interval)
    for r, st in zip(runs, plan[1]):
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
            ensemble.run_to_file(r.resolved_scene(directory), out, comm, restart=resume,
                                 checkpoint_interval=checkpoint_interval,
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


def run_equilibrations(camp: Campaign, directory: Path, runs: list[Run], comm, log=None,
                       checkpoint_interval: float = 300.0) -> None:
    """Equilibrate the state of each of ``runs`` (one realisation each: rank k takes runs k, k + size, ...,
    so they run side by side), then log every one (root) as a session of one rank. Each saves its progress
    every ``checkpoint_interval`` seconds and on SIGTERM/SIGINT beside its state file
    (``branching.checkpoint_path``), and a later call resumes it; a stopped one is logged as an interrupted
    session, and ensemble.Interrupted is raised on every rank once all have saved.

    A run whose equilibration starts tiled from L/2 (``Run.tile_from``) waits for that state: the runs go in
    waves, each holding the runs whose sources exist or were made by an earlier wave."""
    if comm.rank == 0:
        (directory / runs[0].state_file).parent.mkdir(parents=True, exist_ok=True)
        if log:  # the equilibrations are a campaign's first compile
            from .. import jit
            msg = jit.notice()
            if msg:
                log(msg)
    comm.barrier()
    for wave in equilibration_waves(with_tiling_sources(camp, directory, runs)):
        _equilibration_wave(wave, directory, comm, log, checkpoint_interval)


def equilibration_waves(runs: list[Run]) -> list[list[Run]]:
    """``runs`` (from :func:`with_tiling_sources`) in waves: a run whose tiled start needs the state of another
    of them goes in a later wave than that run. ``campaign run`` runs the waves in order, and so do the job
    scripts of ``campaign jobs`` (one equilibration array per wave, each after the one before)."""
    pending, waves = list(runs), []
    while pending:
        todo = {r.state_file for r in pending}
        wave = [r for r in pending if r.tile_from is None or r.tile_from not in todo]
        if not wave:
            raise CampaignError("members[].equilibration.start", "tiled",
                                f"sources that can be made first; {pending[0].label} waits for {pending[0].tile_from}")
        pending = [r for r in pending if r not in wave]
        waves.append(wave)
    return waves


def with_tiling_sources(camp: Campaign, directory: Path, runs: list[Run]) -> list[Run]:
    """``runs`` and the equilibrations their tiled starts need made again: a source (the state of L/2) that
    is neither on disk nor among ``runs`` (its output is done but state files are not kept) is equilibrated
    again under another name, ``<its name>.source.state.h5`` (beside it; its output keeps the digest of the
    state it was branched from, which the remade one need not have), and the run tiles that instead."""
    import dataclasses
    by_state = {r.state_file: r for r in camp.runs if r.branched}
    out = list(runs)
    i = 0
    while i < len(out):
        r = out[i]
        made = {x.state_file for x in out}
        if r.tile_from is not None and r.tile_from not in made and not (directory / r.tile_from).exists():
            src = by_state.get(r.tile_from)
            if src is None:
                raise CampaignError("members[].equilibration.start", "tiled",
                                    f"a source state for {r.label}: nothing in the campaign makes {r.tile_from}")
            alt = src.remade_state_file
            if alt not in made:
                out.append(dataclasses.replace(src, state_as=alt))
            out[i] = dataclasses.replace(r, tile_from=alt)
        i += 1
    return out


def _equilibration_wave(runs: list[Run], directory: Path, comm, log, checkpoint_interval: float) -> None:
    from .. import branching, ensemble
    done = []
    stopped = 0
    sig = ensemble._Signals().install()
    try:
        for r in runs[comm.rank::comm.size]:
            ck = branching.EquilibrationCheckpoint(branching.checkpoint_path(directory / r.state_file))
            resume = ck.exists()
            if log:
                log(f"{r.label}: {'resuming the equilibration' if resume else 'equilibrating'} (rank {comm.rank}) "
                    f"-> {directory / r.state_file}")
            start = time.time()
            entry = {"state": r.state_file, "label": r.label, "start": _iso(start), "start_epoch": start,
                     "resumed": resume, "tiled_from": r.tile_from, "remade_source": r.state_as is not None}
            try:
                tiled = (branching.tiled_start(directory / r.tile_from, r.equilibration_scene)
                         if r.tile_from is not None else None)
                real, record = branching.equilibrate(r.equilibration_scene, r.rule, checkpoint=ck, resume=resume,
                                                     stop=lambda: bool(sig.stop), save_every=checkpoint_interval,
                                                     start=tiled)
                branching.write_state(directory / r.state_file, r.equilibration_scene, real, record)
                ck.discard()
            except branching.Stopped as exc:
                stopped = sig.stop or 15
                done.append({**entry, "outcome": "interrupted", "wall": time.time() - start, "strain": exc.strain})
                if log:
                    log(f"{r.label}: {exc}")
                break
            except Exception as exc:
                if comm.size > 1:  # the other ranks would wait for ever in the gather below
                    import logging
                    logging.getLogger("epm_mpi").critical("rank %d: the equilibration of %s failed, aborting the "
                                                          "job: %s: %s", comm.rank, r.label, type(exc).__name__, exc)
                    comm.abort(1)
                raise
            done.append({**entry, "outcome": "done", "wall": time.time() - start,
                         "stationary": record["stationary"], "strain": record["strain"]})
            if log:
                log(f"{r.label}: {'stationary' if record['stationary'] else 'NOT stationary'} after strain "
                    f"{record['strain']:.4g} ({done[-1]['wall']:.0f} s this session)")
    finally:
        sig.restore()
    parts = comm.gather(done, root=0)
    if comm.rank == 0:
        data = read_log(directory)
        for d in (x for p in parts for x in p):
            entry = data["runs"].setdefault(d["state"], {"member": "equilibration", "label": d["label"],
                                                         "sessions": []})
            if d["remade_source"]:  # made for the run that tiles it, which pays for it (equilibration_core_hours)
                entry["remade_source"] = True
            session = {"start": d["start"], "start_epoch": d["start_epoch"], "ranks": 1, "outcome": d["outcome"],
                       "resumed": d["resumed"], "wall": d["wall"], "core_hours": d["wall"] / 3600.0,
                       "host": socket.gethostname(), "strain": d["strain"]}
            if d["tiled_from"] is not None:
                session["tiled_from"] = d["tiled_from"]
            if "stationary" in d:
                session["stationary"] = d["stationary"]
            entry["sessions"].append(session)
        write_log(directory, data)
    stopped = comm.allreduce_max(stopped)
    if stopped:
        raise ensemble.Interrupted(stopped, f"{directory / EQUILIBRATION_DIR} (beside each state file)")
    comm.barrier()


def equilibration_core_hours(run: Run, directory: Path) -> float | None:
    """What a branched run's equilibration cost: its logged sessions, else the wall time in its state file; and,
    when it started tiled from a source made again for it (:func:`with_tiling_sources`: a source no output
    pays for), what that source cost, with the sources it needed in turn (from the log)."""
    runs = read_log(directory)["runs"]
    own = _state_core_hours(run.state_file, runs, directory)
    return None if own is None else own + _remade_sources_core_hours(run.state_file, runs)


def _state_core_hours(state_file: str, runs: dict, directory: Path) -> float | None:
    from .. import store
    entry = runs.get(state_file, {})
    if entry.get("sessions"):
        return actual_core_hours(entry)
    try:
        return float(store.read_state_file(directory / state_file)["record"]["wall"]) / 3600.0
    except (store.StateFileError, KeyError, TypeError, ValueError):
        return None


def _remade_sources_core_hours(state_file: str, runs: dict, seen: frozenset = frozenset()) -> float:
    """The logged cost of the remade sources the equilibration of ``state_file`` tiled (its sessions name them),
    and of theirs. A source made again twice under one name (state files dropped twice) counts both makes."""
    seen = seen | {state_file}
    srcs = sorted({s["tiled_from"] for s in runs.get(state_file, {}).get("sessions", []) if s.get("tiled_from")})
    return sum(actual_core_hours(runs[src]) + _remade_sources_core_hours(src, runs, seen)
               for src in srcs if src not in seen and runs.get(src, {}).get("remade_source"))


def _iso(t: float) -> str:
    return datetime.datetime.fromtimestamp(t).astimezone().isoformat(timespec="seconds")
