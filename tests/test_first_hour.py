"""A new user's first hour (issue 37): runs that can measure nothing are warned of, absurd strains refused,
idle ranks noted, the stored scene holds every setting, summary says where a branched file started, a stop
by a signal is reported as a stop, the equilibrate log names its tested fraction, and a cold numba cache is
announced before the compile."""
from __future__ import annotations

import json
import logging

import h5py
import pytest

from epm_mpi import cli, ensemble, jit, store
from epm_mpi.scene import scene_from_toml

from mpi_helpers import needs_mpirun, run

FLOWING = ["run", "scenes/fixed_stress_2d.toml", "--set", "lattice.L=16", "--set", "run.strain=2",
           "--set", "run.warmup_strain=1", "--set", "run.realisations=2", "--set", "protocol.sigma=5"]


@pytest.fixture(scope="module")
def flowing(tmp_path_factory):
    """Fixed stress far above Sigma_c (the issue's repro, smaller): every realisation flows, no avalanche."""
    from mpi_helpers import REPO
    out = tmp_path_factory.mktemp("flowing") / "fs.h5"
    q = run(FLOWING + ["-o", str(out)], cwd=REPO)
    assert q.returncode == 0, q.stderr
    return out, q.stderr


def test_a_run_that_records_no_avalanche_warns_at_its_end(flowing):
    out, err = flowing
    lines = [ln for ln in err.splitlines() if "WARNING" in ln]
    assert len(lines) == 1, err
    assert "no avalanche was recorded in 2 realisations" in lines[0] and "every realisation flowed (2 of 2)" in lines[0]
    assert "protocol.sigma = 5" in lines[0]


def test_summary_warns_of_a_file_that_measured_nothing(flowing, capsys):
    out, _ = flowing
    assert cli.main(["summary", str(out)]) == 0
    text = capsys.readouterr().out
    assert "warning: no avalanche was recorded in 2 realisations, every realisation flowed (2 of 2)" in text
    assert cli.main(["summary", str(out), "--json"]) == 0
    assert any("no avalanche" in w for w in json.loads(capsys.readouterr().out)["warnings"])


def test_measurement_warnings_only_where_nothing_was_measured():
    sc = cli.load("scenes/fixed_stress_2d.toml", [])
    assert store.measurement_warnings(sc, avalanches=10, flowing=1, n=4) == []
    (w,) = store.measurement_warnings(sc, avalanches=10, flowing=4, n=4)
    assert w.startswith("every realisation flowed (4 of 4)")
    flow = cli.load("scenes/fixed_stress_2d.toml", ["observables.record=['flow']"])
    assert store.measurement_warnings(flow, avalanches=0, flowing=4, n=4) == []  # the flow is what it records


def test_the_stored_scene_holds_every_setting_defaults_included(flowing):
    out, _ = flowing
    with h5py.File(out) as f:
        stored = f.attrs["scene_toml"]
        stored = stored.decode() if isinstance(stored, bytes) else stored
        group = {sec: set(f["scene"][sec].attrs) for sec in f["scene"]}
    every = cli.load("scenes/fixed_stress_2d.toml", []).to_dict(every=True)
    for sec, vals in every.items():
        for key in vals:
            assert f"\n{key} = " in "\n" + stored, f"{sec}.{key} not in the stored scene"
            assert key in group[sec], f"{sec}.{key} not in /scene/{sec}"
    assert "far_field = " in stored and "branch_from = " in stored
    assert scene_from_toml(stored).to_toml() == stored == store.read_results(out)["scene"].to_toml()


def test_summary_shows_the_branch_and_its_equilibration_shortcuts(tmp_path, capsys):
    state = tmp_path / "eq.h5"
    q = run(["equilibrate", "--set", "lattice.L=16", "--set", "engine.precision=float32", "-o", str(state), "-q"])
    assert q.returncode == 0, q.stderr
    out = tmp_path / "b.h5"
    q = run(["run", "--set", "lattice.L=16", "--set", "run.realisations=2", "--set", "run.strain=1",
             "--set", f"run.branch_from={state}", "--set", "engine.precision=float32", "-o", str(out), "-q"])
    assert q.returncode == 0, q.stderr
    assert cli.main(["summary", str(out)]) == 0
    text = capsys.readouterr().out
    (line,) = [ln for ln in text.splitlines() if ln.strip().startswith("branch_from")]
    assert str(state) in line and "stationary" in line and "digest" in line
    (eq,) = [ln for ln in text.splitlines() if ln.strip().startswith("equilibration")]
    assert "equilibrated in float32" in eq
    assert cli.main(["summary", str(out), "--json"]) == 0
    b = json.loads(capsys.readouterr().out)["branch"]
    assert b["branch_from"] == str(state) and b["shortcuts"] == ["equilibrated in float32"]


def test_a_strain_no_run_could_finish_is_refused_before_any_work(tmp_path, capsys):
    from epm_mpi.scene import SceneError
    with pytest.raises(SceneError, match="run.strain"):  # first: a scene that is accepted would run for ever
        cli.load("scenes/fixed_stress_2d.toml", ["lattice.L=16", "run.strain=1e308"])
    out = tmp_path / "o.h5"
    rc = cli.main(["run", "scenes/fixed_stress_2d.toml", "--set", "lattice.L=16", "--set", "run.strain=1e308",
                   "-o", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "run.strain = 1e+308" in err and "at most" in err and "L = 16" in err, err
    assert not out.exists()


def test_time_left_is_said_in_units_a_reader_plans_with():
    assert ensemble.duration(42) == "42 s" and ensemble.duration(3 * 3600) == "3 h"
    assert ensemble.duration(5 * 86400) == "5 days"
    assert len(ensemble.duration(1e300)) < 20 and ensemble.duration(1e300).endswith("years")


@needs_mpirun
def test_idle_ranks_are_noted(tmp_path):
    out = tmp_path / "o.h5"
    q = run(["run", "--set", "lattice.L=8", "--set", "run.realisations=1", "--set", "run.strain=1",
             "--set", "run.warmup_strain=0", "-o", str(out), "-q"], n=2)
    assert q.returncode == 0, q.stderr
    (line,) = [ln for ln in q.stderr.splitlines() if "idle" in ln]
    assert "1 of the 2 ranks idle" in line and "at most 1 ranks" in line


def test_the_equilibrate_log_names_the_tested_fraction_it_uses(tmp_path, capsys):
    out = tmp_path / "eq.h5"
    assert cli.main(["equilibrate", "--set", "lattice.L=16", "--tested", "0.5", "--min-blocks", "20",
                     "-o", str(out)]) == 0
    err = capsys.readouterr().err
    trend = [ln for ln in err.splitlines() if "trend in the last" in ln]
    assert trend and all("trend in the last 50% of the run (--tested 0.5)" in ln for ln in trend), err
    assert "last half" not in err


def test_a_cold_numba_cache_is_announced_once_before_the_compile(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(jit, "cold", lambda: True)
    with caplog.at_level(logging.INFO, logger="epm_mpi.test"):
        jit.announce(logging.getLogger("epm_mpi.test"))
    (rec,) = caplog.records
    assert "compiling" in rec.getMessage() and "once" in rec.getMessage()
    monkeypatch.setattr(jit, "cold", lambda: False)
    caplog.clear()
    jit.announce(logging.getLogger("epm_mpi.test"))
    assert not caplog.records


@pytest.mark.slow  # a compile into a fresh cache: about a minute
def test_cold_reads_the_cache_of_the_driver_kernel(tmp_path):
    """A fresh NUMBA_CACHE_DIR is cold for a new process; the one this session compiled into is not."""
    import os
    import subprocess
    import sys
    code = "from epm_mpi import jit; print(jit.cold())"
    fresh = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path)),
                           capture_output=True, text=True)
    assert fresh.stdout.strip() == "True", fresh.stderr
    q = run(["run", "--set", "lattice.L=8", "--set", "run.realisations=1", "--set", "run.strain=0.5",
             "--set", "run.warmup_strain=0", "-o", str(tmp_path / "o.h5")], NUMBA_CACHE_DIR=str(tmp_path / "c"))
    assert q.returncode == 0 and "compiling the engine's numba kernels" in q.stderr, q.stderr
    again = subprocess.run([sys.executable, "-c", code],
                           env=dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "c")), capture_output=True, text=True)
    assert again.stdout.strip() == "False", again.stderr


def test_every_option_outside_bench_has_a_help_text():
    import argparse
    missing = []

    def scan(p, name):
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for n, sp in a.choices.items():
                    scan(sp, f"{name} {n}")
            elif not a.help and a.dest != "help":
                missing.append(f"{name} {'/'.join(a.option_strings) or a.dest}")
    scan(cli._parser(), "epm_mpi")
    scan(cli._campaign_parser()[0], "epm_mpi campaign")
    assert not missing, missing
