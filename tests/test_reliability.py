"""Reliability (issue 6) at the command line: bad scenes, bad files, faults of the output location.

* a table of bad scenes given to ``python -m epm_mpi run`` (``--set`` values, TOML files with bad values,
  types, unknown keys and sections, meaningless combinations): exit 2, one error line naming the field,
  the bad value and what is allowed, no output file or checkpoint created, an existing output untouched;
  most in-process through ``cli.main`` (the same code path as the command), a few as subprocesses and
  under ``mpirun -n 2``;
* a table of bad files given to ``summary``, ``fit``, ``plot`` and bad checkpoints given to
  ``run --restart``: exit 2, one line naming the file and the problem, never a traceback;
* the output location: missing, not a directory, unwritable (before the run, exit 2), and the disk
  filling up while the results are written (exit 1, nothing under the final name, a previous file
  untouched, no temporary file left, the checkpoint kept so that ``--restart`` writes the file).

Faults of the ranks (SIGKILL, SIGTERM, SIGUSR1) are in tests/test_restart.py; see docs/reliability.md.
"""
from __future__ import annotations

import errno
import json
import os
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest

from epm_mpi import cli, ensemble, restart, store
from epm_mpi.scene import scene_from_dict

from mpi_helpers import needs_mpirun, run

TINY = """
[lattice]
d = 2
L = 8
[run]
realisations = 2
seed = 1
warmup_strain = 1.0
strain = 5.0
"""

# ---------------------------------------------------------------- bad scenes
# (id, --set overrides, words the error must contain: field, bad value, what is allowed)
BAD_SET = [
    ("L_too_small", ["lattice.L=1"], ["lattice.L", "1", ">= 2"]),
    ("L_not_integer", ["lattice.L=3.5"], ["lattice.L", "3.5", "integer"]),
    ("L_nan", ["lattice.L=nan"], ["lattice.L", "nan", "integer"]),
    ("L_too_many_sites", ["lattice.L=100000"], ["lattice.L", "100000", "2^27"]),
    ("d_4", ["lattice.d=4"], ["lattice.d", "4", "one of 2, 3"]),
    ("kernel", ["model.kernel=gaussian"], ["model.kernel", "gaussian", "eshelby, laplacian, meanfield"]),
    ("discretisation", ["model.discretisation=spectral"], ["model.discretisation", "spectral", "continuum"]),
    ("eps_above_1", ["model.eps=2"], ["model.eps", "2", "[0, 1]"]),
    ("eps_negative", ["model.eps=-0.1"], ["model.eps", "-0.1", "inverted range"]),
    ("init_width", ["model.init_width=-1"], ["model.init_width", "-1", ">= 0"]),
    ("init_sigma", ["model.init_sigma=20"], ["model.init_sigma", "20", "[-10, 10]"]),
    ("meanfield_std", ["model.meanfield_std=0"], ["model.meanfield_std", "0", "> 0"]),
    ("kind", ["protocol.kind=oscillatory"], ["protocol.kind", "oscillatory", "extremal, fixed_stress, fixed_rate"]),
    ("sigma_inf", ["protocol.kind=fixed_stress", "protocol.sigma=inf"], ["protocol.sigma", "inf", "finite"]),
    ("kick", ["protocol.kick=random"], ["protocol.kick", "random", "propagator, weakest"]),
    ("A_zero", ["protocol.kind=fixed_stress", "protocol.A=0"], ["protocol.A", "0", "> 0"]),
    ("realisations", ["run.realisations=0"], ["run.realisations", "0", ">= 1"]),
    ("seed_negative", ["run.seed=-1"], ["run.seed", "-1", "[0, 2^63)"]),
    ("seed_huge", ["run.seed=1e30"], ["run.seed", "10000000000", "[0, 2^63)"]),
    ("init_width_overflows", ["model.init_width=1e308"], ["model.init_width", "1e+308", "at most", "overflow"]),
    ("A_overflows", ["protocol.kind=fixed_stress", "protocol.A=1e300"], ["protocol.A", "1e+300", "overflow"]),
    ("record_toml_list", ['observables.record=["S", "Q"]'], ["observables.record", "Q", "one of S, T, px"]),
    ("strain_zero", ["run.strain=0"], ["run.strain", "0", "> 0"]),
    ("warmup_negative", ["run.warmup_strain=-5"], ["run.warmup_strain", "-5", ">= 0"]),
    ("blocks", ["run.blocks=0"], ["run.blocks", "0", ">= 1"]),
    ("record_unknown", ["observables.record=S,Q"], ["observables.record", "Q", "one of S, T, px"]),
    ("record_twice", ["observables.record=S,S"], ["observables.record", "'S', 'S'", "at most once"]),
    ("bins", ["observables.bins_per_decade=1000"], ["observables.bins_per_decade", "1000", "[1, 100]"]),
    ("px_xmin", ["observables.px_xmin=0.5"], ["observables.px_xmin", "0.5", "(0, 1e-2]"]),
    ("dynamics", ["engine.dynamics=magic"], ["engine.dynamics", "magic", "exact, stepped, auto"]),
    ("dt", ["engine.dt=2"], ["engine.dt", "2", "(0, 1]"]),
    ("precision", ["engine.precision=float16"], ["engine.precision", "float16", "float64, float32"]),
    ("threads", ["engine.threads=0"], ["engine.threads", "0", "[1, 256]"]),
    ("max_kicks", ["engine.max_kicks=0"], ["engine.max_kicks", "0", ">= 1"]),
    ("chunk_events", ["engine.chunk_events=0"], ["engine.chunk_events", "0", ">= 1"]),
    # meaningless combinations
    ("signal_at_fixed_stress", ["observables.record=signal", "protocol.kind=fixed_stress"],
     ["observables.record", "signal", "protocol.kind in extremal", "fixed_stress"]),
    ("px_at_fixed_rate", ["observables.record=px", "protocol.kind=fixed_rate"],
     ["observables.record", "px", "extremal, fixed_stress", "fixed_rate"]),
    ("flow_at_extremal", ["observables.record=S,flow"], ["observables.record", "flow", "fixed_stress, fixed_rate"]),
    ("fixed_strain_kernel_at_fixed_stress", ["protocol.kind=fixed_stress", "model.boundary=fixed_strain"],
     ["model.boundary", "fixed_strain", "needs the fixed_stress kernel"]),
    ("fixed_stress_kernel_at_fixed_rate", ["protocol.kind=fixed_rate", "model.boundary=fixed_stress"],
     ["model.boundary", "fixed_stress", "needs the fixed_strain kernel"]),
    ("fraction_below_one_site", ["protocol.kind=fixed_rate", "protocol.fraction=0.001", "lattice.L=8"],
     ["protocol.fraction", "0.001", "at least one unstable site"]),
    # the --set syntax itself
    ("set_without_equals", ["noequals"], ["--set", "noequals", "section.key=value"]),
    ("set_without_section", ["L=3"], ["--set", "L=3", "section.key=value"]),
    ("unknown_setting", ["lattice.Q=3"], ["lattice.Q", "3", "unknown setting", "lattice has d, L"]),
    ("unknown_section", ["physics.L=4"], ["physics", "unknown section", "sections are lattice, model"]),
]

# (id, TOML text, words). "{path}" in the words is replaced by the scene file's path.
BAD_TOML = [
    ("toml_L_string", '[lattice]\nL = "big"\n', ["lattice.L", "'big'", "must be an integer"]),
    ("toml_eps_bool", "[model]\neps = true\n", ["model.eps", "True", "must be a number"]),
    ("toml_eps_list", "[model]\neps = [0.1]\n", ["model.eps", "[0.1]", "must be a number"]),
    ("toml_record_int", "[observables]\nrecord = 3\n", ["observables.record", "3", "a list of names"]),
    ("toml_kind_int", "[protocol]\nkind = 3\n", ["protocol.kind", "3", "must be a string"]),
    ("toml_seed_date", "[run]\nseed = 1979-05-27\n", ["run.seed", "1979", "must be an integer"]),
    ("toml_unknown_section", "[physics]\nL = 4\n", ["physics", "unknown section", "sections are lattice"]),
    ("toml_unknown_key", "[lattice]\nsize = 4\n", ["lattice.size", "4", "unknown setting", "lattice has d, L"]),
    ("toml_subtable", "[lattice.extra]\nx = 1\n", ["lattice.extra", "unknown setting", "lattice has d, L"]),
    ("toml_section_not_table", "lattice = 3\n", ["lattice", "3", "must be a table of settings"]),
    ("toml_combination", '[protocol]\nkind = "fixed_stress"\n[model]\nboundary = "fixed_strain"\n',
     ["model.boundary", "fixed_strain", "needs the fixed_stress kernel"]),
    ("toml_signal_at_fixed_stress", '[protocol]\nkind = "fixed_stress"\n[observables]\nrecord = ["S", "signal"]\n',
     ["observables.record", "signal", "protocol.kind in extremal"]),
    ("toml_syntax", "[lattice\nL = 3\n", ["scene file", "{path}", "not valid TOML"]),
]


def _error_lines(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.strip()]


def _check_refused(rc, err, words, path=None):
    assert rc == 2, err
    assert "Traceback" not in err, err
    lines = _error_lines(err)
    assert len(lines) == 1 and lines[0].startswith("epm_mpi: error: "), err
    for w in words:
        w = w.replace("{path}", str(path)) if path is not None else w
        assert w in lines[0], (w, err)


def _listing(d: Path) -> dict:
    return {p.name: (p.read_bytes() if p.is_file() else None) for p in sorted(d.iterdir())}


def _bad_scene_run(tmp_path, capsys, args, words, path=None):
    """Refused twice: no output there (nothing created), then an existing output with --overwrite (untouched)."""
    out = tmp_path / "o.h5"
    before = _listing(tmp_path)
    rc = cli.main(["run"] + args + ["-o", str(out), "-q"])
    _check_refused(rc, capsys.readouterr().err, words, path)
    assert _listing(tmp_path) == before  # no output, no temporary file, no checkpoint directory
    out.write_bytes(b"precious results")
    before = _listing(tmp_path)
    rc = cli.main(["run"] + args + ["-o", str(out), "-q", "--overwrite"])
    _check_refused(rc, capsys.readouterr().err, words, path)
    assert _listing(tmp_path) == before  # byte-identical


def test_the_tables_hold_at_least_30_bad_scenes():
    assert len(BAD_SET) + len(BAD_TOML) >= 30
    ids = [c[0] for c in BAD_SET + BAD_TOML]
    assert len(set(ids)) == len(ids)


@pytest.mark.parametrize("over,words", [c[1:] for c in BAD_SET], ids=[c[0] for c in BAD_SET])
def test_bad_set_value_is_refused(tmp_path, capsys, over, words):
    args = [a for o in over for a in ("--set", o)]
    _bad_scene_run(tmp_path, capsys, args, words)


@pytest.mark.parametrize("text,words", [c[1:] for c in BAD_TOML], ids=[c[0] for c in BAD_TOML])
def test_bad_scene_file_is_refused(tmp_path, capsys, text, words):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    _bad_scene_run(tmp_path, capsys, [str(f)], words, f)


def test_unreadable_scene_files_are_refused(tmp_path, capsys):
    _bad_scene_run(tmp_path, capsys, [str(tmp_path / "missing.toml")],
                   ["scene file", str(tmp_path / "missing.toml"), "cannot be read"])
    (tmp_path / "adir.toml").mkdir()
    _bad_scene_run(tmp_path, capsys, [str(tmp_path / "adir.toml")],
                   ["scene file", str(tmp_path / "adir.toml"), "cannot be read"])


def test_a_good_scene_file_with_a_bad_override_is_refused(tmp_path, capsys):
    f = tmp_path / "good.toml"
    f.write_text(TINY)
    _bad_scene_run(tmp_path, capsys, [str(f), "--set", "protocol.kind=fixed_stress", "--set",
                                      "observables.record=signal"], ["observables.record", "signal"])


def test_fraction_above_one_names_the_upper_bound(tmp_path, capsys):
    _bad_scene_run(tmp_path, capsys, ["--set", "protocol.kind=fixed_rate", "--set", "protocol.fraction=1.5"],
                   ["protocol.fraction", "1.5", "1]"])


# the same refusals from a real process: exit status, stderr, files
_BY_ID = {c[0]: c for c in BAD_SET + BAD_TOML}
SUBPROCESS_CASES = [_BY_ID[k] for k in ("L_too_small", "signal_at_fixed_stress", "fixed_strain_kernel_at_fixed_stress",
                                         "unknown_section")]


@pytest.mark.parametrize("over,words", [c[1:] for c in SUBPROCESS_CASES], ids=[c[0] for c in SUBPROCESS_CASES])
def test_bad_scene_in_a_subprocess(tmp_path, over, words):
    args = [a for o in over for a in ("--set", o)]
    p = run(["run", "-o", tmp_path / "o.h5", "-q"] + args, cwd=tmp_path, timeout=120)
    _check_refused(p.returncode, p.stderr, words)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "o.h5").write_bytes(b"precious")
    p = run(["run", "-o", tmp_path / "o.h5", "-q", "--overwrite"] + args, cwd=tmp_path, timeout=120)
    _check_refused(p.returncode, p.stderr, words)
    assert _listing(tmp_path) == {"o.h5": b"precious"}


def test_bad_toml_in_a_subprocess(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(BAD_TOML[0][1])
    p = run(["run", f, "-o", tmp_path / "o.h5", "-q"], cwd=tmp_path, timeout=120)
    _check_refused(p.returncode, p.stderr, BAD_TOML[0][2])
    assert sorted(x.name for x in tmp_path.iterdir()) == ["bad.toml"]


MPI_CASES = [_BY_ID["px_at_fixed_rate"], _BY_ID["toml_L_string"]]


@needs_mpirun
@pytest.mark.parametrize("case", MPI_CASES, ids=[c[0] for c in MPI_CASES])
def test_bad_scene_on_two_ranks_is_reported_once(tmp_path, case):
    name, spec, words = case
    if isinstance(spec, str):
        f = tmp_path / "bad.toml"
        f.write_text(spec)
        args = [f]
    else:
        args = [a for o in spec for a in ("--set", o)]
    (tmp_path / "o.h5").write_bytes(b"precious")
    before = _listing(tmp_path)
    p = run(["run"] + args + ["-o", tmp_path / "o.h5", "-q", "--overwrite"], n=2, cwd=tmp_path, timeout=120)
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("epm_mpi: error:") == 1, p.stderr  # the root says it, once
    for w in words:
        assert w in p.stderr, (w, p.stderr)
    assert "Traceback" not in p.stderr
    assert _listing(tmp_path) == before


@needs_mpirun
def test_missing_output_directory_on_two_ranks(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(TINY)
    p = run(["run", f, "-o", tmp_path / "nowhere" / "o.h5", "-q"], n=2, cwd=tmp_path, timeout=120)
    assert p.returncode == 2, p.stderr
    assert p.stderr.count("epm_mpi: error:") == 1 and "does not exist" in p.stderr, p.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == ["s.toml"]


# ---------------------------------------------------------------- bad results files
@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A small, real results file."""
    d = tmp_path_factory.mktemp("good")
    (d / "s.toml").write_text(TINY)
    assert cli.main(["run", str(d / "s.toml"), "-o", str(d / "good.h5"), "-q"]) == 0
    return d / "good.h5"


def _make_bad_file(kind: str, d: Path, good: Path) -> tuple[Path, str]:
    """(path, words the error must contain besides the path)."""
    p = d / f"{kind}.h5"
    if kind == "missing":
        return p, "no such file"
    if kind == "empty":
        p.write_bytes(b"")
        return p, "not a readable HDF5 file"
    if kind == "truncated":
        data = good.read_bytes()
        p.write_bytes(data[: len(data) // 2])
        return p, "HDF5"
    if kind == "garbage":
        p.write_bytes(np.random.default_rng(6).bytes(4096))
        return p, "not a readable HDF5 file"
    if kind == "hdf5_signature_only":
        p.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 200)
        return p, "HDF5"
    if kind == "foreign_hdf5":
        with h5py.File(p, "w") as f:
            f["data"] = np.arange(10)
            f.attrs["format"] = "someone-else"
        return p, "not an epm_mpi results file"
    if kind == "other_format_version":
        p.write_bytes(good.read_bytes())
        with h5py.File(p, "a") as f:
            f.attrs["format_version"] = 3
        return p, "format_version 3 not supported"
    if kind == "incomplete":
        p.write_bytes(good.read_bytes())
        with h5py.File(p, "a") as f:
            del f["edges"]
        return p, "/edges is missing"
    if kind == "directory":
        p.mkdir()
        return p, "directory"
    raise ValueError(kind)


BAD_FILES = ["missing", "empty", "truncated", "garbage", "hdf5_signature_only", "foreign_hdf5",
             "other_format_version", "incomplete", "directory"]


def _command(cmd: str, path: Path, d: Path) -> list[str]:
    return {"summary": ["summary", str(path)], "summary_json": ["summary", str(path), "--json"],
            "fit": ["fit", str(path)], "plot": ["plot", str(path), "-o", str(d / "figs")]}[cmd]


@pytest.mark.parametrize("cmd", ["summary", "summary_json", "fit", "plot"])
@pytest.mark.parametrize("kind", BAD_FILES)
def test_bad_results_file_is_one_clear_line(tmp_path, capsys, good, cmd, kind):
    path, why = _make_bad_file(kind, tmp_path, good)
    rc = cli.main(_command(cmd, path, tmp_path))
    cap = capsys.readouterr()
    assert rc == 2, cap.err
    lines = _error_lines(cap.err)
    assert len(lines) == 1 and "error:" in lines[0], cap.err
    assert str(path) in lines[0] and why in lines[0], cap.err
    assert lines[0].count(str(path)) == 1, cap.err  # named once, not "f: f: ..."
    assert cap.out == "" and "Traceback" not in cap.err
    assert not (tmp_path / "figs").exists()


@pytest.mark.parametrize("cmd", ["summary", "fit", "plot"])
def test_bad_results_file_in_a_subprocess(tmp_path, good, cmd):
    for kind in ("truncated", "foreign_hdf5"):
        path, why = _make_bad_file(kind, tmp_path, good)
        p = run(_command(cmd, path, tmp_path), cwd=tmp_path, timeout=120)
        assert p.returncode == 2, p.stderr
        assert "Traceback" not in p.stderr and str(path) in p.stderr and why in p.stderr, p.stderr
        assert len(_error_lines(p.stderr)) == 1, p.stderr


def test_a_good_file_among_bad_ones_is_still_refused_naming_the_bad_one(tmp_path, capsys, good):
    bad, why = _make_bad_file("garbage", tmp_path, good)
    assert cli.main(["fit", str(good), str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and str(good) not in err and "Traceback" not in err


# ---------------------------------------------------------------- bad checkpoints for --restart
def _checkpoint(d: Path, scene_file: Path) -> Path:
    """The checkpoint directory an interrupted run of TINY into d/o.h5 would have left (one realisation done)."""
    from epm_mpi.protocols import Realisation
    sc = scene_from_dict(tomllib.loads(scene_file.read_text()))
    ck = restart.Checkpoint.create(restart.default_dir(d / "o.h5"), sc)
    r = Realisation(sc, 0)
    r.advance(max_events=50)
    ck.save_state(0, r.get_state())
    return ck.dir


BAD_CHECKPOINTS = {
    "not_a_directory": lambda ck: (_rm(ck), ck.write_bytes(b"junk"), "not an epm_mpi checkpoint"),
    "foreign_directory": lambda ck: (_rm(ck), ck.mkdir(), (ck / "notes.txt").write_text("x"),
                                     "not an epm_mpi checkpoint"),
    "info_garbage": lambda ck: ((ck / "info.json").write_bytes(b"\x00\xff garbage"), "not a usable"),
    "info_not_an_object": lambda ck: ((ck / "info.json").write_text("[1, 2]"), "expected an object"),
    "info_foreign_format": lambda ck: ((ck / "info.json").write_text('{"format": "other", "format_version": 1}'),
                                       "format 'other'"),
    "info_newer_version": lambda ck: (_info(ck, format_version=7), "format_version 7 not supported"),
    "scene_missing": lambda ck: ((ck / "scene.toml").unlink(), "not a usable"),
    "scene_garbage": lambda ck: ((ck / "scene.toml").write_text("[lattice\n"), "cannot be read back"),
    "other_scene": lambda ck: ((ck / "scene.toml").write_text((ck / "scene.toml").read_text()
                                                              .replace("seed = 1", "seed = 2")),
                               "different scene; run.seed"),
    "state_empty": lambda ck: ((ck / "state-000000.npz").write_bytes(b""), "damaged checkpoint file"),
    "state_garbage": lambda ck: ((ck / "state-000000.npz").write_bytes(np.random.default_rng(1).bytes(3000)),
                                 "damaged checkpoint file"),
    "state_truncated": lambda ck: (_truncate(ck / "state-000000.npz"), "damaged checkpoint file"),
    "state_foreign_npz": lambda ck: (np.savez(ck / "state-000000.npz", x=np.arange(3)), "not a realisation state"),
    "done_garbage": lambda ck: ((ck / "done-000001.npz").write_bytes(b"PK\x03\x04 not really a zip"),
                                "damaged checkpoint file"),
    "index_outside_scene": lambda ck: ((ck / "state-000000.npz").rename(ck / "state-000009.npz"),
                                       "outside this scene"),
}


def _rm(ck: Path):
    import shutil
    shutil.rmtree(ck)


def _info(ck: Path, **kv):
    info = json.loads((ck / "info.json").read_text())
    info.update(kv)
    (ck / "info.json").write_text(json.dumps(info))


def _truncate(p: Path):
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])


@pytest.mark.parametrize("kind", sorted(BAD_CHECKPOINTS))
def test_bad_checkpoint_for_restart_is_one_clear_line(tmp_path, capsys, kind):
    f = tmp_path / "s.toml"
    f.write_text(TINY)
    ck = _checkpoint(tmp_path, f)
    why = BAD_CHECKPOINTS[kind](ck)[-1]
    before = {p.relative_to(tmp_path): (p.read_bytes() if p.is_file() else None)
              for p in sorted(tmp_path.rglob("*"))}
    rc = cli.main(["run", str(f), "-o", str(tmp_path / "o.h5"), "-q", "--restart"])
    err = capsys.readouterr().err
    _check_refused(rc, err, [why])
    assert str(ck) in err, err
    after = {p.relative_to(tmp_path): (p.read_bytes() if p.is_file() else None) for p in sorted(tmp_path.rglob("*"))}
    assert after == before  # the damaged checkpoint is left as it was, for inspection; no output file


def test_bad_checkpoint_in_a_subprocess(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(TINY)
    ck = _checkpoint(tmp_path, f)
    _truncate(ck / "state-000000.npz")
    p = run(["run", f, "-o", tmp_path / "o.h5", "-q", "--restart"], cwd=tmp_path, timeout=120)
    _check_refused(p.returncode, p.stderr, [str(ck / "state-000000.npz"), "damaged checkpoint file"])
    assert not (tmp_path / "o.h5").exists()


def test_the_good_checkpoint_of_these_tests_does_resume(tmp_path, capsys):
    """The bad-checkpoint table is not vacuous: the undamaged checkpoint resumes and writes the file."""
    f = tmp_path / "s.toml"
    f.write_text(TINY)
    _checkpoint(tmp_path, f)
    assert cli.main(["run", str(f), "-o", str(tmp_path / "o.h5"), "-q", "--restart"]) == 0
    assert store.read_results(tmp_path / "o.h5")["realisations"]["index"].tolist() == [0, 1]


# ---------------------------------------------------------------- the output location
def test_output_parent_that_is_a_file_is_refused_before_the_run(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(TINY)
    (tmp_path / "afile").write_text("x")
    rc = cli.main(["run", str(f), "-o", str(tmp_path / "afile" / "o.h5"), "-q"])
    _check_refused(rc, capsys.readouterr().err, [str(tmp_path / "afile"), "is not a directory"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "s.toml"]


def test_output_that_is_a_directory_is_refused(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(TINY)
    (tmp_path / "o.h5").mkdir()
    for extra in ([], ["--overwrite"]):
        rc = cli.main(["run", str(f), "-o", str(tmp_path / "o.h5"), "-q"] + extra)
        _check_refused(rc, capsys.readouterr().err, [str(tmp_path / "o.h5"), "is a directory"])
    assert (tmp_path / "o.h5").is_dir() and not list((tmp_path / "o.h5").iterdir())


def test_checkpoint_dir_under_a_file_is_refused_before_the_run(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(TINY)
    (tmp_path / "afile").write_text("x")
    rc = cli.main(["run", str(f), "-o", str(tmp_path / "o.h5"), "-q", "--checkpoint-dir",
                   str(tmp_path / "afile" / "ck")])
    _check_refused(rc, capsys.readouterr().err, [str(tmp_path / "afile"), "is not a directory", "checkpoint"])
    assert not (tmp_path / "o.h5").exists()


def test_unwritable_output_directory_is_refused_before_the_run():
    """root ignores the permission bits: then the check runs in a forked child that dropped to uid nobody."""
    import shutil
    import sys
    import tempfile
    base = Path(tempfile.mkdtemp(prefix="epm-ro-"))  # traversable by nobody (pytest's tmp_path is not)
    try:
        base.chmod(0o755)
        f = base / "s.toml"
        f.write_text(TINY)
        f.chmod(0o644)
        ro = base / "ro"
        ro.mkdir()
        (ro / "old.h5").write_bytes(b"old")
        ro.chmod(0o555)
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # child: never returns into pytest
            code = 99
            fh = os.fdopen(w, "w")
            try:
                os.close(r)
                if os.geteuid() == 0:
                    os.setgid(65534)
                    os.setuid(65534)
                sys.stderr = fh
                code = cli.main(["run", str(f), "-o", str(ro / "o.h5"), "-q"])
            except BaseException as exc:  # noqa: BLE001
                fh.write(f"cannot drop privileges: {exc!r}")
            finally:
                fh.flush()
                os._exit(code)
        os.close(w)
        with os.fdopen(r) as fh:
            err = fh.read()
        _, status = os.waitpid(pid, 0)
        rc = os.waitstatus_to_exitcode(status)
        if rc == 99:
            pytest.skip(f"could not run the check as an unprivileged user: {err}")
        _check_refused(rc, err, [str(ro), "not writable"])
        ro.chmod(0o755)
        assert sorted(p.name for p in ro.iterdir()) == ["old.h5"] and (ro / "old.h5").read_bytes() == b"old"
    finally:
        (base / "ro").chmod(0o755) if (base / "ro").exists() else None
        shutil.rmtree(base)


def _enospc_writer(real):
    """store.write_results that writes part of the file, then finds the disk full."""
    def write(path, *a, **k):
        Path(path).write_bytes(b"\x89HDF\r\n\x1a\n partial")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
    return write


@pytest.mark.parametrize("previous", [False, True], ids=["no_previous_file", "previous_file"])
def test_disk_full_while_writing_leaves_nothing_half_written(tmp_path, capsys, monkeypatch, previous):
    f = tmp_path / "s.toml"
    f.write_text(TINY)
    out = tmp_path / "o.h5"
    if previous:
        out.write_bytes(b"previous results")
    monkeypatch.setattr(store, "write_results", _enospc_writer(store.write_results))
    rc = cli.main(["run", str(f), "-o", str(out), "-q"] + (["--overwrite"] if previous else []))
    err = capsys.readouterr().err
    assert rc == 1, err
    lines = _error_lines(err)
    assert len(lines) == 1 and "Traceback" not in err, err
    assert f"writing {out} failed" in lines[0] and "No space left on device" in lines[0], err
    assert "--restart" in lines[0], err
    if previous:
        assert out.read_bytes() == b"previous results"
    else:
        assert not out.exists()
    assert not list(tmp_path.glob(".o.h5.tmp*")), "temporary file left behind"
    ck = restart.default_dir(out)
    assert restart.Checkpoint(ck, None).status()["done"] == [0, 1]  # the work is not lost
    # space freed: --restart writes the file from the checkpoint, without recomputing
    monkeypatch.undo()
    import epm_mpi.protocols as protocols

    def no_compute(*a, **k):
        raise AssertionError("a finished realisation was computed again")
    monkeypatch.setattr(protocols.Realisation, "advance", no_compute)
    extra = ["--overwrite"] if previous else []
    assert cli.main(["run", str(f), "-o", str(out), "-q", "--restart"] + extra) == 0, capsys.readouterr().err
    assert store.read_results(out)["realisations"]["index"].tolist() == [0, 1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.h5", "s.toml"]


def test_disk_full_while_checkpointing_is_a_clear_error(tmp_path, capsys, monkeypatch):
    """ENOSPC while a checkpoint file is written: exit 1, one line, no temporary file in the checkpoint."""
    f = tmp_path / "s.toml"
    f.write_text(TINY)
    real = np.savez

    def full(fh, **arrays):
        real(fh, **arrays)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(restart.np, "savez", full)
    rc = cli.main(["run", str(f), "-o", str(tmp_path / "o.h5"), "-q"])
    err = capsys.readouterr().err
    assert rc == 1 and "No space left on device" in err and "Traceback" not in err, err
    assert len(_error_lines(err)) == 1, err
    assert str(restart.default_dir(tmp_path / "o.h5")) in err, err  # names the file it could not write
    assert not (tmp_path / "o.h5").exists()
    ck = restart.default_dir(tmp_path / "o.h5")
    assert not [p.name for p in ck.iterdir() if p.name.endswith(".tmp")]


# ---------------------------------------------------------------- wiring: summary warnings, bench
def test_summary_reports_stationarity_warnings(tmp_path, capsys, monkeypatch):
    f = tmp_path / "s.toml"
    f.write_text(TINY + "blocks = 2\n")  # too few strain blocks: the check itself says it was not done
    out = tmp_path / "o.h5"
    assert cli.main(["run", str(f), "-o", str(out), "-q"]) == 0
    capsys.readouterr()
    assert cli.main(["summary", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert isinstance(s["warnings"], list) and s["warnings"]
    assert all(isinstance(w, str) and str(out) in w and "not checked" in w for w in s["warnings"]), s["warnings"]
    assert cli.main(["summary", str(out)]) == 0
    text = capsys.readouterr().out.splitlines()
    warn = [i for i, ln in enumerate(text) if ln.startswith("warning: ")]
    assert warn and warn[0] > 0 and all(text[i].startswith("warning: ") for i in range(warn[0], len(text)))
    # what summary prints is what the analysis module says
    from epm_mpi.analysis.methods import stationarity
    monkeypatch.setattr(stationarity, "stationarity_warnings", lambda res: [f"{res['path']}: drifts"])
    assert cli.main(["summary", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["warnings"] == [f"{out}: drifts"]
    assert cli.main(["summary", str(out)]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == f"warning: {out}: drifts"


def test_summary_of_a_stationary_run_has_no_warnings(tmp_path, capsys, good):
    assert cli.main(["summary", str(good), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["warnings"] == []
    assert cli.main(["summary", str(good)]) == 0
    assert not [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("warning: ")]


def test_bench_dispatches_to_epm_mpi_bench(monkeypatch, capsys):
    import sys
    import types
    seen = []
    fake = types.ModuleType("epm_mpi.bench")
    fake.main = lambda argv: (seen.append(argv), 5)[1]
    monkeypatch.setitem(sys.modules, "epm_mpi.bench", fake)
    assert cli.main(["bench", "--quick", "-n", "3"]) == 5
    assert seen == [["--quick", "-n", "3"]]
    assert cli.main(["bench"]) == 5 and seen[-1] == []


def test_bench_without_the_module_is_a_clear_error(monkeypatch, capsys):
    import importlib
    real = importlib.import_module

    def missing(name, *a, **k):
        if name == "epm_mpi.bench":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return real(name, *a, **k)
    monkeypatch.setattr(importlib, "import_module", missing)
    assert cli.main(["bench"]) == 1
    assert "bench" in capsys.readouterr().err


# ---------------------------------------------------------------- fit windows outside the data
@pytest.mark.parametrize("window,rc,words", [
    ("S=1e12:1e14", 1, ["tau", "fit window [1e+12, 1e+14] contains no whole bin", "edges span [0.01,"]),
    ("x=1e3:1e4", 1, ["theta", "fit window [1000, 1e+04] contains no whole bin", "edges span [1e-07, 10]"]),
    ("S=5:2", 2, ["fit window [5, 2] is empty", "lo < hi"]),
    ("bogus=1:2", 2, ["unknown window 'bogus'", "windows are S, x"]),
    ("S=a:b", 2, ["'S=a:b'", "bounds must be numbers"]),
])
def test_fit_window_outside_the_data_is_reported(tmp_path_factory, capsys, window, rc, words):
    d = tmp_path_factory.getbasetemp() / "fixed_stress_window"
    out = d / "fs.h5"
    if not out.exists():
        d.mkdir(exist_ok=True)
        (d / "s.toml").write_text(TINY.replace("[run]", '[protocol]\nkind = "fixed_stress"\n[run]'))
        assert cli.main(["run", str(d / "s.toml"), "-o", str(out), "-q"]) == 0
        capsys.readouterr()
    got = cli.main(["fit", str(out), "--window", window, "--wide"])  # --wide: each message on one line
    cap = capsys.readouterr()
    err = cap.out + cap.err  # bad options on stderr; a failed estimate in the table, with its reason (issue 37)
    assert got == rc, err
    assert "Traceback" not in err
    for w in words:
        assert w in err, (w, err)


def test_output_appearing_during_the_run_is_not_overwritten(tmp_path, capsys, monkeypatch):
    """Another job writes the same output name while this one runs: it is left alone, ours is kept aside."""
    f = tmp_path / "s.toml"
    f.write_text(TINY)
    out = tmp_path / "o.h5"
    real = store.write_results

    def write(path, *a, **k):
        out.write_bytes(b"the other job's results")
        return real(path, *a, **k)
    monkeypatch.setattr(store, "write_results", write)
    rc = cli.main(["run", str(f), "-o", str(out), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "appeared during the run" in err and "Traceback" not in err, err
    assert out.read_bytes() == b"the other job's results"
    kept = list(tmp_path.glob(".o.h5.tmp*"))
    assert len(kept) == 1 and str(kept[0]) in err
    assert store.read_results(kept[0])["realisations"]["index"].tolist() == [0, 1]
    assert restart.Checkpoint.exists(restart.default_dir(out))
