"""The same bits on every x86-64 CPU: the bin edges, the lattice propagator, and files written in parts on two.

numpy's vectorised power gave S edges one ulp apart on AVX2 and AVX-512 machines (issue 26), so a results
file's edges depended on the CPU that wrote it. The edges are now exact decimal values rounded once
(observables.log_edges) and the lattice symbol's cosines are summed in decimal (kernels.exact_cos). These
tests hold them to a table computed independently (mpmath), and write files on this machine's two vector
paths (tests/vector_paths.py: numpy's dispatch turned down a generation, the engine compiled for it) and
compare them. docs/reliability.md ("Bitwise across machines") says what is and is not covered.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from epm_mpi import cli, kernels, observables, restart
from epm_mpi.scene import load_scene

from h5compare import assert_same_file
from mpi_helpers import env as clean_env
from mpi_helpers import kill_group, run, start, wait_for
from vector_paths import disabled_groups, features, other_path

ROOT = Path(__file__).resolve().parents[1]
TABLE = json.loads((Path(__file__).with_name("data") / "exact_edges.json").read_text())["edges"]
OTHER = other_path()
needs_other_path = pytest.mark.skipif(OTHER is None, reason="a CPU without AVX2: no lower vector path to take")

TINY = """
[lattice]
d = 2
L = 8
[run]
realisations = 4
seed = 5
warmup_strain = 1.0
strain = 6.0
blocks = 3
[observables]
record = ["S", "T", "px", "signal", "avalanches"]
"""


@pytest.mark.parametrize("key", sorted(TABLE))
def test_edges_are_the_exact_decimal_values(key):
    lo, hi, bpd = key.split()
    got = observables.log_edges(float(lo), float(hi), int(bpd))
    want = np.array([float(v) for v in TABLE[key]])  # float(str): the nearest double of the decimal value
    assert got.shape == want.shape
    bad = np.flatnonzero(got != want)
    assert bad.size == 0, f"{key}: edges {bad[:5].tolist()} differ, e.g. {got[bad[0]]!r} vs {TABLE[key][bad[0]]}"


def test_every_scene_has_the_tabled_edges():
    """The edges every example scene writes are rows of the table (S, T, x)."""
    for path in [None, *sorted((ROOT / "scenes").glob("*.toml"))]:
        e = observables.scene_edges(load_scene(path))
        for name, lo in (("S", "0.01"), ("T", "0.001"), ("x", "1e-07")):
            key = next(k for k in TABLE if k.split()[0] == lo and float(k.split()[1]) == e[name][-1]
                       and k.split()[2] == "10")
            assert np.array_equal(e[name], [float(v) for v in TABLE[key]]), (path, name)


def test_the_lattice_cosine_is_correctly_rounded():
    """exact_cos against mpmath at 60 digits on every FFT grid up to L = 1024, and at random arguments."""
    mpmath = pytest.importorskip("mpmath")
    mpmath.mp.dps = 60
    xs = [float(v) for L in (2, 3, 8, 12, 64, 100, 1024) for v in 2 * np.pi * (np.fft.fftfreq(L) * L) / L]
    xs += np.random.default_rng(0).uniform(-np.pi, np.pi, 300).tolist() + [math.pi / 2, -math.pi, 0.0]
    for x in xs:
        assert kernels.exact_cos(x) == float(mpmath.cos(mpmath.mpf(x))), x
    with pytest.raises(ValueError, match="> 4"):
        kernels.exact_cos(7.0)


def test_the_vector_path_is_the_one_asked_for():
    """Under NPY_DISABLE_CPU_FEATURES (the second pass of .ci/run) the groups named are really off, so that pass
    runs the other path and not this machine's own again."""
    names = disabled_groups()
    if not names:
        pytest.skip("NPY_DISABLE_CPU_FEATURES is not set: this is the machine's own path")
    f = features()
    assert not any(f.get(n) for n in names), {n: f.get(n) for n in names}


_PROBE = """
import json, sys
import numpy as np
from epm_mpi import kernels, observables
from epm_mpi.scene import load_scene, scene_from_dict
sc = load_scene(None)
e = observables.scene_edges(sc)
lat = scene_from_dict({"lattice": {"L": 16}, "model": {"discretisation": "lattice"}})
G = kernels.scene_propagator(lat)
print(json.dumps({"edges": {k: v.tobytes().hex() for k, v in e.items()}, "G": G.tobytes().hex(),
                  "pow": (1e-2 * 10.0 ** (np.arange(101) / 10)).tobytes().hex()}))
"""


def _probe(extra: dict) -> dict:
    p = subprocess.run([sys.executable, "-c", _PROBE], env=clean_env(**extra), capture_output=True, text=True,
                       cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


@needs_other_path
def test_edges_and_the_lattice_propagator_are_the_same_on_both_paths():
    own, other = _probe({}), _probe(OTHER)
    assert own["edges"] == other["edges"]
    assert own["G"] == other["G"]
    # what the test stands on: the two paths really differ where numpy's vectorised power is used
    # (if they did not, this test would show nothing about the CPUs it is meant for)
    if own["pow"] == other["pow"]:
        pytest.skip("numpy's vectorised power agrees on both paths here: the comparison above proves little")


def _write(scene: Path, out: Path, first: int, n: int, extra: dict, *args) -> Path:
    q = run(["run", str(scene), "--set", f"run.first_realisation={first}", "--set", f"run.realisations={n}",
             "-o", str(out), "-q", *args], cwd=scene.parent, timeout=900, **extra)
    assert q.returncode == 0, q.stderr
    return out


@pytest.mark.slow
@needs_other_path
def test_parts_written_on_two_vector_paths_merge_to_the_file_of_one_run(tmp_path):
    sc = tmp_path / "tiny.toml"
    sc.write_text(TINY)
    a = _write(sc, tmp_path / "A.h5", 0, 2, {})
    b = _write(sc, tmp_path / "B.h5", 2, 2, OTHER)
    one = _write(sc, tmp_path / "ALL.h5", 0, 4, {})
    out = tmp_path / "merged.h5"
    assert cli.main(["merge", str(a), str(b), "-o", str(out)]) == 0
    assert_same_file(out, one)
    # and the whole run on the other path is the same file too
    assert_same_file(_write(sc, tmp_path / "ALL_other.h5", 0, 4, OTHER), one)


LONG = TINY.replace("strain = 6.0", "strain = 400.0").replace("L = 8", "L = 16")


@pytest.mark.slow
@needs_other_path
def test_a_run_checkpointed_on_one_path_resumes_bitwise_on_the_other(tmp_path):
    sc = tmp_path / "long.toml"
    sc.write_text(LONG)
    ref = _write(sc, tmp_path / "ref.h5", 0, 4, {})
    out = tmp_path / "o.h5"
    ck = restart.default_dir(out)
    p = start(["run", str(sc), "-o", str(out), "-q", "--checkpoint-interval", "0.2"], cwd=tmp_path, **OTHER)
    try:
        wait_for(lambda: ck.exists() and any(ck.glob("state-*.npz")), 600, "a partial realisation saved", p)
    finally:
        kill_group(p, signal.SIGKILL)
        p.wait(timeout=30)
    assert not out.exists(), "the run finished before it could be stopped: make LONG longer"
    q = run(["run", str(sc), "-o", str(out), "-q", "--restart"], cwd=tmp_path, timeout=900)
    assert q.returncode == 0, q.stderr
    assert_same_file(out, ref)
