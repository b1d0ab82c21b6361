"""theta from P(x), tau from rho(S), theta from <DeltaSigma>(L): synthetic data with known answers."""
import numpy as np
import pytest

from analysis_synth import S_EDGES, X_EDGES, power_samples, px_samples, signal_blocks_from_samples
from epm_mpi.analysis import AnalysisError, Resampler, Window
from epm_mpi.analysis.methods import fits
from epm_mpi.observables import bin_counts

N_BOOT = 200
# Coverage checks use 99% intervals: an unbiased estimator then misses the truth on ~1% of seeds
# while a biased one (see the "detectably biased" tests) misses it by far. The tests use 32
# realisations: the width of a bootstrap interval over n realisations is itself uncertain by
# ~1/sqrt(2(n-1)) (63% at n = 6, 18% at n = 16), so few realisations give unreliable intervals
# (with 16 realisations one draw here gave a bootstrap std 28% below the true scatter).
CONF = 0.99


def resampler(n=N_BOOT):
    return Resampler(n, CONF, seed=3)


def inside(e, truth, tol):
    assert e.lo <= truth <= e.hi, (e.value, e.lo, e.hi, truth)
    assert abs(e.value - truth) < tol, (e.value, truth)


@pytest.mark.parametrize("tau", [1.25, 1.6])
def test_tau_samples_pure_power_law(tau):
    # (estimator unbiased to < 1e-4 over 40 independent data sets of this size; see docs/analysis.md)
    rng = np.random.default_rng([11, int(100 * tau)])
    S = [power_samples(rng, 750, tau) for _ in range(32)]
    e = fits.tau_samples_estimate(S, Window(1.0, 1e4), resampler(), "pure")
    inside(e, tau, 0.03)
    assert e.window == {"S": [1.0, 1e4]}


def test_tau_samples_with_cutoff_inside_window():
    rng = np.random.default_rng(12)
    S = [power_samples(rng, 1000, 1.3, cutoff=1e4) for _ in range(32)]
    inside(fits.tau_samples_estimate(S, Window(1.0, 100.0), resampler(), "cut"), 1.3, 0.03)


def test_tau_window_past_cutoff_is_detectably_biased():
    # the same estimator must *fail* to recover tau when the window includes the cut-off
    rng = np.random.default_rng(13)
    S = [power_samples(rng, 1000, 1.3, cutoff=30.0) for _ in range(32)]
    e = fits.tau_samples_estimate(S, Window(1.0, 1e4), resampler(), "cut2")
    assert not (e.lo <= 1.3 <= e.hi)
    assert e.value > 1.35


def test_tau_binned_matches_truth_and_samples():
    rng = np.random.default_rng(14)
    S = [power_samples(rng, 1000, 1.3, cutoff=1e4) for _ in range(32)]
    C = np.stack([bin_counts(s, S_EDGES) for s in S])
    e = fits.tau_binned_estimate(C, S_EDGES, Window(1.0, 100.0), resampler(), "binned")
    inside(e, 1.3, 0.03)
    e2 = fits.tau_samples_estimate(S, Window(1.0, 100.0), resampler(), "binned")
    assert abs(e.value - e2.value) < 0.5 * (e2.hi - e2.lo)


def test_powerlaw_package_fit_matches_own_likelihood():
    rng = np.random.default_rng(15)
    x = power_samples(rng, 20000, 1.25)
    from scipy.optimize import minimize_scalar
    a, b = 1.0, 100.0
    y = x[(x >= a) & (x <= b)]

    def nll(t):
        return -(y.size * np.log((t - 1) / (a ** (1 - t) - b ** (1 - t))) - t * np.log(y).sum())
    own = minimize_scalar(nll, bounds=(1.01, 3), method="bounded").x
    assert abs(fits.fit_tau_samples(x, a, b) - own) < 1e-3


def test_theta_px_pure_power():
    rng = np.random.default_rng(21)
    C = np.stack([bin_counts(px_samples(rng, 4000, 0.6), X_EDGES) for _ in range(32)])
    e = fits.theta_px_estimate(C, X_EDGES, Window(1e-4, 0.5), resampler(), "px", form="power")
    inside(e, 0.6, 0.03)
    lo, hi = e.window["x"]
    assert 1e-4 * (1 - 1e-9) <= lo and hi <= 0.5


def test_theta_px_with_plateau_needs_offset_form():
    rng = np.random.default_rng(22)
    C = np.stack([bin_counts(px_samples(rng, 4000, 0.6, plateau=0.05), X_EDGES) for _ in range(32)])
    e = fits.theta_px_estimate(C, X_EDGES, Window(1e-4, 0.5), resampler(100), "px2", form="offset")
    inside(e, 0.6, 0.08)
    assert e.extra["P0"] > 0
    pure = fits.theta_px_estimate(C, X_EDGES, Window(1e-4, 0.5), resampler(), "px2", form="power")
    assert not (pure.lo <= 0.6 <= pure.hi)  # the pure power law is biased by the plateau


def test_theta_from_increments():
    rng = np.random.default_rng(23)
    theta, d = 0.6, 2
    Ls = [16, 32, 64, 128]
    sums = []
    for L in Ls:
        mean = 0.3 * L ** (-d / (1 + theta))
        blocks = [signal_blocks_from_samples([np.zeros(200)] * 4,
                                             [rng.exponential(mean, 200) for _ in range(4)]) for _ in range(16)]
        sums.append(fits.increment_sums(np.stack(blocks)))
    e = fits.theta_increment_estimate(Ls, sums, d, resampler(), [f"L{L}" for L in Ls])
    inside(e, theta, 0.05)


# --- degenerate inputs -----------------------------------------------------------------------

def test_empty_histogram_raises():
    C = np.zeros((4, X_EDGES.size + 1))
    with pytest.raises(AnalysisError, match="empty"):
        fits.theta_px_estimate(C, X_EDGES, Window(1e-4, 0.5), resampler(), "e")


def test_window_outside_data_raises():
    rng = np.random.default_rng(31)
    C = np.stack([bin_counts(px_samples(rng, 1000, 0.6), X_EDGES) for _ in range(4)])
    with pytest.raises(AnalysisError, match="window"):
        fits.theta_px_estimate(C, X_EDGES, Window(2.0, 5.0), resampler(), "w")
    with pytest.raises(AnalysisError, match="no whole bin"):
        fits.fit_tau_binned(C[0], X_EDGES, Window(1e3, 1e4))
    S = [power_samples(rng, 100, 1.3) for _ in range(4)]
    with pytest.raises(AnalysisError, match="samples inside"):
        fits.tau_samples_estimate(S, Window(1e8, 1e9), resampler(), "w")


def test_tau_needs_explicit_window():
    S = [np.ones(50) for _ in range(4)]
    with pytest.raises(AnalysisError, match="explicit"):
        fits.tau_samples_estimate(S, Window(1.0, None), resampler(), "x")


def test_too_few_realisations_raises():
    rng = np.random.default_rng(32)
    S = [power_samples(rng, 1000, 1.3) for _ in range(2)]
    with pytest.raises(AnalysisError, match="2 realisation"):
        fits.tau_samples_estimate(S, Window(1.0, 100.0), resampler(), "few")


def test_single_size_for_increment_fit_raises():
    with pytest.raises(AnalysisError, match="2 distinct"):
        fits.fit_theta_increment(np.array([32, 32]), np.array([0.1, 0.1]), 2)


def test_bad_window_and_resampler_options():
    with pytest.raises(AnalysisError):
        Window(2.0, 1.0)
    with pytest.raises(AnalysisError):
        Resampler(5)
    with pytest.raises(AnalysisError):
        Resampler(100, confidence=1.5)


@pytest.mark.parametrize("tau", [1.05, 1.5, 2.4])
def test_sufficient_statistic_likelihood_equals_powerlaw(tau):
    rng = np.random.default_rng([16, int(100 * tau)])
    x = power_samples(rng, 5000, tau)
    a, b = 1.0, 300.0
    m = (x >= a) & (x <= b)
    own = fits.tau_mle_from_stats(m.sum(), np.log(x[m]).sum(), a, b)
    assert abs(own - fits.fit_tau_samples(x, a, b)) < 1e-4


def test_small_sample_widening():
    rng = np.random.default_rng(33)
    S = [power_samples(rng, 2000, 1.3) for _ in range(4)]
    plain = fits.tau_samples_estimate(S, Window(1.0, 100.0), Resampler(100, 0.95, 1), "s")
    wide = fits.tau_samples_estimate(S, Window(1.0, 100.0), Resampler(100, 0.95, 1, small_sample=True), "s")
    f = Resampler(100, 0.95, small_sample=True).widening(4)
    assert f == pytest.approx(np.sqrt(4 / 3) * 3.182446 / 1.959964, rel=1e-5)
    assert wide.value == plain.value
    assert wide.hi - wide.value == pytest.approx(f * (plain.hi - plain.value))
    assert Resampler(100).widening(4) == 1.0
