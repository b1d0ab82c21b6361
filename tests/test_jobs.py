"""The batch job templates (jobs/): signals reach the ranks, and resubmission resumes from the checkpoint
directory that epm_mpi.restart uses. The launcher is replaced by a stub on PATH that records its arguments."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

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


# ---------------------------------------------------------------- campaign jobs: tiled equilibrations (issue 28)
# The member of tests/test_equilibration_shortcuts.py (start = "tiled", dynamics = "auto") at L = 8, 16, 32: the
# L = 16 equilibration tiles the L = 8 state, the L = 32 one the L = 16 state.
TILED = """
[base.lattice]
d = 2
[base.run]
seed = 3
[[members]]
name = "fs"
protocol = "fixed_stress"
sizes = [8, 16, 32]
sigma = [0.5]
realisations = 2
warmup_strain = 1.0
strain = {8 = 2.0, 16 = 2.0, 32 = 0.5}
branch = true
[members.equilibration]
start = "tiled"
dynamics = "auto"
"""


def _state(L, remade=False):
    return f"equilibration/fs_L{L}_sigma0.5{'.source' if remade else ''}.state.h5"


def _stub_python(tmp_path):
    """A 'python' that records its arguments (one per line, a blank line between calls) and does nothing."""
    stub = tmp_path / "bin" / "python"
    stub.parent.mkdir(exist_ok=True)
    stub.write_text('#!/bin/sh\nprintf "%s\\n" "$@" "" >> "$STUB_ARGS"\n')
    stub.chmod(0o755)
    return stub


def _run_script(path, scheduler, task, extra_env=None):
    env = dict(os.environ, SLURM_ARRAY_TASK_ID=str(task), PBS_ARRAY_INDEX=str(task), **(extra_env or {}))
    p = subprocess.run([BASH, str(path)], env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    return p


def _calls(args_file):
    text = args_file.read_text() if args_file.exists() else ""
    return [c.split("\n") for c in text.split("\n\n") if c.strip()]


@pytest.mark.skipif(BASH is None, reason="no bash")
@pytest.mark.parametrize("scheduler, dep", [("slurm", "--dependency=afterok:"), ("pbs", "-W depend=afterok:")])
def test_jobs_equilibrate_a_tiled_member_in_waves_from_its_source(tmp_path, scheduler, dep):
    """campaign jobs equilibrates a tiled start as campaign run does: --tile-from the L/2 state, the tiled floor,
    the member's equilibration scene, and in waves, each submitted after the one that makes its sources."""
    from epm_mpi import campaign as cp
    from epm_mpi import cli
    from epm_mpi.scene import scene_from_toml
    f = tmp_path / "c.toml"
    f.write_text(TILED)
    d = tmp_path / "d"
    stub = _stub_python(tmp_path)
    assert cli.main(["campaign", "jobs", str(f), "--scheduler", scheduler, "--dir", str(d),
                     "--equilibration-time", "00:10:00", "--python", str(stub)]) == 0
    jobs = d / "jobs"
    assert not (jobs / f"equilibrate.{scheduler}.sh").exists()
    waves = [jobs / f"equilibrate.wave{k}.{scheduler}.sh" for k in (1, 2, 3)]
    args_file = tmp_path / "args"
    want = {8: None, 16: _state(8), 32: _state(16)}
    for L, w in zip((8, 16, 32), waves):
        if args_file.exists():
            args_file.unlink()
        _run_script(w, scheduler, 0, {"STUB_ARGS": str(args_file)})
        (args,) = _calls(args_file)  # one task per wave: this size's equilibration
        assert args[args.index("equilibrate") + 1] == f"scenes/fs_L{L}_sigma0.5.equilibration.toml"
        assert args[args.index("-o") + 1] == _state(L)
        floor = args[args.index("--min-strain-per-L") + 1]
        if want[L] is None:
            assert "--tile-from" not in args and float(floor) == 1.0, args
        else:
            assert args[args.index("--tile-from") + 1] == want[L], args
            assert float(floor) == cp.spec.TILED_FLOOR, args  # the tiled start's own floor, as campaign run
        assert "--restart" not in args
        sc = scene_from_toml((d / "scenes" / f"fs_L{L}_sigma0.5.equilibration.toml").read_text())
        assert sc.engine.dynamics == "auto" and sc.run.realisations == 1  # the member's equilibration engine
    # a checkpoint beside the state (where branching.checkpoint_path puts it): resubmitting resumes it
    from epm_mpi import branching
    ck = d / branching.checkpoint_path(_state(16))
    ck.parent.mkdir(parents=True)
    ck.write_text("")
    args_file.unlink()
    _run_script(waves[1], scheduler, 0, {"STUB_ARGS": str(args_file)})
    (args,) = _calls(args_file)
    assert "--restart" in args and args[args.index("--tile-from") + 1] == _state(8)
    # the order: wave k after wave k - 1, every run array after all of them
    sub = (jobs / f"submit_{scheduler}.sh").read_text().splitlines()
    at = {k: next(i for i, ln in enumerate(sub) if f"equilibrate.wave{k}.{scheduler}.sh" in ln) for k in (1, 2, 3)}
    assert at[1] < at[2] < at[3]
    assert dep not in sub[at[1]]
    assert f"{dep}$jeq1 " in sub[at[2]] and f"{dep}$jeq2 " in sub[at[3]]
    arrays = [ln for ln in sub if "jobs/array" in ln]
    assert arrays and all(f"{dep}$jeq1:$jeq2:$jeq3 " in ln and sub.index(ln) > at[3] for ln in arrays)


def test_jobs_remake_a_tiled_source_that_is_no_longer_on_disk(tmp_path):
    """Outputs of L = 8 and 16 done, their state files gone (a clone): the L = 32 run tiles remade sources,
    <name>.source.state.h5, made in the waves before it (execute.with_tiling_sources decides, as for campaign
    run); the done runs get no equilibration."""
    from epm_mpi import campaign as cp
    f = tmp_path / "c.toml"
    f.write_text(TILED)
    camp = cp.load(f)
    d = tmp_path / "d"
    d.mkdir()
    for r in camp.runs[:2]:
        (d / r.output).write_text("done")  # only its existence counts here
    waves = cp.equilibration_tasks(camp, d)
    assert [[(t["output"], t["tile_from"]) for t in w] for w in waves] == [
        [(_state(8, True), None)], [(_state(16, True), _state(8, True))], [(_state(32), _state(16, True))]]
    cp.write_jobs(camp, d, "slurm", 32, "01:00:00", 0, equilibration_walltime="00:10:00")
    text = (d / "jobs" / "equilibrate.wave3.slurm.sh").read_text()
    assert f"OUT={_state(32)};" in text and f"TILE={_state(16, True)};" in text
    (d / camp.runs[2].output).write_text("done")
    assert cp.equilibration_tasks(camp, d) == []  # nothing left to equilibrate


def test_jobs_refuse_a_tiled_start_that_nothing_makes_with_exit_2(tmp_path, capsys, monkeypatch):
    import dataclasses
    from epm_mpi import campaign as cp
    from epm_mpi import cli
    f = tmp_path / "c.toml"
    f.write_text(TILED)
    camp = cp.load(f)
    camp.runs[2] = dataclasses.replace(camp.runs[2], tile_from="equilibration/elsewhere.state.h5")
    monkeypatch.setattr(cp, "load", lambda path: camp)
    d = tmp_path / "d"
    rc = cli.main(["campaign", "jobs", str(f), "--scheduler", "pbs", "--dir", str(d),
                   "--equilibration-time", "00:10:00"])
    err = capsys.readouterr().err
    assert rc == 2 and "members[].equilibration.start" in err, err
    assert camp.runs[2].label in err and "equilibration/elsewhere.state.h5" in err, err
    assert not d.exists()  # refused before any file


@pytest.mark.skipif(BASH is None, reason="no bash")
def test_the_job_scripts_equilibrate_tiled_as_campaign_run_does(tmp_path):
    """The generated equilibration scripts, run for real wave by wave (one rank, no scheduler): each tiled state
    records its start from the state the wave before wrote, with the member's dynamics, and ends where
    campaign run's equilibration of the same campaign ends (same blocks, strain equal to rounding: FFTW's
    plans may differ between processes, so the arrays are not compared bitwise)."""
    import sys
    from epm_mpi import campaign as cp
    from epm_mpi import store
    from epm_mpi.ensemble import SerialComm
    f = tmp_path / "c.toml"
    f.write_text(TILED)
    camp = cp.load(f)
    d = tmp_path / "jobs_dir"
    cp.write_jobs(camp, d, "slurm", 32, "01:00:00", 0, python=sys.executable, equilibration_walltime="00:10:00")
    for k in (1, 2, 3):
        _run_script(d / "jobs" / f"equilibrate.wave{k}.slurm.sh", "slurm", 0)
    ref = tmp_path / "run_dir"
    cp.run_equilibrations(camp, ref, camp.runs, SerialComm())
    for r in camp.runs:
        st, want = store.read_state_file(d / r.state_file), store.read_state_file(ref / r.state_file)
        rec = st["record"]
        assert rec["stationary"] and rec["dynamics"] == "auto"
        assert rec["rule"]["min_strain_per_L"] == r.rule.min_strain_per_L
        if r.tile_from is None:
            assert rec["start"] == {"kind": "fresh"}
        else:
            assert rec["start"]["kind"] == "tiled" and rec["start"]["source"] == r.tile_from
            assert rec["start"]["source_digest"] == store.read_state_file(d / r.tile_from)["digest"]
        assert len(rec["blocks"]) == len(want["record"]["blocks"])
        assert rec["strain"] == pytest.approx(want["record"]["strain"], rel=1e-9)


# ---------------------------------------------------------------- campaign jobs submitted and run (issue 37)
# Stand-ins for the scheduler: sbatch/qsub record each submission (script, dependencies, submission directory)
# and print a job id; srun/mpiexec run their command; the python stand-in makes the file it would write and
# fails when a file it reads is missing or the set-up did not run first. _schedule then runs every job's array
# tasks as a scheduler would, in an order that honours only the recorded dependencies (the last ready job
# first), so a missing dependency shows as a missing input.
SUBMIT_STUB = r"""#!/bin/bash
n=$(( $(cat "$STUB_DIR/count" 2>/dev/null || echo 0) + 1 )); echo $n > "$STUB_DIR/count"
dep=""; script=""
while [ $# -gt 0 ]; do
  case "$1" in
    --dependency=*) dep="${1#--dependency=}" ;;
    -W) shift; dep="${1#depend=}" ;;
    --parsable) ;;
    *) script="$1" ;;
  esac
  shift
done
printf '%s\t%s\t%s\t%s\n' "$n" "$dep" "$script" "$PWD" >> "$STUB_DIR/submitted"
if [ "$(basename "$0")" = qsub ]; then grep -q '^#PBS -J' "$script" && echo "$n[].server" || echo "$n.server"
else echo "$n"; fi
"""
LAUNCH_STUB = r"""#!/bin/bash
while [ $# -gt 0 ] && [ "${1#-}" != "$1" ]; do shift; done
exec "$@"
"""
PYTHON_STUB = r"""#!/bin/bash
[ "${EPM_SETUP_RAN:-}" = 1 ] || { echo "the set-up did not run first" >&2; exit 7; }
printf '%s ' "$@" >> "$STUB_DIR/python"; echo >> "$STUB_DIR/python"
need() { [ -e "$1" ] || { echo "missing input $1" >&2; exit 8; }; }
verb=$3; shift 3; out=""; inputs=()
while [ $# -gt 0 ]; do
  case "$1" in
    -o) out=$2; shift ;;
    --tile-from) need "$2"; shift ;;
    --set|--min-strain-per-L|--max-strain|--block|--sub-blocks|--tested|--z-max|--min-blocks|--checkpoint-interval) shift ;;
    -*) ;;
    *) inputs+=("$1") ;;
  esac
  shift
done
for f in "${inputs[@]}"; do need "$f"; done
if [ "$verb" = run ]; then
  b=$(sed -n 's/^branch_from = "\(.*\)"$/\1/p' "${inputs[0]}")
  [ -z "$b" ] || need "$b"
fi
mkdir -p "$(dirname "$out")"; echo "$verb" > "$out"
"""


def _stand_ins(tmp_path):
    bindir = tmp_path / "bin"
    bindir.mkdir(exist_ok=True)
    for name, text in (("sbatch", SUBMIT_STUB), ("qsub", SUBMIT_STUB), ("srun", LAUNCH_STUB),
                       ("mpiexec", LAUNCH_STUB), ("python", PYTHON_STUB)):
        (bindir / name).write_text(text)
        (bindir / name).chmod(0o755)
    return bindir


def _schedule(stub_dir, scheduler, env):
    """Run every submitted job (each array task) once its recorded dependencies are done; returns the
    submissions in the order they ran."""
    subs = []
    for line in (stub_dir / "submitted").read_text().splitlines():
        n, dep, script, cwd = line.split("\t")
        deps = [d.split("[")[0].split(".")[0] for d in dep.removeprefix("afterok:").split(":") if d]
        subs.append({"id": n, "deps": deps, "script": script, "cwd": cwd})
    done, order = set(), []
    while len(order) < len(subs):
        ready = [s for s in subs if s["id"] not in done and set(s["deps"]) <= done]
        assert ready, f"a dependency cycle or an unknown job id: {subs}"
        job = ready[-1]
        text = (Path(job["cwd"]) / job["script"]).read_text()
        m = re.search(r"^#(?:SBATCH --array=|PBS -J )0-(\d+)$", text, re.M)
        for task in range(int(m.group(1)) + 1 if m else 1):
            e = dict(env, SLURM_ARRAY_TASK_ID=str(task), PBS_ARRAY_INDEX=str(task))
            e["SLURM_SUBMIT_DIR" if scheduler == "slurm" else "PBS_O_WORKDIR"] = job["cwd"]
            # a scheduler runs its copy of the script from elsewhere: $0 says nothing of the campaign directory
            copy = stub_dir / "spool.sh"
            copy.write_text(text)
            p = subprocess.run([BASH, str(copy)], cwd=stub_dir, env=e, capture_output=True, text=True, timeout=60)
            assert p.returncode == 0, f"{job['script']} task {task}: {p.stdout}{p.stderr}"
        done.add(job["id"])
        order.append(job)
    return order


@pytest.mark.skipif(BASH is None, reason="no bash")
@pytest.mark.parametrize("scheduler", ["slurm", "pbs"])
def test_generated_job_scripts_run_as_written_in_their_dependency_order(tmp_path, scheduler):
    """campaign jobs of the tiled campaign in chunks, the directory then moved (the scripts name no path of
    the machine that wrote them): the submit script, run with stand-in sbatch/qsub, submits the three
    equilibration waves, the run array and the merge; run in any order their dependencies allow, every job
    finds its inputs (the state of the wave before, the branch state, the chunks), the set-up lines run
    before python, and every output ends up made."""
    from epm_mpi import campaign as cp
    from epm_mpi import cli
    f = tmp_path / "c.toml"
    f.write_text(TILED)
    bindir = _stand_ins(tmp_path)
    d = tmp_path / "d"
    assert cli.main(["campaign", "jobs", str(f), "--scheduler", scheduler, "--dir", str(d), "--chunk", "1",
                     "--equilibration-time", "00:10:00", "--setup", f"export PATH={bindir}:$PATH",
                     "--setup", "export EPM_SETUP_RAN=1"]) == 0
    scripts = sorted((d / "jobs").glob("*.sh"))
    assert len(scripts) == 3 + 1 + 1 + 1  # waves, the run array, the merge, the submit script
    for s in scripts:
        text = s.read_text()
        assert str(d) not in text and "torque" not in text.lower().replace("not torque", "").replace(
            "torque is not supported", ""), s
        if scheduler == "pbs" and not s.name.startswith("submit"):
            assert "\n#PBS -V\n" in text, s
    moved = tmp_path / "moved"
    shutil.move(d, moved)
    stub_dir = tmp_path / "stub"
    stub_dir.mkdir()
    env = dict(os.environ, STUB_DIR=str(stub_dir))
    env.pop("EPM_SETUP_RAN", None)
    env["PATH"] = f"{bindir}{os.pathsep}{env['PATH']}"
    p = subprocess.run([BASH, str(moved / "jobs" / f"submit_{scheduler}.sh")], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    # the jobs start without the stand-ins on PATH: the set-up must put them there (as a module load would)
    order = _schedule(stub_dir, scheduler, dict(env, PATH=os.environ["PATH"]))
    names = [Path(j["script"]).name for j in order]
    assert names == [f"equilibrate.wave{k}.{scheduler}.sh" for k in (1, 2, 3)] + [
        f"array.{scheduler}.sh", f"merge.{scheduler}.sh"], names
    assert {j["cwd"] for j in order} == {str(moved)}  # submitted from the campaign directory, wherever it is
    camp = cp.load(f)
    for r in camp.runs:
        assert (moved / r.output).read_text().strip() == "merge" and (moved / r.state_file).exists()


def test_campaign_jobs_removes_the_scripts_of_an_earlier_call_it_does_not_write_again(tmp_path, capsys):
    from epm_mpi import cli
    f = tmp_path / "c.toml"
    f.write_text(TILED)
    d = tmp_path / "d"
    base = ["campaign", "jobs", str(f), "--scheduler", "slurm", "--dir", str(d), "--equilibration-time", "00:10:00"]
    assert cli.main(base + ["--chunk", "1"]) == 0
    assert (d / "jobs" / "merge.slurm.sh").exists()
    mine = d / "jobs" / "mine.slurm.sh"
    mine.write_text("#!/bin/bash\necho a script of the user's\n")
    capsys.readouterr()
    assert cli.main(base) == 0
    out = capsys.readouterr()
    assert not (d / "jobs" / "merge.slurm.sh").exists() and "merge.slurm.sh" in out.err
    assert mine.exists()  # not written by campaign jobs: left alone
    assert sorted(p.name for p in (d / "jobs").glob("*.sh")) == sorted(
        [f"equilibrate.wave{k}.slurm.sh" for k in (1, 2, 3)] + ["array.slurm.sh", "submit_slurm.sh", "mine.slurm.sh"])


def test_job_scripts_activate_the_python_that_wrote_them_by_default(tmp_path):
    import sys
    from epm_mpi import campaign as cp
    f = tmp_path / "c.toml"
    f.write_text(TILED)
    cp.write_jobs(cp.load(f), tmp_path / "d", "pbs", 32, "01:00:00", 0, equilibration_walltime="00:10:00")
    lines = (tmp_path / "d" / "jobs" / "array.pbs.sh").read_text().splitlines()
    import shlex
    setup = cp.jobs.default_setup()
    if sys.prefix != sys.base_prefix:  # the tests run in the project's venv
        assert setup == [f". {shlex.quote(str(Path(sys.prefix) / 'bin' / 'activate'))}"]
    else:
        assert setup == [f"export PATH={shlex.quote(str(Path(sys.executable).parent))}:$PATH"]
    at = lines.index(setup[0])
    assert at < next(i for i, ln in enumerate(lines) if "-m epm_mpi" in ln)
    assert lines[at - 2:at] == ["set -eo pipefail", "# set-up (campaign jobs --setup): run before anything else"]
