"""Every observable behind an exponent against an independent computation.

The engine's avalanche columns, histograms, signal moments and flow windows
against the slow numpy automaton (tests/reference.py, propagators from their
closed-form definitions); the stress-signal moments recomputed from the
avalanche columns without ``observables``; the normalisations of the
histograms; one time-stepped step against a numpy step.
"""
import math

import numpy as np
import pytest

from epm_mpi.engine import core
from epm_mpi.observables import scene_edges, signal_stats
from epm_mpi.protocols import Realisation, run_realisation
from epm_mpi.scene import scene_from_dict

from reference import Automaton, propagator, reference_run

REC = "observables.record=S,T,signal,avalanches"
REC_FS = "observables.record=S,T,avalanches"  # the stress signal is an extremal observable
CASES = {
    "extremal": ("lattice.L=4", "run.warmup_strain=2", "run.strain=25", REC),
    "extremal-lattice": ("lattice.L=5", "model.discretisation=lattice", "run.warmup_strain=2", "run.strain=20", REC),
    "extremal-3d": ("lattice.d=3", "lattice.L=3", "run.warmup_strain=2", "run.strain=20", REC),
    "laplacian": ("lattice.L=4", "model.kernel=laplacian", "run.warmup_strain=2", "run.strain=25", REC),
    "meanfield": ("lattice.L=4", "model.kernel=meanfield", "run.warmup_strain=2", "run.strain=25", REC),
    "fixed_stress-weakest": ("lattice.L=4", "protocol.kind=fixed_stress", "protocol.kick=weakest",
                             "protocol.sigma=0.5", "run.warmup_strain=2", "run.strain=25", REC_FS),
    "fixed_stress-propagator": ("lattice.L=4", "protocol.kind=fixed_stress", "protocol.sigma=0.45",
                                "run.warmup_strain=2", "run.strain=25", REC_FS),
    "fixed_stress-propagator-A0.1": ("lattice.L=4", "protocol.kind=fixed_stress", "protocol.sigma=0.45",
                                     "protocol.A=0.1", "run.warmup_strain=2", "run.strain=25", REC_FS),
    "fixed_stress-same-centre": ("lattice.L=4", "protocol.kind=fixed_stress", "protocol.sigma=0.45",
                                 "protocol.kick=propagator_same_centre", "protocol.A=0.1", "run.warmup_strain=2",
                                 "run.strain=25", REC_FS),
    "fixed_stress-weakest-3d": ("lattice.d=3", "lattice.L=3", "protocol.kind=fixed_stress", "protocol.kick=weakest",
                                "protocol.sigma=0.5", "run.warmup_strain=2", "run.strain=20", REC_FS),
}
EXTREMAL = [k for k in CASES if not k.startswith("fixed")]


def scene(*over):
    return scene_from_dict({}, list(over))


def histogram(values, edges):
    """Counts per bin [e_i, e_i+1), with underflow (< e_0) and overflow (>= e_last) first and last: by definition."""
    v = np.asarray(values)
    inner = [np.count_nonzero((v >= lo) & (v < hi)) for lo, hi in zip(edges[:-1], edges[1:])]
    return np.array([np.count_nonzero(v < edges[0])] + inner + [np.count_nonzero(v >= edges[-1])])


def strain_weighted_moments(sigma_pairs, dgamma_per_site):
    """Mean and spread of Sigma over strain, Sigma linear on each strain step (Simpson's rule is exact there)."""
    a, b = sigma_pairs[:, 0], sigma_pairs[:, 1]
    m = (a + b) / 2
    w = dgamma_per_site
    i1 = np.sum(w * m)
    i2 = np.sum(w * (a * a + 4 * m * m + b * b) / 6)
    mean = i1 / w.sum()
    return mean, math.sqrt(i2 / w.sum() - mean * mean)


@pytest.fixture(scope="module", params=list(CASES))
def pair(request):
    sc = scene(*CASES[request.param])
    r = Realisation(sc, 1)
    out = r.run().to_dict()
    return request.param, sc, r, out, reference_run(sc, 1)


def test_avalanche_columns_equal_the_reference(pair):
    name, sc, r, out, ref = pair
    assert out["flowing"][0] == 0 and out["counts"][1] > 30, "scene too short for the comparison"
    av = ref["aval"]
    assert av["S"].size == out["aval_S"].size == out["counts"][1]
    np.testing.assert_allclose(out["aval_S"], av["S"], rtol=1e-10)
    np.testing.assert_allclose(out["aval_T"], av["T"], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(out["aval_sigma0"], av["sigma0"], rtol=0, atol=1e-11)
    np.testing.assert_allclose(out["aval_drive"], av["drive"], rtol=1e-8, atol=1e-11)
    c = ref["counts"]
    np.testing.assert_array_equal(out["counts"], [c["events"], c["avalanches"], c["kicks"], c["loads"]])
    np.testing.assert_allclose(out["totals"][:2], [ref["strain"], ref["time"]], rtol=1e-10)
    # T is the time from the first to the last yield (SPEC §3): the reference's event times say so
    t = ref["event_times"]
    first = np.concatenate([[0], np.cumsum(av["events"])[:-1]])
    last = np.cumsum(av["events"]) - 1
    np.testing.assert_allclose(av["T"], t[last] - t[first], rtol=1e-12, atol=0)
    np.testing.assert_array_equal(np.diff(t) >= 0, True)


def test_histograms_equal_the_reference(pair):
    name, sc, r, out, ref = pair
    e = scene_edges(sc)
    np.testing.assert_array_equal(out["S_counts"], histogram(ref["aval"]["S"], e["S"]))
    np.testing.assert_array_equal(out["T_counts"], histogram(ref["aval"]["T"], e["T"]))
    # S_counts is the histogram of aval_S, T_counts that of aval_T, and every avalanche is counted once
    np.testing.assert_array_equal(out["S_counts"], histogram(out["aval_S"], e["S"]))
    np.testing.assert_array_equal(out["T_counts"], histogram(out["aval_T"], e["T"]))
    assert out["S_counts"].sum() == out["T_counts"].sum() == out["counts"][1]


def test_one_event_avalanches_have_T_zero_and_are_underflow(pair):
    """docs/model.md, docs/results-format.md: a one-event avalanche has T = 0, counted in the T underflow bin."""
    name, sc, r, out, ref = pair
    one = ref["aval"]["events"] == 1
    assert one.any() and (~one).any()
    np.testing.assert_array_equal(out["aval_T"] == 0, one)
    assert out["T_counts"][0] == np.count_nonzero(out["aval_T"] < scene_edges(sc)["T"][0]) >= one.sum()


@pytest.mark.parametrize("name", EXTREMAL)
def test_signal_moments_equal_the_reference_and_the_avalanche_columns(name):
    """sigma_mean / sigma_std (strain-weighted moments of Sigma(gamma), SPEC §3) three ways.

    From the reference's field, event by event (Sigma before and after each yield);
    from the engine's avalanche columns (Sigma falls from the onset stress by S/N
    along slope -1); and from ``observables.signal_stats`` of the signal blocks.
    """
    sc = scene(*CASES[name])
    out, ref = run_realisation(sc, 1), reference_run(sc, 1)
    st = signal_stats(out["signal_blocks"])
    # from the field: each event lowers Sigma linearly over its strain dgamma / N
    m_ref, s_ref = strain_weighted_moments(ref["event_sigma"], ref["event_dgamma"] / sc.N)
    s0, dg = out["aval_sigma0"], out["aval_S"] / sc.N
    m_col, s_col = strain_weighted_moments(np.stack([s0, s0 - dg], axis=1), dg)
    assert abs(st["sigma_mean"] - m_col) < 1e-12 and abs(st["sigma_std"] - s_col) < 1e-9
    assert abs(st["sigma_mean"] - m_ref) < 1e-10 and abs(st["sigma_std"] - s_ref) < 1e-8
    # the drop of Sigma over each event is dgamma / N (fixed-strain kernel), from the field itself
    np.testing.assert_allclose(ref["event_sigma"][:, 0] - ref["event_sigma"][:, 1], ref["event_dgamma"] / sc.N,
                               rtol=1e-9, atol=1e-14)
    assert abs(st["mean_increment"] - ref["aval"]["drive"].mean()) < 1e-12
    assert abs(st["mean_drop"] - ref["aval"]["S"].mean() / sc.N) < 1e-12
    assert abs(st["sigma_onset_mean"] - ref["aval"]["sigma0"].mean()) < 1e-11


def test_fixed_rate_flow_windows_equal_the_reference():
    sc = scene("lattice.L=4", "protocol.kind=fixed_rate", "protocol.fraction=0.13", "run.warmup_strain=2",
               "run.strain=20", "observables.record=flow", "observables.flow_windows=4")
    out, ref = run_realisation(sc, 2), reference_run(sc, 2)
    w = out["flow_windows"]
    assert w.shape == ref["flow_windows"].shape == (4, 4)
    np.testing.assert_allclose(w, ref["flow_windows"], rtol=1e-10)
    c = ref["counts"]
    np.testing.assert_array_equal(out["counts"], [c["events"], c["avalanches"], c["kicks"], c["loads"]])
    np.testing.assert_allclose(out["totals"][:2], [ref["strain"], ref["time"]], rtol=1e-10)


def test_px_counts_sum_to_N_per_snapshot():
    sc = scene("lattice.L=8", "protocol.kind=fixed_stress", "protocol.sigma=0.4", "protocol.kick=weakest",
               "run.warmup_strain=1", "run.strain=4", "observables.record=px", "observables.px_interval=0.25")
    out = run_realisation(sc, 0)
    n = out["px_snapshots"][0]
    assert n >= 16  # one snapshot per px_interval of strain, at rest
    assert out["px_counts"].sum() == sc.N * n


PX_CASES = {
    "fixed_stress-propagator": ("lattice.L=4", "protocol.kind=fixed_stress", "protocol.sigma=0.45"),
    "fixed_stress-propagator-A0.1": ("lattice.L=4", "protocol.kind=fixed_stress", "protocol.sigma=0.45",
                                     "protocol.A=0.1"),
    "fixed_stress-weakest": ("lattice.L=4", "protocol.kind=fixed_stress", "protocol.kick=weakest",
                             "protocol.sigma=0.5"),
    "fixed_stress-lattice": ("lattice.L=5", "protocol.kind=fixed_stress", "protocol.sigma=0.45",
                             "model.discretisation=lattice"),
    "fixed_stress-3d": ("lattice.d=3", "lattice.L=3", "protocol.kind=fixed_stress", "protocol.sigma=0.4"),
    "extremal": ("lattice.L=4",),  # the stored threshold moves: x = thr - stored stress
    "underflow": ("lattice.L=4", "protocol.kind=fixed_stress", "protocol.sigma=0.45",
                  "observables.px_xmin=1e-2"),  # x < px_xmin does occur: the underflow bin is compared too
}


def px_histogram(x, edges):
    """np.histogram on the edges, with an explicit underflow (x < edges[0]) and overflow (x >= edges[-1])."""
    x = np.asarray(x)
    inside = (x >= edges[0]) & (x < edges[-1])
    inner, _ = np.histogram(x[inside], bins=edges)
    return np.concatenate([[np.count_nonzero(x < edges[0])], inner, [np.count_nonzero(x >= edges[-1])]])


def reference_px_snapshots(sc, index):
    """x = sigma_th - sigma of every site of the reference automaton at the rests P(x) is taken at.

    As protocols.py documents: warm-up to the first rest past run.warmup_strain; then a snapshot at the
    first rest (recording starts at one), and after that at the first rest once observables.px_interval
    of strain has passed since the last snapshot, until the first rest past run.strain."""
    N = sc.N
    a = Automaton(sc, index)
    W = sc.run.warmup_strain * N
    assert a.run_until(W, W + N * max(2.0, 0.1 * sc.run.warmup_strain)) == "rest"
    g0 = a.gamma
    end = g0 + sc.run.strain * N
    limit = end + N * max(2.0, 0.1 * sc.run.strain)
    next_px, snaps = g0, []
    while True:
        why = a.run_until(min(end, next_px), limit)
        assert why == "rest", "a scene of this test must rest"
        if a.gamma >= next_px:
            snaps.append(1.0 - a.sigma.ravel())  # sigma_th = 1
            next_px = a.gamma + sc.observables.px_interval * N
        if a.gamma >= end:
            return snaps


@pytest.mark.parametrize("name", list(PX_CASES))
def test_px_counts_are_the_histogram_of_the_reference_x_at_the_same_rests(name):
    """The values binned into P(x): the engine's x at each snapshot is the reference's x at the same rest,
    and px_counts is, bin by bin, the reference's own histogram of those x (not ``bin_counts``)."""
    sc = scene(*PX_CASES[name], "run.warmup_strain=2", "run.strain=25", "observables.record=px",
               "observables.px_interval=0.3")
    edges = scene_edges(sc)["x"]
    r = Realisation(sc, 1)
    seen, add_px = [], r.obs.add_px
    r.obs.add_px = lambda x: (seen.append(np.array(x, copy=True)), add_px(x))[1]  # what the engine bins
    out = r.run().to_dict()
    ref = reference_px_snapshots(sc, 1)
    assert out["px_snapshots"][0] == len(seen) == len(ref) >= 40
    for k, (xe, xr) in enumerate(zip(seen, ref)):
        np.testing.assert_allclose(xe, xr, rtol=0, atol=1e-11, err_msg=f"snapshot {k}")
        np.testing.assert_array_equal(px_histogram(xe, edges), px_histogram(xr, edges), err_msg=f"snapshot {k}")
    expected = sum(px_histogram(x, edges) for x in ref)
    np.testing.assert_array_equal(out["px_counts"], expected)
    assert expected.sum() == sc.N * len(ref)
    inner = expected[1:-1]
    assert np.count_nonzero(inner) >= 10  # many bins are compared, not only one or two
    assert expected[-1] == 0 and (np.concatenate(ref) > 0).all()  # at rest every site is stable and x < 10
    assert (expected[0] > 0) == (name == "underflow")


@pytest.mark.parametrize("over", [
    ("lattice.L=8", "protocol.kind=fixed_stress", "protocol.sigma=1.3", "protocol.kick=weakest",
     "engine.dynamics=stepped", "engine.dt=0.3"),  # every step by one FFT batch
    ("lattice.L=8", "protocol.kind=fixed_stress", "protocol.sigma=1.3", "protocol.kick=weakest",
     "engine.dynamics=auto", "engine.dt=0.3", "engine.fft_threshold=100000"),  # every step by direct updates
    ("lattice.L=6", "protocol.kind=fixed_stress", "protocol.sigma=1.3", "protocol.kick=weakest",
     "model.kernel=laplacian", "engine.dynamics=stepped", "engine.dt=0.3"),
])
def test_one_time_step_equals_a_numpy_step(over):
    """SPEC §1: in a step of dt every unstable site yields with probability dt, all with the stress at its start.

    Draws, per unstable site in site order: u < dt decides, then eps (engine/core.py's documented order).
    """
    sc = scene(*over, "run.warmup_strain=0", "run.strain=1e9")
    r = Realisation(sc, 0)
    L, d, N = sc.lattice.L, sc.lattice.d, sc.N
    sigma = r.stress().copy()
    gpl = r.state.plastic_strain.copy()
    rng = np.random.Generator(np.random.PCG64())
    rng.bit_generator.state = r.state.rng.bit_generator.state
    unstable = np.flatnonzero(sigma.ravel() >= 1.0)
    assert unstable.size > 10
    G = propagator(d, L, sc.model.kernel, sc.model.discretisation)
    new = sigma.copy()
    for j in unstable:
        if rng.random() < sc.engine.dt:
            dg = sigma.ravel()[j] + sc.model.eps * (2.0 * rng.random() - 1.0)
            gpl[j] += dg
            new += dg * np.roll(G, np.unravel_index(j, sigma.shape), axis=tuple(range(d)))
    r._chunk(math.inf, math.inf, 1)
    assert r.state.scalars[core.TIME] == sc.engine.dt  # exactly one step
    np.testing.assert_allclose(r.stress(), new, atol=1e-12)
    np.testing.assert_allclose(r.state.plastic_strain, gpl, atol=1e-15)
    assert r.state.rng.bit_generator.state == rng.bit_generator.state  # the same number of draws


@pytest.mark.slow
@pytest.mark.parametrize("over", [("lattice.L=16",), ("lattice.L=16", "model.kernel=meanfield")])
def test_bookkept_sigma_is_the_mean_of_the_field_after_1e5_events(over):
    """Sigma = SBASE + 1 - thr (book-kept, moved by loads and the 1/N terms) against the field's own mean."""
    sc = scene(*over, "run.warmup_strain=0", "run.strain=1e9", "observables.record=S")
    r = Realisation(sc, 0)
    while r.state.int_scalars[core.EVENTS] < 100_000:
        r.advance(max_events=20_000)
    assert r.state.int_scalars[core.EVENTS] >= 100_000 and r.state.int_scalars[core.LOADS] > 1000
    # rounding: ~1e-16 per event, as a random walk over 1e5 events ~ 3e-14; the field is O(1)
    assert abs(r.sigma() - r.mean_stress()) < 1e-11
    assert abs(r.sigma() - float(np.mean(r.stress()))) < 1e-11
