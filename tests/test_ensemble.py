"""The ensemble layer: distribution of realisations, rank independence, failure handling."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from epm_mpi import ensemble, store
from epm_mpi.protocols import run_realisation
from epm_mpi.scene import scene_from_dict

from mpi_helpers import PY, REPO, compare_results, env, needs_mpirun, run

TINY = """
[lattice]
d = 2
L = 12
[protocol]
kind = "extremal"
[run]
realisations = 5
seed = 7
warmup_strain = 2.0
strain = 20.0
blocks = 4
[observables]
record = ["S", "T", "signal", "avalanches", "px"]
px_interval = 2.0
[engine]
chunk_events = 3000
"""


def tiny(**over):
    import tomllib
    d = tomllib.loads(TINY)
    ov = [f"{k.replace('__', '.')}={v}" for k, v in over.items()]
    return scene_from_dict(d, ov)


@pytest.mark.parametrize("how", ensemble.DISTRIBUTIONS)
def test_assign_is_a_partition(how):
    for n in range(0, 12):
        for size in range(1, 5):
            parts = [ensemble.assign(n, size, r, how) for r in range(size)]
            flat = sorted(i for p in parts for i in p)
            assert flat == list(range(n)), (n, size, parts)
            assert max(map(len, parts)) - min(map(len, parts)) <= 1


def test_assign_block_is_contiguous_and_round_robin_strided():
    assert ensemble.assign(7, 2, 0, "block") == [0, 1, 2, 3]
    assert ensemble.assign(7, 2, 1, "block") == [4, 5, 6]
    assert ensemble.assign(7, 2, 1, "round_robin") == [1, 3, 5]
    with pytest.raises(ValueError, match="one of"):
        ensemble.assign(3, 1, 0, "random")


def test_serial_ensemble_equals_independent_realisations():
    sc = tiny()
    res = ensemble.run_ensemble(sc, ensemble.SerialComm())
    assert sorted(res) == list(range(sc.run.realisations))
    for i in (0, 3):
        ref = run_realisation(sc, i)
        assert set(ref) == set(res[i])
        for k in ref:
            a, b = res[i][k], ref[k]
            if k == "totals":
                a, b = a[:2], b[:2]
            assert np.array_equal(a, b, equal_nan=True), k


def test_get_comm_without_launcher_is_serial_and_never_imports_mpi4py():
    code = ("import sys, epm_mpi.ensemble as e, epm_mpi.cli, epm_mpi.store, epm_mpi.restart;"
            "c = e.get_comm(); assert isinstance(c, e.SerialComm) and c.size == 1;"
            "assert 'mpi4py' not in sys.modules, 'mpi4py imported';"
            "assert 'h5py' not in sys.modules, 'h5py imported at import time';"
            "print('ok')")
    p = subprocess.run([PY, "-c", code], env=env(), capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "ok" in p.stdout


def test_serial_cli_run_does_not_import_mpi4py(tmp_path):
    sc = tmp_path / "s.toml"
    sc.write_text(TINY)
    code = ("import sys; from epm_mpi.cli import main; rc = main(['run', %r, '-o', %r, '-q']);"
            "assert rc == 0, rc; assert 'mpi4py' not in sys.modules; print('ok')"
            % (str(sc), str(tmp_path / "o.h5")))
    p = subprocess.run([PY, "-c", code], env=env(), capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "o.h5").exists()


@needs_mpirun
def test_one_and_two_ranks_are_bitwise_identical(tmp_path):
    """The key property: results depend on (scene, index) only, never on the number of ranks."""
    sc = tmp_path / "tiny.toml"
    sc.write_text(TINY)
    outs = {}
    for label, n, extra in (("serial", None, []), ("n1", 1, []), ("n2", 2, []),
                            ("n2block", 2, ["--distribute", "block"])):
        out = tmp_path / f"{label}.h5"
        p = run(["run", sc, "-o", out, "-q"] + extra, n=n, cwd=tmp_path)
        assert p.returncode == 0, (label, p.stderr)
        outs[label] = store.read_results(out)
    assert outs["n2"]["attrs"]["n_ranks"] == 2 and outs["n1"]["attrs"]["n_ranks"] == 1
    assert outs["n2"]["realisations"]["index"].tolist() == list(range(5))
    for label in ("n1", "n2", "n2block"):
        diff = compare_results(outs["serial"], outs[label])
        assert not diff, f"{label} differs from serial in {diff}"
    # the comparison is not vacuous: a different seed changes the arrays
    p = run(["run", sc, "-o", tmp_path / "other.h5", "-q", "--set", "run.seed=8"], cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert compare_results(outs["serial"], store.read_results(tmp_path / "other.h5"))


@needs_mpirun
def test_more_ranks_than_realisations(tmp_path):
    sc = tmp_path / "tiny.toml"
    sc.write_text(TINY)
    p = run(["run", sc, "-o", tmp_path / "a.h5", "-q", "--set", "run.realisations=1"], n=2, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    r = store.read_results(tmp_path / "a.h5")
    assert r["realisations"]["index"].tolist() == [0]


@needs_mpirun
def test_exception_on_one_rank_aborts_the_job(tmp_path):
    """Realisation 1 (rank 1 of 2) raises: the job must end non-zero with a clear message, not hang."""
    sc = tmp_path / "tiny.toml"
    sc.write_text(TINY.replace("strain = 20.0", "strain = 2000.0"))
    helper = REPO / "tests" / "mpi_fail.py"
    p = run([helper, "run", sc, "-o", tmp_path / "x.h5", "-q"], n=2, cwd=tmp_path, module=False, timeout=120)
    assert p.returncode != 0
    assert "rank 1 of 2 failed in realisation 1" in p.stderr, p.stderr
    assert "injected failure in realisation 1" in p.stderr, p.stderr
    assert not (tmp_path / "x.h5").exists()


def test_exception_in_serial_run_is_one_clear_line(tmp_path):
    sc = tmp_path / "tiny.toml"
    sc.write_text(TINY)
    p = subprocess.run([PY, str(REPO / "tests" / "mpi_fail.py"), "run", str(sc), "-o", str(tmp_path / "x.h5"),
                        "-q"], env=env(), capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 1
    assert "injected failure in realisation 1" in p.stderr
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "x.h5").exists()
    assert not list(tmp_path.glob(".x.h5.tmp*"))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-v"]))


IDLE = """
import json, sys, time
from epm_mpi.ensemble import MPIComm
comm = MPIComm()
out = {}
for name, call in (("barrier", comm.barrier), ("gather", lambda: comm.gather(comm.rank)),
                   ("bcast", lambda: comm.bcast("x"))):
    t0, c0 = time.time(), time.process_time()
    if comm.rank == 1:
        time.sleep(1.0)          # the busy rank: the others wait for it
    call()
    out[name] = (time.time() - t0, time.process_time() - c0)
if comm.rank == 0:
    print(json.dumps(out))
"""


@needs_mpirun
def test_a_rank_waiting_in_a_collective_does_not_hold_a_core(tmp_path):
    """While rank 1 works for 1 s, rank 0 waits in barrier / gather / bcast: it must sleep, not poll at full
    speed (MPICH's blocking collectives spin, about 1 CPU-second per second waited)."""
    f = tmp_path / "idle.py"
    f.write_text(IDLE)
    p = run([f], n=2, cwd=tmp_path, module=False, timeout=120)
    assert p.returncode == 0, p.stderr
    for name, (wall, cpu) in json.loads(p.stdout).items():
        assert wall >= 0.9 and cpu < 0.3 * wall, (name, wall, cpu)
