"""Fixed-stress kicks (SPEC §2(a)): every kick at its own random centre, applied exactly.

The engine's kick phase is compared kick by kick with plain numpy: the same
centres drawn from a copy of the realisation's Generator (one rng.random()
per kick, before it), each kick added to the whole field, until a site is
unstable. Then the old checkpoints and results files, which ran the
same-centre rule under the name ``propagator``, are checked to be named by
the rule they ran. Last, what the kick amplitude A changes (SPEC §2(a)): smaller A triggers smaller
avalanches and needs more kicks per avalanche, and every kick conserves the mean stress at any A.
"""
import json

import numpy as np
import pytest

from epm_mpi import restart, store
from epm_mpi.engine import core
from epm_mpi.protocols import Realisation, run_realisation
from epm_mpi.scene import scene_from_dict

from reference import reference_yields


def scene(*over):
    return scene_from_dict({}, list(over))


def at_rest(sc, index=1, room=None):
    """A realisation of sc after its warm-up (at rest, about to kick), with ``room`` deferred updates per row."""
    r = Realisation(sc, index)
    while r.stage == "warmup":
        r.advance()
    assert r.state.int_scalars[core.NUNST] == 0 and r.state.scalars[core.THR] == 1.0  # stored stress = sigma at fixed stress
    if room is not None:
        row_counts, row_bounds = core.row_arrays(r.params.propagator, r.N, r.params.shape[2], room)
        row_counts[:core.RC_DEFERRED] = r.state.row_counts[:core.RC_DEFERRED]
        row_bounds[core.RB_BOUND] = r.state.row_bounds[core.RB_BOUND]
        r.state.row_counts, r.state.row_bounds = row_counts, row_bounds
    return r


def copy_rng(rng):
    g = np.random.Generator(np.random.PCG64())
    g.bit_generator.state = rng.bit_generator.state
    return g


def numpy_kicks(r, A, rng, same_centre=False):
    """Kicks of plain numpy on a copy of r's field: (number of kicks, field, centres)."""
    n0, n1, n2 = r.params.shape
    G = r.params.propagator.reshape(n0, n1, 2 * n2)[:, :, :n2]  # the engine's own propagator values, in its precision
    sigma = r.state.stress.reshape(n0, n1, n2).copy()
    a = sigma.dtype.type(A)
    centres = []
    if same_centre:  # the variant: one centre, n repeats applied as one kick of n A
        i = int(rng.random() * r.N)
        g = np.roll(G, np.unravel_index(i, sigma.shape), axis=(0, 1, 2)).astype(np.float64)
        x = (1.0 - sigma).astype(np.float64)
        n = max(1, int(np.ceil(np.min(x[g > 0] / (A * g[g > 0])))))
        sigma = sigma + sigma.dtype.type(n * A) * np.roll(G, np.unravel_index(i, sigma.shape), axis=(0, 1, 2))
        return n, sigma.ravel(), [i]
    while not (sigma >= 1.0).any():
        i = int(rng.random() * r.N)
        centres.append(i)
        sigma = sigma + a * np.roll(G, np.unravel_index(i, sigma.shape), axis=(0, 1, 2))
    return len(centres), sigma.ravel(), centres


def relax(r):
    """Run the avalanche the kicks started, up to the next rest (the engine stops there: rest target reached)."""
    assert r._chunk(float(r.state.scalars[core.GAMMA]), np.inf, 10 ** 6) == core.REST and r.state.int_scalars[core.NUNST] == 0


def engine_kicks(r, A, same_centre=False):
    e = r.state
    args = (e.stress, e.unstable, e.fenwick, e.row_counts, e.row_bounds, r.params.propagator, *r.params.shape,
            e.scalars, e.int_scalars, e.rng, A)
    nk = core.same_centre_kicks(*args, 10 ** 6) if same_centre else core.random_kicks(*args, False, 10 ** 6)
    core.flush_rows(e.stress, r.params.propagator, e.row_bounds, e.row_counts, e.scalars[core.THR], -np.inf)
    return nk


KICK_CASES = [
    ("lattice.L=16", "protocol.A=0.1"),
    ("lattice.L=16", "protocol.A=1"),
    ("lattice.L=16", "protocol.A=0.1", "engine.precision=float32"),
    ("lattice.d=3", "lattice.L=6", "protocol.A=0.1"),
    ("lattice.L=12", "model.discretisation=lattice", "protocol.A=0.1"),
]


@pytest.mark.parametrize("room", [0, 6, core.DEFERRED])
@pytest.mark.parametrize("over", KICK_CASES, ids=lambda o: ",".join(o))
def test_kicks_are_the_fields_of_single_kicks_at_new_centres(over, room):
    """Several restarts: the engine's kick count, field and unstable set are bitwise those of numpy's single kicks."""
    sc = scene(*over, "protocol.kind=fixed_stress", "protocol.sigma=0.45", "run.warmup_strain=0.5",
               "run.strain=1e9", "observables.record=S")
    A = sc.protocol.A
    r = at_rest(sc, room=room)
    several = 0
    for restart_no in range(6):
        rng = copy_rng(r.state.rng)
        n_ref, s_ref, centres = numpy_kicks(r, A, rng)
        nk = engine_kicks(r, A)
        assert nk == n_ref
        np.testing.assert_array_equal(r.state.stress, s_ref)
        np.testing.assert_array_equal(np.flatnonzero(r.state.unstable), np.flatnonzero(s_ref >= 1.0))
        assert r.state.int_scalars[core.NUNST] == np.count_nonzero(s_ref >= 1.0) > 0
        assert r.state.rng.bit_generator.state == rng.bit_generator.state  # one draw per kick, no more
        several += len(set(centres)) >= 3
        relax(r)
    if A < 1:
        assert several >= 3  # restarts that took several kicks at distinct centres


def test_same_centre_reuse_is_caught():
    """Where the rules differ (several kicks needed): the same-centre field is not the engine's."""
    sc = scene("lattice.L=16", "protocol.kind=fixed_stress", "protocol.sigma=0.45", "protocol.A=0.1",
               "run.warmup_strain=0.5", "run.strain=1e9", "observables.record=S")
    r = at_rest(sc)
    rng_new, rng_same = copy_rng(r.state.rng), copy_rng(r.state.rng)
    n_new, s_new, centres = numpy_kicks(r, 0.1, rng_new)
    while n_new < 3:  # find a restart that needs several kicks
        engine_kicks(r, 0.1)
        relax(r)
        rng_new, rng_same = copy_rng(r.state.rng), copy_rng(r.state.rng)
        n_new, s_new, centres = numpy_kicks(r, 0.1, rng_new)
    _, s_same, _ = numpy_kicks(r, 0.1, rng_same, same_centre=True)
    assert not np.array_equal(s_new, s_same)
    assert engine_kicks(r, 0.1) == n_new
    np.testing.assert_array_equal(r.state.stress, s_new)


@pytest.mark.parametrize("A", [1.0, 0.1])
def test_same_centre_variant_matches_its_numpy_rule(A):
    sc = scene("lattice.L=16", "protocol.kind=fixed_stress", "protocol.sigma=0.45", f"protocol.A={A}",
               "protocol.kick=propagator_same_centre", "run.warmup_strain=0.5", "run.strain=1e9",
               "observables.record=S")
    r = at_rest(sc)
    for _ in range(4):
        n_ref, s_ref, _ = numpy_kicks(r, A, copy_rng(r.state.rng), same_centre=True)
        assert engine_kicks(r, A, same_centre=True) == n_ref
        np.testing.assert_array_equal(r.state.stress, s_ref)
        relax(r)


REFERENCE_KICK_CASES = [
    ("lattice.L=4", "protocol.sigma=0.45", "protocol.A=0.1"),
    ("lattice.L=5", "protocol.sigma=0.45", "protocol.A=0.1", "model.discretisation=lattice"),
    ("lattice.d=3", "lattice.L=3", "protocol.sigma=0.4", "protocol.A=0.1"),
    ("lattice.L=4", "protocol.sigma=0.45", "protocol.kick=propagator_same_centre"),
    ("lattice.L=4", "protocol.sigma=0.45", "protocol.A=0.1", "protocol.kick=propagator_same_centre"),
]


@pytest.mark.parametrize("over", REFERENCE_KICK_CASES, ids=lambda o: ",".join(o))
def test_kicked_dynamics_event_by_event_as_the_numpy_reference(over):
    """Whole runs (kicks and avalanches) yield the same sites in the same order as tests/reference.py."""
    sc = scene(*over, "protocol.kind=fixed_stress", "run.warmup_strain=0", "run.strain=30")
    K = 400
    r = Realisation(sc, 3, trace=K)
    while r.state.int_scalars[core.NTRACE] < K and not r.done:
        r.advance(max_events=K)
    assert r.state.int_scalars[core.NTRACE] >= K
    np.testing.assert_array_equal(r.buffers.trace, reference_yields(sc, 3, K))
    if sc.protocol.kick == "propagator":
        assert r.state.int_scalars[core.KICKS] >= 2 * r.state.int_scalars[core.AVALANCHES]  # restarts of several kicks are compared too


def _digest(r):
    import hashlib
    h = hashlib.sha1()
    for a in (r.state.stress, r.state.plastic_strain, r.state.scalars, r.state.int_scalars):
        h.update(np.ascontiguousarray(a).tobytes())
    for k, v in sorted(r.obs.to_dict().items()):
        if k not in ("totals", "T_onset_counts", "aval_T_onset"):  # the wall time; observables added since the pin
            h.update(k.encode())
            h.update(np.ascontiguousarray(v).tobytes())
    return h.hexdigest()


# Regression pins: sha1 of the final state and observables of realisation 2 of each scene, written by
# commit 5f30746 (the engine before the kick-rule change; `_digest` below, run on that commit). The
# protocols that never use the propagator kick, and the meanfield kernel (which drew a new centre per kick
# already), must be bitwise unchanged by it; so must the same-centre rule, under its new name.
# Re-pinned once at issue 34 (the eshelby G made exactly symmetric, kernels.symmetrised: with that step
# undone the fixed-rate, fixed-stress and same-centre digests of 5f30746 came back bitwise; meanfield did not
# move) and issue 36 (signal_blocks with the sums of S^1..S^5 and T^1..T^5: the two extremal scenes).
PINNED = {
    "extremal_2d": (["lattice.L=16", "run.warmup_strain=1", "run.strain=3"], "b67750242c13271ac4719650cad0216da36eb89e"),
    "extremal_3d": (["lattice.d=3", "lattice.L=8", "run.warmup_strain=1", "run.strain=2"], "8e68e0e9c2315b3dd3c7c4a327c3718cd3116a80"),
    "fixed_rate_2d": (["lattice.L=16", "protocol.kind=fixed_rate", "run.warmup_strain=0.5", "run.strain=1"], "86fc495a386f687de55ac7507291b1a3fa7106c8"),
    "fixed_rate_auto": (["lattice.L=16", "protocol.kind=fixed_rate", "engine.dynamics=auto",
                         "engine.fft_threshold=8", "run.warmup_strain=0.5", "run.strain=1"], "c399c5cd36b0770305cfc03d477c4fb0d26dc3dc"),
    "fixed_stress_weakest": (["lattice.L=16", "protocol.kind=fixed_stress", "protocol.kick=weakest",
                              "protocol.sigma=0.45", "run.warmup_strain=1", "run.strain=3"], "3de37831cd4fc65fda9238c34b4bcc405f972993"),
    "meanfield_fixed_stress": (["lattice.L=16", "model.kernel=meanfield", "protocol.kind=fixed_stress",
                                "protocol.sigma=0.3", "run.warmup_strain=1", "run.strain=3"], "8ee5148d5b6f42be14dcc1d1ca51a6921efd94d6"),
    "same_centre": (["lattice.L=16", "protocol.kind=fixed_stress", "protocol.kick=propagator_same_centre",
                     "protocol.sigma=0.45", "run.warmup_strain=1", "run.strain=3"], "c2738cc1f8a8451d2c75783700d3e867fae22784"),
}


@pytest.mark.parametrize("name", list(PINNED))
def test_pin_unchanged_by_the_kick_rule(name):
    over, digest = PINNED[name]
    r = Realisation(scene(*over), 2)
    r.run()
    assert _digest(r) == digest


def _propagator_scene(**kw):
    over = ["lattice.L=8", "protocol.kind=fixed_stress", "protocol.sigma=0.45", "run.realisations=1",
            "run.warmup_strain=0", "run.strain=0.5", "observables.record=S,px"] + [f"{k}={v}" for k, v in kw.items()]
    return scene(*over)


def test_version_1_checkpoint_of_propagator_kicks_is_refused_then_resumes_as_same_centre(tmp_path):
    sc = _propagator_scene()
    ck = tmp_path / "ck"
    restart.Checkpoint.create(ck, sc)
    info = json.loads((ck / "info.json").read_text())
    info["format_version"] = 1
    (ck / "info.json").write_text(json.dumps(info))
    with pytest.raises(restart.CheckpointError, match="propagator_same_centre") as exc:
        restart.Checkpoint.resume(ck, sc)
    assert "protocol.kick" in str(exc.value) and "format version 2" in str(exc.value)
    old = _propagator_scene(**{"protocol.kick": "propagator_same_centre"})
    assert restart.Checkpoint.resume(ck, old).scene.protocol.kick == "propagator_same_centre"
    # a version-2 checkpoint of the paper's rule resumes as it is
    restart.Checkpoint.create(tmp_path / "ck2", sc)
    assert restart.Checkpoint.resume(tmp_path / "ck2", sc).scene.protocol.kick == "propagator"


def test_version_1_checkpoint_recording_durations_is_refused(tmp_path):
    """Version-1 states lack T_onset_counts: a resumed histogram would miss the part run before."""
    sc = scene("lattice.L=8", "run.realisations=1", "run.strain=0.5")  # extremal: S, T, signal
    restart.Checkpoint.create(tmp_path / "ck", sc)
    info = json.loads((tmp_path / "ck" / "info.json").read_text())
    info["format_version"] = 1
    (tmp_path / "ck" / "info.json").write_text(json.dumps(info))
    with pytest.raises(restart.CheckpointError, match="T_onset_counts"):
        restart.Checkpoint.resume(tmp_path / "ck", sc)


@pytest.mark.parametrize("over, kick", [
    ({}, "propagator_same_centre"),                                    # ran the same-centre rule
    ({"protocol.kick": "weakest"}, "weakest"),                         # never kicked a propagator
    ({"model.kernel": "meanfield"}, "propagator"),                     # a new centre per kick already
])
def test_version_1_results_are_named_by_the_rule_they_ran(tmp_path, over, kick):
    import h5py
    sc = _propagator_scene(**over)
    p = tmp_path / "r.h5"
    store.write_results(p, sc, [run_realisation(sc, 0)], [0])
    assert store.read_results(p)["scene"].protocol.kick == sc.protocol.kick
    with h5py.File(p, "a") as f:
        f.attrs["format_version"] = 1
    assert store.read_results(p)["scene"].protocol.kick == kick


# What the kick amplitude changes (SPEC §2(a); docs/model.md, "What the kick amplitude A changes"). Measured on
# this scene (2D, L = 16, Sigma = 0.52 near Sigma_c, warm-up 5, recorded strain 50, one realisation) for
# run.seed = 1..10 (344-372 avalanches per seed at A = 1, 1114-1191 at A = 0.1): <S> 34.5-37.3 at A = 1,
# 15.4-17.2 at A = 0.3, 10.8-11.5 at A = 0.1 (ratio A = 1 / A = 0.1 3.08-3.27 per seed); the fraction of
# avalanches with S < 2 0.070-0.119 at A = 1 and 0.335-0.382 at A = 0.1 (difference 0.24-0.30 per seed);
# kicks per avalanche 1.23-1.31 (A = 1), 4.26-4.54 (A = 0.3), 19.7-21.6 (A = 0.1) (ratios 3.24-3.67 and
# 4.46-4.92 per seed). The thresholds below sit well inside those ranges; the seed is fixed (run.seed = 1).
# Whether tau agrees between amplitudes (what the paper reports, at Sigma_c, L = 256) is a production
# measurement, not a test.
AMPLITUDES = (1.0, 0.3, 0.1)


@pytest.fixture(scope="module")
def by_amplitude():
    """A -> (avalanche sizes, kicks per avalanche) on the scene above."""
    out = {}
    for A in AMPLITUDES:
        sc = scene("lattice.L=16", "protocol.kind=fixed_stress", "protocol.sigma=0.52", f"protocol.A={A}",
                   "run.seed=1", "run.warmup_strain=5", "run.strain=50", "observables.record=S,avalanches")
        o = run_realisation(sc, 0)
        assert o["flowing"][0] == 0 and o["counts"][1] == o["aval_S"].size > 300
        out[A] = (o["aval_S"], o["counts"][2] / o["counts"][1])
    return out


def test_smaller_kicks_trigger_smaller_avalanches(by_amplitude):
    """SPEC §2(a): smaller A triggers smaller avalanches at small S (<S> 3-4x smaller at A = 0.1)."""
    (S1, _), (S01, _) = by_amplitude[1.0], by_amplitude[0.1]
    assert S1.mean() > 2.0 * S01.mean()  # measured 3.08-3.27 over ten seeds
    assert np.mean(S01 < 2) > np.mean(S1 < 2) + 0.15  # measured differences 0.24-0.30
    mean_S = [by_amplitude[A][0].mean() for A in AMPLITUDES]
    assert mean_S[0] > mean_S[1] > mean_S[2]


def test_kicks_per_avalanche_grow_as_the_amplitude_shrinks(by_amplitude):
    k1, k03, k01 = (by_amplitude[A][1] for A in AMPLITUDES)
    assert k1 >= 1.0  # an avalanche is started by at least one kick
    assert k03 > 2.0 * k1 and k01 > 3.0 * k03  # measured ratios 3.24-3.67 and 4.46-4.92


@pytest.mark.parametrize("A", [1.0, 0.3, 0.1, 0.01])
def test_every_kick_conserves_the_mean_stress(A):
    """One kick at a time (core.random_kicks with max_kicks = 1): the field's own mean is unchanged by each kick, at
    every amplitude, and each kick lowers its centre by exactly A (G(0) = -1) and moves the field."""
    sc = scene("lattice.L=16", "protocol.kind=fixed_stress", "protocol.sigma=0.52", f"protocol.A={A}",
               "run.warmup_strain=1", "run.strain=1e9", "observables.record=S")
    r = at_rest(sc)
    e = r.state
    sigma0 = r.mean_stress()
    assert abs(sigma0 - 0.52) < 1e-12
    kicks = 0
    for restart_no in range(3):
        while True:
            before, mean_before = r.stress().ravel().copy(), r.mean_stress()
            rng = copy_rng(e.rng)
            centre = int(rng.random() * r.N)  # the centre the engine draws next (one rng.random() per kick)
            nk = core.random_kicks(e.stress, e.unstable, e.fenwick, e.row_counts, e.row_bounds, r.params.propagator,
                                   *r.params.shape, e.scalars, e.int_scalars, e.rng, A, False, 1)
            core.flush_rows(e.stress, r.params.propagator, e.row_bounds, e.row_counts, e.scalars[core.THR], -np.inf)
            kicks += 1
            after = r.stress().ravel()
            assert abs(r.mean_stress() - mean_before) < 1e-14, f"kick {kicks}"
            assert after[centre] - before[centre] == pytest.approx(-A, rel=1e-12, abs=1e-15)
            assert np.abs(after - before).max() == pytest.approx(A, rel=1e-12)  # |G| is largest on the centre
            if nk == 1:  # a site is unstable: this restart is over
                break
            assert nk == -1 and e.int_scalars[core.NUNST] == 0
        relax(r)  # the avalanche conserves it too
        assert abs(r.mean_stress() - sigma0) < 1e-12
    assert kicks >= 3 and (A == 1.0 or kicks >= 10)
