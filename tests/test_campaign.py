"""Campaigns (epm_mpi.campaign, epm_mpi.cost): validation of the file, the plan and its cost model, the smoke
campaign end to end under 2 ranks (killed and resumed), the job scripts."""
from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from epm_mpi import campaign as cp
from epm_mpi import cli, cost, restart, store
from epm_mpi.scene import scene_from_toml

from mpi_helpers import REPO, compare_results, kill_group, needs_mpirun, run, start, wait_for

SMOKE = REPO / "campaigns" / "smoke_2d.toml"
BASH = shutil.which("bash")

GOOD = """
[base.lattice]
d = 2
[[members]]
name = "ext"
protocol = "extremal"
sizes = [8, 16]
realisations = 4
warmup_strain = 2.0
strain = 5.0
[[members]]
name = "fs"
protocol = "fixed_stress"
sizes = [8]
sigma = [0.45, 0.5]
realisations = {8 = 3}
warmup_strain = {rule = "a*L**b", a = 0.25, b = 1.0}
strain = 4.0
"""


def _write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


# ---------------------------------------------------------------- validation
BAD = [
    ('sizes = [8, 16]', 'sizes = []', "members[0].sizes"),
    ('sizes = [8, 16]', 'sizes = [1, 8]', "members[0].sizes"),
    ('sizes = [8, 16]', 'sizes = [8, 8]', "members[0].sizes"),
    ('protocol = "extremal"', 'protocol = "quasi"', "members[0].protocol"),
    ('protocol = "extremal"', 'protocol = "extremal"\nsigma = [0.5]', "members[0].sigma"),
    ('sigma = [0.45, 0.5]', '', "members[1].sigma"),
    ('sigma = [0.45, 0.5]', 'sigma = [0.5, 0.5]', "members[1].sigma"),
    ('realisations = 4', 'realisations = 0', "members[0] (L=8): run.realisations"),
    ('realisations = 4', 'realisations = 2.5', "members[0].realisations"),
    ('realisations = 4', 'realisations = {rule = "a*L**b", a = 1, b = 1}', "members[0].realisations"),
    ('strain = 5.0', 'strain = {8 = 5.0}', "members[0].strain.16"),
    ('strain = 5.0', 'strain = {8 = 5.0, 16 = 5.0, 32 = 1.0}', "members[0].strain.32"),
    ('strain = 5.0', 'strain = -1.0', "members[0] (L=8): run.strain"),
    ('rule = "a*L**b"', 'rule = "exp(L)"', "members[1].warmup_strain.rule"),
    ('a = 0.25, b = 1.0', 'a = 0.25', "members[1].warmup_strain.b"),
    ('name = "ext"', 'name = "ext"\ncolour = "red"', "members[0].colour"),
    ('name = "fs"', 'name = "ext"', "members[1].name"),
    ('name = "fs"', 'name = "f s"', "members[1].name"),
    ('[base.lattice]\nd = 2', '[base.lattice]\nd = 4', "base.lattice.d"),
    ('[base.lattice]\nd = 2', '[base.lattice]\nd = 2\nL = 32', "base.lattice.L"),
    ('strain = 4.0', 'strain = 4.0\n[members.scene.model]\neps = 5.0', "members[1] (L=8, sigma=0.45): model.eps"),
    ('strain = 4.0', 'strain = 4.0\n[members.scene.run]\nrealisations = 9', "members[1].scene.run.realisations"),
    ('strain = 4.0', 'strain = 4.0\n[members.scene.run]\nbranch_from = "x.h5"', "members[1].scene.run.branch_from"),
    ('strain = 5.0', 'strain = 5.0\nbranch = "yes"', "members[0].branch"),
    ('strain = 5.0', 'strain = 5.0\n[members.equilibration]\nz_max = 2.0', "members[0].equilibration"),
    ('strain = 5.0', 'strain = 5.0\nbranch = true\n[members.equilibration]\nzmax = 2.0',
     "members[0].equilibration.zmax"),
    ('strain = 5.0', 'strain = 5.0\nbranch = true\n[members.equilibration]\nsub_blocks = 2',
     "members[0] (L=8): members[0].equilibration.sub_blocks"),
    # Sigma relative to Sigma_c (issue 22): only "Sigma_c", "Sigma_c - D", "Sigma_c + D"
    *[('sigma = [0.45, 0.5]', f'sigma = [{bad}]', "members[1].sigma")
      for bad in ('"Sigma_c - x"', '"sigma_c"', '"Sigma_c * 0.9"', '"Sigma_c - -0.01"', '"0.5"', '" Sigma_c"',
                  '"Sigma_c - 0.01 "', '"Sigma_c-"', '"Sigma_c - 1e"', 'true', '"Sigma_c - 0.01", "Sigma_c-0.01"',
                  '"Sigma_c", "Sigma_c + 0"', '[0.5]')],
    ('[base.lattice]\nd = 2', '[campaign]\nsigma_c = "0.52"\n[base.lattice]\nd = 2', "campaign.sigma_c"),
    ('[base.lattice]\nd = 2', '[campaign]\nsigma_c = nan\n[base.lattice]\nd = 2', "campaign.sigma_c"),
]


@pytest.mark.parametrize("old,new,field", BAD, ids=[b[2] for b in BAD])
@pytest.mark.parametrize("action", ["plan", "run"])
def test_bad_campaign_is_refused_with_the_field_named_and_nothing_written(tmp_path, capsys, old, new, field,
                                                                          action):
    assert old in GOOD
    f = _write(tmp_path, GOOD.replace(old, new, 1))
    d = tmp_path / "dir"
    rc = cli.main(["campaign", action, str(f), "--dir", str(d)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert field in err and "is not allowed" in err, err
    assert not d.exists()
    with pytest.raises(cp.CampaignError) as ei:
        cp.load(f)
    assert ei.value.field.startswith(field.split(":")[0])


def test_a_good_campaign_expands_into_validated_scenes_with_deterministic_names(tmp_path):
    c = cp.load(_write(tmp_path, GOOD))
    assert [r.output for r in c.runs] == ["ext_L8.h5", "ext_L16.h5", "fs_L8_sigma0.45.h5", "fs_L8_sigma0.5.h5"]
    fs = c.runs[2].scene
    assert (fs.protocol.kind, fs.protocol.sigma, fs.lattice.L) == ("fixed_stress", 0.45, 8)
    assert fs.run.realisations == 3 and fs.run.warmup_strain == pytest.approx(2.0)  # 0.25 * 8
    assert c.runs[1].scene.run.strain == 5.0 and c.name == "c"


def test_shipped_campaigns_validate():
    for name in ("smoke_2d", "table_2d", "table_3d"):
        c = cp.load(REPO / "campaigns" / f"{name}.toml")
        assert c.runs and c.name == name


def test_production_campaigns_reach_the_sizes_the_table_needs():
    t2 = cp.load(REPO / "campaigns" / "table_2d.toml")
    ext = [r.L for r in t2.runs if r.scene.protocol.kind == "extremal"]
    fs = [r for r in t2.runs if r.scene.protocol.kind == "fixed_stress" and "px" in r.scene.record]
    flow = [r for r in t2.runs if r.scene.protocol.kind == "fixed_stress" and "flow" in r.scene.record]
    assert max(ext) >= 256 and max(r.L for r in fs) >= 256
    assert len({r.scene.protocol.sigma for r in flow if r.L >= 128}) >= 6
    t3 = cp.load(REPO / "campaigns" / "table_3d.toml")
    assert max(r.L for r in t3.runs if r.scene.protocol.kind == "extremal") >= 32


# ---------------------------------------------------------------- cost model and plan
def _fake_cache(tmp_path, camp, e=1.25, t0=1e-6, b=1e-9):
    """A cache whose entries follow t = t0 + b N exactly, e events per strain per site."""
    c = cost.Cache(tmp_path / "cache.json")
    for runs in cp.families(camp).values():
        for L in cost.calibration_points(runs[0].scene, [r.L for r in runs]):
            sc = cost.at_size(runs[0].scene, L)
            N = sc.N
            c.put(cost.lattice_key(sc), {"events_per_strain_site": e, "seconds_per_event": t0 + b * N})
    c.save()
    return c


def test_deferred_sizes_are_priced_from_a_calibration_of_the_deferred_path(tmp_path):
    """3D extremal at L = 8, 16 and 64: L = 64 runs the deferred far field (auto), so the family is also
    calibrated where auto first takes it (L = 48, not 64: seconds, not minutes), and L = 64 is priced from
    there by sqrt(N log N), not by the direct path's a + b N. A direct-only scene keeps a + b N."""
    text = GOOD.replace("d = 2", "d = 3").replace("sizes = [8, 16]", "sizes = [8, 16, 64]")
    camp = cp.load(_write(tmp_path, text))
    scene = next(r.scene for r in camp.runs if r.member == "ext")
    assert cost.calibration_points(scene, [8, 16, 64]) == [8, 16, 48]
    assert [cost.deferred(cost.at_size(scene, L)) for L in (16, 48, 64)] == [False, True, True]
    cache = _fake_cache(tmp_path, camp, t0=1e-6, b=1e-9)
    fams = [runs for runs in cp.families(camp).values() if runs[0].member == "ext"]
    model = cost.model_for(fams[0][0].scene, [r.L for r in fams[0]], cache)
    t48 = 1e-6 + 1e-9 * 48 ** 3
    growth = math.sqrt(64 ** 3 * math.log(64 ** 3)) / math.sqrt(48 ** 3 * math.log(48 ** 3))
    assert model.seconds_per_event(64) == pytest.approx(t48 * growth)
    assert model.seconds_per_event(64) < 1e-6 + 1e-9 * 64 ** 3  # cheaper than the direct extrapolation
    assert model.seconds_per_event(32) == pytest.approx(1e-6 + 1e-9 * 32 ** 3)  # L = 32 runs direct
    # a keyed difference: the direct and deferred calibrations of one size are two entries
    direct = dataclasses.replace(scene, engine=dataclasses.replace(scene.engine, far_field="direct"))
    assert cost.lattice_key(cost.at_size(direct, 48)) != cost.lattice_key(cost.at_size(scene, 48))
    assert cost.calibration_points(direct, [8, 16, 64]) == [8, 16]
    # fixed rate grows as N^0.75
    assert cost.deferred_growth(16.0, "fixed_rate") == pytest.approx(8.0)


def test_overhead_plus_sites_fit_recovers_its_parameters_and_never_goes_negative():
    import numpy as np
    N = np.array([64.0, 256.0, 1024.0])
    a, b = cost.fit_overhead_plus_sites(N, 3e-6 + 2e-9 * N)
    assert a == pytest.approx(3e-6) and b == pytest.approx(2e-9)
    a, b = cost.fit_overhead_plus_sites(N, np.array([5e-6, 4e-6, 3e-6]))  # noise: falling with N
    assert a == 0.0 and b == pytest.approx(3e-6 / 1024)


def test_plan_prints_every_run_with_events_and_cost_from_the_cached_model(tmp_path, capsys):
    text = GOOD.replace("sizes = [8, 16]", "sizes = [8, 16, 128]").replace(
        "realisations = 4", "realisations = 4", 1)
    f = _write(tmp_path, text)
    camp = cp.load(f)
    cache = _fake_cache(tmp_path, camp)
    d = tmp_path / "dir"
    rc = cli.main(["campaign", "plan", str(f), "--dir", str(d), "--cost-cache", str(cache.path), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and len(out["runs"]) == len(camp.runs)
    by = {Path(r["output"]).name: r for r in out["runs"]}
    r128 = by["ext_L128.h5"]
    ev = 4 * (2.0 + 5.0) * 1.25 * 128 ** 2
    assert r128["events"] == pytest.approx(ev)
    # L = 128 is not calibrated (N > 4096): t = a + b N extrapolated from the calibrated sizes
    assert not r128["calibrated_size"]
    assert r128["core_hours"] == pytest.approx(ev * (1e-6 + 1e-9 * 128 ** 2) / 3600)
    assert out["total_core_hours"] == pytest.approx(sum(r["core_hours"] for r in out["runs"]))
    assert all(r["status"] == "to do" for r in out["runs"])
    rc = cli.main(["campaign", "plan", str(f), "--dir", str(d), "--cost-cache", str(cache.path)])
    text = capsys.readouterr().out
    assert rc == 0 and "total:" in text and "ext_L128.h5" in text and " *" in text
    for r in camp.runs:
        assert r.output in text


@pytest.mark.slow
def test_cost_model_counts_the_events_of_a_measured_run_and_prices_them_by_its_calibration(tmp_path):
    """Calibrate at L = 8 and 16 (extremal), predict L = 32 (extrapolated) and run it. The count of events is
    the exact part of the model and is asserted; the time per event is a measurement of a shared machine, so
    the estimate-to-engine-time ratio is printed (a figure, as `campaign report` gives it), not asserted: an
    earlier version asserted 1/3 < ratio < 3 and failed at 3.02 and 3.52 with production runs beside it.
    What is asserted of the time: each calibration point's seconds per event are its own wall time over its
    events, the estimate is events x seconds per event, and the extrapolation does not fall below the
    largest calibrated size."""
    from epm_mpi import ensemble
    text = GOOD.replace("sizes = [8, 16]", "sizes = [8, 16, 32]").replace("strain = 5.0", "strain = {8 = 5.0, 16 = 5.0, 32 = 300.0}")
    camp = cp.load(_write(tmp_path, text))
    runs = [r for r in camp.runs if r.member == "ext"]
    cache = cost.Cache(tmp_path / "cache.json")
    model = cost.model_for(runs[0].scene, [8, 16], cache)
    assert sorted(model.points) == [8, 16]
    for L, pt in model.points.items():
        assert pt["seconds_per_event"] == pytest.approx(pt["wall"] / pt["events"]) and pt["events"] > 0
        assert pt["events_per_strain_site"] == pytest.approx(pt["events"] / (pt["N"] * pt["strain"]))
    r32 = runs[2]
    est = model.estimate(32, r32.scene.run.realisations, r32.total_strain)
    assert not est["measured"]
    assert est["core_hours"] * 3600 == pytest.approx(est["events"] * model.seconds_per_event(32))
    assert model.seconds_per_event(32) >= model.seconds_per_event(16) > 0
    out = ensemble.run_to_file(r32.scene, tmp_path / "L32.h5", checkpoint_interval=0)
    res = store.read_results(out)
    engine_hours = float(res["realisations"]["wall_time"].sum()) / 3600
    events = float(res["realisations"]["events"].sum())
    print(f"L=32: estimated {est['core_hours'] * 3600:.3g} core-s, engine {engine_hours * 3600:.3g} s "
          f"(ratio {est['core_hours'] / engine_hours:.2f}); events recorded {events:.3g}, estimated (warm-up "
          f"included) {est['events']:.3g}")
    # events per strain per site = 1/<dgamma>, nearly independent of L: 0.1-0.5% off on every production run
    recorded = r32.scene.run.strain / r32.total_strain
    assert abs(events / (est["events"] * recorded) - 1) < 0.1


# ---------------------------------------------------------------- job scripts
def _directives(path, prefix):
    return [ln.split(None, 1)[1].strip() for ln in path.read_text().splitlines() if ln.startswith(prefix)]


def _task_lines(path):
    return [ln for ln in path.read_text().splitlines() if re.match(r"^\s+\d+\) ", ln)]


@pytest.mark.parametrize("scheduler,prefix,launcher", [("slurm", "#SBATCH", "srun"), ("pbs", "#PBS", "mpiexec")])
def test_job_writer_directives_tasks_chunks_and_merge(tmp_path, scheduler, prefix, launcher):
    camp = cp.load(_write(tmp_path, GOOD.replace("realisations = 4", "realisations = 5")))
    d = tmp_path / "dir"
    # --ntasks 1: every task (chunks of 2 and 1) asks for one rank, so one array holds them all
    rc = cli.main(["campaign", "jobs", str(_write(tmp_path, GOOD.replace("realisations = 4", "realisations = 5"))),
                   "--scheduler", scheduler, "--dir", str(d), "--ntasks", "1", "--time", "02:00:00",
                   "--chunk", "2", "--setup", ""])  # no set-up: the stub launcher below stays first on PATH
    assert rc == 0
    arr = d / "jobs" / f"array.{scheduler}.sh"
    dirs = _directives(arr, prefix)
    tasks = _task_lines(arr)
    # ext L8, L16: 5 realisations in chunks of 2 -> 3 tasks each; fs: 3 realisations -> 2 tasks each
    assert len(tasks) == 3 + 3 + 2 + 2
    if scheduler == "slurm":
        assert "--array=0-9" in dirs and "--ntasks=1" in dirs and "--time=02:00:00" in dirs
        assert "--signal=USR1@300" in dirs  # as jobs/slurm_ensemble.sh: the ranks, not only the shell
        assert re.search(r"^srun --kill-on-bad-exit=1 python -m epm_mpi run", arr.read_text(), re.M)
    else:
        assert "-J 0-9" in dirs and "-l walltime=02:00:00" in dirs
        assert "-l select=1:ncpus=1:mpiprocs=1" in dirs
    for x in dirs:
        assert "#" not in x
    assert "SCENE=scenes/ext_L8.toml; OUT=chunks/ext_L8.r000004-000004.h5; " \
           "SETS='--set run.first_realisation=4 --set run.realisations=1'" in arr.read_text()
    for r in camp.runs:  # every scene file is the run's full scene
        sc = scene_from_toml((d / "scenes" / f"{r.stem}.toml").read_text())
        assert not restart.scene_differences(sc, r.scene)
    merge = (d / "jobs" / f"merge.{scheduler}.sh").read_text()
    assert ("[ -e ext_L8.h5 ] || python -m epm_mpi merge chunks/ext_L8.r000000-000001.h5 "
            "chunks/ext_L8.r000002-000003.h5 chunks/ext_L8.r000004-000004.h5 -o ext_L8.h5") in merge
    sub = (d / "jobs" / f"submit_{scheduler}.sh").read_text()
    assert ("--dependency=afterok:$jid" if scheduler == "slurm" else "-W depend=afterok:$jid") in sub
    if BASH is None:
        return
    # run task 2 (third chunk of ext L8) with the launcher replaced by a stub that records its arguments
    bindir = tmp_path / "bin"
    bindir.mkdir()
    (bindir / launcher).write_text('#!/bin/sh\nprintf "%s\\n" "$@" > "$STUB_ARGS"\n')
    (bindir / launcher).chmod(0o755)
    envx = dict(os.environ, PATH=f"{bindir}{os.pathsep}{os.environ['PATH']}", STUB_ARGS=str(tmp_path / "args"),
                SLURM_ARRAY_TASK_ID="2", PBS_ARRAY_INDEX="2")

    def launch():
        if (tmp_path / "args").exists():
            (tmp_path / "args").unlink()
        p = subprocess.run([BASH, str(arr)], cwd=tmp_path, env=envx, capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stderr
        return (tmp_path / "args").read_text().splitlines() if (tmp_path / "args").exists() else None

    args = launch()
    assert args[args.index("run") + 1] == "scenes/ext_L8.toml"
    assert args[args.index("-o") + 1] == "chunks/ext_L8.r000004-000004.h5"
    assert "--restart" not in args and "run.first_realisation=4" in args and "run.realisations=1" in args
    restart.Checkpoint.create(d / "chunks" / "ext_L8.r000004-000004.h5.checkpoint", camp.runs[0].scene)
    assert "--restart" in launch()
    (d / "chunks" / "ext_L8.r000004-000004.h5").write_text("done")
    assert launch() is None  # a finished output: the task exits 0 without launching


def test_jobs_without_chunks_run_each_run_whole(tmp_path):
    f = _write(tmp_path, GOOD)
    assert cli.main(["campaign", "jobs", str(f), "--scheduler", "slurm", "--dir", str(tmp_path / "d")]) == 0
    # ext: 4 realisations a run -> 4 ranks; fs: 3 -> 3 ranks (not the default 32 of --ntasks)
    arrs = {n: tmp_path / "d" / "jobs" / f"array.{n}ranks.slurm.sh" for n in (4, 3)}
    assert [len(_task_lines(a)) for a in arrs.values()] == [2, 2]
    assert all("first_realisation" not in a.read_text() for a in arrs.values())
    assert not (tmp_path / "d" / "jobs" / "merge.slurm.sh").exists()


@pytest.mark.parametrize("scheduler,prefix,launcher", [("slurm", "#SBATCH", "srun"), ("pbs", "#PBS", "mpiexec")])
def test_each_job_task_asks_for_the_ranks_its_realisations_can_use(tmp_path, scheduler, prefix, launcher):
    """--chunk 4 of 7 realisations: chunks of 4 and 3 ask for 4 and 3 ranks (not --ntasks, 32 by default:
    an ensemble spreads realisations over ranks, so a rank beyond the chunk's realisations idles); a run of
    3 realisations, unchunked, asks for 3; --ntasks caps them all."""
    f = _write(tmp_path, GOOD.replace("realisations = 4", "realisations = 7"))
    d = tmp_path / "d"
    assert cli.main(["campaign", "jobs", str(f), "--scheduler", scheduler, "--dir", str(d), "--chunk", "4",
                     "--setup", ""]) == 0  # no set-up: the stub launcher below stays first on PATH
    jobs = d / "jobs"
    assert not (jobs / f"array.{scheduler}.sh").exists()
    want = {4: ["chunks/ext_L8.r000000-000003.h5", "chunks/ext_L16.r000000-000003.h5"],
            3: ["chunks/ext_L8.r000004-000006.h5", "chunks/ext_L16.r000004-000006.h5", "fs_L8_sigma0.45.h5",
                "fs_L8_sigma0.5.h5"]}
    arrs = {}
    for n, outs in want.items():
        arr = arrs[n] = jobs / f"array.{n}ranks.{scheduler}.sh"
        dirs = _directives(arr, prefix)
        assert [re.search(r"OUT=(\S+);", t).group(1) for t in _task_lines(arr)] == outs
        if scheduler == "slurm":
            assert f"--ntasks={n}" in dirs and f"--array=0-{len(outs) - 1}" in dirs
            assert not any(x.startswith("--ntasks=") and x != f"--ntasks={n}" for x in dirs)
        else:
            assert f"-l select=1:ncpus={n}:mpiprocs={n}" in dirs and f"-J 0-{len(outs) - 1}" in dirs
    sub = (jobs / f"submit_{scheduler}.sh").read_text()
    submit = "sbatch --parsable" if scheduler == "slurm" else "qsub"
    assert f"jid4=$({submit} jobs/array.4ranks.{scheduler}.sh)" in sub
    assert f"jid3=$({submit} jobs/array.3ranks.{scheduler}.sh)" in sub
    assert ("--dependency=afterok:$jid4:$jid3 " if scheduler == "slurm" else "-W depend=afterok:$jid4:$jid3 ") in sub
    if BASH is not None:  # task 0 of the 3-rank array is the remainder chunk of ext L8
        bindir = tmp_path / "bin"
        bindir.mkdir()
        (bindir / launcher).write_text('#!/bin/sh\nprintf "%s\\n" "$@" > "$STUB_ARGS"\n')
        (bindir / launcher).chmod(0o755)
        envx = dict(os.environ, PATH=f"{bindir}{os.pathsep}{os.environ['PATH']}", STUB_ARGS=str(tmp_path / "args"),
                    SLURM_ARRAY_TASK_ID="0", PBS_ARRAY_INDEX="0")
        p = subprocess.run([BASH, str(arrs[3])], cwd=tmp_path, env=envx, capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stderr
        args = (tmp_path / "args").read_text().splitlines()
        assert args[args.index("-o") + 1] == "chunks/ext_L8.r000004-000006.h5" and "run.realisations=3" in args
    # --ntasks is a maximum: with 2, every task asks for 2 ranks, all in one array
    assert cli.main(["campaign", "jobs", str(f), "--scheduler", scheduler, "--dir", str(tmp_path / "d2"),
                     "--chunk", "4", "--ntasks", "2"]) == 0
    dirs = _directives(tmp_path / "d2" / "jobs" / f"array.{scheduler}.sh", prefix)
    assert ("--ntasks=2" if scheduler == "slurm" else "-l select=1:ncpus=2:mpiprocs=2") in dirs


# ---------------------------------------------------------------- the smoke campaign, end to end
@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    d = tmp_path_factory.mktemp("smoke_ref")
    p = run(["campaign", "run", SMOKE, "--dir", d / "c", "-q"], n=2, cwd=d, timeout=600)
    assert p.returncode == 0, p.stderr
    return d / "c"


@pytest.mark.slow  # ~45 s on the shared 2-core machine (calibration, three 2-rank campaign runs)
@needs_mpirun
def test_smoke_campaign_killed_and_rerun_gives_the_uninterrupted_results(tmp_path, uninterrupted):
    camp = cp.load(SMOKE)
    d = tmp_path / "c"
    # plan first (fresh cost cache: the calibration runs here)
    p = run(["campaign", "plan", SMOKE, "--dir", d], cwd=tmp_path, EPM_MPI_COST_CACHE=tmp_path / "cost.json")
    assert p.returncode == 0, p.stderr
    assert p.stdout.count(".h5") == len(camp.runs) and "total:" in p.stdout and not d.exists()
    # kill the 2-rank campaign once the third run's output exists and a later run is in progress (logged as
    # running, not yet written): killed then, that run's session must be found 'running' and marked 'killed'
    third = d / camp.runs[2].output

    def in_a_later_run():
        if not third.exists():
            return False
        try:
            logd = json.loads((d / cp.LOG_NAME).read_text())
        except (OSError, ValueError):
            return False
        return any(s["outcome"] == "running" and not (d / out).exists()
                   for out, e in logd["runs"].items() for s in e["sessions"])
    proc = start(["campaign", "run", SMOKE, "--dir", d, "-q", "--checkpoint-interval", "0.05"], n=2, cwd=tmp_path)
    try:
        wait_for(in_a_later_run, 300, f"{third} and a later run in progress", proc)
    finally:
        kill_group(proc)
        proc.communicate()
    missing = [r.output for r in camp.runs if not (d / r.output).exists()]
    assert missing, "the campaign finished before it was killed: the test proves nothing"
    logd = json.loads((d / cp.LOG_NAME).read_text())
    assert any(s["outcome"] == "running" for e in logd["runs"].values() for s in e["sessions"])
    p = run(["campaign", "plan", SMOKE, "--dir", d], cwd=tmp_path, EPM_MPI_COST_CACHE=tmp_path / "cost.json")
    assert p.returncode == 0 and " done" in p.stdout and "to do" in p.stdout + "partial", p.stdout
    p = run(["campaign", "run", SMOKE, "--dir", d], n=2, cwd=tmp_path, timeout=600)
    assert p.returncode == 0, p.stderr
    assert "done, skipped" in p.stderr
    for r in camp.runs:
        a, b = store.read_results(uninterrupted / r.output), store.read_results(d / r.output)
        assert not compare_results(a, b), (r.output, compare_results(a, b))
        assert not list(d.glob(f"{r.output}.checkpoint"))
    logd = json.loads((d / cp.LOG_NAME).read_text())
    sessions = [s for e in logd["runs"].values() for s in e["sessions"]]
    assert any(s["outcome"] == "killed" for s in sessions)
    assert all(s["outcome"] in ("done", "killed") for s in sessions)
    assert all(e["sessions"][-1]["outcome"] == "done" for e in logd["runs"].values())
    # a third run does nothing
    p = run(["campaign", "run", SMOKE, "--dir", d, "-q"], cwd=tmp_path)
    assert p.returncode == 0 and json.loads((d / cp.LOG_NAME).read_text()) == logd
    # report: estimate beside actual, per member
    p = run(["campaign", "report", SMOKE, "--dir", d, "--json"], cwd=tmp_path,
            EPM_MPI_COST_CACHE=tmp_path / "cost.json")
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    assert [m["member"] for m in rep] == camp.members()
    for m in rep:
        assert m["done"] == m["runs"] and m["actual_core_hours"] > 0 and m["estimate_core_hours"] > 0
        # the ratio split in two: events (the model's physics) times time per event (the machine)
        assert abs(m["events_over_estimate"] - 1) < 0.1
        assert m["actual_over_estimate"] == pytest.approx(m["events_over_estimate"]
                                                          * m["time_per_event_over_estimate"])


def _blocks(rng, n_real, blocks, fields, trend=0.0):
    """Block sums of a stationary series (noise about 1), or one that rises by ``trend`` per block."""
    v = 1.0 + 0.01 * rng.standard_normal((n_real, blocks, fields))
    return v + trend * np.arange(blocks)[None, :, None]


def test_stationarity_verdict_says_not_checked_when_no_strain_blocks_are_recorded():
    """A member none of whose outputs records a block series gets "not checked", naming what to record,
    never "stationary"; a trend in one output makes its member NOT stationary."""
    from epm_mpi.observables import FLOW_FIELDS, SIGNAL_FIELDS
    camp, rng = cp.load(SMOKE), np.random.default_rng(3)
    results = {}
    for r in camp.runs:
        reals = {"S_counts": np.ones((4, 5))}
        if r.member == "extremal":
            reals["signal_blocks"] = _blocks(rng, 4, 4, len(SIGNAL_FIELDS))
        if r.member == "flow":
            reals["flow_windows"] = _blocks(rng, 4, 4, len(FLOW_FIELDS))
        results[r.output] = {"path": r.output, "scene": r.scene, "realisations": reals}
    verdict = {s["member"]: s for s in cp.stationarity(camp, Path("."), results, 3.0)}
    assert verdict["extremal"]["verdict"] == "stationary" and verdict["extremal"]["checked"] == 2
    assert verdict["flow"]["verdict"] == "stationary"
    fs = verdict["fixed_stress"]
    assert fs["verdict"].startswith("not checked") and '"flow"' in fs["verdict"] and fs["checked"] == 0
    assert '"signal"' not in fs["verdict"]  # a fixed-stress scene may not record it
    # one fixed-stress output with flow windows: checked, and the verdict says how many were
    one = next(r.output for r in camp.runs if r.member == "fixed_stress")
    results[one]["realisations"]["flow_windows"] = _blocks(rng, 4, 4, len(FLOW_FIELDS))
    fs = {s["member"]: s for s in cp.stationarity(camp, Path("."), results, 3.0)}["fixed_stress"]
    assert fs["verdict"].startswith("stationary (1 of 4 outputs checked")
    ext = next(r.output for r in camp.runs if r.member == "extremal")
    results[ext]["realisations"]["signal_blocks"] = _blocks(rng, 4, 4, len(SIGNAL_FIELDS), trend=0.05)
    assert {s["member"]: s for s in cp.stationarity(camp, Path("."), results, 3.0)}["extremal"]["verdict"] \
        == "NOT stationary"


@pytest.mark.slow  # ~20 s per fit of the 8 files on the shared 2-core machine, three fits
@needs_mpirun
def test_smoke_campaign_fit_gives_the_table_with_drift_and_stationarity(uninterrupted):
    # L = 8, 16: the default tau window [10, L] would span less than a decade and be refused; set one
    win = ["--window", "S=1:"]
    # one fit, both outputs written to files
    jf, mf = uninterrupted.parent / "table.json", uninterrupted.parent / "table.md"
    p = run(["campaign", "fit", SMOKE, "--dir", uninterrupted, "--json", jf, "--markdown", mf,
             "--n-resamples", "40", *win], cwd=uninterrupted.parent)
    assert p.returncode == 0 and p.stdout == "", p.stderr
    md = mf.read_text()
    assert "| quantity |" in md and "Stationarity per member" in md
    out = json.loads(jf.read_text())
    (t,) = out["tables"]
    assert t["d"] == 2
    names = {r["name"] for r in t["table"]}
    assert {"nu", "Sigma_c", "d_f", "z", "tau", "theta"} <= names
    for r in t["table"]:
        assert r["value"] is not None and r["drift_from"]
        if r["name"] == "tau":  # per-size estimate: drift against the next smaller size
            assert r["drift_from"] == "value at L=8" and r["drift"] is not None
    assert [s["member"] for s in t["stationarity"]] == cp.load(SMOKE).members()
    verdicts = {s["member"]: s["verdict"] for s in t["stationarity"]}
    assert verdicts["extremal"] in ("stationary", "NOT stationary")
    assert verdicts["fixed_stress"].startswith("not checked")  # S, T and P(x) only: no strain blocks
    # core-hours per number: its own file for a per-size row, the extremal member's files for fits over L
    camp, log = cp.load(SMOKE), cp.read_log(uninterrupted)["runs"]
    spent = {r.output: cp.actual_core_hours(log[r.output]) for r in camp.runs}
    extremal = sum(spent[r.output] for r in camp.runs if r.scene.protocol.kind == "extremal")
    for r in t["table"]:
        if r["name"] == "nu":
            assert r["core_hours"] == pytest.approx(extremal)
        if r["name"] == "tau":
            sigma = float(re.search(r"Sigma=([0-9.]+)", r["sizes"]).group(1))
            (mine,) = [q.output for q in camp.runs if q.scene.protocol.kind == "fixed_stress"
                       and q.L == r["extra"]["L"] and "flow" not in q.scene.record
                       and math.isclose(q.scene.protocol.sigma, sigma)]
            assert r["core_hours"] == pytest.approx(spent[mine]) and 0 < spent[mine] < extremal + spent[mine]
    # the same numbers as `fit` on the same files (the campaign layer adds no fitting of its own)
    files = [str(uninterrupted / r.output) for r in cp.load(SMOKE).runs]
    q = run(["fit", *files, "--json", "--n-resamples", "40", *win], cwd=uninterrupted.parent)
    ref = json.loads(q.stdout)
    assert t["fit"]["estimates"] == ref["estimates"]


def _split_smoke(tmp_path, done_dir):
    """The smoke campaign as two campaign files (the extremal member; the others), each with a directory
    holding its outputs and the log, copied from the finished smoke campaign ``done_dir``."""
    head, *members = SMOKE.read_text().split("[[members]]")
    parts = {"part_a": [m for m in members if 'name = "extremal"' in m],
             "part_b": [m for m in members if 'name = "extremal"' not in m]}
    out = []
    for name, ms in parts.items():
        f = _write(tmp_path, re.sub(r'name = "smoke_2d"', f'name = "{name}"', head) + "".join(
            "[[members]]" + m for m in ms), f"{name}.toml")
        d = tmp_path / name
        d.mkdir()
        for r in cp.load(f).runs:
            shutil.copy(done_dir / r.output, d / r.output)
        shutil.copy(done_dir / cp.LOG_NAME, d / cp.LOG_NAME)
        out.append((f, d))
    return out


@pytest.mark.slow  # two fits of the smoke campaign's files (shared fixture)
@needs_mpirun
def test_campaign_fit_with_another_campaign_is_the_table_of_both_together(tmp_path, uninterrupted):
    """`campaign fit A --with B:DIR` is one table over both campaigns' outputs: the same estimates, drifts and
    core-hours as the campaign that held both members, and each member's stationarity under its campaign."""
    (fa, da), (fb, db) = _split_smoke(tmp_path, uninterrupted)
    win = ["--window", "S=1:", "--n-resamples", "40"]
    whole, both = tmp_path / "whole.json", tmp_path / "both.json"
    p = run(["campaign", "fit", SMOKE, "--dir", uninterrupted, "--json", whole, *win], cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    p = run(["campaign", "fit", fa, "--dir", da, "--with", f"{fb}:{db}", "--json", both, *win], cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    # the copies sit at other paths: compare the tables with each file's directory left out
    w = json.loads(whole.read_text().replace(f"{uninterrupted}/", "DIR/"))
    b = json.loads(both.read_text().replace(f"{da}/", "DIR/").replace(f"{db}/", "DIR/"))
    assert b["campaign"] == "part_a+part_b" and [c["name"] for c in b["campaigns"]] == ["part_a", "part_b"]
    (tw,), (tb,) = w["tables"], b["tables"]
    assert tb["fit"]["estimates"] == tw["fit"]["estimates"]
    key = lambda r: (r["name"], r["sizes"], json.dumps(r["extra"], sort_keys=True))  # noqa: E731
    rows_w, rows_b = {key(r): r for r in tw["table"]}, {key(r): r for r in tb["table"]}
    assert rows_w.keys() == rows_b.keys() and rows_w
    for k, r in rows_w.items():
        assert rows_b[k]["core_hours"] == pytest.approx(r["core_hours"]), k
        assert rows_b[k]["drift"] == (pytest.approx(r["drift"]) if r["drift"] is not None else None), k
    assert [s["member"] for s in tb["stationarity"]] == ["part_a/extremal", "part_b/fixed_stress", "part_b/flow"]
    assert [s["verdict"] for s in tb["stationarity"]] == [s["verdict"] for s in tw["stationarity"]]


def _est(name, value, source, extra, method="m"):
    return {"name": name, "value": value, "ci": [value - 0.01, value + 0.01], "source": source, "method": method,
            "extra": extra, "window": {"S": [10, 100]}}


def test_paper_rows_carry_drift_and_cost_and_say_why_a_paper_row_is_missing():
    theta = _est("theta", 0.6, "fixed_stress L=256 Sigma=0.52", {"L": 256, "from": "px", "form": "offset"})
    small = _est("theta", 0.7, "fixed_stress L=128 Sigma=0.52", {"L": 128, "from": "px", "form": "offset"})
    sc = _est("Sigma_c", 0.52, "extremal, L = 32,64", {})
    fit = {"by_exponent": [
        {"exponent": "theta", "role": "paper", "method": "P(x)", "status": "accepted", "estimate": theta},
        {"exponent": "theta", "role": "other", "method": "m", "status": "accepted", "estimate": small},
        {"exponent": "tau", "role": "paper", "method": "overlap", "status": "not measured", "estimate": None},
        {"exponent": "Sigma_c", "role": "paper", "method": "ext", "status": "accepted", "estimate": sc}],
        "errors": ["tau from the overlap of sizes at Sigma=0.5: refused: far",
                   "tau from the overlap of sizes at Sigma=0.52: refused: near"], "skipped": [],
        "files": [{"kind": "fixed_stress"}]}
    rows = [dict(theta, drift=-0.02, drift_from="value at L=128", core_hours=0.4)]
    paper = {p["exponent"]: p for p in cp.paper_rows(rows, fit)}
    assert paper["theta"]["drift"] == -0.02 and paper["theta"]["core_hours"] == 0.4
    assert paper["theta"]["others"] == []  # the L = 128 row is in the full table, not beside the paper's
    assert paper["tau"]["estimate"] is None and paper["tau"]["why"].endswith("refused: near")
    md = "\n".join(cp.fit._paper_markdown(list(paper.values())))
    assert "| tau | - | - | not measured |" in md and "refused: near" in md and "| 0.40 |" in md


@pytest.mark.parametrize("spec, named", [("no/such.toml", "--with no/such.toml"),
                                         ("SMOKE", "already in the fit")])
def test_campaign_fit_with_a_bad_campaign_is_refused_naming_it(tmp_path, capsys, spec, named):
    spec = str(SMOKE) if spec == "SMOKE" else spec
    rc = cli.main(["campaign", "fit", str(SMOKE), "--dir", str(tmp_path / "empty"), "--with", spec])
    err = capsys.readouterr().err
    assert rc == 2 and named in err and "no finished outputs" not in err, err


@pytest.mark.slow  # the smoke campaign under 2 ranks (shared fixture)
@needs_mpirun
def test_outputs_outside_the_log_cost_their_engine_wall_times(tmp_path, uninterrupted):
    """Chunks run by job scripts and merged leave no session in campaign_log.json: the table's core-hours
    fall back to the files' per-realisation wall times instead of going missing."""
    camp = cp.load(SMOKE)
    results = {r.output: store.read_results(uninterrupted / r.output) for r in camp.runs}
    rows = [{"name": "nu", "sizes": "extremal, L = 8,16", "extra": {}}]
    cp.attach_core_hours(rows, camp, tmp_path, results)  # tmp_path: no log
    ext = sum(float(results[r.output]["realisations"]["wall_time"].sum()) for r in camp.runs
              if r.scene.protocol.kind == "extremal") / 3600
    assert ext > 0 and rows[0]["core_hours"] == pytest.approx(ext)
    cp.attach_core_hours(rows, camp, uninterrupted, results)  # with the log: the sessions' core-hours
    logged = cp.read_log(uninterrupted)["runs"]
    assert rows[0]["core_hours"] == pytest.approx(sum(cp.actual_core_hours(logged[r.output]) for r in camp.runs
                                                     if r.scene.protocol.kind == "extremal"))
    assert rows[0]["core_hours"] > ext  # start-up and writing are in the sessions, not in the engine times


@pytest.mark.parametrize("outputs, named", [(["--json", "--markdown"], "both print"),
                                            (["--json", "no/such/dir/t.json"], "--json no/such/dir/t.json"),
                                            (["--markdown", "."], "--markdown .")])
def test_campaign_fit_refuses_unwritable_outputs_before_fitting(tmp_path, capsys, outputs, named):
    # the directory holds no outputs: a refusal after the outputs were read would say so instead
    rc = cli.main(["campaign", "fit", str(SMOKE), "--dir", str(tmp_path / "empty"), *outputs])
    err = capsys.readouterr().err
    assert rc == 2 and named in err and "no finished outputs" not in err, err


def test_an_output_of_another_scene_is_refused_before_any_work(tmp_path, capsys):
    f = _write(tmp_path, GOOD)
    camp = cp.load(f)
    d = tmp_path / "dir"
    d.mkdir()
    other = camp.runs[1].scene  # ext L16 written under ext_L8's name
    store.write_results(d / camp.runs[0].output, other, [], [], {})
    rc = cli.main(["campaign", "run", str(f), "--dir", str(d)])
    err = capsys.readouterr().err
    assert rc == 2 and "holds another scene" in err and "lattice.L" in err, err
    assert sorted(p.name for p in d.iterdir()) == [camp.runs[0].output]


@pytest.mark.slow
def test_max_L_runs_the_small_sizes_only_and_a_later_run_does_the_rest(tmp_path):
    """`campaign run --max-L 8` leaves the L = 16 runs alone; the same call again skips what is done."""
    from epm_mpi.ensemble import SerialComm
    camp = cp.load(REPO / "campaigns" / "smoke_2d.toml")
    small = [r for r in camp.runs if r.scene.lattice.L <= 8]
    assert small and len(small) < len(camp.runs)
    lines = []
    cp.run_campaign(camp, tmp_path, SerialComm(), log=lines.append, max_L=8)
    for r in camp.runs:
        assert (tmp_path / r.output).exists() == (r.scene.lattice.L <= 8), r.label
    assert sum("held back" in m for m in lines) == len(camp.runs) - len(small)
    lines.clear()
    cp.run_campaign(camp, tmp_path, SerialComm(), log=lines.append, max_L=8)
    assert sum("done, skipped" in m for m in lines) == len(small)


def test_a_session_logged_running_is_running_while_its_process_lives_and_killed_after():
    import socket
    import sys
    host = socket.gethostname()
    assert cp.session_state({"outcome": "running", "host": host, "pid": os.getpid()}) == "running"
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    assert cp.session_state({"outcome": "running", "host": host, "pid": gone.pid}) == "killed"
    assert cp.session_state({"outcome": "running"}) == "killed"  # logged before hosts were recorded
    assert cp.session_state({"outcome": "running", "host": host + "-other", "pid": 1}).startswith("running")
    assert cp.session_state({"outcome": "done", "host": host, "pid": os.getpid()}) == "done"


# ---------------------------------------------------------------- branched members (epm_mpi.branching)
BRANCHED = GOOD.replace('strain = 5.0', 'strain = 5.0\nbranch = true', 1).replace(
    'strain = 4.0', 'strain = 4.0\nbranch = true\n[members.equilibration]\nz_max = 2.5', 1)


def test_a_branched_member_equilibrates_once_per_run_and_its_files_name_the_state(tmp_path):
    from epm_mpi.ensemble import SerialComm
    camp = cp.load(_write(tmp_path, BRANCHED))
    assert all(r.branched for r in camp.runs)
    assert camp.runs[2].rule.z_max == 2.5 and camp.runs[0].rule.z_max == 2.0
    assert camp.runs[0].scene.run.branch_from == "equilibration/ext_L8.state.h5"
    d = tmp_path / "dir"
    assert [cp.status(r, d) for r in camp.runs] == ["to do (equilibration first)"] * 4
    lines = []
    cp.run_campaign(camp, d, SerialComm(), log=lines.append)
    assert sum("equilibrating" in m for m in lines) == 4
    for r in camp.runs:
        st = store.read_state_file(d / r.state_file)
        assert st["record"]["stationary"]
        res = store.read_results(d / r.output)
        assert res["attrs"]["branch_digest"] == st["digest"]
        assert cp.status(r, d) == "done"
        assert cp.equilibration_core_hours(r, d) > 0
    log = cp.read_log(d)["runs"]
    assert all(log[r.state_file]["sessions"][0]["ranks"] == 1 for r in camp.runs)
    lines.clear()
    cp.run_campaign(camp, d, SerialComm(), log=lines.append)
    assert not any("equilibrating" in m for m in lines) and sum("skipped" in m for m in lines) == 4
    # a clone without the state files (only the outputs committed): nothing to do, nothing equilibrated again
    shutil.move(d / "equilibration", tmp_path / "kept")
    est = {k: {"events": 1.0, "core_hours": 1.0, "measured": True, "independent_core_hours": 1.0}
           for r in camp.runs for k in (r.output, r.state_file)}
    rows = cp.plan_rows(camp, d, est)
    assert [row["status"] for row in rows] == ["done (not kept; its output is)", "done"] * 4
    assert "(0 core-s not done yet)" in cp.format_plan(camp, d, rows, "cache")
    lines.clear()
    cp.run_campaign(camp, d, SerialComm(), log=lines.append)
    assert not any("equilibrating" in m for m in lines) and sum("skipped" in m for m in lines) == 4
    shutil.rmtree(d / "equilibration", ignore_errors=True)
    shutil.move(tmp_path / "kept", d / "equilibration")
    # a state file replaced after the run: its outputs no longer count as the campaign's
    r = camp.runs[1]
    (d / r.state_file).rename(d / "old.h5")
    (d / r.state_file).write_bytes((d / camp.runs[0].state_file).read_bytes())  # L = 8's state: another lattice
    assert cp.status(r, d) == "mismatch"


def test_the_plan_prints_equilibrations_beside_branches_and_the_saving(tmp_path, capsys, monkeypatch):
    camp = cp.load(_write(tmp_path, BRANCHED))
    est = {}
    for r in camp.runs:
        est[r.output] = {"events": 1e6, "core_hours": 1.0, "measured": True, "independent_core_hours": 3.0}
        est[r.state_file] = {"events": 2e5, "core_hours": 0.5, "measured": True}
    rows = cp.plan_rows(camp, tmp_path / "nowhere", est)
    assert [row["stage"] for row in rows] == ["equilibration", "branches"] * 4
    text = cp.format_plan(camp, tmp_path / "nowhere", rows, "cache")
    assert "4 equilibrations 2 core-h" in text and "branches 4 core-h = 6 core-h, against 12 core-h" in text
    assert "saves 6 core-h" in text


@pytest.mark.parametrize("scheduler, dep", [("slurm", "--dependency=afterok:$jeq"), ("pbs", "-W depend=afterok:$jeq")])
def test_jobs_equilibrate_first_on_one_rank_and_the_arrays_wait_for_it(tmp_path, scheduler, dep):
    camp = cp.load(_write(tmp_path, BRANCHED))
    d = tmp_path / "dir"
    cp.write_jobs(camp, d, scheduler, 32, "01:00:00", 0, equilibration_walltime="00:20:00")
    eq = (d / "jobs" / f"equilibrate.{scheduler}.sh").read_text()
    assert ("#SBATCH --ntasks=1" in eq and "#SBATCH --time=00:20:00" in eq and "#SBATCH --array=0-3" in eq) \
        if scheduler == "slurm" else ("select=1:ncpus=1" in eq and "walltime=00:20:00" in eq and "-J 0-3" in eq)
    assert "epm_mpi equilibrate" in eq and "--z-max 2.5" in eq
    sub = (d / "jobs" / f"submit_{scheduler}.sh").read_text().splitlines()
    first = next(i for i, line in enumerate(sub) if "equilibrate" in line)
    arrays = [line for line in sub if "array" in line and ("sbatch" in line or "qsub" in line)]
    assert arrays and all(dep in line for line in arrays)
    assert all(sub.index(line) > first for line in arrays)
    sc = scene_from_toml((d / "scenes" / "ext_L8.equilibration.toml").read_text())
    assert sc.run.realisations == 1 and not sc.run.branch_from
    assert scene_from_toml((d / "scenes" / "ext_L8.toml").read_text()).run.branch_from == \
        "equilibration/ext_L8.state.h5"
    assert cp.walltime_of(0.5) == "01:30:00" and cp.walltime_of(1e-4) == "00:10:00"


# ---------------------------------------------------------------- Sigma relative to Sigma_c (issue 22)
FS_ONLY = """
[campaign]
sigma_c = 0.5219
[base.lattice]
d = 2
[[members]]
name = "fs"
protocol = "fixed_stress"
sizes = [8]
sigma = ["Sigma_c - 0.01", 0.45, "Sigma_c + 0.003", "Sigma_c"]
realisations = 2
warmup_strain = 0.5
strain = 0.5
"""


def test_sigma_c_by_hand_resolves_relative_sigma_in_the_scene_and_the_written_file(tmp_path):
    from epm_mpi.ensemble import SerialComm
    camp = cp.load(_write(tmp_path, FS_ONLY))
    assert not camp.waiting and camp.sigma_c == 0.5219
    assert [r.output for r in camp.runs] == ["fs_L8_sigmaSigma_c-0.01.h5", "fs_L8_sigma0.45.h5",
                                             "fs_L8_sigmaSigma_c+0.003.h5", "fs_L8_sigmaSigma_c.h5"]
    want = [0.5219 - 0.01, 0.45, 0.5219 + 0.003, 0.5219]
    assert [r.scene.protocol.sigma for r in camp.runs] == pytest.approx(want, abs=1e-12)
    assert camp.runs[0].scene.protocol.sigma == 0.5119  # rounded: no float noise in the scene
    assert camp.runs[0].label.endswith("sigma=Sigma_c-0.01=0.5119")
    d = tmp_path / "dir"
    only = dataclasses.replace(camp, runs=camp.runs[:1])  # one tiny run is enough for the file
    cp.run_campaign(only, d, SerialComm())
    res = store.read_results(d / "fs_L8_sigmaSigma_c-0.01.h5")
    assert res["scene"].protocol.sigma == 0.5119 and cp.status(camp.runs[0], d) == "done"
    assert not (d / cp.SIGMA_C_RECORD).exists()  # nothing fitted, nothing recorded
    # another campaign.sigma_c: the same name now holds another scene
    other = cp.load(_write(tmp_path, FS_ONLY.replace("0.5219", "0.53"), "o.toml"))
    assert cp.status(other.runs[0], d) == "mismatch"
    # resolved values are validated and must stay distinct
    for text, field in ((FS_ONLY.replace('"Sigma_c"]', '"Sigma_c + 11"]'),
                         "members[0] (L=8, sigma=Sigma_c+11.0=11.5219): protocol.sigma"),
                        (FS_ONLY.replace("0.5219", "0.46"), "members[0].sigma")):  # Sigma_c - 0.01 = 0.45
        with pytest.raises(cp.CampaignError) as ei:
            cp.load(_write(tmp_path, text, "bad.toml"))
        assert ei.value.field == field, ei.value


FS_NO_SIGMA_C = FS_ONLY.replace("sigma_c = 0.5219", "")
EXT_MEMBER = "[[members]]" + GOOD.split("[[members]]")[1]  # GOOD's extremal member, L = 8, 16


@pytest.mark.parametrize("text, why", [
    (FS_NO_SIGMA_C, "no extremal member of d = 2"),
    # an extremal member of another dimension, or of another model, cannot give this member its Sigma_c
    (FS_NO_SIGMA_C + EXT_MEMBER + "[members.scene.lattice]\nd = 3\n", "no extremal member of d = 2"),
    (FS_NO_SIGMA_C + EXT_MEMBER + "[members.scene.model]\neps = 0.05\n", "have another model"),
    (FS_NO_SIGMA_C + EXT_MEMBER.replace("sizes = [8, 16]", "sizes = [8]"), "has one size"),
    (FS_NO_SIGMA_C + EXT_MEMBER + EXT_MEMBER.replace('"ext"', '"ext2"'), "could each give it"),
], ids=["none", "other d", "other model", "one size", "two members"])
def test_relative_sigma_without_sigma_c_or_an_extremal_member_is_refused_naming_the_field(tmp_path, capsys,
                                                                                          text, why):
    f = _write(tmp_path, text)
    d = tmp_path / "dir"
    for action in ("plan", "run"):
        rc = cli.main(["campaign", action, str(f), "--dir", str(d)])
        err = capsys.readouterr().err
        assert rc == 2 and "members[0].sigma" in err and why in err and "campaign.sigma_c" in err, err
        assert not d.exists()
    with pytest.raises(cp.CampaignError) as ei:
        cp.load(f)
    assert ei.value.field == "members[0].sigma"


LAZY = """
[base.lattice]
d = 2
[[members]]
name = "fs"
protocol = "fixed_stress"
sizes = [8]
sigma = ["Sigma_c - 0.02", 0.45]
realisations = 3
warmup_strain = 0.5
strain = 0.5
branch = true
[[members]]
name = "ext"
protocol = "extremal"
sizes = [8, 16]
realisations = 4
warmup_strain = 1.0
strain = 3.0
"""


def test_relative_sigma_waits_for_the_extremal_fit_then_resolves_to_the_analysed_sigma_c(tmp_path, capsys,
                                                                                         monkeypatch):
    """No campaign.sigma_c: the relative run waits (plan, jobs) until the campaign's extremal member is done;
    `campaign run` then fits Sigma_c (the Sigma_c of `analyse` on those files, rounded to 5 decimals), records
    it in DIR/sigma_c.json, equilibrates and runs the branched relative run; later calls read the record."""
    from epm_mpi.analysis.pipeline import analyse
    from epm_mpi.campaign import sigma_c as sc
    from epm_mpi.ensemble import SerialComm
    f = _write(tmp_path, LAZY)
    camp = cp.load(f)
    assert [r.output for r in camp.waiting] == ["fs_L8_sigmaSigma_c-0.02.h5"]
    assert [r.output for r in camp.runs] == ["fs_L8_sigma0.45.h5", "ext_L8.h5", "ext_L16.h5"]
    (w,) = camp.waiting
    assert w.waiting and w.sigma_from == "ext" and math.isnan(w.scene.protocol.sigma)
    d = tmp_path / "dir"
    # before the extremal outputs exist: the plan says waiting, costs nothing for it, writes nothing
    cache = _fake_cache(tmp_path, camp)
    rc = cli.main(["campaign", "plan", str(f), "--dir", str(d), "--cost-cache", str(cache.path), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["waiting"] == 1 and not d.exists()
    row = next(r for r in out["runs"] if r["output"].endswith("fs_L8_sigmaSigma_c-0.02.h5"))
    assert row["status"] == "waiting for Sigma_c (extremal member ext)" and row["core_hours"] is None
    rc = cli.main(["campaign", "plan", str(f), "--dir", str(d), "--cost-cache", str(cache.path)])
    text = capsys.readouterr().out
    assert rc == 0 and "waiting for Sigma_c (extremal member ext)" in text and "1 runs wait for Sigma_c" in text
    # jobs: the waiting run gets no scene and no task, and the user is told to come back
    assert cli.main(["campaign", "jobs", str(f), "--scheduler", "slurm", "--dir", str(tmp_path / "jobs"),
                     "--equilibration-time", "00:10:00"]) == 0
    assert "1 runs wait for Sigma_c" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "jobs" / "scenes").glob("fs_*.toml")) == [
        "fs_L8_sigma0.45.equilibration.toml", "fs_L8_sigma0.45.toml"]
    # --max-L 8: ext L = 16 held back, so Sigma_c cannot be fitted and the relative run still waits
    lines = []
    part = cp.run_campaign(camp, d, SerialComm(), log=lines.append, max_L=8)
    assert [r.output for r in part.waiting] == [w.output] and not (d / w.output).exists()
    assert any("waiting for Sigma_c" in m for m in lines) and not (d / cp.SIGMA_C_RECORD).exists()
    # the rest: the extremal member first, then the fit, then the relative run
    lines.clear()
    done = cp.run_campaign(camp, d, SerialComm(), log=lines.append)
    assert not done.waiting
    fit_at = next(i for i, m in enumerate(lines) if m.startswith("Sigma_c = "))
    ext_at = next(i for i, m in enumerate(lines) if "running" in m and m.endswith("ext_L16.h5"))
    rel_at = next(i for i, m in enumerate(lines) if "running" in m and m.endswith(w.output))
    assert ext_at < fit_at < rel_at
    ref = analyse([store.read_results(d / o) for o in ("ext_L8.h5", "ext_L16.h5")]).get("Sigma_c")
    sigma_c = round(ref.value, sc.DIGITS)
    rec = json.loads((d / cp.SIGMA_C_RECORD).read_text())["ext"]
    assert rec["value"] == sigma_c and rec["fitted"] == ref.value and rec["ci"] == [ref.lo, ref.hi]
    assert sorted(rec["files"]) == ["ext_L16.h5", "ext_L8.h5"] and rec["error"] > 0
    (rel,) = [r for r in done.runs if r.output == w.output]
    assert rel.scene.protocol.sigma == round(sigma_c - 0.02, 10)
    res = store.read_results(d / w.output)
    assert res["scene"].protocol.sigma == rel.scene.protocol.sigma  # a plain number in the file's scene
    assert store.read_state_file(d / rel.state_file)["scene"].protocol.sigma == rel.scene.protocol.sigma
    assert [r.output for r in done.runs] == ["fs_L8_sigmaSigma_c-0.02.h5", "fs_L8_sigma0.45.h5", "ext_L8.h5",
                                             "ext_L16.h5"]  # file order once resolved
    # later calls take the recorded value, without fitting again; plan shows it done
    monkeypatch.setattr(sc, "fit", lambda *a: pytest.fail("fitted again"))
    again = cp.resolve_sigma_c(cp.load(f), d)
    assert not again.waiting and all(cp.status(r, d) == "done" for r in again.runs)
    rc = cli.main(["campaign", "plan", str(f), "--dir", str(d), "--cost-cache", str(cache.path), "--json"])
    assert rc == 0 and json.loads(capsys.readouterr().out)["waiting"] == 0
    lines.clear()
    cp.run_campaign(cp.load(f), d, SerialComm(), log=lines.append)
    assert sum("done, skipped" in m for m in lines) == 4
    # an extremal output replaced since: the record no longer matches, refused with what to do
    (d / "ext_L8.h5").write_bytes((d / "ext_L8.h5").read_bytes() + b"\0")
    rc = cli.main(["campaign", "plan", str(f), "--dir", str(d), "--cost-cache", str(cache.path)])
    err = capsys.readouterr().err
    assert rc == 2 and "sigma_c.json" in err and "ext_L8.h5" in err and "move the record away" in err, err


def test_relative_sigma_whose_extremal_fit_fails_is_refused_naming_the_field(tmp_path, capsys):
    """Two extremal realisations a size: too few to bootstrap Sigma_c, so `campaign run` runs the extremal
    member, then refuses the relative run (exit 2, its field and the fit's reason named, nothing recorded)."""
    f = _write(tmp_path, LAZY.replace("realisations = 4", "realisations = 2").replace("branch = true\n", ""))
    d = tmp_path / "dir"
    rc = cli.main(["campaign", "run", str(f), "--dir", str(d), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "members[0].sigma" in err and "the fit over its outputs failed" in err, err
    assert (d / "ext_L16.h5").exists() and not (d / "fs_L8_sigmaSigma_c-0.02.h5").exists()
    assert not (d / cp.SIGMA_C_RECORD).exists()


def test_a_fixed_stress_member_records_strain_blocks_unless_its_scene_says(tmp_path):
    """Issue 22: fixed-stress members record flow windows by default, so `campaign fit` can check their
    recorded part for stationarity; a member that lists what to record keeps its list."""
    c = cp.load(_write(tmp_path, GOOD))
    fs = [r for r in c.runs if r.member == "fs"]
    assert fs and all(r.scene.record == cp.FIXED_STRESS_RECORD == ("S", "T", "px", "flow") for r in fs)
    assert all(r.scene.record == ("S", "T", "signal") for r in c.runs if r.member == "ext")
    told = GOOD.replace('strain = 4.0', 'strain = 4.0\n[members.scene.observables]\nrecord = ["S", "px"]', 1)
    assert all(r.scene.record == ("S", "px") for r in cp.load(_write(tmp_path, told, "t.toml")).runs
               if r.member == "fs")
