"""The event-driven engine: reference agreement, conservation, determinism, balance."""
import math

import numpy as np
import pytest

from epm_mpi import kernels
from epm_mpi.engine import core
from epm_mpi.observables import signal_stats
from epm_mpi.protocols import Realisation, initial_stress, realisation_seed, run_realisation
from epm_mpi.scene import scene_from_dict

from reference import reference_yields


def scene(*over, **kw):
    return scene_from_dict({}, list(over))


REFERENCE_CASES = [
    ("lattice.L=4", "run.warmup_strain=0", "run.strain=30"),
    ("lattice.L=5", "model.discretisation=lattice", "run.warmup_strain=0", "run.strain=30"),
    ("lattice.d=3", "lattice.L=3", "run.warmup_strain=0", "run.strain=30"),
    ("lattice.L=4", "model.kernel=laplacian", "run.warmup_strain=0", "run.strain=30"),
    ("lattice.L=4", "model.kernel=meanfield", "run.warmup_strain=0", "run.strain=30"),
    ("lattice.L=4", "protocol.kind=fixed_stress", "protocol.sigma=0.45", "run.warmup_strain=0", "run.strain=30"),
    ("lattice.L=4", "protocol.kind=fixed_stress", "protocol.sigma=0.45", "protocol.A=0.1",
     "run.warmup_strain=0", "run.strain=30"),
    ("lattice.L=4", "protocol.kind=fixed_stress", "protocol.kick=weakest", "protocol.sigma=0.4",
     "run.warmup_strain=0", "run.strain=30"),
    ("lattice.d=3", "lattice.L=3", "protocol.kind=fixed_stress", "protocol.kick=weakest", "protocol.sigma=0.4",
     "run.warmup_strain=0", "run.strain=30"),
    ("lattice.L=4", "protocol.kind=fixed_rate", "protocol.fraction=0.13", "run.warmup_strain=0", "run.strain=30"),
]


@pytest.mark.parametrize("over", REFERENCE_CASES, ids=lambda o: ",".join(x for x in o if "strain" not in x))
def test_same_yields_as_numpy_reference(over):
    sc = scene(*over)
    K = 400
    r = Realisation(sc, 3, trace=K)
    while r.state.int_scalars[core.NTRACE] < K and not r.done:
        r.advance(max_events=K)
    assert r.state.int_scalars[core.NTRACE] >= K, "scene too short for the comparison"
    ref = reference_yields(sc, 3, K)
    np.testing.assert_array_equal(r.buffers.trace, ref)


def test_initial_field_has_no_conserved_mode_content():
    for over in [("lattice.L=16",), ("lattice.d=3", "lattice.L=6"),
                 ("lattice.L=12", "protocol.kind=fixed_stress", "protocol.sigma=0.3")]:
        sc = scene(*over)
        rng = np.random.Generator(np.random.PCG64(realisation_seed(sc, 0)))
        sig = initial_stress(sc, rng).reshape((sc.lattice.L,) * sc.lattice.d)
        L, d = sc.lattice.L, sc.lattice.d
        mean = sc.init_sigma
        assert abs(sig.mean() - mean) < 1e-14
        other = tuple(range(1, d)), tuple(a for a in range(d) if a != 1)
        for axes in other:  # sums over planes normal to x, and normal to y
            np.testing.assert_allclose(sig.sum(axis=axes) / L ** (d - 1), mean, atol=1e-13)
        assert sig.std() > 0.2  # it is not trivially flat


def _line_sums(r):
    f = r.stress()
    d = f.ndim
    return f.sum(axis=tuple(range(1, d))), f.sum(axis=tuple(a for a in range(d) if a != 1))


@pytest.mark.parametrize("over", [
    ("lattice.L=16", "protocol.kind=fixed_stress", "protocol.sigma=0.5"),
    ("lattice.L=16", "protocol.kind=fixed_stress", "protocol.sigma=0.5", "protocol.kick=weakest"),
    ("lattice.d=3", "lattice.L=6", "protocol.kind=fixed_stress", "protocol.sigma=0.5"),
    ("lattice.L=16",),  # extremal: sums shift uniformly with Sigma, their spread is conserved
])
def test_conserved_modes_unchanged_by_yields_and_kicks(over):
    sc = scene(*over, )
    r = Realisation(sc, 1)
    a0, b0 = _line_sums(r)
    S0 = r.mean_stress()
    while not r.done:
        r.advance()
    assert r.state.int_scalars[core.EVENTS] > 1000 and (r.state.int_scalars[core.KICKS] > 0 or r.state.int_scalars[core.LOADS] > 0)
    a1, b1 = _line_sums(r)
    per_line = r.N / sc.lattice.L
    shift = (r.mean_stress() - S0) * per_line
    np.testing.assert_allclose(a1 - shift, a0, atol=1e-9)
    np.testing.assert_allclose(b1 - shift, b0, atol=1e-9)


def test_fixed_stress_conserves_sigma_over_1e5_events():
    sc = scene("lattice.L=32", "protocol.kind=fixed_stress", "protocol.sigma=0.55",
               "run.warmup_strain=0", "run.strain=1000")
    r = Realisation(sc, 0)
    S0 = r.mean_stress()
    while r.state.int_scalars[core.EVENTS] < 100_000:
        r.advance(max_events=20_000)
    assert r.state.int_scalars[core.EVENTS] >= 100_000
    assert abs(r.mean_stress() - S0) / abs(S0) < 1e-12
    assert abs(r.sigma() - 0.55) < 1e-12


def test_determinism_by_scene_and_index():
    sc = scene("lattice.L=12", "run.warmup_strain=2", "run.strain=5", "observables.record=S,T,signal,px,avalanches")
    a, b, c = run_realisation(sc, 4), run_realisation(sc, 4), run_realisation(sc, 5)
    for k in a:
        if k != "totals":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    np.testing.assert_array_equal(a["totals"][:2], b["totals"][:2])
    assert not np.array_equal(a["S_counts"], c["S_counts"])
    assert not np.array_equal(a["aval_S"][:50], c["aval_S"][:50])


def test_restart_from_state_is_bitwise_identical():
    sc = scene("lattice.L=12", "run.warmup_strain=2", "run.strain=6", "observables.record=S,T,signal,px,avalanches")
    full = run_realisation(sc, 2)
    r = Realisation(sc, 2)
    for _ in range(7):
        r.advance(max_events=997)
    st = r.get_state()
    r2 = Realisation.from_state(sc, 2, st)
    out = r2.run().to_dict()
    for k in full:
        if k != "totals":
            np.testing.assert_array_equal(full[k], out[k], err_msg=k)



def test_restart_from_a_state_without_deferral_counts():
    """A checkpoint of the earlier layout (rowc of 2 rows, nothing deferred) restores to the same run."""
    sc = scene("lattice.L=128", "run.warmup_strain=0", "run.strain=1e9", "observables.record=S")
    a = Realisation(sc, 4)
    a.advance(max_events=3000)
    st = a.get_state()
    assert st["rowc"].shape[0] == core.N_ROW_COUNTS and a.state.row_bounds.shape[0] > core.RB_DEFERRED  # this lattice defers
    old = dict(st, rowc=np.asarray(st["rowc"])[:2])
    b = Realisation.from_state(sc, 4, old)
    a.advance(max_events=3000)
    b.advance(max_events=3000)
    np.testing.assert_array_equal(a.state.stress, b.state.stress)
    assert a.state.int_scalars[core.EVENTS] == b.state.int_scalars[core.EVENTS]

def _block_means(scene_over, n_real):
    vals = []
    for i in range(n_real):
        o = run_realisation(scene(*scene_over), i)
        vals.append(signal_stats(o["signal_blocks"]))
    return vals


@pytest.mark.slow
def test_extremal_balance_and_realisations_agree():
    """Stationary extremal dynamics: mean load increment = mean drop; indices agree within errors."""
    over = ("lattice.L=16", "run.warmup_strain=30", "run.strain=120", "run.blocks=12")
    per = []
    for i in range(6):
        o = run_realisation(scene(*over), i)
        b = o["signal_blocks"]
        # increment - drop per avalanche, one value per strain block (blocks are ~independent)
        inc = b[:, 4] / b[:, 0]
        drop = b[:, 8] / b[:, 0]
        diff = inc - drop
        assert abs(diff.mean()) < 3 * diff.std(ddof=1) / math.sqrt(diff.size) + 1e-12
        per.append(signal_stats(b)["sigma_mean"])
        per_block = b[:, 2] / b[:, 1]
        per[-1] = (per[-1], per_block.std(ddof=1) / math.sqrt(per_block.size))
    m = np.array([p[0] for p in per])
    e = np.array([p[1] for p in per])
    chi2 = np.sum((m - np.average(m, weights=1 / e ** 2)) ** 2 / e ** 2)
    assert chi2 < 25  # 5 degrees of freedom: p ~ 1e-4; block errors are slightly optimistic


def test_extremal_increments_balance_drops_quick():
    o = run_realisation(scene("lattice.L=16", "run.warmup_strain=10", "run.strain=40"), 0)
    st = signal_stats(o["signal_blocks"])
    n = o["signal_blocks"][:, 0].sum()
    b = o["signal_blocks"].sum(axis=0)
    sd = math.sqrt(b[5] / n - (b[4] / n) ** 2) / math.sqrt(n)
    assert abs(st["mean_increment"] - st["mean_drop"]) < 6 * sd
    # the recorded part starts and ends at rest, so the field's own mean stress changed by exactly the sum of
    # the increments minus the sum of the drops (S / N each): the book-kept signal against the field
    sc = scene("lattice.L=16", "run.warmup_strain=10", "run.strain=40")
    r = Realisation(sc, 0)
    while r.stage == "warmup":
        r.advance()
    s0 = r.mean_stress()
    b = r.run().to_dict()["signal_blocks"].sum(axis=0)
    assert abs((r.mean_stress() - s0) - (b[4] - b[8])) < 1e-10


def _px(over, n_real=3):
    from epm_mpi.observables import density, scene_edges
    sc = scene(*over)
    counts = np.sum([run_realisation(sc, i)["px_counts"] for i in range(n_real)], axis=0)
    e = scene_edges(sc)["x"]
    return np.sqrt(e[1:] * e[:-1]), density(counts, e)


def _loglog_slope(x, p, lo, hi):
    sel = (x > lo) & (x < hi) & (p > 0)
    return np.polyfit(np.log(x[sel]), np.log(p[sel]), 1)[0]


PX = ("run.warmup_strain=20", "run.strain=20", "observables.record=px", "observables.bins_per_decade=5")


def test_px_eshelby_vanishes_at_small_x():
    x, p = _px(("lattice.L=32", "protocol.kind=fixed_stress", "protocol.sigma=0.5") + PX)
    assert 0.2 < _loglog_slope(x, p, 3e-3, 0.1) < 1.0


def test_px_laplacian_is_flat():
    x, p = _px(("lattice.L=32", "model.kernel=laplacian", "protocol.kind=fixed_stress", "protocol.sigma=0.3") + PX)
    assert abs(_loglog_slope(x, p, 3e-3, 0.1)) < 0.15


def test_px_meanfield_rises_linearly():
    from scipy.optimize import curve_fit
    x, p = _px(("lattice.L=64", "model.kernel=meanfield", "model.meanfield_std=0.7") + PX)
    sel = (x > 3e-3) & (x < 0.12)
    # finite N levels P(x) off below the kick size std/sqrt(N) ~ 0.01: fit P0 + c x^theta
    (p0, c, theta), _ = curve_fit(lambda x, p0, c, t: p0 + c * x ** t, x[sel], p[sel], p0=(0.05, 3.0, 1.0))
    assert 0.75 < theta < 1.35
    assert p0 < 0.1 * p[x < 1].max()


def test_fixed_rate_holds_the_unstable_fraction():
    sc = scene("lattice.L=16", "protocol.kind=fixed_rate", "protocol.fraction=0.02", "run.strain=5")
    r = Realisation(sc, 0)
    seen = []
    while not r.done:
        r.advance(max_events=500)
        seen.append(r.state.int_scalars[core.NUNST])
    assert min(seen) >= round(0.02 * 256)
    o = r.obs.to_dict()
    w = o["flow_windows"]
    assert np.all(w[:, 0] > 0) and np.all(w[:, 1] > 0)
    # Gillespie: events come at a rate equal to the number of unstable sites, never below the target (held
    # after every event), so events / time >= n_target up to the Poisson error of the count; each event
    # adds dgamma = sigma_i + eps >= 0.9, so the strain rate is at least 0.9 events / time / N
    n_target = round(0.02 * 256)
    events, time = w[:, 3].sum(), w[:, 0].sum()
    assert events / time > n_target * (1 - 4 / math.sqrt(events))
    assert np.all(w[:, 1] * sc.N >= 0.9 * w[:, 3])
    # the Gillespie clock itself: each waiting time times the number of unstable sites before it is Exp(1)
    r = Realisation(sc, 1)
    wn = []
    for _ in range(2000):
        n, t, e = r.state.int_scalars[core.NUNST], r.state.scalars[core.TIME], r.state.int_scalars[core.EVENTS]
        r.advance(max_events=1)
        if r.state.int_scalars[core.EVENTS] == e + 1 and n > 0:
            wn.append((r.state.scalars[core.TIME] - t) * n)
    assert len(wn) > 1500 and abs(np.mean(wn) - 1) < 4 / math.sqrt(len(wn))


def test_float32_engine_follows_the_float64_trajectory():
    """Same (scene, index) in float32 and float64: the same yields, and the signal equal to float32 rounding.

    The rounding of float32 stresses (2^-24 ~ 6e-8 per update of an O(1) stress, accumulating like a
    random walk over ~1e4 events: ~1e-5 at most) is far below the seed-to-seed spread of sigma_mean
    (~4e-4 here), so a float32 fault that moves the signal by more than rounding is caught. The
    resynchronisation of the conserved modes runs several times (engine.resync_events).
    """
    base = ("lattice.L=16", "run.warmup_strain=10", "run.strain=40")
    K = 2000
    a = Realisation(scene(*base), 0, trace=K)
    b = Realisation(scene(*base, "engine.precision=float32", "engine.resync_events=3000"), 0, trace=K)
    sa, sb = (signal_stats(r.run().to_dict()["signal_blocks"]) for r in (a, b))
    assert b.state.int_scalars[core.EVENTS] > 3 * 3000
    np.testing.assert_array_equal(a.buffers.trace, b.buffers.trace)
    assert abs(sa["sigma_mean"] - sb["sigma_mean"]) < 1e-5 and abs(sa["sigma_std"] - sb["sigma_std"]) < 1e-5
    assert abs(b.sigma() - b.mean_stress()) < 1e-5


def test_kick_limit_is_reported():
    from epm_mpi.protocols import EngineError
    sc = scene("lattice.L=8", "model.kernel=meanfield", "protocol.kind=fixed_stress", "protocol.sigma=0.1",
               "protocol.A=1e-6", "engine.max_kicks=50", "run.warmup_strain=0")
    with pytest.raises(EngineError, match="max_kicks"):
        run_realisation(sc, 0)


@pytest.mark.parametrize("over", [
    ("lattice.L=32",),
    ("lattice.L=32", "engine.precision=float32"),
    ("lattice.d=3", "lattice.L=8"),
    ("lattice.L=32", "protocol.kind=fixed_stress", "protocol.sigma=0.5"),
    ("lattice.L=32", "protocol.kind=fixed_rate", "protocol.fraction=0.02", "engine.dynamics=auto",
     "engine.dt=0.1", "engine.fft_threshold=8"),
    ("lattice.L=16", "model.kernel=meanfield"),
])
def test_row_bounds_hold_and_skipping_rows_changes_nothing(over):
    """Rows skipped by their bound (row_bounds) give bitwise the run that reads every row, and the bounds hold."""
    sc = scene(*over, "run.warmup_strain=0", "run.strain=1e9", "observables.record=S")
    fast, full = Realisation(sc, 3), Realisation(sc, 3)
    full.state.row_bounds[core.RB_G_MAX:] = np.inf  # every bound is infinite after one update: every row is read every time
    L = sc.lattice.L
    for _ in range(6):
        fast.advance(max_events=2000)
        full.advance(max_events=2000)
        rows = fast.state.stress.reshape(-1, L).astype(np.float64)
        assert np.all(fast.state.row_bounds[core.RB_BOUND] >= rows.max(axis=1))
        np.testing.assert_array_equal(fast.state.unstable, (fast.state.stress >= fast.state.stress.dtype.type(fast.state.scalars[core.THR])).astype(np.uint8))
    np.testing.assert_array_equal(fast.state.stress, full.state.stress)
    np.testing.assert_array_equal(fast.state.plastic_strain, full.state.plastic_strain)
    assert fast.state.int_scalars[core.EVENTS] == full.state.int_scalars[core.EVENTS] >= 6000


DEFERRAL_CASES = [
    ("lattice.L=32",),
    ("lattice.L=32", "engine.precision=float32"),
    ("lattice.d=3", "lattice.L=8"),
    ("lattice.L=32", "protocol.kind=fixed_stress", "protocol.sigma=0.5"),
    ("lattice.L=32", "protocol.kind=fixed_stress", "protocol.kick=weakest", "protocol.sigma=0.45"),
    ("lattice.L=32", "protocol.kind=fixed_rate", "protocol.fraction=0.02"),
    ("lattice.L=32", "protocol.kind=fixed_rate", "protocol.fraction=0.02", "engine.dynamics=auto",
     "engine.dt=0.1", "engine.fft_threshold=8"),
    ("lattice.L=32", "protocol.kind=fixed_rate", "protocol.fraction=0.005", "engine.dynamics=auto",
     "engine.dt=0.1", "engine.fft_threshold=1000"),  # time-stepped, every step by direct updates
    ("lattice.L=16", "model.kernel=meanfield"),
]


def _with_room(r, P):
    """r with row arrays holding P deferred updates, its per-row counts and bounds kept."""
    row_counts, row_bounds = core.row_arrays(r.params.propagator, r.N, r.params.shape[2], P)
    row_counts[:core.RC_DEFERRED] = r.state.row_counts[:core.RC_DEFERRED]
    row_bounds[core.RB_BOUND] = r.state.row_bounds[core.RB_BOUND]
    r.state.row_counts, r.state.row_bounds = row_counts, row_bounds
    return r


@pytest.mark.parametrize("P", [1, 6, core.DEFERRED])  # one, an odd group then a full one, the default room
@pytest.mark.parametrize("over", DEFERRAL_CASES, ids=lambda o: ",".join(o))
def test_deferred_updates_change_nothing(over, P):
    """Updates deferred and applied four per pass give bitwise the run that applies each at once, across a restart."""
    sc = scene(*over, "run.warmup_strain=0", "run.strain=1e9", "observables.record=S")
    ref, fast = _with_room(Realisation(sc, 5), 0), _with_room(Realisation(sc, 5), P)
    deferred = 0
    for k in range(6):
        ref.advance(max_events=1500)
        fast.advance(max_events=1500)
        deferred += int(fast.state.row_bounds[core.RB_DEFERRED + 1].any())  # amplitudes of applied deferred updates stay behind
        assert not fast.state.row_counts[core.RC_DEFERRED].any()  # nothing is left pending outside the engine
        if k == 2:
            fast = _with_room(Realisation.from_state(sc, 5, fast.get_state()), P)
        np.testing.assert_array_equal(fast.state.stress, ref.state.stress)
    np.testing.assert_array_equal(fast.state.plastic_strain, ref.state.plastic_strain)
    np.testing.assert_array_equal(fast.state.unstable, ref.state.unstable)
    assert fast.state.int_scalars[core.EVENTS] == ref.state.int_scalars[core.EVENTS] >= 3000
    assert deferred > 0


@pytest.mark.parametrize("L", [16, 12])  # rows of 16 flags are scanned by words, rows of 12 by bytes
@pytest.mark.parametrize("fraction", [0.005, 0.02, 0.3])  # sparse and dense Fenwick builds
def test_rebuild_gives_the_fenwick_tree_and_site_order_of_single_adds(L, fraction):
    """The rebuild pass's tree (sparse or O(N) build) equals one built by single adds; the scan lists sites in order."""
    N = L * L
    rng = np.random.default_rng(int(fraction * 1000) + L)
    s = rng.random(N)
    thr = float(np.quantile(s, 1 - fraction))
    unst, tree = np.zeros(N, np.uint8), np.zeros(N + 1, np.int32)
    row_counts, row_bounds = core.row_arrays(np.zeros(2 * N), N, L)
    n = core.rebuild_unstable(s, unst, tree, row_counts, row_bounds, thr, s, False)
    sites = np.flatnonzero(s >= thr)
    assert n == sites.size > 0 and np.array_equal(np.flatnonzero(unst), sites)
    ref = np.zeros(N + 1, np.int32)
    for j in sites:
        core.fenwick_add(ref, j, 1)
    np.testing.assert_array_equal(tree, ref)
    out = np.zeros(N, np.int64)
    assert core.unstable_sites(unst, row_counts, out) == n
    np.testing.assert_array_equal(out[:n], sites)
    np.testing.assert_array_equal(out[:n], [core.fenwick_select(tree, k) for k in range(n)])


def test_engine_params_are_keyword_only_and_typed():
    """A and eps (both floats) cannot be swapped by position; each field has the type the engine is compiled for."""
    from epm_mpi.engine.interface import EngineParams
    r = Realisation(scene("lattice.L=8"), 0)
    fields = dict(propagator=r.params.propagator, shape=(1, 8, 8), protocol=core.FIXED_STRESS,
                  kick=core.KICK_PROPAGATOR, kick_amplitude=1, eps=0, fixed_strain=0, annealed=0, n_target=1.0,
                  max_kicks=10.0, stepped=0, dt=1, fft_threshold=0.0)
    with pytest.raises(TypeError):
        EngineParams(*fields.values())
    p = EngineParams(**fields)
    assert [type(getattr(p, k)) for k in ("kick_amplitude", "eps", "dt")] == [float] * 3
    assert [type(getattr(p, k)) for k in ("fixed_strain", "annealed", "stepped")] == [bool] * 3
    assert [type(getattr(p, k)) for k in ("protocol", "kick", "n_target", "max_kicks", "fft_threshold")] == [int] * 5


def test_layout_slots_are_dense_and_distinct():
    """Every scalar slot of layout.py has its own index, and the slots fill the arrays the state is made with."""
    from epm_mpi.engine import layout
    floats = [layout.THR, layout.TIME, layout.GAMMA, layout.SBASE, layout.INT_SIGMA_DT, layout.AV_S, layout.AV_T0,
              layout.AV_T1, layout.AV_SIGMA0, layout.AV_DRIVE, layout.AV_GAMMA0, layout.AV_TIME0, layout.DELTA]
    ints = [layout.NUNST, layout.IN_AVALANCHE, layout.EVENTS, layout.AVALANCHES, layout.KICKS, layout.AV_EVENTS,
            layout.NBUF, layout.REASON, layout.LOADS, layout.NTRACE, layout.NY]
    assert sorted(floats) == list(range(layout.N_SC)) and sorted(ints) == list(range(layout.N_IC))
    assert sorted([layout.RC_UNSTABLE, layout.RC_NEAR, layout.RC_DEFERRED]) == list(range(layout.N_ROW_COUNTS))
    assert sorted([layout.RB_BOUND, layout.RB_G_MAX, layout.RB_G_ABSMAX]) == list(range(layout.RB_DEFERRED))
    r = Realisation(scene("lattice.L=128"), 0)
    assert r.state.scalars.shape == (layout.N_SC,) and r.state.int_scalars.shape == (layout.N_IC,)
    assert r.state.row_counts.shape[0] == layout.N_ROW_COUNTS
    assert (r.state.row_bounds.shape[0] - layout.RB_DEFERRED) // 2 == core.DEFERRED


def test_checkpoint_keys_keep_the_file_format():
    """The state's fields are saved under the keys old checkpoints have (restart.STATE_KEYS among them)."""
    import json

    from epm_mpi import restart
    r = Realisation(scene("lattice.L=8", "run.warmup_strain=0", "run.strain=1"), 0)
    r.advance(max_events=200)
    st = r.get_state()
    assert {"s", "gpl", "unst", "tree", "rowc", "sc", "ic", "cmodes", "meta"} <= set(st)
    assert set(restart.STATE_KEYS) <= set(st)
    np.testing.assert_array_equal(st["s"], r.state.stress)
    np.testing.assert_array_equal(st["ic"], r.state.int_scalars)
    meta = json.loads(str(st["meta"]))
    assert meta["mark0"] == r.at_record_start and "at_record_start" not in meta
    b = Realisation.from_state(r.scene, 0, st)
    assert b.at_record_start == r.at_record_start


@pytest.mark.parametrize("sigma", [0.50, 0.60])  # quiescent (rests between avalanches) and flowing
def test_a_flow_recording_ends_as_the_run_without_it(sigma):
    """Recording "flow" closes its windows at their strain, mid-avalanche, but the run still ends at rest
    (or, flowing, past the slack) as without it: the same avalanches, events, strain and time."""
    from epm_mpi import run_realisation, scene_from_dict
    base = {"lattice": {"L": 32}, "protocol": {"kind": "fixed_stress", "sigma": sigma},
            "run": {"warmup_strain": 10.0, "strain": 10.0}, "observables": {"record": ["S", "T", "px"]}}
    a = run_realisation(scene_from_dict(base), 0)
    base["observables"]["record"] = ["S", "T", "px", "flow"]
    b = run_realisation(scene_from_dict(base), 0)
    assert np.array_equal(a["counts"], b["counts"])
    assert np.array_equal(a["totals"][:2], b["totals"][:2])
    assert np.array_equal(a["S_counts"], b["S_counts"]) and np.array_equal(a["px_counts"], b["px_counts"])
    assert a["flowing"][0] == b["flowing"][0] == int(sigma > 0.55)
    # the windows cover the recorded strain and no more
    assert b["flow_windows"].shape[0] == 10
    assert b["flow_windows"][:, 1].sum() == pytest.approx(10.0, rel=1e-3)
