"""Time-stepped dynamics, FFT batch updates and float32 re-synchronisation (the fast paths)."""
import math
import signal

import numpy as np
import pytest

from epm_mpi import kernels
from epm_mpi.engine import core, fft
from epm_mpi.observables import signal_stats
from epm_mpi.protocols import Realisation, run_realisation
from epm_mpi.scene import scene_from_dict


def scene(*over):
    return scene_from_dict({}, list(over))


@pytest.mark.parametrize("over", [("lattice.L=16",), ("lattice.d=3", "lattice.L=8"),
                                  ("lattice.L=16", "model.kernel=meanfield"),
                                  ("lattice.L=16", "engine.precision=float32"),
                                  ("lattice.d=3", "lattice.L=8", "engine.precision=float32")])
def test_fft_batch_equals_sum_of_direct_updates(over):
    sc = scene(*over, "engine.dynamics=stepped")
    f32 = sc.engine.precision == "float32"
    r = Realisation(sc, 0)
    N = sc.N
    rng = np.random.default_rng(5)
    ny = 40
    r.buffers.yield_site[:ny] = rng.choice(N, ny, replace=False)
    r.buffers.yield_dgamma[:ny] = rng.uniform(0.9, 1.1, ny)
    r.buffers.yield_centre[:ny] = rng.integers(0, N, ny) if sc.model.kernel == "meanfield" else r.buffers.yield_site[:ny]
    a = Realisation(sc, 0)
    b = Realisation(sc, 0)
    # direct: one shifted propagator per yield
    for k in range(ny):
        if a.params.annealed:
            core._annealed_self(a.state.stress, a.state.scalars, r.buffers.yield_site[k], r.buffers.yield_dgamma[k])
        if a.params.fixed_strain:
            a.state.scalars[core.THR] += r.buffers.yield_dgamma[k] / N
        a.state.int_scalars[core.NUNST] = core.apply_kernel(a.state.stress, a.state.unstable, a.state.fenwick, a.state.row_counts, a.state.row_bounds, a.params.propagator, *a.params.shape, r.buffers.yield_centre[k],
                                             r.buffers.yield_dgamma[k], a.state.scalars[core.THR], a.state.int_scalars[core.NUNST])
    core.flush_rows(a.state.stress, a.params.propagator, a.state.row_bounds, a.state.row_counts, a.state.scalars[core.THR], -np.inf)  # updates the engine deferred
    # batch: one convolution
    b.buffers.yield_site[:], b.buffers.yield_dgamma[:], b.buffers.yield_centre[:] = r.buffers.yield_site, r.buffers.yield_dgamma, r.buffers.yield_centre
    b.state.int_scalars[core.NY] = ny
    b._fft_step()
    # float32 (single-precision transforms): 40 direct updates round 40 times at 6e-8 of |s| <~ 1
    np.testing.assert_allclose(b.state.stress, a.state.stress, rtol=0, atol=1e-5 if f32 else 1e-12)
    assert b.conv.p.real.dtype == (np.float32 if f32 else np.float64)  # single-precision transforms for float32
    np.testing.assert_array_equal(b.state.unstable, a.state.unstable)
    np.testing.assert_array_equal(b.state.row_counts[core.RC_UNSTABLE], a.state.row_counts[core.RC_UNSTABLE])
    assert b.state.int_scalars[core.NUNST] == a.state.int_scalars[core.NUNST] == a.state.unstable.sum()
    assert abs(b.sigma() - a.sigma()) < 1e-14


def test_auto_and_stepped_paths_agree_to_rounding():
    base = ("lattice.L=16", "run.warmup_strain=2", "run.strain=4", "engine.dt=0.2")
    st = run_realisation(scene(*base, "engine.dynamics=stepped"), 1)
    au = run_realisation(scene(*base, "engine.dynamics=auto", "engine.fft_threshold=1000000"), 1)
    # same random stream, same rule; only FFT vs direct rounding differs
    np.testing.assert_array_equal(st["counts"], au["counts"])
    np.testing.assert_array_equal(st["S_counts"], au["S_counts"])


def _extremal_stats(dyn, dt, n_real=4):
    out = []
    for i in range(n_real):
        o = run_realisation(scene("lattice.L=16", "run.warmup_strain=20", "run.strain=60", f"engine.dynamics={dyn}",
                                  f"engine.dt={dt}", "engine.fft_threshold=8"), i)
        st = signal_stats(o["signal_blocks"])
        b = o["signal_blocks"]
        S = b[:, 8] / b[:, 0] * 256  # mean S per block
        out.append((st["sigma_mean"], st["sigma_std"], S.mean()))
    return np.array(out)


@pytest.mark.slow
def test_stepped_converges_to_exact_as_dt_vanishes():
    ref = _extremal_stats("exact", 0.1)
    small = _extremal_stats("auto", 0.02)
    for k, name in enumerate(["sigma_mean", "sigma_std", "mean_S"]):
        diff = small[:, k].mean() - ref[:, k].mean()
        err = math.sqrt(small[:, k].var(ddof=1) / len(small) + ref[:, k].var(ddof=1) / len(ref))
        assert abs(diff) < 4 * err + 1e-3 * abs(ref[:, k].mean()), (name, diff, err)


def test_float32_resync_bounds_mean_stress_drift():
    over = ("lattice.L=32", "protocol.kind=fixed_stress", "protocol.sigma=0.55", "engine.precision=float32",
            "run.warmup_strain=0", "run.strain=1e6", "observables.record=S")
    drift = {}
    for resync in (0, 20000):
        r = Realisation(scene(*over, f"engine.resync_events={resync}"), 0)
        S0 = r.mean_stress()
        worst = 0.0
        while r.state.int_scalars[core.EVENTS] < 1_000_000:
            r.advance(max_events=50_000)
            worst = max(worst, abs(r.mean_stress() - S0) / S0)
        drift[resync] = worst
    # Measured (docs/performance.md): without re-synchronisation float32 rounding drifts the mean by
    # ~6e-11 relative per event (6e-5 after 1e6 events); the drift then grows linearly between
    # re-synchronisations. Stated bound: 1e-10 x resync_events, here 2e-6.
    assert drift[20000] < 2e-6
    assert drift[0] > 10 * drift[20000]


def test_stepped_fixed_rate_holds_target_and_flows():
    sc = scene("lattice.L=32", "protocol.kind=fixed_rate", "protocol.fraction=0.05", "engine.dynamics=auto",
               "engine.dt=0.2", "run.strain=5")
    o = run_realisation(sc, 0)
    w = o["flow_windows"]
    assert np.all(w[:, 1] > 0) and np.all(w[:, 0] > 0)
    assert o["flowing"][0] == 1


def test_fft_steps_respect_the_event_budget_of_a_chunk():
    """A chunk of FFT steps ends at its event budget (checkpoints and signals are served between chunks)."""
    sc = scene("lattice.L=32", "protocol.kind=fixed_rate", "protocol.fraction=0.05", "engine.dynamics=stepped",
               "engine.dt=0.2", "run.warmup_strain=0", "run.strain=1e9")
    r = Realisation(sc, 0)
    per_step = 0.05 * sc.N * 0.2

    def overrun(signum, frame):
        # the FFT steps loop in Python between numba calls, so the alarm lands: a fail, not a hang
        raise AssertionError("advance(max_events=300) did not return within 60 s: the chunk ignores its budget")

    previous = signal.signal(signal.SIGALRM, overrun)
    signal.alarm(60)
    try:
        while r.stage == "warmup":
            r.advance()
        for _ in range(5):
            e0 = r.state.int_scalars[core.EVENTS]
            r.advance(max_events=300)
            assert 300 <= r.state.int_scalars[core.EVENTS] - e0 < 300 + 10 * per_step
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_top_up_gathered_by_the_fft_pass_equals_its_own_search(precision):
    """fixed_rate FFT steps: the top-up from the candidates gathered in the rebuild pass is bitwise the search's."""
    sc = scene("lattice.L=32", "protocol.kind=fixed_rate", "protocol.fraction=0.1", "engine.dynamics=stepped",
               "engine.dt=0.3", f"engine.precision={precision}", "run.warmup_strain=0", "run.strain=1e9")
    fast, slow = Realisation(sc, 1), Realisation(sc, 1)
    fast.top_window[0] = 1.0  # wide: it only shrinks, and only after a gathered top-up
    slow.top_window[0] = 0.0  # nothing is gathered: every top-up runs its own search
    for _ in range(4):
        fast.advance(max_events=3000)
        slow.advance(max_events=3000)
    np.testing.assert_array_equal(fast.state.stress, slow.state.stress)
    np.testing.assert_array_equal(fast.state.unstable, slow.state.unstable)
    assert fast.state.scalars[core.THR] == slow.state.scalars[core.THR]
    assert fast.top_window[0] < 1.0 and slow.top_window[0] == 0.0  # the gathered path was taken


def test_plans_are_shared_between_realisations():
    a = Realisation(scene("lattice.L=16", "engine.dynamics=stepped"), 0)
    b = Realisation(scene("lattice.L=16", "engine.dynamics=stepped"), 1)
    assert a.conv.p is b.conv.p
    x = np.random.default_rng(0).random(256)
    G = kernels.propagator(2, 16)
    ref = np.real(np.fft.ifft2(np.fft.fft2(G) * np.fft.fft2(x.reshape(16, 16)))).ravel()
    np.testing.assert_allclose(a.conv(x), ref, atol=1e-12)


@pytest.mark.parametrize("k", [1, 5, 17, 200])
def test_fixed_rate_top_up_loads_exactly_the_k_weakest(k):
    rng = np.random.default_rng(k)
    N, L = 1024, 32
    s = rng.uniform(-1, 1, N)
    unst = np.zeros(N, np.uint8)
    tree = np.zeros(N + 1, np.int32)
    G_doubled = np.zeros(2 * N)  # unused: nothing is deferred here
    row_counts, row_bounds = core.row_arrays(G_doubled, N, L)
    sc = np.zeros(core.N_SC)
    ic = np.zeros(core.N_IC, np.int64)
    sc[core.THR] = 0.95
    sc[core.DELTA] = 1e-3
    ic[core.NUNST] = core.rebuild_unstable(s, unst, tree, row_counts, row_bounds, 0.95, s, False)
    n0 = ic[core.NUNST]
    stable = np.sort(s[s < 0.95])
    core._top_up(s, unst, tree, row_counts, row_bounds, G_doubled, sc, ic, n0 + k)
    assert ic[core.NUNST] == n0 + k == unst.sum() == tree_total(tree)
    assert sc[core.THR] == stable[-k]  # every stress rose until the k-th weakest stable site reached threshold
    np.testing.assert_array_equal(unst.astype(bool), s >= stable[-k])


def tree_total(tree):
    """Prefix sum of the whole Fenwick tree (the number of sites it holds)."""
    i, total = tree.size - 1, 0
    while i > 0:
        total += int(tree[i])
        i -= i & (-i)
    return total
