"""``campaign jobs``: batch job scripts for Slurm and PBS (:func:`write_jobs`): one array task per run or
per chunk of realisations (:func:`chunks`, :func:`chunk_output`, :func:`job_tasks`), each asking for a rank
per realisation up to ``--ntasks`` (:func:`task_ranks`; one array per rank count), and the merge of the
chunks after the arrays."""
from __future__ import annotations

from pathlib import Path

from .spec import Campaign, Run

# ---------------------------------------------------------------- jobs
SCHEDULERS = ("slurm", "pbs")
# every script this module writes, per scheduler: what a new call replaces (stale_scripts)
GENERATED = ("array.{s}.sh", "array.*ranks.{s}.sh", "merge.{s}.sh", "equilibrate.{s}.sh",
             "equilibrate.wave*.{s}.sh", "submit_{s}.sh")


def default_setup() -> list[str]:
    """The shell lines that give a job the Python (and its packages) that wrote the scripts: its venv's
    activation when it runs in one, else its directory first on PATH. A batch job starts from a login
    environment, where ``python`` may be another interpreter without epm_mpi."""
    import sys
    prefix = Path(sys.prefix)
    activate = prefix / "bin" / "activate"
    if sys.prefix != sys.base_prefix and activate.is_file():
        return [f". {_q(str(activate))}"]
    return [f"export PATH={_q(str(Path(sys.executable).parent))}:$PATH"]


def _setup_lines(setup: list[str]) -> list[str]:
    """``set -u`` only after the set-up: module and activation scripts read unset variables."""
    out = ["set -eo pipefail"]
    if setup:
        out += ["# set-up (campaign jobs --setup): run before anything else"] + list(setup)
    return out + ["set -u"]


def _campaign_dir(env: str) -> str:
    """Into the campaign directory without naming it: the scheduler's submission directory (submit_*.sh
    submits from the campaign directory), else the directory above this script's (run by hand), so the
    directory can be copied to a cluster as it is."""
    return f'cd "${{{env}:-$(dirname "$0")/..}}"'


def stale_scripts(directory: Path, scheduler: str, keep: list[Path]) -> list[Path]:
    """Scripts an earlier ``campaign jobs`` wrote for this scheduler that the new set does not: a
    different --chunk or --ntasks renames arrays, and a left-over array would run its tasks again. Only files
    that start as this module's scripts do (``#!/bin/bash`` then ``# campaign ``, or a submit script)."""
    import glob
    jobs = directory / "jobs"
    keep = {p.resolve() for p in keep}
    out = []
    for pattern in GENERATED:
        for name in sorted(glob.glob(str(jobs / pattern.format(s=scheduler)))):
            p = Path(name)
            if p.resolve() in keep or not p.is_file():
                continue
            head = p.read_text(errors="replace").splitlines()[:3]
            if head[:1] == ["#!/bin/bash"] and (any(ln.startswith("# campaign ") for ln in head)
                                                 or p.name == f"submit_{scheduler}.sh"):
                out.append(p)
    return out


def chunks(realisations: int, size: int) -> list[tuple[int, int]]:
    """(first index, count) of each chunk; one chunk when size <= 0 or the run is small enough."""
    if size <= 0 or realisations <= size:
        return [(0, realisations)]
    return [(k, min(size, realisations - k)) for k in range(0, realisations, size)]


def chunk_output(run: Run, first: int, count: int) -> str:
    return f"chunks/{run.stem}.r{first:06d}-{first + count - 1:06d}.h5"


def job_tasks(camp: Campaign, chunk: int) -> tuple[list[dict], list[dict]]:
    """(array tasks, merges): a task runs one run or one chunk (``realisations`` of them); a merge joins a
    chunked run's parts."""
    tasks, merges = [], []
    for r in camp.runs:
        parts = chunks(r.scene.run.realisations, chunk)
        scene_file = f"scenes/{r.stem}.toml"
        if len(parts) == 1:
            tasks.append({"run": r, "scene": scene_file, "output": r.output, "sets": [],
                          "realisations": r.scene.run.realisations})
            continue
        outs = []
        for first, count in parts:
            o = chunk_output(r, first, count)
            outs.append(o)
            tasks.append({"run": r, "scene": scene_file, "output": o,
                          "sets": [f"run.first_realisation={first}", f"run.realisations={count}"],
                          "realisations": count})
        merges.append({"run": r, "parts": outs, "output": r.output})
    return tasks, merges


def _q(s: str) -> str:
    import shlex
    return shlex.quote(s)


def task_ranks(task: dict, ntasks: int) -> int:
    """The MPI ranks a task asks for: one per realisation, at most ``ntasks`` (a rank without a realisation
    would idle: the ensemble spreads realisations, not sites, over ranks)."""
    return min(ntasks, task["realisations"])


def equilibration_tasks(camp: Campaign, directory: Path) -> list[list[dict]]:
    """The equilibrations of the branched runs whose outputs are not in ``directory``, in waves: one task each
    (one rank, writing its state file), a wave after the one that makes the states its tiled starts need.

    The runs, their sources and the order are decided by the functions ``campaign run`` uses
    (``execute.with_tiling_sources``: a source neither on disk nor made by a run is made again as
    ``<name>.source.state.h5``, and CampaignError naming the run and the source when nothing in the campaign
    makes it; ``execute.equilibration_waves``), so the job scripts make the state files ``campaign run`` would."""
    from .execute import equilibration_waves, with_tiling_sources
    runs = [r for r in camp.runs if r.branched and not (directory / r.output).exists()]
    if not runs:
        return []
    return [[{"run": r, "scene": f"scenes/{r.stem}.equilibration.toml", "output": r.state_file,
              "tile_from": r.tile_from} for r in wave]
            for wave in equilibration_waves(with_tiling_sources(camp, directory, runs))]


def walltime_of(core_hours: float, factor: float = 3.0, floor_minutes: float = 10.0) -> str:
    """HH:MM:SS for a one-rank task of ``core_hours`` (estimated): ``factor`` times it, at least
    ``floor_minutes``: a queue kills a task at its limit, and an equilibration is not checkpointed."""
    sec = max(floor_minutes * 60.0, factor * core_hours * 3600.0)
    h, rem = divmod(int(sec + 59) // 60 * 60, 3600)
    return f"{h:02d}:{rem // 60:02d}:00"


def write_jobs(camp: Campaign, directory: Path, scheduler: str, ntasks: int, walltime: str, chunk: int,
               python: str = "python", equilibration_walltime: str | None = None,
               setup: list[str] | None = None, removed: list | None = None) -> list[Path]:
    """Write DIR/scenes/*.toml, the array job scripts, DIR/jobs/merge.<scheduler>.sh and
    DIR/jobs/submit_<scheduler>.sh.

    Each task asks for :func:`task_ranks` ranks (``ntasks`` is a maximum). The tasks of one rank count form
    one array, since an array's tasks share one resource request: DIR/jobs/array.<scheduler>.sh when every
    task asks for the same, else DIR/jobs/array.<N>ranks.<scheduler>.sh per count N (largest first). The
    submit script submits every array, then the merge after all of them. Branched runs (member key ``branch``)
    first need their equilibrations (:func:`equilibration_tasks`): DIR/jobs/equilibrate.<scheduler>.sh, one
    array task of one rank each (``equilibration_walltime``, from the plan), and every array depends on it
    (afterok). Tiled starts (``[members.equilibration] start = "tiled"``) need their L/2 state first: then one
    equilibration array per wave, DIR/jobs/equilibrate.wave<k>.<scheduler>.sh, each submitted afterok the one
    before (an array's tasks run side by side; a wave waits for the whole array before, as ``campaign run``
    does), and every run array depends on all of them. CampaignError when a tiled start has no source.

    Every script but the submit script runs ``setup`` (shell lines; None: :func:`default_setup`) first. The
    scripts name no absolute path of their own: submit_<scheduler>.sh submits from the campaign directory,
    and each job goes to its submission directory. Scripts of an earlier call that this one does not write
    are deleted (:func:`stale_scripts`), their paths appended to ``removed``."""
    setup = default_setup() if setup is None else [ln for ln in setup if ln.strip()]
    eq_waves = equilibration_tasks(camp, directory)  # first: a tiled start without a source writes nothing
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
    eq_scripts = []  # one per wave, in order
    for k, wave in enumerate(eq_waves, 1):
        for t in wave:
            r = t["run"]
            (directory / t["scene"]).write_text(f"# campaign {camp.name}: the equilibration of {r.label}\n"
                                                + r.equilibration_scene.to_toml())
        (directory / wave[0]["output"]).parent.mkdir(exist_ok=True)
        name = f"equilibrate.{scheduler}.sh" if len(eq_waves) == 1 else f"equilibrate.wave{k}.{scheduler}.sh"
        ep = directory / "jobs" / name
        ep.write_text("\n".join(_equilibration_body(camp, directory, scheduler, wave,
                                                    equilibration_walltime or walltime, python,
                                                    (k, len(eq_waves)), setup)))
        written.append(ep)
        eq_scripts.append(name)
    slurm = scheduler == "slurm"
    launch = "srun --kill-on-bad-exit=1" if slurm else "mpiexec"
    groups = {}
    for t in tasks:
        groups.setdefault(task_ranks(t, ntasks), []).append(t)
    arrays = []  # (ranks, script name)
    for ranks in sorted(groups, reverse=True):
        name = f"array.{scheduler}.sh" if len(groups) == 1 else f"array.{ranks}ranks.{scheduler}.sh"
        job = f"epm-{camp.name}" if len(groups) == 1 else f"epm-{camp.name}-{ranks}ranks"
        arr = directory / "jobs" / name
        arr.write_text("\n".join(_array_body(camp, directory, scheduler, groups[ranks], ranks, len(tasks), job,
                                             walltime, launch, python, setup)))
        written.append(arr)
        arrays.append((ranks, name))
    if merges:
        if slurm:
            mhead = ["#!/bin/bash", f"# campaign {camp.name}: merge the chunks of chunked runs (after the array job)",
                     f"#SBATCH --job-name=epm-{camp.name}-merge", "#SBATCH --ntasks=1", "#SBATCH --time=01:00:00",
                     "#SBATCH --output=jobs/epm-merge-%j.log"] + _setup_lines(setup) + [
                     _campaign_dir("SLURM_SUBMIT_DIR")]
        else:
            mhead = ["#!/bin/bash", f"# campaign {camp.name}: merge the chunks of chunked runs (after the array job)",
                     f"#PBS -N epm-{camp.name}-merge", "#PBS -V", "#PBS -l select=1:ncpus=1",
                     "#PBS -l walltime=01:00:00"] + _setup_lines(setup) + [_campaign_dir("PBS_O_WORKDIR")]
        mbody = list(mhead)
        for m in merges:
            parts = " ".join(_q(p) for p in m["parts"])
            mbody.append(f"[ -e {_q(m['output'])} ] || {python} -m epm_mpi merge {parts} -o {_q(m['output'])}")
        mbody.append("")
        mp = directory / "jobs" / f"merge.{scheduler}.sh"
        mp.write_text("\n".join(mbody))
        written.append(mp)
    sub = ["#!/bin/bash", f"# campaign {camp.name}: submit every job, in dependency order, from the campaign "
           "directory (their submission directory, where each job goes)", "set -euo pipefail",
           'cd "$(dirname "$0")/.."']
    after = ""
    jeqs = []  # the equilibration waves' job ids: each wave after the one before, the run arrays after all
    for k, name in enumerate(eq_scripts, 1):
        jeq = "jeq" if len(eq_scripts) == 1 else f"jeq{k}"
        dep = "" if not jeqs else (f" --dependency=afterok:{jeqs[-1]}" if slurm else f" -W depend=afterok:{jeqs[-1]}")
        sub += [f"{jeq}=$(sbatch --parsable{dep} jobs/{name})" if slurm else f"{jeq}=$(qsub{dep} jobs/{name})",
                f'echo "equilibration array job ${jeq}' + (" (the arrays below wait for it)" if len(eq_scripts) == 1
                                                            else f", wave {k} of {len(eq_scripts)}") + '"']
        jeqs.append(f"${jeq}")
    if jeqs:
        after = f" --dependency=afterok:{':'.join(jeqs)}" if slurm else f" -W depend=afterok:{':'.join(jeqs)}"
    jids = []
    for ranks, name in arrays:
        jid = "jid" if len(arrays) == 1 else f"jid{ranks}"
        jids.append(f"${jid}")
        sub += [f"{jid}=$(sbatch --parsable{after} jobs/{name})" if slurm else f"{jid}=$(qsub{after} jobs/{name})",
                f'echo "array job ${jid}' + ('"' if len(arrays) == 1 else f' ({ranks} ranks per task)"')]
    if merges:
        sub += [f"sbatch --dependency=afterok:{':'.join(jids)} jobs/merge.{scheduler}.sh" if slurm
                else f"qsub -W depend=afterok:{':'.join(jids)} jobs/merge.{scheduler}.sh"]
    sp = directory / "jobs" / f"submit_{scheduler}.sh"
    sp.write_text("\n".join(sub) + "\n")
    written.append(sp)
    for p in written:
        p.chmod(0o755)
    for p in stale_scripts(directory, scheduler, written):
        p.unlink()
        if removed is not None:
            removed.append(p)
    return written


def _equilibration_body(camp: Campaign, directory: Path, scheduler: str, tasks: list[dict], walltime: str,
                        python: str, wave: tuple[int, int] = (1, 1), setup: list[str] = ()) -> list[str]:
    """One equilibration array (wave ``wave[0]`` of ``wave[1]``): one task per run, one rank, ``epm_mpi
    equilibrate`` as ``campaign run`` equilibrates (``execute._equilibration_wave``): the run's
    ``equilibration_scene`` (its member's equilibration dynamics and precision are in that scene file), its
    ``rule`` (a tiled start's own floor included) and, for a tiled start, ``--tile-from`` its source."""
    import dataclasses
    from ..branching import checkpoint_path
    slurm = scheduler == "slurm"
    cases = []
    for i, t in enumerate(tasks):
        rule = t["run"].rule
        flags = " ".join(f"--{f.name.replace('_', '-')} {getattr(rule, f.name)!r}"
                         for f in dataclasses.fields(rule))
        tile = t["tile_from"] or ""
        cases.append(f"  {i}) SCENE={_q(t['scene'])}; OUT={_q(t['output'])}; RULE={_q(flags)}; TILE={_q(tile)}; "
                     f"CK={_q(str(checkpoint_path(t['output'])))} ;;  # {t['run'].label}"
                     + (f", tiled from {tile}" if tile else ""))
    n = len(tasks)
    k, waves = wave
    about = [f"# campaign {camp.name}: one equilibration per branched run, {n} tasks of one rank (one realisation",
             "# warmed up until its block rule says stationary, from a fresh field or, where TILE is set, from",
             "# that state of L/2 tiled 2^d times). Each saves its progress every 300 s and on SIGTERM beside its",
             "# state file ($CK): resubmitting this script resumes it (--restart) and skips finished ones."]
    if waves > 1:  # a tiled start needs its L/2 state: the waves run one after another (execute.equilibration_waves)
        about += [f"# Wave {k} of {waves}: jobs/submit_*.sh submits wave k after wave k - 1 succeeded (afterok), since",
                  "# the tiled starts of a wave need the states of the waves before; the run arrays wait for all."]
    else:
        about.append("# The run arrays of jobs/submit_*.sh start after this array succeeded.")
    job = f"epm-{camp.name}-equilibrate" + (f"-wave{k}" if waves > 1 else "")
    if slurm:
        head = ["#!/bin/bash"] + about + [f"#SBATCH --job-name={job}",
                                          f"#SBATCH --array=0-{n - 1}", "#SBATCH --ntasks=1",
                                          f"#SBATCH --time={walltime}", "#SBATCH --output=jobs/epm-eq-%A_%a.log"
                                          ] + _setup_lines(setup) + [_campaign_dir("SLURM_SUBMIT_DIR"),
                                                                     "TASK=${SLURM_ARRAY_TASK_ID:?not an array task}"]
    else:
        head = ["#!/bin/bash"] + about + [f"#PBS -N {job}", "#PBS -V", f"#PBS -J 0-{n - 1}",
                                          "#PBS -l select=1:ncpus=1", f"#PBS -l walltime={walltime}"
                                          ] + _setup_lines(setup) + [_campaign_dir("PBS_O_WORKDIR"), PBS_TASK]
    return head + _task_lines(cases) + [
        'RESTART=""',
        '[ -e "$CK" ] && RESTART="--restart"',
        f'{python} -m epm_mpi equilibrate "$SCENE" -o "$OUT" --quiet --checkpoint-interval 300 $RULE '
        '${TILE:+--tile-from "$TILE"} '
        '$RESTART "$@"', ""]


# PBS Pro numbers array tasks PBS_ARRAY_INDEX (#PBS -J); Torque's arrays (qsub -t, PBS_ARRAYID, afterokarray
# dependencies) differ in all three, and these scripts are not written for it.
PBS_TASK = "TASK=${PBS_ARRAY_INDEX:?not a PBS Pro array task (#PBS -J; Torque is not supported)}"


def _task_lines(cases: list[str]) -> list[str]:
    """The part every array script shares (after the set-up and the cd into the campaign directory): pick
    the task's case, and exit 0 when its output exists already (resubmitting an array finishes what is
    left)."""
    return ["export NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR:-$PWD/.numba_cache}",
            'case "$TASK" in'] + cases + [
            '  *) echo "no task $TASK" >&2; exit 2 ;;',
            "esac",
            'if [ -e "$OUT" ]; then echo "$OUT exists: task $TASK done"; exit 0; fi']


def _array_body(camp: Campaign, directory: Path, scheduler: str, tasks: list[dict], ranks: int, n_all: int,
                job: str, walltime: str, launch: str, python: str, setup: list[str] = ()) -> list[str]:
    """The lines of one array job script: ``tasks`` (numbered 0.. in this array), ``ranks`` ranks each."""
    slurm = scheduler == "slurm"
    cases = []
    for i, t in enumerate(tasks):
        sets = "".join(f" --set {s}" for s in t["sets"])
        cases.append(f"  {i}) SCENE={_q(t['scene'])}; OUT={_q(t['output'])}; SETS={_q(sets.strip())} ;;"
                     f"  # {t['run'].label}"
                     + (f", realisations {t['sets'][0].split('=')[1]}..+{t['sets'][1].split('=')[1]}" if t["sets"]
                        else ""))
    n = len(tasks)
    about = [f"# campaign {camp.name}: one array task per run (or chunk of realisations), {n} tasks of {ranks} "
             "ranks", "# (a rank per realisation, at most --ntasks)."]
    if n != n_all:
        about[-1] += f" The campaign's other {n_all - n} tasks ask for other rank counts:"
        about.append(f"# the other jobs/array.*ranks.{scheduler}.sh; jobs/submit_{scheduler}.sh submits them all.")
    if slurm:
        head = ["#!/bin/bash"] + about + [
                "# Signals as jobs/slurm_ensemble.sh: SIGUSR1 to every rank 5 minutes before the limit (checkpoint,",
                "# go on), SIGTERM at the limit (checkpoint, exit 3). Resubmit this script: finished outputs are",
                "# skipped, interrupted ones resume from OUT.checkpoint with --restart.",
                f"#SBATCH --job-name={job}",
                f"#SBATCH --array=0-{n - 1}",
                f"#SBATCH --ntasks={ranks}",
                f"#SBATCH --time={walltime}",
                "#SBATCH --signal=USR1@300",
                "#SBATCH --output=jobs/epm-%A_%a.log"] + _setup_lines(setup) + [
                _campaign_dir("SLURM_SUBMIT_DIR"),
                "TASK=${SLURM_ARRAY_TASK_ID:?not an array task}"]
    else:
        head = ["#!/bin/bash"] + about + [
                "# PBS Pro (#PBS -J arrays; not Torque). As jobs/pbs_ensemble.sh: SIGTERM at the walltime",
                "# (checkpoint, exit 3), periodic checkpoints bound what the later SIGKILL loses. Resubmit: finished",
                "# outputs are skipped, interrupted ones resume from OUT.checkpoint with --restart.",
                f"#PBS -N {job}",
                "#PBS -V",
                f"#PBS -J 0-{n - 1}",
                f"#PBS -l select=1:ncpus={ranks}:mpiprocs={ranks}",
                f"#PBS -l walltime={walltime}"] + _setup_lines(setup) + [
                _campaign_dir("PBS_O_WORKDIR"), PBS_TASK]
    return head + ["# the campaign directory: outputs, scenes/ and chunks/ are relative to it"] + \
        _task_lines(cases) + [
        'RESTART=""',
        '[ -e "$OUT.checkpoint/info.json" ] && RESTART="--restart"',
        f'{launch} {python} -m epm_mpi run "$SCENE" -o "$OUT" --quiet --checkpoint-interval 600 $RESTART $SETS "$@"',
        ""]
