"""The batch job templates (jobs/): signals reach the ranks, and resubmission resumes from the checkpoint
directory that epm_mpi.restart uses. The launcher is replaced by a stub on PATH that records its arguments."""
from __future__ import annotations

import os
import re
import shutil
import subprocess

import pytest

from epm_mpi import restart

from mpi_helpers import REPO

JOBS = REPO / "jobs"
BASH = shutil.which("bash")


def _directives(path, prefix):
    return [ln.split(None, 1)[1].strip() for ln in path.read_text().splitlines() if ln.startswith(prefix)]


def test_slurm_signals_the_job_steps_not_only_the_batch_shell():
    d = _directives(JOBS / "slurm_ensemble.sh", "#SBATCH")
    sig = [x for x in d if x.startswith("--signal")]
    assert sig == ["--signal=USR1@300"], d  # 'B:' would signal only the batch shell, never the ranks
    for x in d:
        assert "#" not in x, f"comment on an #SBATCH line: {x!r}"
    assert re.search(r"^srun --kill-on-bad-exit=1 python -m epm_mpi run", (JOBS / "slurm_ensemble.sh").read_text(),
                     re.M), "srun must end the other ranks when one dies"


def _launch(tmp_path, script, launcher, make_checkpoint, extra_env=None):
    bindir = tmp_path / "bin"
    bindir.mkdir(exist_ok=True)
    stub = bindir / launcher
    stub.write_text('#!/bin/sh\nprintf "%s\\n" "$@" > "$STUB_ARGS"\n')
    stub.chmod(0o755)
    work = tmp_path / "work"
    work.mkdir(exist_ok=True)
    out = "res/run1.h5"
    (work / "res").mkdir(exist_ok=True)
    ck = restart.default_dir(work / out)
    if ck.exists():
        shutil.rmtree(ck)
    if make_checkpoint:
        from epm_mpi.scene import scene_from_dict
        restart.Checkpoint.create(ck, scene_from_dict({}))
    env = dict(os.environ, PATH=f"{bindir}{os.pathsep}{os.environ['PATH']}", OUT=out, SCENE="scenes/x.toml",
               STUB_ARGS=str(tmp_path / "args"), PBS_O_WORKDIR=str(work), **(extra_env or {}))
    p = subprocess.run([BASH, str(JOBS / script)], cwd=work, env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return (tmp_path / "args").read_text().splitlines()


@pytest.mark.skipif(BASH is None, reason="no bash")
@pytest.mark.parametrize("script,launcher", [("slurm_ensemble.sh", "srun"), ("pbs_ensemble.sh", "mpiexec")])
def test_resubmission_resumes_from_the_checkpoint_restart_uses(tmp_path, script, launcher):
    args = _launch(tmp_path, script, launcher, make_checkpoint=False)
    assert "--restart" not in args and args[args.index("-o") + 1] == "res/run1.h5", args
    assert "--checkpoint-interval" in args
    args = _launch(tmp_path, script, launcher, make_checkpoint=True)
    assert "--restart" in args, args  # $OUT.checkpoint is where epm_mpi.restart.default_dir puts it
