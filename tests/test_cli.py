"""The command line: default run, --set, --help, bad input, overwrite rules, summary, example scenes."""
from __future__ import annotations

import json
import math
import os
import pty
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest

from epm_mpi.protocols import run_realisation
from epm_mpi.scene import scene_from_dict
from epm_mpi import cli, scene, store

from mpi_helpers import PY, REPO, env, needs_mpirun, run

TINY = """
[lattice]
d = 2
L = 8
[run]
realisations = 2
warmup_strain = 1.0
strain = 5.0
"""


@pytest.fixture
def tiny_default(monkeypatch):
    """Make the embedded default scene tiny, to test the no-argument path quickly in-process."""
    monkeypatch.setattr(cli, "default_scene_text", lambda: TINY)


def test_no_arguments_runs_the_default_scene(tmp_path, monkeypatch, tiny_default, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main([]) == 0
    res = store.read_results(tmp_path / "epm_results.h5")
    assert res["scene"].lattice.L == 8 and res["realisations"]["index"].tolist() == [0, 1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["epm_results.h5"]  # no temp file, no checkpoint left


def test_embedded_default_scene_is_the_documented_one():
    d = tomllib.loads(cli.default_scene_text())
    sc = scene.scene_from_dict(d)
    assert (sc.lattice.d, sc.lattice.L, sc.model.kernel, sc.protocol.kind) == (2, 32, "eshelby", "extremal")
    assert sc.run.realisations >= 8 and sc.run.strain >= 1000
    assert "signal" in sc.record and "S" in sc.record


def test_set_overrides_and_scene_command(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(TINY)
    assert cli.main(["scene", str(f), "--set", "lattice.L=12", "--set", "run.seed=5"]) == 0
    out = capsys.readouterr().out
    d = tomllib.loads(out)
    assert d["lattice"]["L"] == 12 and d["run"]["seed"] == 5 and d["run"]["strain"] == 5.0
    assert scene.scene_from_toml(out).lattice.L == 12


def test_help_lists_every_setting_with_its_default(capsys):
    for argv in (["--help"], ["run", "--help"]):
        assert cli.main(argv) == 0
        text = capsys.readouterr().out
        for sec, key, default, _t, doc, _c in scene.settings():
            assert f"{sec}.{key} = " in text, f"{sec}.{key} missing from {argv}"
            assert doc.split()[0] in text
        assert "[default scene: 16]" in text  # run.realisations of the embedded scene


@pytest.mark.parametrize("bad, words", [
    (["--set", "lattice.L=1"], ["lattice.L", "1", ">= 2"]),
    (["--set", "protocol.kind=sideways"], ["protocol.kind", "sideways", "extremal"]),
    (["--set", "lattice.Q=3"], ["lattice.Q", "unknown setting"]),
    (["--set", "model.eps=-0.5"], ["model.eps", "-0.5"]),
    (["--set", "noequals"], ["--set", "noequals"]),
])
def test_bad_scene_input_exits_2_naming_field_and_leaves_files_alone(tmp_path, bad, words):
    out = tmp_path / "o.h5"
    p = run(["run", "-o", out, "-q"] + bad, cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    for w in words:
        assert w in p.stderr, (w, p.stderr)
    assert "Traceback" not in p.stderr
    assert list(tmp_path.iterdir()) == []
    # an existing file given as output is untouched by a bad scene
    out.write_bytes(b"precious")
    p = run(["run", "-o", out, "-q", "--overwrite"] + bad, cwd=tmp_path)
    assert p.returncode == 2
    assert out.read_bytes() == b"precious"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["o.h5"]


def test_bad_scene_files(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[lattice\nL = 3\n")
    assert cli.main(["run", str(bad), "-o", str(tmp_path / "o.h5"), "-q"]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    assert cli.main(["run", str(tmp_path / "missing.toml"), "-o", str(tmp_path / "o.h5"), "-q"]) == 2
    assert "cannot be read" in capsys.readouterr().err
    assert not (tmp_path / "o.h5").exists()


def test_bad_option_exits_2(tmp_path, capsys):
    assert cli.main(["run", "--checkpoint-interval", "-3", "-o", str(tmp_path / "o.h5")]) == 2
    assert "checkpoint-interval" in capsys.readouterr().err


def test_existing_output_needs_overwrite(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(TINY)
    out = tmp_path / "o.h5"
    out.write_bytes(b"precious")
    assert cli.main(["run", str(f), "-o", str(out), "-q"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert out.read_bytes() == b"precious"
    assert cli.main(["run", str(f), "-o", str(out), "-q", "--overwrite"]) == 0
    assert store.read_results(out)["scene"].lattice.L == 8
    assert sorted(x.name for x in tmp_path.iterdir()) == ["o.h5", "s.toml"]


def test_output_directory_must_exist(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(TINY)
    assert cli.main(["run", str(f), "-o", str(tmp_path / "no" / "o.h5"), "-q"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_summary_json_and_table(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(TINY)
    out = tmp_path / "o.h5"
    assert cli.main(["run", str(f), "-o", str(out), "-q"]) == 0
    capsys.readouterr()
    assert cli.main(["summary", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    for k in ("scene", "n_realisations", "events", "avalanches", "sigma_mean", "sigma_std", "mean_increment",
              "sigma_onset_mean", "mean_S", "sigma_drift", "S_hist", "T_hist"):
        assert k in s
    assert s["n_realisations"] == 2 and s["scene"]["lattice"]["L"] == 8
    assert s["sigma_drift"] is None
    # sigma_mean / sigma_std against an independent computation: rerun both realisations in-process with the
    # avalanche columns (recording them does not change the dynamics) and integrate Sigma(gamma) over strain,
    # falling from each onset stress by S/N along slope -1 (Simpson's rule, exact on a line)
    sc = scene_from_dict(tomllib.loads(TINY), ["observables.record=S,T,signal,avalanches"])
    cols = [run_realisation(sc, i) for i in range(2)]
    a = np.concatenate([c["aval_sigma0"] for c in cols])
    w = np.concatenate([c["aval_S"] for c in cols]) / sc.N
    b, m = a - w, a - w / 2
    mean = np.sum(w * m) / w.sum()
    std = math.sqrt(np.sum(w * (a * a + 4 * m * m + b * b) / 6) / w.sum() - mean * mean)
    assert abs(s["sigma_mean"] - mean) < 1e-12 and abs(s["sigma_std"] - std) < 1e-9
    assert cli.main(["summary", str(out)]) == 0
    table = capsys.readouterr().out
    assert "sigma_mean" in table and "S_hist" in table


def test_summary_of_a_bad_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)
    for target in (bad, tmp_path / "missing.h5"):
        p = run(["summary", target, "--json"], cwd=tmp_path)
        assert p.returncode == 2
        assert str(target) in p.stderr and "Traceback" not in p.stderr
        assert p.stdout == ""


SCENES = sorted((REPO / "scenes").glob("*.toml"))


def test_example_scenes_cover_every_protocol_in_2d_and_3d():
    seen = set()
    for f in SCENES:
        sc = scene.load_scene(f)
        seen.add((sc.protocol.kind, sc.lattice.d))
    for kind in scene.PROTOCOLS:
        for d in (2, 3):
            assert (kind, d) in seen, f"no example scene for {kind} in {d}D"


@pytest.mark.parametrize("path", SCENES, ids=[p.stem for p in SCENES])
def test_every_example_scene_runs(tmp_path, path):
    out = tmp_path / "o.h5"
    assert cli.main(["run", str(path), "-o", str(out), "-q"]) == 0
    s = store.summarize(store.read_results(out))
    json.dumps(s, allow_nan=False)
    assert s["events"] > 0
    sc = scene.load_scene(path)
    if sc.protocol.kind == "extremal":
        assert s["sigma_mean"] is not None and s["sigma_std"] > 0 and s["avalanches"] > 100
    if "flow" in sc.record:
        assert all(r is not None and r > 0 for r in s["flow"]["rate"])
    if "px" in sc.record:
        assert sum(s["px"]["density"]) > 0


def test_progress_bar_only_on_a_terminal(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(TINY.replace("strain = 5.0", "strain = 50.0"))
    # not a terminal: no bar
    p = run(["run", f, "-o", tmp_path / "a.h5"], cwd=tmp_path)
    assert p.returncode == 0 and "realisations:" not in p.stderr and "%|" not in p.stderr
    # a terminal: a tqdm bar on stderr; --quiet turns it off
    for extra, want in (([], True), (["--quiet"], False)):
        master, slave = pty.openpty()
        proc = subprocess.Popen([PY, "-m", "epm_mpi", "run", str(f), "-o", str(tmp_path / f"b{want}.h5")] + extra,
                                cwd=tmp_path, env=env(), stdout=subprocess.DEVNULL, stderr=slave)
        os.close(slave)
        chunks = []
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:
                break
            if not data:
                break
            chunks.append(data)
        proc.wait(timeout=120)
        os.close(master)
        text = b"".join(chunks).decode(errors="replace")
        assert proc.returncode == 0, text
        assert ("realisations:" in text and "2/2 done" in text) == want, text


@pytest.mark.slow
@needs_mpirun
def test_default_scene_on_two_ranks_regression_pin(tmp_path):
    """`mpirun -n 2 python -m epm_mpi` exactly as the README says (about a minute).

    A regression pin, not a physics bound: the ranges on sigma_mean and sigma_std bracket the values this
    code has measured for the default scene (Sigma_c and deltaSigma are non-universal, SPEC §1; no
    closed form gives them). A change that moves them is a change of the model or of its numerics,
    to be explained, not a proof of a bug. The engine's own numbers are checked against the numpy
    reference in tests/test_references.py.
    """
    p = run([], n=2, cwd=tmp_path, timeout=900)
    assert p.returncode == 0, p.stderr
    s = store.summarize(store.read_results(tmp_path / "epm_results.h5"))
    assert s["n_ranks"] == 2 and s["n_realisations"] == 16
    assert 0.51 < s["sigma_mean"] < 0.535 and 0.005 < s["sigma_std"] < 0.03
    assert s["avalanches"] > 1e6


@needs_mpirun
def test_bad_input_on_two_ranks_exits_2_once(tmp_path):
    p = run(["--set", "lattice.L=1"], n=2, cwd=tmp_path, timeout=120)
    assert p.returncode == 2
    assert p.stderr.count("lattice.L = 1 is not allowed") == 1, p.stderr  # the root says it, once
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "epm_results.h5").write_bytes(b"precious")
    p = run(["--set", "run.strain=1", "-q"], n=2, cwd=tmp_path, timeout=120)
    assert p.returncode == 2 and "--overwrite" in p.stderr
    assert (tmp_path / "epm_results.h5").read_bytes() == b"precious"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["epm_results.h5"]


def test_set_takes_a_toml_list_on_the_command_line(capsys):
    """`--set 'observables.record=["flow"]'` (a TOML list, as in a scene file) and `record=flow,px` both work."""
    for item, want in (('observables.record=["flow"]', ["flow"]), ("observables.record=S,px", ["S", "px"])):
        assert cli.main(["scene", "--set", "protocol.kind=fixed_stress", "--set", item]) == 0
        assert tomllib.loads(capsys.readouterr().out)["observables"]["record"] == want
