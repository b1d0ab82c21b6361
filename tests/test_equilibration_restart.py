"""Long equilibrations carried over (issue 28): saved at a block boundary, stopped by SIGTERM with exit 3, and
resumed (`equilibrate --restart`, `campaign run`) to the state file of one uninterrupted equilibration.

"The same state file" means: the same arrays and digest (what a branch starts from), and the same
stationarity record (every block's sums, every check's z, the strain and events) but ``wall``, which adds up
the wall time of the sessions.
"""
from __future__ import annotations

import signal

import numpy as np
import pytest

from epm_mpi import branching, store
from epm_mpi.scene import scene_from_dict

from mpi_helpers import kill_group, run, start, wait_for

FIXED = {"lattice": {"L": 16}, "protocol": {"kind": "fixed_stress", "sigma": 0.5}}
RULE = branching.Rule(min_strain_per_L=2.0)


def _same_state(a: dict, b: dict) -> None:
    assert a["digest"] == b["digest"]
    for k in a["arrays"]:
        assert np.array_equal(a["arrays"][k], b["arrays"][k]), k
    ra = {k: v for k, v in a["record"].items() if k != "wall"}
    rb = {k: v for k, v in b["record"].items() if k != "wall"}
    assert ra == rb


def _stop_after(n: int):
    calls = [0]

    def stop():
        calls[0] += 1
        return calls[0] > n
    return stop


@pytest.mark.parametrize("kind, stops", [("fixed_stress", (7,)), ("extremal", (3, 20))])
def test_a_stopped_and_resumed_equilibration_is_the_uninterrupted_one(tmp_path, kind, stops):
    over = dict(FIXED) if kind == "fixed_stress" else {"lattice": {"L": 16}}
    sc = scene_from_dict(over)
    real, rec = branching.equilibrate(sc, RULE)
    ref = tmp_path / "ref.h5"
    branching.write_state(ref, sc, real, rec)
    ck = branching.EquilibrationCheckpoint(tmp_path / "ck" / "equilibration.npz")
    resume = False
    for n in stops:  # stopped once or twice, resumed each time
        with pytest.raises(branching.Stopped) as exc:
            branching.equilibrate(sc, RULE, checkpoint=ck, resume=resume, stop=_stop_after(n))
        assert ck.exists() and 0 < exc.value.strain < rec["strain"]
        resume = True
    real2, rec2 = branching.equilibrate(sc, RULE, checkpoint=ck, resume=True)
    got = tmp_path / "got.h5"
    branching.write_state(got, sc, real2, rec2)
    _same_state(store.read_state_file(ref), store.read_state_file(got))
    # the comparison sees a difference: a state stopped earlier and not resumed is another state
    early = branching.EquilibrationCheckpoint(tmp_path / "early.npz")
    with pytest.raises(branching.Stopped):
        branching.equilibrate(sc, RULE, checkpoint=early, stop=_stop_after(2))
    part, head = early.load(sc, RULE)
    assert not np.array_equal(part.branch_arrays()["s"], real.branch_arrays()["s"])


def test_a_checkpoint_of_another_scene_or_rule_is_refused(tmp_path):
    sc = scene_from_dict(FIXED)
    ck = branching.EquilibrationCheckpoint(tmp_path / "equilibration.npz")
    with pytest.raises(branching.Stopped):
        branching.equilibrate(sc, RULE, checkpoint=ck, stop=_stop_after(2))
    other = scene_from_dict({**FIXED, "protocol": {"kind": "fixed_stress", "sigma": 0.51}})
    with pytest.raises(ValueError, match=r"protocol\.sigma"):
        branching.equilibrate(other, RULE, checkpoint=ck, resume=True)
    with pytest.raises(ValueError, match="equilibration rule"):
        branching.equilibrate(sc, branching.Rule(min_strain_per_L=3.0), checkpoint=ck, resume=True)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="damaged"):
        branching.EquilibrationCheckpoint(tmp_path / "bad.npz").load(sc, RULE)


def test_the_saved_progress_is_read_through_the_checkpoint_and_a_damaged_one_is_said_unreadable(tmp_path):
    from epm_mpi.campaign import plan
    sc = scene_from_dict(FIXED)
    state = tmp_path / "eq.state.h5"
    ck = branching.EquilibrationCheckpoint(branching.checkpoint_path(state))
    assert plan._equilibration_progress(state) is None
    with pytest.raises(branching.Stopped) as exc:
        branching.equilibrate(sc, RULE, checkpoint=ck, stop=_stop_after(3))
    got = ck.progress()
    assert got["strain"] == exc.value.strain > 0 and got["wall"] > 0  # a fresh start: from strain 0
    assert plan._equilibration_progress(state) == f"in progress (strain {exc.value.strain:.4g} saved, " \
                                                   f"{got['wall']:.0f} s)"
    ck.path.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="damaged"):
        ck.progress()
    assert plan._equilibration_progress(state) == "in progress (checkpoint unreadable)"


ARGS = ["--set", "lattice.L=16", "--set", "protocol.kind=fixed_stress", "--set", "protocol.sigma=0.5",
        "--min-strain-per-L", "8", "-q"]


@pytest.mark.slow
def test_sigterm_stops_equilibrate_with_exit_3_and_restart_gives_the_uninterrupted_state_file(tmp_path):
    ref = tmp_path / "ref.h5"
    q = run(["equilibrate", *ARGS, "-o", str(ref)], cwd=tmp_path)
    assert q.returncode == 0, q.stderr
    out = tmp_path / "eq.h5"
    ck = branching.checkpoint_path(out)
    p = start(["equilibrate", *ARGS, "-o", str(out), "--checkpoint-interval", "0.001"], cwd=tmp_path)
    try:
        wait_for(ck.exists, 300, "the first saved block", p)
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=120)
    finally:
        kill_group(p, signal.SIGKILL)
    assert p.returncode == 3, p.stderr.read() if p.stderr else p.returncode
    assert ck.exists() and not out.exists()
    # the unfinished equilibration is not thrown away without --restart
    q = run(["equilibrate", *ARGS, "-o", str(out)], cwd=tmp_path)
    assert q.returncode == 2 and "--restart" in q.stderr and ck.exists()
    # nor resumed under another scene
    q = run(["equilibrate", *ARGS, "--set", "protocol.sigma=0.51", "-o", str(out), "--restart"], cwd=tmp_path)
    assert q.returncode == 2 and "protocol.sigma" in q.stderr and ck.exists() and not out.exists()
    q = run(["equilibrate", *ARGS, "-o", str(out), "--restart"], cwd=tmp_path)
    assert q.returncode == 0, q.stderr
    assert not ck.exists() and not ck.parent.exists()  # no empty checkpoint directory left behind
    _same_state(store.read_state_file(ref), store.read_state_file(out))


CAMPAIGN = """
[base.lattice]
d = 2
[base.run]
seed = 3
[[members]]
name = "fs"
protocol = "fixed_stress"
sizes = [16]
sigma = [0.5]
realisations = 2
warmup_strain = 1.0
strain = 1.0
branch = true
"""


def test_campaign_run_saves_a_stopped_equilibration_and_resumes_it(tmp_path, monkeypatch):
    """A signal during a campaign's equilibration: Interrupted, the session logged as interrupted, and the
    next `campaign run` resumes it to the state an uninterrupted one writes."""
    from epm_mpi import campaign as cp
    from epm_mpi import ensemble
    from epm_mpi.ensemble import SerialComm
    text = CAMPAIGN + """[members.equilibration]
min_strain_per_L = 2.0
"""
    f = tmp_path / "c.toml"
    f.write_text(text)
    camp = cp.load(f)
    (r,) = camp.runs
    real, rec = branching.equilibrate(r.equilibration_scene, r.rule)
    branching.write_state(tmp_path / "ref.h5", r.equilibration_scene, real, rec)

    class StopSoon(ensemble._Signals):  # SIGTERM arrives during the 5th block
        reads = 0

        @property
        def stop(self):
            StopSoon.reads += 1
            return signal.SIGTERM if StopSoon.reads > 5 else 0

        @stop.setter
        def stop(self, value):
            pass
    d = tmp_path / "dir"
    monkeypatch.setattr(ensemble, "_Signals", StopSoon)
    with pytest.raises(ensemble.Interrupted):
        cp.run_campaign(camp, d, SerialComm(), log=None)
    assert branching.checkpoint_path(d / r.state_file).exists() and not (d / r.state_file).exists()
    sessions = cp.read_log(d)["runs"][r.state_file]["sessions"]
    assert [s["outcome"] for s in sessions] == ["interrupted"] and sessions[0]["core_hours"] > 0
    est = {k: {"events": 1.0, "core_hours": 1.0, "measured": True, "independent_core_hours": 1.0}
           for k in (r.output, r.state_file)}
    eq_row = cp.plan_rows(camp, d, est)[0]
    assert eq_row["stage"] == "equilibration" and eq_row["status"].startswith("in progress (strain "), eq_row
    monkeypatch.undo()
    lines = []
    cp.run_campaign(camp, d, SerialComm(), log=lines.append)
    assert any("resuming the equilibration" in m for m in lines)
    _same_state(store.read_state_file(tmp_path / "ref.h5"), store.read_state_file(d / r.state_file))
    sessions = cp.read_log(d)["runs"][r.state_file]["sessions"]
    assert [s["outcome"] for s in sessions] == ["interrupted", "done"] and sessions[1]["resumed"]
    assert (d / r.output).exists() and not branching.checkpoint_path(d / r.state_file).exists()


@pytest.mark.parametrize("command", ["campaign run", "equilibrate", "run"])
def test_a_stopped_run_says_how_to_resume_it_from_its_own_entry_point(tmp_path, monkeypatch, capsys, command):
    """`campaign run` has no --restart: it says to run the campaign again; `run` and `equilibrate` say
    --restart. Stopped as by a SIGTERM at the first check."""
    from epm_mpi import cli, ensemble

    class StopNow(ensemble._Signals):
        @property
        def stop(self):
            return signal.SIGTERM

        @stop.setter
        def stop(self, value):
            pass
    monkeypatch.setattr(ensemble, "_Signals", StopNow)
    if command == "campaign run":
        f = tmp_path / "c.toml"
        f.write_text(CAMPAIGN)
        argv = ["campaign", "run", str(f), "--dir", str(tmp_path / "d")]
    else:
        argv = [command, "--set", "lattice.L=16", "--set", "protocol.kind=fixed_stress", "--set",
                "protocol.sigma=0.5", "-o", str(tmp_path / "o.h5"), "--checkpoint-interval", "0"]
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc == 3, err
    if command == "campaign run":
        assert "run the campaign again to resume" in err and "--restart" not in err, err
    else:
        assert "(resume with --restart)" in err and "campaign" not in err, err
