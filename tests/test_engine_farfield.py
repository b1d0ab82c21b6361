"""The deferred far field (engine/farfield.py): the same process as the direct path, rigorous bounds, restarts.

Sites that land within rounding of threshold: the two paths round differently (an FFT and catch-up sums
against single updates, ~1e-15 here), so a site whose stress came within that of threshold could be
unstable in one path and not in the other. Nothing in these tests is adjusted for that: the yields are
compared exactly, and with these seeds no site came that close (the chance per site and event is of
order 1e-13). A mismatch would show as a different trace, not be hidden.
"""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from epm_mpi import kernels
from epm_mpi.engine import core, farfield
from epm_mpi.errors import SceneError
from epm_mpi.protocols import EngineError, Realisation
from epm_mpi.scene import scene_from_dict

K = 60000  # yields traced

CASES = [
    ("lattice.L=32",),
    ("lattice.L=32", "protocol.kind=fixed_stress", "protocol.sigma=0.52"),
    ("lattice.L=32", "protocol.kind=fixed_stress", "protocol.sigma=0.5", "protocol.A=0.1"),
    ("lattice.L=32", "protocol.kind=fixed_stress", "protocol.kick=weakest", "protocol.sigma=0.45"),
    ("lattice.L=32", "protocol.kind=fixed_rate", "protocol.fraction=0.02"),
    ("lattice.L=32", "model.kernel=laplacian"),
    ("lattice.L=24", "model.discretisation=lattice"),
    ("lattice.d=3", "lattice.L=12"),
    ("lattice.d=3", "lattice.L=12", "protocol.kind=fixed_stress", "protocol.sigma=0.5"),
    ("lattice.d=3", "lattice.L=12", "protocol.kind=fixed_stress", "protocol.kick=weakest", "protocol.sigma=0.45"),
    ("lattice.d=3", "lattice.L=12", "protocol.kind=fixed_rate", "protocol.fraction=0.02"),
]


def scene(*over):
    return scene_from_dict({}, ["run.warmup_strain=0", "run.strain=1e9", "observables.record=S", *over])


def pair(over, index=3, **far):
    direct = Realisation(scene(*over, "engine.far_field=direct"), index, trace=K)
    deferred = Realisation(scene(*over, "engine.far_field=deferred"), index, trace=K)
    if far:
        deferred.far = farfield.FarField(deferred.params.propagator, deferred.params.shape, deferred.dtype, **far)
    assert direct.far is None and deferred.far is not None
    return direct, deferred


def assert_same_run(a, b, chunks=6, events=2000):
    """Same yields, waiting times and unstable set; stresses to 1e-12 after every chunk."""
    for _ in range(chunks):
        a.advance(max_events=events)
        b.advance(max_events=events)
        ia, ib = a.state.int_scalars, b.state.int_scalars
        assert ia[core.EVENTS] == ib[core.EVENTS] and ia[core.KICKS] == ib[core.KICKS]
        n = min(int(ia[core.NTRACE]), K)
        np.testing.assert_array_equal(a.buffers.trace[:n], b.buffers.trace[:n])
        np.testing.assert_array_equal(a.state.unstable, b.state.unstable)
        np.testing.assert_allclose(b.state.stress, a.state.stress, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.state.plastic_strain, a.state.plastic_strain, rtol=1e-12, atol=1e-11)  # sums of yields
        # the waiting times are drawn from the same stream and the same unstable counts: equal to rounding
        assert math.isclose(a.state.scalars[core.TIME], b.state.scalars[core.TIME], rel_tol=1e-13)
        assert math.isclose(a.state.scalars[core.THR], b.state.scalars[core.THR], rel_tol=0, abs_tol=1e-12)
        assert not b.state.row_counts[core.RC_DEFERRED].any()


@pytest.mark.parametrize("over", CASES, ids=lambda o: ",".join(o))
def test_deferred_path_gives_the_direct_trajectory(over):
    a, b = pair(over)
    b.far.clear_counters()
    assert_same_run(a, b)
    fi = b.far.fi
    # the path was exercised: batches flushed, sites deferred, caught up and sent back, no bound violated
    assert fi[farfield.F_FLUSHES] > 5 and fi[farfield.F_CATCHUPS] > 0 and fi[farfield.F_VIOLATIONS] == 0
    # sent back: every protocol but fixed rate (farfield.run_chunk keeps its exact sites)
    assert (fi[farfield.F_REDEFERRED] > 0) == (b.params.protocol != core.FIXED_RATE)


@pytest.mark.parametrize("over", [CASES[0], CASES[1], CASES[7]], ids=lambda o: ",".join(o))
def test_small_patches_and_short_batches_give_the_same_trajectory(over):
    """Patches of 2 sites, a near box of radius 1, batches of at most 16 events: bounds at their loosest."""
    a, b = pair(over, b=2, R=1, F=16)
    assert_same_run(a, b, chunks=3)
    assert b.far.fi[farfield.F_VIOLATIONS] == 0


@pytest.mark.parametrize("over, far", [
    (("lattice.L=64", "protocol.kind=fixed_stress", "protocol.sigma=0.52"), dict(b=16, R=16, F=512)),
    (("lattice.d=3", "lattice.L=16", "protocol.kind=fixed_stress", "protocol.sigma=0.5"), dict(b=4, R=6, F=256)),
], ids=["2d-defaults-of-L1024", "3d-defaults-of-L48"])
def test_the_large_lattice_parameters_give_the_same_trajectory(over, far):
    """The patch size, near box and batch auto uses on large lattices (farfield.defaults), on a small one."""
    a, b = pair(over, **far)
    assert_same_run(a, b, chunks=3)
    assert b.far.fi[farfield.F_FLUSHES] > 0 and b.far.fi[farfield.F_VIOLATIONS] == 0


@pytest.mark.slow
@pytest.mark.parametrize("over", [
    ("lattice.L=1024", "protocol.kind=fixed_stress", "protocol.sigma=0.52"),
    ("lattice.L=1024",),
    ("lattice.d=3", "lattice.L=96", "protocol.kind=fixed_stress", "protocol.sigma=0.5"),
    ("lattice.d=3", "lattice.L=96"),
], ids=["2d-L1024-fixed_stress", "2d-L1024-extremal", "3d-L96-fixed_stress", "3d-L96-extremal"])
def test_the_largest_lattices_give_the_direct_trajectory(over):
    """The sizes the deferred path is for (its defaults: farfield.defaults), from a fresh field: the same yields,
    unstable set and stresses to 1e-12 as the direct path, through several flushes."""
    a, b = pair(over)
    b.far.clear_counters()
    assert_same_run(a, b, chunks=2, events=1500)
    assert b.far.fi[farfield.F_FLUSHES] >= 2 and b.far.fi[farfield.F_VIOLATIONS] == 0


@pytest.mark.parametrize("d,L", [(2, 8), (2, 16), (3, 6), (3, 8)])
def test_the_folded_table_gives_back_every_value_of_the_propagator(d, L):
    """fold keeps one value per orbit of the kernel's symmetries; unfold, the engine's index (_folded, as the
    exact updates read it) and the table agree with the full propagator at every separation."""
    G = kernels.propagator(d, L)
    table = farfield.fold(G, d)
    H = L // 2 + 1
    assert table.size == (H * (H + 1) // 2) * (H if d == 3 else 1)
    np.testing.assert_array_equal(farfield.unfold(table, d, L), G)
    shape = (1, L, L) if d == 2 else (L, L, L)
    G3 = G.reshape(shape)
    rng = np.random.default_rng(L)
    for _ in range(200):
        i, j = rng.integers(0, shape, size=(2, 3))
        k = farfield._folded(*j, *i, *shape, H, d == 3)
        assert table[k] == G3[tuple((j - i) % shape)]


def test_a_propagator_without_the_symmetries_is_refused():
    """The folded table would read other values than the direct path: refused where it is built."""
    G_doubled = np.array(kernels._doubled(2, 16, "eshelby", "continuum", 0.5, 0, "float64"))
    G_doubled[0, 1, 3] += 1e-16
    G_doubled[0, 1, 19] += 1e-16
    with pytest.raises(ValueError, match="symmetries"):
        farfield.FarField(G_doubled.reshape(-1), (1, 16, 16), np.float64)


def test_float32_follows_the_direct_float32_run():
    """float32: the deferred sum is rounded once into the stored stress, the direct path once per update, so
    the two runs differ by float32 roundings; they yield the same sites over a short run."""
    a, b = pair(("lattice.L=32", "engine.precision=float32"))
    for _ in range(2):
        a.advance(max_events=1000)
        b.advance(max_events=1000)
    n = int(a.state.int_scalars[core.NTRACE])
    np.testing.assert_array_equal(a.buffers.trace[:n], b.buffers.trace[:n])
    np.testing.assert_allclose(b.state.stress, a.state.stress, rtol=0, atol=1e-4)


@pytest.mark.parametrize("over", [CASES[0], CASES[1]], ids=lambda o: ",".join(o))
def test_restart_at_a_chunk_boundary_is_bitwise(over):
    """Every chunk ends with a flush (the deferral invariant): a checkpoint restores bitwise the same run."""
    sc = scene(*over, "engine.far_field=deferred")
    a = Realisation(sc, 2)
    for _ in range(3):
        a.advance(max_events=997)
    b = Realisation.from_state(sc, 2, a.get_state())
    for _ in range(3):
        a.advance(max_events=997)
        b.advance(max_events=997)
        for key, x in a.get_state().items():
            y = b.get_state()[key]
            if key != "meta":
                np.testing.assert_array_equal(x, y, err_msg=key)
    assert a.state.int_scalars[core.EVENTS] == b.state.int_scalars[core.EVENTS] >= 4000


def test_shrunk_bounds_are_caught():
    """The planted fault of docs/mutations.md: patch bounds halved. Deferred sites then cross threshold
    unseen, and the run either stops with a bound violation or leaves the direct trajectory."""
    a, b = pair(CASES[0], bound_scale=0.5)
    with pytest.raises((AssertionError, EngineError)):
        assert_same_run(a, b, chunks=6)


def test_a_violated_bound_stops_the_run():
    """No departure bound at all (bound_scale 0): a deferred site crosses threshold unseen, the flush finds
    it above threshold, and the run stops with an EngineError instead of going on with a wrong process."""
    _, b = pair(CASES[0], bound_scale=0.0)
    with pytest.raises(EngineError, match="deferred site"):
        for _ in range(6):
            b.advance(max_events=2000)


def _far_part(G_doubled, far):
    """G outside the near box of radius far.R (R0 = 0 in 2D), from the engine's full propagator."""
    n0, n1, n2 = far.shape
    G = np.asarray(G_doubled, np.float64).reshape(n0, n1, 2 * n2)[:, :, :n2]
    r = [np.minimum(np.arange(n), n - np.arange(n)) for n in (n0, n1, n2)]
    R0 = far.R if far.d == 3 else 0
    near = (r[0][:, None, None] <= R0) & (r[1][None, :, None] <= far.R) & (r[2][None, None, :] <= far.R)
    return np.where(near, 0.0, G)


def _deferred_sums(far, G_doubled, n0, n1, n2):
    """The exact deferred sum of every site: sum over the batch of amp * G_far(j - i)."""
    nf = int(far.fi[farfield.F_NF])
    G = _far_part(G_doubled, far)
    out = np.zeros((n0, n1, n2))
    for e in range(nf):
        i0, i1, i2 = far.fev[1:, e]
        out += far.famp[e] * np.roll(G, (i0, i1, i2), axis=(0, 1, 2))
    return out.reshape(-1)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), d=st.sampled_from([2, 3]), events=st.integers(1, 60),
       b=st.sampled_from([1, 2, 4]), R=st.integers(0, 2), spread=st.floats(0.01, 2.0))
def test_no_deferred_site_is_unstable_once_its_updates_are_applied(seed, d, events, b, R, spread):
    """Random fields and event sequences (sites, amplitudes of both signs): after each event every site the
    scheme left deferred is below threshold with its deferred updates applied, and the patch bound covers
    its deferred sum; at the flush the FFT's error is within fft_error_coefficient."""
    rng = np.random.default_rng(seed)
    L = 8
    G_doubled = kernels._doubled(d, L, "eshelby", "continuum", 0.5, 0, "float64").reshape(-1)
    shape = (1, L, L) if d == 2 else (L, L, L)
    N = L ** d
    far = farfield.FarField(G_doubled, shape, np.float64, b=b, R=R, F=64)
    thr = 1.0
    s = thr - spread * rng.random(N) ** 2  # many sites close to threshold
    s[rng.random(N) < 0.05] += spread  # and some unstable
    unst = (s >= thr).astype(np.uint8)
    tree = np.zeros(N + 1, np.int32)
    row_counts = np.zeros((core.N_ROW_COUNTS, N // L), np.int32)
    for j in np.nonzero(unst)[0]:
        core.fenwick_add(tree, j, 1)
        row_counts[core.RC_UNSTABLE, j // L] += 1
    nunst = int(unst.sum())
    ex, elist, eacc, B, smax = far.ex, far.elist, far.eacc, far.B, far.smax
    farfield.ff_rebatch(s, unst, thr, s, False, ex, elist, eacc, B, smax, far.fi, far.ffs, *shape, far.geo, far.pof)
    s0 = s.copy()
    direct = s.copy()
    G = G_doubled.reshape(shape[0], shape[1], 2 * L)[:, :, :L]
    pq = np.array([far.pof[0, j0] * far.geo[farfield.G_Q1] * far.geo[farfield.G_Q2] + far.pof[1, j1] * far.geo[farfield.G_Q2]
                   + far.pof[2, j2] for j0 in range(shape[0]) for j1 in range(L) for j2 in range(L)])
    for _ in range(events):
        site = int(rng.integers(N))
        amp = float(rng.choice([-1.0, 1.0]) * rng.exponential(0.3))
        i0, i1, i2 = core._coords(site, shape[1], L)
        direct += amp * np.roll(G, (i0, i1, i2), axis=(0, 1, 2)).reshape(-1)
        nunst = farfield.ff_apply(s, unst, tree, row_counts, *shape, site, amp, thr, nunst, *far.arrays())
        deferred = ~far.exact_sites()
        D = _deferred_sums(far, G_doubled, *shape)
        assert np.all((s + D)[deferred] < thr), "a deferred site is unstable"
        centre, spread = far.B[0, pq[deferred]], far.B[1, pq[deferred]] * (1 + 2e-9) + 1e-13
        assert np.all(np.abs(D[deferred] - centre) <= spread), "a patch bound does not hold"
        # exact sites are current
        np.testing.assert_allclose(s[~deferred], direct[~deferred], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(unst, (direct >= thr).astype(np.uint8))
        assert nunst == unst.sum()
    D = _deferred_sums(far, G_doubled, *shape)
    nf = int(far.fi[farfield.F_NF])
    conv = far.conv.sources(core.scatter_sources, np.ascontiguousarray(far.fev[0, :nf]), far.famp, nf).copy()
    err = np.abs(conv - D).max()
    assert err <= far.ffs[farfield.FS_FFT_C] * np.abs(far.famp[:nf]).sum()
    far.flush(_State(s, unst))
    np.testing.assert_allclose(s, direct, rtol=0, atol=1e-12)
    assert far.fi[farfield.F_VIOLATIONS] == 0
    del s0


class _State:
    def __init__(self, s, unst):
        self.stress, self.unstable = s, unst
        self.scalars = np.zeros(core.N_SC)
        self.scalars[core.THR] = 1.0


def test_fft_error_bound_against_the_measured_error():
    """fft_error_coefficient bounds the convolution's rounding with room: the measured error at 2D L = 128
    and 3D L = 24 of a batch of 256 events is printed against it (and must lie below it)."""
    for d, L in ((2, 128), (3, 24)):
        rng = np.random.default_rng(d)
        G_doubled = kernels._doubled(d, L, "eshelby", "continuum", 0.5, 0, "float64").reshape(-1)
        shape = (1, L, L) if d == 2 else (L, L, L)
        far = farfield.FarField(G_doubled, shape, np.float64)
        nf = 256
        src = rng.integers(L ** d, size=nf)
        amp = 0.9 + 0.2 * rng.random(nf)
        G = _far_part(G_doubled, far)
        exact = np.zeros(shape)
        for e in range(nf):
            exact += amp[e] * np.roll(G, core._coords(int(src[e]), shape[1], L), axis=(0, 1, 2))
        conv = far.conv.sources(core.scatter_sources, src.astype(np.int64), amp, nf)
        err = np.abs(conv - exact.reshape(-1)).max()
        bound = far.ffs[farfield.FS_FFT_C] * amp.sum()
        print(f"d={d} L={L}: measured FFT error {err:.2e}, bound {bound:.2e} (ratio {bound / err:.0f})")
        assert err <= bound


@pytest.mark.parametrize("over, word", [
    (("engine.dynamics=stepped",), "exact dynamics"),
    (("model.kernel=meanfield",), "meanfield"),
    (("protocol.kind=fixed_stress", "protocol.kick=propagator_same_centre"), "propagator_same_centre"),
    (("lattice.L=15",), "even lattice.L"),
])
def test_unsupported_combinations_are_refused(over, word):
    with pytest.raises(SceneError, match=word) as e:
        scene("lattice.L=16", *over, "engine.far_field=deferred")
    assert "engine.far_field" in str(e.value)


def test_auto_keeps_the_direct_path_on_small_lattices():
    """The pinned scenes (small L) run the path they always ran; auto chooses deferred only where measured
    faster (per precision and protocol: farfield.AUTO_MIN_L), never where it is refused."""
    for over in (("lattice.L=64",), ("lattice.d=3", "lattice.L=16")):
        assert Realisation(scene(*over), 0).far is None
    pays = farfield.deferred_pays
    for kind in ("extremal", "fixed_stress", "fixed_rate"):
        k = f"protocol.kind={kind}"
        # float64: 2D from L = 256, 3D from 48 (3D L = 32 was within 20% of break-even)
        assert pays(scene(k, "lattice.L=256")) and pays(scene(k, "lattice.L=1024"))
        assert not pays(scene(k, "lattice.L=128"))
        assert pays(scene(k, "lattice.d=3", "lattice.L=48")) and not pays(scene(k, "lattice.d=3", "lattice.L=32"))
        # float32: the direct path is twice as fast, so 2D from 512, 3D from 48
        f32 = "engine.precision=float32"
        assert not pays(scene(k, f32, "lattice.L=256")) and pays(scene(k, f32, "lattice.L=512"))
        assert pays(scene(k, f32, "lattice.d=3", "lattice.L=48"))
        assert not pays(scene(k, f32, "lattice.d=3", "lattice.L=32"))
        # odd L: the folded table needs G(r) = G(L - r), so auto keeps the direct path
        assert not pays(scene(k, "lattice.L=1023")) and not pays(scene(k, "lattice.d=3", "lattice.L=49"))
    assert not pays(scene("lattice.L=1024", "engine.dynamics=auto"))


# --- the numpy reference, on the deferred path --------------------------------------------------------------

REFERENCE = ["extremal", "extremal-lattice", "extremal-3d", "laplacian", "fixed_stress-weakest",
             "fixed_stress-propagator", "fixed_stress-propagator-A0.1", "fixed_stress-weakest-3d"]


@pytest.mark.parametrize("name", REFERENCE)
def test_deferred_path_matches_the_numpy_reference(name):
    """tests/test_references.py's cases (the meanfield and same-centre ones are refused by the path) with
    engine.far_field = deferred, patches of 2 and a near box of radius 1 so that these tiny lattices defer."""
    from reference import reference_run
    from test_references import CASES
    # the path needs an even L (its folded propagator): the odd-L cases run one site larger here
    over = [o if not o.startswith("lattice.L=") or int(o[10:]) % 2 == 0 else f"lattice.L={int(o[10:]) + 1}"
            for o in CASES[name]]
    sc = scene_from_dict({}, [*over, "engine.far_field=deferred"])
    r = Realisation(sc, 1)
    r.far = farfield.FarField(r.params.propagator, r.params.shape, r.dtype, b=2, R=1, F=16)
    out = r.run().to_dict()
    ref = reference_run(sc, 1)
    av = ref["aval"]
    assert av["S"].size == out["aval_S"].size == out["counts"][1] > 30
    np.testing.assert_allclose(out["aval_S"], av["S"], rtol=1e-10)
    np.testing.assert_allclose(out["aval_T"], av["T"], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(out["aval_sigma0"], av["sigma0"], rtol=0, atol=1e-11)
    c = ref["counts"]
    np.testing.assert_array_equal(out["counts"], [c["events"], c["avalanches"], c["kicks"], c["loads"]])
    assert r.far.fi[farfield.F_FLUSHES] > 0 and r.far.fi[farfield.F_VIOLATIONS] == 0


# --- statistics (slow) ---------------------------------------------------------------------------------------

def _t_ok(a, b, what, keep=None, totals=None):
    """Per observable: |mean difference| <= 3 of its standard errors over realisations (or equal). For an
    array (the P(x) bins) the bound is Bonferroni's for a family-wise 1% over its m varying bins, from
    Student's t with 2n - 2 degrees of freedom (4 realisations a side give t = 3 in ~2% of the bins by
    chance: one of 50 bins crossed 3 in float32, where the paths' trajectories differ). ``keep``: the bins
    compared (the others hold too few counts for a t-test, see the P(x) caller). ``totals``: a and b are
    histogram fractions of about that many counts a realisation (per side), whose spread over realisations is
    taken as at least the Poisson one (fraction / total): four samples can show almost none by chance."""
    from scipy import stats
    a, b = np.asarray(a, float), np.asarray(b, float)
    if keep is not None:
        a, b = a[:, keep], b[:, keep]
    d = a.mean(axis=0) - b.mean(axis=0)
    va, vb = a.var(axis=0, ddof=1), b.var(axis=0, ddof=1)
    if totals is not None:
        va, vb = np.maximum(va, a.mean(axis=0) / totals[0]), np.maximum(vb, b.mean(axis=0) / totals[1])
    se = np.sqrt(va / len(a) + vb / len(b))
    m = int(np.count_nonzero(se > 0)) if d.ndim else 1
    k = 3.0 if m <= 1 else max(3.0, float(stats.t.ppf(1 - 0.005 / m, len(a) + len(b) - 2)))
    ok = (np.abs(d) <= k * se) | (np.abs(d) <= 1e-9 * (np.abs(a.mean(axis=0)) + 1e-300))
    assert np.all(ok), f"{what}: t = {np.max(np.abs(d) / np.where(se > 0, se, np.inf)):.2f}"


@pytest.mark.slow
@pytest.mark.parametrize("L,precision", [(64, "float64"), (128, "float64"), (64, "float32")])
def test_observables_of_the_two_paths_agree(L, precision):
    """<S>, <Sigma>, the P(x) bins (extremal) and the flow rate (fixed stress above Sigma_c) of the two
    paths over 4 realisations each, per observable within 3 standard errors. In float32 the trajectories part
    after a few flushes (the rounding differs), so only this statistical check covers whole runs."""
    from epm_mpi.observables import signal_stats
    from epm_mpi.protocols import run_realisation
    ext = ("lattice.L=%d" % L, "run.warmup_strain=2", "run.strain=4", "observables.record=S,signal,px,avalanches")
    flow = ("lattice.L=%d" % L, "protocol.kind=fixed_stress", "protocol.sigma=0.56", "run.warmup_strain=1",
            "run.strain=2", "observables.record=flow")
    for over, keys in ((ext, ("S_mean", "sigma_mean", "px")), (flow, ("gdot",))):
        res = {p: [run_realisation(scene_from_dict({}, [*over, f"engine.far_field={p}",
                                                        f"engine.precision={precision}"]), i) for i in range(4)]
               for p in ("direct", "deferred")}
        for k in keys:
            def val(o):
                if k == "S_mean":
                    return o["aval_S"].mean()
                if k == "sigma_mean":
                    return signal_stats(o["signal_blocks"])["sigma_mean"]
                if k == "px":
                    return o["px_counts"] / max(o["px_counts"].sum(), 1)
                return o["totals"][0] / o["totals"][1]  # strain per site over time: the flow rate
            if k != "px":
                _t_ok([val(o) for o in res["direct"]], [val(o) for o in res["deferred"]], f"L={L} {precision} {k}")
                continue
            # P(x): bins with fewer than 10 counts a realisation on either side left out (far from normal),
            # the spread over realisations at least Poisson's: in float32 a bin at x ~ 0.005 with ~20 counts a
            # realisation had four direct realisations within 1 count of each other (22.0-23.0), and four
            # deferred ones too (18.0-19.3; before issue 34 the same path gave 19-31): t = 9.9 on the sample
            # spread alone
            c = {p: np.array([o["px_counts"] for o in res[p]], float) for p in ("direct", "deferred")}
            keep = (c["direct"].mean(axis=0) >= 10) & (c["deferred"].mean(axis=0) >= 10)
            assert keep.sum() >= 20  # the bulk of P(x) is still compared
            tot = [c[p].sum(axis=1).mean() for p in ("direct", "deferred")]
            _t_ok([val(o) for o in res["direct"]], [val(o) for o in res["deferred"]], f"L={L} {precision} px",
                  keep, tot)


@pytest.mark.parametrize("F", [16, 256])  # the kicks run across flushes, or within one batch
def test_kick_limit_is_reported_on_the_deferred_path(F):
    """Tiny kicks at a low stress never make a site unstable: the kick count survives the flushes between
    kicks, and the run stops with the direct path's error after engine.max_kicks kicks."""
    sc = scene_from_dict({}, ["lattice.L=16", "protocol.kind=fixed_stress", "protocol.sigma=0.1", "protocol.A=1e-6",
                              "engine.max_kicks=100", "run.warmup_strain=0", "run.strain=1",
                              "engine.far_field=deferred"])
    r = Realisation(sc, 0)
    r.far = farfield.FarField(r.params.propagator, r.params.shape, r.dtype, F=F)
    with pytest.raises(EngineError, match="max_kicks"):
        r.run()


def test_a_batch_starts_with_the_sites_within_the_margin_of_threshold_exact():
    """ff_rebatch (the batch start, and every flush): a stable site closer to threshold than the margin, or an
    unstable one, is exact and listed in site order; every other site is deferred, its patch's smax its
    largest stress (the rounding the margin covers could otherwise carry such a site over unseen)."""
    L, d = 16, 2
    G_doubled = kernels._doubled(d, L, "eshelby", "continuum", 0.5, 0, "float64").reshape(-1)
    shape, N = (1, L, L), L * L
    far = farfield.FarField(G_doubled, shape, np.float64, b=4, R=1, F=64)
    thr = 1.0
    s = np.linspace(0.0, 0.9, N)
    near, unstable = [37, 200], [91]
    s[near] = thr - 1e-15  # within the margin 8 u (|thr| + 2) of threshold, below it
    s[unstable] = thr + 0.5
    unst = (s >= thr).astype(np.uint8)
    ex, elist, eacc, B, smax = far.ex, far.elist, far.eacc, far.B, far.smax
    farfield.ff_rebatch(s, unst, thr, s, False, ex, elist, eacc, B, smax, far.fi, far.ffs, *shape, far.geo, far.pof)
    ne = int(far.fi[farfield.F_NE])
    assert list(elist[:ne, 0]) == sorted(near + unstable)
    assert np.array_equal(np.nonzero(far.exact_sites())[0], sorted(near + unstable))
    b = far.geo[farfield.G_B]
    patch = (np.arange(N) // L // b) * (L // b) + (np.arange(N) % L) // b
    for q in range(smax.size):
        mine = (patch == q) & ~far.exact_sites()
        assert smax[q] == s[mine].max()
