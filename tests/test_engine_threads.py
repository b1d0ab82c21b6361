"""engine.threads > 1: one realisation's event updates shared among numba's threads (core.threaded).

Each row's arithmetic is the one-thread path's, and the Fenwick tree (the one structure rows share) is
updated after, in row order, so the whole run must be bitwise the one-thread run: stresses, flags,
counters, random stream and avalanche rows. The lattices are small; core.PARALLEL_MIN_SITES (the size
from which interface.run_chunk takes the threaded path) is lowered for them.
"""
import numba as nb
import numpy as np
import pytest

from epm_mpi.engine import core, interface
from epm_mpi.protocols import Realisation
from epm_mpi.scene import scene_from_dict

pytestmark = [pytest.mark.slow,  # the threaded copies compile uncached: ~30 s per dtype
              pytest.mark.skipif(nb.config.NUMBA_NUM_THREADS < 2, reason="numba sees one core: nothing to share")]

CASES = [
    ("lattice.L=32",),
    ("lattice.L=32", "protocol.kind=fixed_stress", "protocol.sigma=0.52"),
    ("lattice.L=32", "protocol.kind=fixed_stress", "protocol.kick=weakest", "protocol.sigma=0.45"),
    ("lattice.L=32", "protocol.kind=fixed_rate", "protocol.fraction=0.02"),
    ("lattice.L=32", "protocol.kind=fixed_rate", "protocol.fraction=0.05", "engine.dynamics=stepped"),
    ("lattice.L=32", "model.kernel=meanfield"),
    ("lattice.d=3", "lattice.L=12", "protocol.kind=fixed_stress", "protocol.sigma=0.5"),
    ("lattice.L=32", "protocol.kind=fixed_stress", "protocol.sigma=0.52", "engine.precision=float32"),
]


def realisation(over, threads):
    scene = scene_from_dict({}, ["run.warmup_strain=0", "run.strain=1e9", "observables.record=S",
                                 "engine.far_field=direct", f"engine.threads={threads}", *over])
    return Realisation(scene, 2, trace=20000)


def state(r):
    st = r.state
    return [st.stress, st.plastic_strain, st.unstable, st.fenwick, st.scalars, st.int_scalars,
            st.row_counts[core.RC_UNSTABLE], st.row_counts[core.RC_DEFERRED], r.buffers.trace,
            r.buffers.avalanches[:int(st.int_scalars[core.NBUF])]]


@pytest.mark.parametrize("over", CASES, ids=lambda o: ",".join(o))
def test_two_threads_give_the_one_thread_run_bitwise(over, monkeypatch):
    monkeypatch.setattr(core, "PARALLEL_MIN_SITES", 0)
    one, two = realisation(over, 1), realisation(over, 2)
    assert two.params.threads == 2 and interface._entry(two.params, "run_chunk") is core.threaded()["run_chunk"]
    for _ in range(4):
        one.advance(max_events=3000)
        two.advance(max_events=3000)
        for a, b in zip(state(one), state(two)):
            np.testing.assert_array_equal(a, b)
    assert one.state.int_scalars[core.EVENTS] > 5000
    assert nb.get_num_threads() == 2  # the threaded run did run on two threads


def test_threaded_copies_rebind_only_the_update():
    """Every engine function that reaches apply_kernel has a threaded copy, and nothing else does."""
    t = core.threaded()
    assert t["apply_kernel"] is core.apply_kernel_threaded
    assert {"run_chunk", "_apply_event", "_time_step", "random_kicks"} <= set(t)
    assert "weakest_stable" not in t and "flush_rows" not in t and "finish_fft_step" not in t
    for name, f in t.items():
        if name != "apply_kernel":
            assert f is not getattr(core, name) and f.py_func.__code__ is getattr(core, name).py_func.__code__


def test_small_lattices_keep_the_one_thread_path():
    r = realisation(("lattice.L=32",), 2)
    assert 32 * 32 < core.PARALLEL_MIN_SITES
    assert interface._entry(r.params, "run_chunk") is core.run_chunk


def test_bench_threads_row(monkeypatch):
    """bench --threads: the four paired runs of a row, the direct pair bitwise, the deferred run the same run."""
    from epm_mpi import bench
    monkeypatch.setattr(core, "PARALLEL_MIN_SITES", 0)
    b = bench.bench_threads(2, 64, "fixed_stress", repeats=1, events=800, settle=0.01, threads=2)
    assert b is not None and b["bitwise"] and b["same"] and b["events"] == 800
    assert min(b["direct_1"], b["direct_2"], b["deferred_1"], b["deferred_2"]) > 0
