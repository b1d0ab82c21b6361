"""Numerical stability at the extremes of every parameter (issue: reliability), each asserting an invariant."""
import math

import numpy as np
import pytest

from epm_mpi import kernels
from epm_mpi.engine import core
from epm_mpi.observables import bin_counts, scene_edges
from epm_mpi.protocols import Realisation, run_realisation
from epm_mpi.scene import scene_from_dict


def scene(*over):
    return scene_from_dict({}, list(over))


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("L", [2, 3, 4])
def test_smallest_lattices_conserve_stress(d, L):
    G = kernels.propagator(d, L)
    assert G.flat[0] == -1.0 and abs(math.fsum(G.ravel())) < 1e-15
    sc = scene(f"lattice.d={d}", f"lattice.L={L}", "protocol.kind=fixed_stress", "protocol.sigma=0.4",
               "run.warmup_strain=0", "run.strain=200")
    r = Realisation(sc, 0)
    S0 = r.mean_stress()
    r.run()
    assert r.state.int_scalars[core.EVENTS] > 100
    assert abs(r.mean_stress() - S0) < 1e-12 * max(1.0, abs(S0))
    # extremal on the same lattice: every load increment and every avalanche drop is accounted for,
    # sum(increments) - sum(drops) = Sigma(end) - Sigma(start) exactly
    o = run_realisation(scene(f"lattice.d={d}", f"lattice.L={L}", "run.warmup_strain=5", "run.strain=200",
                              "observables.record=S,signal,avalanches"), 0)
    b = o["signal_blocks"].sum(axis=0)
    s0, S, inc = o["aval_sigma0"], o["aval_S"], o["aval_drive"]
    start, end = s0[0] - inc[0], s0[-1] - S[-1] / L ** d
    assert abs((b[4] - b[8]) - (end - start)) < 1e-9
    np.testing.assert_allclose(s0[1:], s0[:-1] - S[:-1] / L ** d + inc[1:], atol=1e-12)


@pytest.mark.parametrize("over", [("lattice.L=8",), ("lattice.L=8", "protocol.kind=fixed_stress",
                                                      "protocol.kick=weakest", "protocol.sigma=0.4")])
def test_eps_zero_terminates_and_reports_cycles(over):
    o = run_realisation(scene(*over, "model.eps=0", "run.warmup_strain=20", "run.strain=40"), 0)
    assert o["totals"][0] >= 40
    assert o["cycle_period"][0] > 0  # the locked, periodic state is detected
    o2 = run_realisation(scene(*over, "model.eps=0.1", "run.warmup_strain=20", "run.strain=40"), 0)
    assert "cycle_period" not in o2


def test_cycle_detector_finds_the_period_and_not_noise():
    from epm_mpi.observables import CycleDetector
    det = CycleDetector(100)
    seq = np.tile([1.0, 2.5, 1.0, 3.0, 7.0], 5)
    assert det.add(seq, seq * 0) == 5
    det2 = CycleDetector(100)
    assert det2.add(np.random.default_rng(0).random(300), np.zeros(300)) == 0


@pytest.mark.parametrize("A", [1.0, 1e-1, 1e-2])
def test_tiny_kicks_still_trigger_avalanches_conserving_sigma(A):
    """Many small kicks (each at a new centre, SPEC §2(a)) restart every avalanche and keep Sigma to rounding.

    With a new centre per kick, kicks per restart grow about like 1/A^2 as A -> 0 (a
    random walk of zero-mean kicks has to carry a site across its x): A = 1e-2 at
    L = 8 takes hundreds per restart, 1e5 or more in all, which is the stability
    check. Each kick's G sums to zero, so the mean stress may move only by rounding:
    each kick or yield rounds every stress once, by at most u |sigma| (u = 2^-53,
    |sigma| < 2 here), which bounds the drift of the mean by (kicks + events) 2u.
    """
    sc = scene("lattice.L=8", "protocol.kind=fixed_stress", "protocol.sigma=0.5", f"protocol.A={A}",
               "run.warmup_strain=1", "run.strain=3", "observables.record=S,avalanches")
    o = run_realisation(sc, 0)
    n_av, kicks = o["counts"][1], o["counts"][2]
    assert n_av > 10
    assert kicks == o["aval_drive"].sum()  # every kick of the recorded part is one restart's drive
    assert np.all(o["aval_drive"] >= 1)
    drift = o["sigma_drift"][0] * sc.protocol.sigma  # stored relative to Sigma
    assert drift <= (kicks + o["counts"][0]) * 2 * 2.0 ** -53
    if A == 1e-2:
        assert kicks > 1e4


def test_stress_far_above_threshold_flows_bounded():
    sc = scene("lattice.L=16", "protocol.kind=fixed_stress", "protocol.sigma=5", "run.warmup_strain=1",
               "run.strain=5", "observables.record=S,flow")
    r = Realisation(sc, 0)
    assert r.state.int_scalars[core.NUNST] == sc.N  # every site starts unstable
    o = r.run().to_dict()
    assert o["flowing"][0] == 1
    assert o["counts"][1] == 0  # no avalanche ever ended
    # a flowing run never rests: it stops at the strain budget plus the protocol's slack (registry:
    # max(2, 0.1 * strain) = 2 here), recording "flow" or not, by the first event past it: the check comes
    # before every event and one event adds dgamma / N = (sigma_i + eps) / N of strain (sigma_i <= max of the
    # field, eps <= 0.1)
    overshoot = (r.stress().max() + 0.1) / sc.N
    assert 7 <= o["totals"][0] < 7 + 2 * overshoot
    assert abs(r.mean_stress() - 5) < 1e-11
    w = o["flow_windows"]
    assert np.all(w[:, 1] / w[:, 0] > 1)  # fast flow: gamma_dot ~ Sigma


@pytest.mark.parametrize("sigma", [0.0, -0.5])
def test_zero_and_negative_stress_follow_the_rules(sigma):
    sc = scene("lattice.L=16", "protocol.kind=fixed_stress", f"protocol.sigma={sigma}", "run.warmup_strain=1",
               "run.strain=3", "observables.record=S,px,avalanches")
    r = Realisation(sc, 0)
    o = r.run().to_dict()
    assert abs(r.mean_stress() - sigma) < 1e-12
    # yields still relax: a site yields only when sigma_i >= 1, so each dgamma = sigma_i + eps >= 0.9 and an
    # avalanche (at least one yield) has S >= 0.9, at any Sigma
    assert o["counts"][1] > 0 and np.all(o["aval_S"] >= 0.9 - 1e-12)


@pytest.mark.slow
def test_mean_stress_drift_after_1e7_events_float64():
    sc = scene("lattice.L=16", "protocol.kind=fixed_stress", "protocol.sigma=0.55", "run.warmup_strain=0",
               "run.strain=1e9", "observables.record=S")
    r = Realisation(sc, 0)
    S0 = r.mean_stress()
    while r.state.int_scalars[core.EVENTS] < 10_000_000:
        r.advance(max_events=1_000_000)
    assert abs(r.mean_stress() - S0) / S0 < 1e-9


def test_histograms_at_the_extremes():
    sc = scene("lattice.L=16")
    e = scene_edges(sc)
    # S: one site (dgamma ~ 1) and the whole lattice many times over stay inside the bins
    c = bin_counts(np.array([0.9, 1.0, 1.1 * sc.N, 50.0 * sc.N]), e["S"])
    assert c[0] == 0 and c[-1] == 0 and c.sum() == 4
    # x: x = 0 exactly and x below px_xmin go to the underflow bin, x > 2 is binned, x > 10 overflows
    c = bin_counts(np.array([0.0, 1e-9, 2.5, 3.0, 11.0]), e["x"])
    assert c[0] == 2 and c[-1] == 1 and c[1:-1].sum() == 2
    # T = 0 (one-event avalanche) is underflow
    assert bin_counts(np.array([0.0]), e["T"])[0] == 1


def _run_planted(plants, over, budget=20.0):
    """tests/plant_nonfinite.py in a subprocess: {plant: (status, seconds, message)}. Once the engine is compiled,
    a run that never returns is killed after ``budget`` seconds and fails the test instead of hanging the suite."""
    import subprocess
    import sys
    from pathlib import Path
    from mpi_helpers import env
    script = Path(__file__).with_name("plant_nonfinite.py")
    p = subprocess.Popen([sys.executable, str(script), ",".join(plants), *over], env=env(),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert p.stdout.readline().strip() == "ready", p.communicate(timeout=60)
        try:
            p.wait(timeout=budget)  # (not communicate: readline has buffered what followed "ready")
        except subprocess.TimeoutExpired:
            raise AssertionError(f"planted {plants} with {over}: no return within {budget} s (a compiled loop "
                                 "that ignores its event budget, deaf to SIGTERM)") from None
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    out, err = p.stdout.read(), p.stderr.read()
    assert p.returncode == 0, err
    res = {}
    for line in out.splitlines():
        what, status, secs, *msg = line.split(" ", 3)
        res[what] = (status, float(secs), msg[0] if msg else "")
    assert set(res) == set(plants), out
    return res


PLANT_SCENES = {
    "extremal": ("lattice.L=8",),
    "fixed_stress_weakest": ("lattice.L=8", "protocol.kind=fixed_stress", "protocol.kick=weakest",
                             "protocol.sigma=0.4"),
    "fixed_stress_propagator": ("lattice.L=8", "protocol.kind=fixed_stress", "protocol.sigma=0.4"),
    "fixed_rate": ("lattice.L=8", "protocol.kind=fixed_rate"),
}


@pytest.mark.parametrize("proto", list(PLANT_SCENES))
def test_a_planted_non_finite_stress_is_a_clear_error_within_seconds(proto):
    """A nan/inf stress never reaches a strain target: the engine returns within its budget (an all-nan field
    at rest has no site to load: it used to walk a Fenwick tree from index -1 forever) and the chunk's
    finiteness check ends the run with an error naming the stress-scale settings. Extremal also gets a
    degenerate finite state, sc[DELTA] = 0: the weakest-site search must still widen, end, and the run finish."""
    plants = ["all_nan", "nan", "inf"] + (["delta_zero"] if proto == "extremal" else [])
    res = _run_planted(plants, PLANT_SCENES[proto] + ("run.warmup_strain=1", "run.strain=2"))
    for plant in set(plants) - {"delta_zero"}:
        status, secs, msg = res[plant]
        assert status == "error" and secs < 10.0, (plant, res[plant])
        assert "not finite" in msg and "model.init_width = 0.5" in msg and "stresses nan or inf" in msg, msg
    if "delta_zero" in res:
        assert res["delta_zero"][0] == "done", res["delta_zero"]


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_stress_scales_beyond_the_float_range_are_refused(precision):
    """The bound is min(cbrt(float64 max), precision max) / N: just below it a scene is accepted, above refused
    naming the field (init_width 1e308 used to run forever: its conserved-mode projection overflowed)."""
    from epm_mpi.scene import SceneError, stress_scale_limit
    L = 8
    lim = stress_scale_limit(L * L, precision)
    assert lim == min(np.finfo(np.float64).max ** (1 / 3), np.finfo(precision).max) / L ** 2
    base = (f"lattice.L={L}", f"engine.precision={precision}")
    fs = base + ("protocol.kind=fixed_stress",)
    scene(*base, f"model.init_width={lim * 0.99!r}")
    scene(*fs, f"protocol.A={lim * 0.99!r}")
    scene(*base, "model.kernel=meanfield", f"model.meanfield_std={lim * 0.99!r}")
    for over, field in (((*base, f"model.init_width={lim * 1.01!r}"), "model.init_width"),
                        ((*base, "model.init_width=1e308"), "model.init_width"),
                        ((*fs, f"protocol.A={lim * 1.01!r}"), "protocol.A"),
                        ((*base, "model.kernel=meanfield", f"model.meanfield_std={lim * 1.01!r}"),
                         "model.meanfield_std")):
        with pytest.raises(SceneError) as ei:
            scene(*over)
        assert ei.value.field == field and "overflow" in str(ei.value)
    # a width just below the bound gives a finite field
    r = Realisation(scene(*base, f"model.init_width={lim * 0.99!r}"), 0)
    assert np.all(np.isfinite(r.state.stress))
