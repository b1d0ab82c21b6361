"""Checkpoints: a run killed (SIGKILL) or stopped (SIGTERM) and restarted gives the results of one never interrupted."""
from __future__ import annotations

import signal
import tomllib
from pathlib import Path

import numpy as np
import pytest

from epm_mpi import restart, store
from epm_mpi.protocols import Realisation, run_realisation
from epm_mpi.scene import scene_from_dict

from mpi_helpers import compare_results, kill_group, needs_mpirun, run, start, wait_for

# About 1 s per realisation, engine chunks of ~10 ms: many checkpoint opportunities.
LONG = """
[lattice]
d = 2
L = 16
[protocol]
kind = "extremal"
[run]
realisations = 4
seed = 11
warmup_strain = 5.0
strain = 6000.0
blocks = 5
[observables]
record = ["S", "T", "signal", "px"]
px_interval = 50.0
[engine]
chunk_events = 20000
"""


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run."""
    d = tmp_path_factory.mktemp("ref")
    (d / "long.toml").write_text(LONG)
    p = run(["run", d / "long.toml", "-o", d / "ref.h5", "-q"], cwd=d)
    assert p.returncode == 0, p.stderr
    return store.read_results(d / "ref.h5")


def _scene_file(tmp_path):
    f = tmp_path / "long.toml"
    f.write_text(LONG)
    return f


def _files(ck, pattern):
    return sorted(ck.glob(pattern)) if ck.exists() else []


def _unfinished(ck) -> bool:
    """A realisation done and another one's partial state on disk."""
    if not ck.exists():
        return False
    st = restart.Checkpoint(ck, None).status()
    return bool(st["done"]) and bool(set(st["partial"]) - set(st["done"]))


def test_state_round_trip_through_a_checkpoint_file(tmp_path):
    sc = scene_from_dict(tomllib.loads(LONG), ["run.strain=200", "engine.chunk_events=5000",
                                               "observables.record=S,T,signal,px,avalanches"])
    ref = run_realisation(sc, 2)
    ck = restart.Checkpoint.create(tmp_path / "ck", sc)
    r = Realisation(sc, 2)
    for _ in range(7):
        r.advance()
    ck.save_state(2, r.get_state())
    r2 = Realisation.from_state(sc, 2, ck.load_state(2))
    got = r2.run().to_dict()
    for k in ref:
        a, b = (ref[k][:2], got[k][:2]) if k == "totals" else (ref[k], got[k])
        assert np.array_equal(a, b, equal_nan=True), k
    ck.save_done(2, got)
    assert ck.load_state(2) is None and ck.status() == {"done": [2], "partial": []}


def test_resume_refuses_another_scene(tmp_path):
    sc = scene_from_dict(tomllib.loads(LONG))
    restart.Checkpoint.create(tmp_path / "ck", sc)
    other = scene_from_dict(tomllib.loads(LONG), ["run.strain=5"])
    with pytest.raises(restart.CheckpointError, match=r"run\.strain"):
        restart.Checkpoint.resume(tmp_path / "ck", other)
    restart.Checkpoint.resume(tmp_path / "ck", sc)  # the same scene is fine
    (tmp_path / "notours").mkdir()
    (tmp_path / "notours" / "x").write_text("x")
    with pytest.raises(restart.CheckpointError, match="not an epm_mpi checkpoint"):
        restart.Checkpoint.discard(tmp_path / "notours")


def test_a_realisation_finishing_is_not_a_partial_one(tmp_path):
    """The kill test's wait condition: done-i beside state-i (save_done between its two steps) is not yet a
    partial realisation; another index's state is."""
    ck = tmp_path / "ck"
    ck.mkdir()
    (ck / "done-000000.npz").write_bytes(b"")
    (ck / "state-000000.npz").write_bytes(b"")
    assert not _unfinished(ck)
    (ck / "state-000001.npz").write_bytes(b"")
    assert _unfinished(ck)


def test_sigkill_then_restart_gives_identical_results(tmp_path, reference):
    f = _scene_file(tmp_path)
    out = tmp_path / "o.h5"
    ck = restart.default_dir(out)
    p = start(["run", f, "-o", out, "-q", "--checkpoint-interval", "0.2"], cwd=tmp_path)
    try:
        # killed in the middle: one realisation finished, the next one partly done. The partial state must be
        # another realisation's: save_done writes done-i before it removes state-i, so for a moment both of
        # one realisation are on disk (seen in CI under load: killed then, the checkpoint held no partial)
        wait_for(lambda: _unfinished(ck), 120, "a finished and a partial realisation in the checkpoint", p)
    finally:
        kill_group(p, signal.SIGKILL)
        p.wait(timeout=30)
    assert p.returncode == -signal.SIGKILL
    assert not out.exists()
    st = restart.Checkpoint(ck, None).status()
    assert st["done"] and st["partial"] and len(st["done"]) < 4
    # without --restart the leftover checkpoint is not silently discarded
    q = run(["run", f, "-o", out, "-q"], cwd=tmp_path)
    assert q.returncode == 2 and "--restart" in q.stderr
    q = run(["run", f, "-o", out, "-q", "--restart"], cwd=tmp_path)
    assert q.returncode == 0, q.stderr
    assert not ck.exists()
    res = store.read_results(out)
    assert not compare_results(reference, res), compare_results(reference, res)


def test_sigterm_checkpoints_exits_3_and_resumes(tmp_path, reference):
    f = _scene_file(tmp_path)
    out = tmp_path / "o.h5"
    ck = restart.default_dir(out)
    p = start(["run", f, "-o", out, "-q", "--checkpoint-interval", "0"], cwd=tmp_path)
    wait_for(lambda: _files(ck, "done-*.npz"), 120, "a finished realisation", p)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 3, err
    assert "SIGTERM" in err and "--restart" in err
    assert "epm_mpi: stopped:" in err and "error" not in err, err  # a stop is no failure: it resumes
    assert _files(ck, "state-*.npz"), "the unfinished realisation was not saved on SIGTERM"
    assert not out.exists()
    # a restart with another scene is refused, naming the setting
    q = run(["run", f, "-o", out, "-q", "--restart", "--set", "run.seed=12"], cwd=tmp_path)
    assert q.returncode == 2 and "run.seed" in q.stderr
    q = run(["run", f, "-o", out, "-q", "--restart"], cwd=tmp_path)
    assert q.returncode == 0, q.stderr
    assert not compare_results(reference, store.read_results(out))


def test_sigusr1_checkpoints_and_goes_on(tmp_path, reference):
    f = _scene_file(tmp_path)
    out = tmp_path / "o.h5"
    ck = restart.default_dir(out)
    p = start(["run", f, "-o", out, "-q", "--checkpoint-interval", "0"], cwd=tmp_path)
    wait_for(lambda: _files(ck, "done-*.npz"), 120, "a finished realisation", p)
    assert not _files(ck, "state-*.npz")
    p.send_signal(signal.SIGUSR1)
    # only the state file counts: a run that ignored the signal would simply finish (and leave none)
    wait_for(lambda: _files(ck, "state-*.npz"), 60, "a checkpoint after SIGUSR1", p)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    assert not compare_results(reference, store.read_results(out))


@needs_mpirun
def test_two_ranks_killed_then_resumed_on_one(tmp_path, reference):
    """SIGKILL of mpirun and both ranks; the checkpoint is by realisation, so one rank can resume it."""
    f = _scene_file(tmp_path)
    out = tmp_path / "o.h5"
    ck = restart.default_dir(out)
    p = start(["run", f, "-o", out, "-q", "--checkpoint-interval", "0.2"], n=2, cwd=tmp_path)
    try:
        wait_for(lambda: len(_files(ck, "state-*.npz")) == 2, 120, "both ranks' partial realisations", p)
    finally:
        kill_group(p, signal.SIGKILL)
        p.wait(timeout=30)
    assert not out.exists()
    q = run(["run", f, "-o", out, "-q", "--restart"], cwd=tmp_path)
    assert q.returncode == 0, q.stderr
    res = store.read_results(out)
    assert res["attrs"]["n_ranks"] == 1
    assert not compare_results(reference, res)


@needs_mpirun
def test_sigterm_to_mpirun_stops_every_rank_then_resume_on_two(tmp_path, reference):
    f = _scene_file(tmp_path)
    out = tmp_path / "o.h5"
    ck = restart.default_dir(out)
    p = start(["run", f, "-o", out, "-q", "--checkpoint-interval", "0"], n=2, cwd=tmp_path)
    wait_for(lambda: ck.exists() and (ck / "info.json").exists(), 120, "the checkpoint directory", p)
    import time
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode != 0 and "SIGTERM" in err, err
    assert not out.exists()
    q = run(["run", f, "-o", out, "-q", "--restart"], n=2, cwd=tmp_path)
    assert q.returncode == 0, q.stderr
    assert not compare_results(reference, store.read_results(out))


@needs_mpirun
@pytest.mark.parametrize("when", ["working", "finished"])
def test_signal_to_one_rank_stops_the_whole_job(tmp_path, reference, when):
    """SIGTERM reaches rank 1 only (while it works, or after its share is done and it waits):
    the job still stops as a whole, checkpointed, without hanging; the restart completes it."""
    import os
    from mpi_helpers import rank_pids
    f = _scene_file(tmp_path)
    out = tmp_path / "o.h5"
    ck = restart.default_dir(out)
    extra = ["--set", "run.realisations=3"] if when == "finished" else []
    p = start(["run", f, "-o", out, "-q", "--checkpoint-interval", "0"] + extra, n=2, cwd=tmp_path)
    try:
        wait_for(lambda: len(rank_pids(p.pid)) == 2, 60, "two ranks", p)
        if when == "working":
            wait_for(lambda: ck.exists() and (ck / "info.json").exists(), 60, "the checkpoint directory", p)
            import time
            time.sleep(1.0)
        else:  # rank 1 owns realisation 1 only; rank 0 still has realisation 2 to do
            wait_for(lambda: (ck / "done-000001.npz").exists() and (ck / "done-000000.npz").exists(), 120,
                     "rank 1 finished", p)
        os.kill(rank_pids(p.pid)[1], signal.SIGTERM)
        _, err = p.communicate(timeout=60)
    finally:
        kill_group(p, signal.SIGKILL)
    assert p.returncode != 0, err
    assert "stopped by SIGTERM" in err, err
    assert not out.exists()
    st = restart.Checkpoint(ck, None).status()
    assert st["partial"], st  # rank 0's unfinished realisation was saved
    q = run(["run", f, "-o", out, "-q", "--restart"] + extra, n=2, cwd=tmp_path)
    assert q.returncode == 0, q.stderr
    res = store.read_results(out)
    if when == "working":
        assert not compare_results(reference, res)
    else:
        assert res["realisations"]["index"].tolist() == [0, 1, 2]


def _task_states(pid) -> list[str]:
    """The state letter (R, S, D, T, t, Z, ...) of every thread of ``pid`` ([] when it is gone)."""
    out = []
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return out
    for t in tasks:
        try:
            out.append((t / "stat").read_text().rsplit(")", 1)[1].split()[0])
        except (OSError, IndexError):
            pass
    return out


def _stopped(pid) -> bool:
    """Every thread of ``pid`` sits in a stop (SIGSTOP delivered): it makes no more system calls."""
    states = _task_states(pid)
    return bool(states) and all(s in "Tt" for s in states)


def _gone(pid) -> bool:
    states = _task_states(pid)
    return not states or all(s in "ZX" for s in states)


@needs_mpirun
def test_sigkill_of_one_rank_ends_the_job_then_restart_is_identical(tmp_path, reference):
    """SIGKILL of rank 1 only, mid-run: the launcher ends the job (rank 0 too) within a bounded time with a
    non-zero exit and a message naming the killed process; no hang, no results file; --restart from the last
    checkpoint (one realisation finished, others partly done) gives the uninterrupted run's results.

    Rank 1 is frozen (SIGSTOP) before it is killed, and killed only once the frozen checkpoint holds a finished
    realisation and an unfinished one of rank 1's own: a stopped rank writes nothing more, so that partial state
    survives whatever rank 0 does until the launcher kills it. (Killing a running rank 1 as soon as *some*
    done and state files were seen was flaky: rank 0 could finish its realisation -- save_done unlinks its state
    file -- in the few ms before hydra killed it, while rank 1 had just started a realisation it had not saved
    yet, leaving no partial realisation at all.)"""
    import os
    import time
    from epm_mpi.ensemble import assign
    from mpi_helpers import rank_pids
    f = _scene_file(tmp_path)
    out = tmp_path / "o.h5"
    ck = restart.default_dir(out)
    rank1_owns = set(assign(tomllib.loads(LONG)["run"]["realisations"], 2, 1))  # round robin, the default
    p = start(["run", f, "-o", out, "-q", "--checkpoint-interval", "0.2"], n=2, cwd=tmp_path)
    try:
        wait_for(lambda: len(rank_pids(p.pid)) == 2, 60, "two ranks", p)
        pids = rank_pids(p.pid)

        def rank1_frozen_mid_run():
            if not (_files(ck, "done-*.npz") and _files(ck, "state-*.npz")):
                return False
            os.kill(pids[1], signal.SIGSTOP)
            wait_for(lambda: _stopped(pids[1]), 30, "rank 1 stopped by SIGSTOP", p)
            st = restart.Checkpoint(ck, None).status()
            if st["done"] and (set(st["partial"]) & rank1_owns) - set(st["done"]):
                return True
            os.kill(pids[1], signal.SIGCONT)  # between two realisations of rank 1: let it save the next one
            return False

        wait_for(rank1_frozen_mid_run, 120, "a finished realisation and a partial one of rank 1 in the checkpoint",
                 p, poll=0.05)
        t0 = time.monotonic()
        os.kill(pids[1], signal.SIGKILL)
        out_text, err = p.communicate(timeout=60)  # bounded: a hang fails here
        elapsed = time.monotonic() - t0
    finally:
        kill_group(p, signal.SIGKILL)
    assert elapsed < 60
    assert p.returncode != 0
    both = out_text + err
    # MPICH's hydra: "BAD TERMINATION ... KILLED BY SIGNAL: 9"/"Killed (signal 9)"; Open MPI: "... signal 9 (Killed)"
    assert "signal 9" in both.lower() or "killed" in both.lower(), both
    for pid in pids.values():  # rank 0 did not survive its partner
        assert _gone(pid), f"pid {pid} still running after the launcher ended"
    assert not out.exists() and not list(tmp_path.glob(".o.h5.tmp*"))
    st = restart.Checkpoint(ck, None).status()
    assert st["done"] and st["partial"] and len(st["done"]) < 4, st
    q = run(["run", f, "-o", out, "-q", "--restart"], n=2, cwd=tmp_path, timeout=300)
    assert q.returncode == 0, q.stderr
    assert not ck.exists()
    res = store.read_results(out)
    assert not compare_results(reference, res), compare_results(reference, res)
