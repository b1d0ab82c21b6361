"""The HDF5 results file: layout, round trip, errors on bad files, summary."""
from __future__ import annotations

import json
import math
import tomllib

import h5py
import numpy as np
import pytest

from epm_mpi import observables as obs
from epm_mpi import store
from epm_mpi.protocols import run_realisation
from epm_mpi.scene import scene_from_dict

from mpi_helpers import PY, REPO, env, needs_mpirun, run

TINY = """
[lattice]
d = 2
L = 10
[run]
realisations = 3
seed = 3
warmup_strain = 1.0
strain = 10.0
blocks = 5
[observables]
record = ["S", "T", "signal", "avalanches"]
"""


@pytest.fixture(scope="module")
def tiny():
    sc = scene_from_dict(tomllib.loads(TINY))
    dicts = [run_realisation(sc, i) for i in range(sc.run.realisations)]
    return sc, dicts


@pytest.fixture
def written(tmp_path, tiny):
    sc, dicts = tiny
    p = tmp_path / "r.h5"
    # deliberately out of order: rows must come out sorted by index
    store.write_results(p, sc, [dicts[2], dicts[0], dicts[1]], [2, 0, 1], {"n_ranks": 3})
    return p


def test_layout_follows_the_contract(written, tiny):
    sc, dicts = tiny
    with h5py.File(written, "r") as f:
        a = f.attrs
        assert a["format"] == "epm_mpi-results" and a["format_version"] == store.FORMAT_VERSION == 2
        assert a["n_ranks"] == 3 and a["epm_mpi_version"] and a["created"]
        assert tomllib.loads(a["scene_toml"])["lattice"]["L"] == 10
        assert set(f["scene"]) == {"lattice", "model", "protocol", "run", "observables", "engine"}
        assert f["scene/lattice"].attrs["L"] == 10
        assert [s.decode() if isinstance(s, bytes) else s for s in f["scene/observables"].attrs["record"]] == \
            ["S", "T", "signal", "avalanches"]
        r = f["realisations"]
        assert r["index"][()].tolist() == [0, 1, 2]
        assert r["seed_entropy"][()].tolist() == [3, 3, 3]
        assert r["seed_state"].shape == (3, 4)
        ss = np.random.SeedSequence(3, spawn_key=(1,)).generate_state(4)
        assert np.array_equal(r["seed_state"][1], ss)
        assert r["wall_time"].shape == (3,) and r["events"].shape == (3,)
        assert r["events"][()].tolist() == [int(d["counts"][0]) for d in dicts]
        for k, v in dicts[0].items():
            if k in obs.RAGGED:
                off = r[k + "_offsets"][()]
                assert off.shape == (4,) and off[0] == 0 and off[-1] == r[k].shape[0]
                assert np.array_equal(r[k][off[1]:off[2]], dicts[1][k])
            else:
                assert r[k].shape == (3,) + np.shape(v)
                assert np.array_equal(r[k][1], dicts[1][k], equal_nan=True)
        m = obs.merge(dicts)
        for k, v in m.items():
            assert np.array_equal(f["merged"][k][()], v, equal_nan=True), k
        for k, v in obs.scene_edges(sc).items():
            assert np.array_equal(f["edges"][k][()], v)


def test_read_results_round_trip(written, tiny):
    sc, dicts = tiny
    res = store.read_results(written)
    assert set(res) == {"path", "scene", "scene_dict", "attrs", "realisations", "ragged", "merged", "edges"}
    assert res["scene"].to_toml() == sc.to_toml()  # (nan != nan: compare the text)
    assert res["scene_dict"]["run"] == sc.to_dict()["run"]
    assert res["attrs"]["n_ranks"] == 3
    for j, d in enumerate(dicts):
        for k, v in d.items():
            got = res["ragged"][k][j] if k in obs.RAGGED else res["realisations"][k][j]
            assert np.array_equal(got, v, equal_nan=True), k
    assert len(res["ragged"]["aval_S"]) == 3
    assert set(res["edges"]) == {"S", "T", "x"}


def _assert_results_error(path, *words):
    with pytest.raises(store.ResultsError) as ei:
        store.read_results(path)
    msg = str(ei.value)
    assert str(path) in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


def test_missing_file(tmp_path):
    _assert_results_error(tmp_path / "nope.h5", "no such file")


def test_empty_and_garbage_files(tmp_path):
    e = tmp_path / "empty.h5"
    e.write_bytes(b"")
    _assert_results_error(e, "not a readable HDF5 file")
    g = tmp_path / "garbage.h5"
    g.write_bytes(np.random.default_rng(0).bytes(5000))
    _assert_results_error(g, "not a readable HDF5 file")
    _assert_results_error(tmp_path, "directory")


def test_truncated_file(written, tmp_path):
    data = written.read_bytes()
    for frac in (0.5, 0.9):
        t = tmp_path / f"trunc{frac}.h5"
        t.write_bytes(data[: int(len(data) * frac)])
        _assert_results_error(t)


def test_foreign_hdf5_file(tmp_path):
    p = tmp_path / "foreign.h5"
    with h5py.File(p, "w") as f:
        f["x"] = np.arange(3)
    _assert_results_error(p, "not an epm_mpi results file")
    with h5py.File(p, "a") as f:
        f.attrs["format"] = "epm_mpi-results"
        f.attrs["format_version"] = 99
    _assert_results_error(p, "format_version")


def test_incomplete_file(written):
    with h5py.File(written, "a") as f:
        del f["merged"]
    _assert_results_error(written, "/merged", "missing")


def test_inconsistent_rows(written):
    with h5py.File(written, "a") as f:
        del f["realisations/counts"]
        f["realisations/counts"] = np.zeros((2, 4))
    _assert_results_error(written, "/realisations/counts")


def test_bad_scene_text(written):
    with h5py.File(written, "a") as f:
        f.attrs["scene_toml"] = "[lattice]\nL = 1\n"
    _assert_results_error(written, "scene_toml", "lattice.L")


def test_summary_keys_and_values(written, tiny):
    sc, dicts = tiny
    s = store.summarize(store.read_results(written))
    json.dumps(s, allow_nan=False)  # nan must have become null
    for k in ("scene", "n_realisations", "events", "avalanches", "sigma_mean", "sigma_std", "mean_increment",
              "sigma_onset_mean", "mean_S", "sigma_drift", "S_hist", "T_hist"):
        assert k in s, k
    m = obs.merge(dicts)
    st = obs.signal_stats(m["signal_blocks"])
    assert s["n_realisations"] == 3
    assert s["events"] == int(m["counts"][0]) and s["avalanches"] == int(m["counts"][1])
    assert s["sigma_mean"] == pytest.approx(st["sigma_mean"], rel=0, abs=0)
    assert s["sigma_std"] == st["sigma_std"] and s["mean_increment"] == st["mean_increment"]
    assert s["mean_S"] == pytest.approx(np.mean(m["aval_S"]), rel=1e-9)
    assert s["sigma_drift"] is None  # extremal: not applicable
    assert s["scene"]["model"]["init_sigma"] is None  # nan -> null
    assert len(s["S_hist"]["edges"]) == len(s["S_hist"]["density"]) + 1
    e = np.array(s["S_hist"]["edges"])
    assert np.sum(np.array(s["S_hist"]["density"]) * np.diff(e)) == pytest.approx(1.0)
    assert "px" not in s and "flow" not in s


def test_summary_of_fixed_stress_and_fixed_rate(tmp_path):
    for proto, rec in (("fixed_stress", '["S", "px", "flow"]'), ("fixed_rate", '["flow"]')):
        sc = scene_from_dict(tomllib.loads(TINY.replace('record = ["S", "T", "signal", "avalanches"]',
                                                        f"record = {rec}") + f'[protocol]\nkind = "{proto}"\n'))
        dicts = [run_realisation(sc, i) for i in range(2)]
        p = tmp_path / f"{proto}.h5"
        store.write_results(p, sc, dicts, [0, 1])
        s = store.summarize(store.read_results(p))
        json.dumps(s, allow_nan=False)
        assert s["mean_increment"] is None
        assert len(s["flow"]["sigma"]) == sc.observables.flow_windows == len(s["flow"]["rate"])
        if proto == "fixed_stress":
            assert s["sigma_drift"] is not None and s["sigma_drift"] < 1e-10
            assert s["sigma_mean"] == sc.protocol.sigma
            assert set(s["px"]) >= {"edges", "density"}
        else:
            assert s["sigma_drift"] is None and math.isfinite(s["sigma_mean"])


def _parallel_h5py():
    """(python, mpirun argv prefix for 2 ranks, extra env, why not) of an interpreter whose h5py has MPI.

    This venv's h5py (PyPI) is serial. Debian's python3-h5py-mpi + python3-mpi4py (Open MPI, for
    /usr/bin/python3; its h5py switches to the MPI build under mpirun) is the known working
    alternative on these machines; it is used when installed together with the engine's
    dependencies (python3-numba, python3-pyfftw, python3-scipy, python3-tomli-w, python3-tqdm;
    `.ci/run` installs them). It has no editable install of epm_mpi: `env()` puts the checkout first
    on PYTHONPATH. Returns (None, None, None, reason) when there is none."""
    import os
    import shutil
    import subprocess
    import sys
    from mpi_helpers import MPIRUN
    if h5py.get_config().mpi and MPIRUN:
        return sys.executable, [MPIRUN, "-n", "2"], {}, None
    py, orun = "/usr/bin/python3", shutil.which("mpirun.openmpi")
    if not os.path.exists(py):
        return None, None, None, f"{py} does not exist"
    if not orun:
        return None, None, None, "no mpirun.openmpi on PATH (Debian's openmpi-bin)"
    probe = ("import h5py, mpi4py, numba, pyfftw, scipy, tomli_w, tqdm, epm_mpi; "
             "assert h5py.get_config().mpi, 'h5py without MPI'; print('ok')")
    try:
        p = subprocess.run([py, "-c", probe], env=env(H5PY_ALWAYS_USE_MPI=1), capture_output=True, text=True,
                           timeout=120)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return None, None, None, f"{py} probe failed: {exc}"
    if p.returncode != 0 or "ok" not in p.stdout:
        return None, None, None, f"{py} cannot import the parallel stack: {p.stderr.strip().splitlines()[-1:]}"
    return py, [orun, "--allow-run-as-root", "--oversubscribe", "-n", "2"], {}, None


def _need_parallel_h5py():
    """_parallel_h5py() or skip; under CI (CI=true, where `.ci/run` installs Debian's stack) a failure."""
    import os
    py, launcher, extra, why = _parallel_h5py()
    if py is None:
        msg = (f"no h5py built with MPI here ({why}; the PyPI wheel is serial; Debian's python3-h5py-mpi with "
               "python3-mpi4py, python3-numba, python3-pyfftw, python3-scipy, python3-tomli-w, python3-tqdm and "
               "openmpi-bin is what `.ci/run` installs): the collective mpio writer cannot run")
        if os.environ.get("CI", "").lower() in ("true", "1", "yes"):
            pytest.fail("CI: " + msg)
        pytest.skip(msg)
    return py, launcher, extra


def _parallel_env(**extra):
    # a separate, persistent numba cache: another numba version must not rewrite the venv's cache index
    import tempfile
    from pathlib import Path
    return env(NUMBA_CACHE_DIR=Path(tempfile.gettempdir()) / "epm_mpi-test-numba-parallel-h5py", **extra)


_MPIO_PROBE = """
import sys, tempfile, os
import h5py
from mpi4py import MPI
from epm_mpi import store
path = os.path.join(sys.argv[1], "probe.h5")
try:
    with h5py.File(path, "w", driver="mpio", comm=MPI.COMM_WORLD) as f:
        f.create_dataset("x", data=[MPI.COMM_WORLD.size])
    opened = True
except Exception:
    opened = False
with open(os.path.join(sys.argv[1], f"rank{MPI.COMM_WORLD.rank}"), "w") as f:
    f.write(f"{store.has_mpio()} {opened}")
"""


def test_has_mpio_says_whether_the_mpio_driver_opens_a_file(tmp_path):
    """store.has_mpio() against the fact: a file opened with driver='mpio' by every rank (this venv's serial
    h5py: refused; Debian's parallel h5py on 2 ranks: written)."""
    import subprocess
    import sys
    from mpi_helpers import MPIRUN
    cases = [([sys.executable] if MPIRUN is None else [MPIRUN, "-n", "1", sys.executable], env())]
    if not h5py.get_config().mpi:
        py, launcher, extra = _need_parallel_h5py()
        cases.append((launcher + [py], _parallel_env(**extra)))
    seen = set()
    for i, (cmd, e) in enumerate(cases):
        d = tmp_path / str(i)
        d.mkdir()
        p = subprocess.run(cmd + ["-c", _MPIO_PROBE, str(d)], env=e, capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr
        ranks = sorted(d.glob("rank*"))
        assert len(ranks) == (int(cmd[cmd.index("-n") + 1]) if "-n" in cmd else 1), (cmd, ranks)
        for r in ranks:
            claim, fact = r.read_text().split()
            assert claim == fact, (cmd, r.name, "has_mpio", claim, "mpio opened", fact, p.stderr)
            seen.add(claim)
    assert seen == {"True", "False"}  # both answers were checked


@pytest.mark.mpi
def test_collective_and_gathered_files_are_identical(tmp_path):
    """Two ranks write collectively (driver='mpio') and by gather-to-root: same datasets, same values."""
    import subprocess
    from mpi_helpers import compare_results
    py, launcher, extra = _need_parallel_h5py()
    sc = tmp_path / "s.toml"
    sc.write_text(TINY)
    e = _parallel_env(**extra)
    outs = {}
    for label, flags in (("mpio", []), ("gather", ["--no-mpio"])):
        out = tmp_path / f"{label}.h5"
        p = subprocess.run(launcher + [py, "-m", "epm_mpi", "run", str(sc), "-o", str(out), "-q"] + flags,
                           cwd=tmp_path, env=e, capture_output=True, text=True, timeout=900)
        assert p.returncode == 0, p.stderr
        outs[label] = store.read_results(out)
    assert outs["mpio"]["attrs"]["writer"] == "mpio" and outs["gather"]["attrs"]["writer"] == "serial"
    assert outs["mpio"]["attrs"]["n_ranks"] == 2
    assert not compare_results(outs["mpio"], outs["gather"]), compare_results(outs["mpio"], outs["gather"])
    assert len(outs["mpio"]["ragged"]["aval_S"]) == 3


@pytest.mark.mpi
def test_writer_choice_is_recorded(tmp_path):
    """The writer is chosen by ranks and h5py, and the file says which: parallel h5py on 2 ranks -> mpio;
    the same h5py on 1 rank -> serial (nothing to gather); a serial h5py on 2 ranks -> serial."""
    import subprocess
    from mpi_helpers import MPIRUN
    py, launcher, extra = _need_parallel_h5py()
    sc = tmp_path / "s.toml"
    sc.write_text(TINY)
    one = [a if a != "2" else "1" for a in launcher]
    cases = [("mpio", launcher + [py], _parallel_env(**extra)), ("serial", one + [py], _parallel_env(**extra))]
    if MPIRUN is not None and not h5py.get_config().mpi:
        cases.append(("serial", [MPIRUN, "-n", "2", PY], env()))
    for i, (want, cmd, e) in enumerate(cases):
        out = tmp_path / f"o{i}.h5"
        p = subprocess.run(cmd + ["-m", "epm_mpi", "run", str(sc), "-o", str(out), "-q"], cwd=tmp_path, env=e,
                           capture_output=True, text=True, timeout=900)
        assert p.returncode == 0, p.stderr
        a = store.read_results(out)["attrs"]
        assert a["writer"] == want and a["n_ranks"] == int(cmd[cmd.index("-n") + 1]), (cmd, a)


def test_merged_signal_statistics_are_attributes(written, tiny):
    sc, dicts = tiny
    st = obs.signal_stats(obs.merge(dicts)["signal_blocks"])
    with h5py.File(written, "r") as f:
        a = f["merged/signal_blocks"].attrs
        for k, v in st.items():
            assert a[k] == v, k


def test_summary_of_a_flowing_fixed_stress_run_without_flow_gives_the_strain_rate(tmp_path):
    """Far above threshold (Sigma = 5) every realisation flows. Without `flow` recorded, summary takes gamma_dot
    from the recorded strain and time; the same realisations recorded with flow windows (the same random
    stream, stopped at the strain target instead of past it) measure the same rate."""
    from epm_mpi import cli
    base = ["lattice.L=8", "protocol.kind=fixed_stress", "protocol.sigma=5", "run.realisations=3",
            "run.warmup_strain=1", "run.strain=20"]
    summ = {}
    for rec in ("S", "S,flow"):
        sc = scene_from_dict({}, base + [f"observables.record={rec}"])
        p = tmp_path / f"{rec}.h5"
        store.write_results(p, sc, [run_realisation(sc, i) for i in range(3)], [0, 1, 2])
        summ[rec] = store.summarize(store.read_results(p))
    s, f = summ["S"], summ["S,flow"]
    assert s["flowing"] == 3 and "flow" not in s
    assert s["strain_rate_of"] == 3 and 0 < s["strain_rate_std"] < s["strain_rate"]
    assert abs(s["strain_rate"] / f["strain_rate"] - 1) < 0.02, (s["strain_rate"], f["strain_rate"])
    assert "strain_rate_of" not in f  # the flow windows' rate is the one given
    text = cli.format_summary(s)
    assert "strain_rate" in text and "strain_rate_std" in text and "3 flowing realisations" in text
