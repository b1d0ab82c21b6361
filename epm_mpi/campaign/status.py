"""What a campaign run's output, checkpoint or state file holds (:func:`status`): read by ``campaign run`` (which
runs what is not done), ``campaign plan`` and ``report``, and by the Sigma_c resolution (:mod:`.sigma_c`, which
fits a member's outputs once every one is done). Below both :mod:`.execute` and :mod:`.sigma_c`, so that the run
can resolve Sigma_c and the resolution can ask what is done without either importing the other."""
from __future__ import annotations

from pathlib import Path

from .spec import Run


def status(run: Run, directory: Path) -> str:
    """done | partial (k/R realisations checkpointed) | to do | to do (equilibration first) | mismatch (the
    output, its checkpoint or its state file holds another scene)."""
    from .. import restart
    out = directory / run.output
    if out.exists():
        return "done" if not output_mismatch(run, out) else "mismatch"
    digest = None
    if run.branched:
        eq = equilibration_status(run, directory)
        if eq == "mismatch":
            return "mismatch"
        if eq != "done":
            return "to do (equilibration first)"
        digest = state_digest(run, directory)
    ck = restart.default_dir(out)
    if restart.Checkpoint.exists(ck):
        try:
            st = restart.Checkpoint.resume(ck, run.resolved_scene(directory), branch_digest=digest).status()
        except restart.CheckpointError:
            return "mismatch"
        return f"partial ({len(st['done'])}/{run.scene.run.realisations} done, {len(st['partial'])} in progress)"
    return "to do"


def equilibration_status(run: Run, directory: Path) -> str:
    """A branched run's state file: done | to do | mismatch (another scene, or not a state file)."""
    from .. import branching, store
    p = directory / run.state_file
    if not p.exists():
        return "to do"
    try:
        st = store.read_state_file(p)
    except store.StateFileError:
        return "mismatch"
    return "mismatch" if branching.differences(st["scene"], run.scene) else "done"


def state_digest(run: Run, directory: Path) -> str | None:
    from .. import store
    try:
        return store.read_state_file(directory / run.state_file)["digest"]
    except store.StateFileError:
        return None


def output_mismatch(run: Run, out: Path) -> list[str]:
    """Differences between the scene in an existing output and the run's (empty: the same run). A branched
    run's file names its state file by an absolute path: the state's digest is compared instead."""
    from .. import restart, store
    try:
        res = store.read_results(out)
    except store.ResultsError as exc:
        return [str(exc)]
    diff = restart.scene_differences(res["scene"], run.scene, ignore=("run.branch_from",))
    if run.branched:
        have, want = res["attrs"].get("branch_digest"), state_digest(run, out.parent)
        if have is None:
            diff.append("it was not branched from an equilibrated state")
        elif want is not None and have != want:
            diff.append(f"it was branched from the state of digest {have[:12]}, {run.state_file} holds {want[:12]}")
    elif res["scene"].run.branch_from:
        diff.append("it was branched from an equilibrated state, the campaign's run is not")
    return diff
