"""d_f from collapses, nu and Sigma_c, beta, scaling relations, stationarity: synthetic known answers."""
import numpy as np
import pytest

from analysis_synth import S_EDGES, collapsing_histograms, signal_blocks_from_samples
from epm_mpi.analysis import AnalysisError, Resampler, Window, stationarity_warnings
from epm_mpi.analysis.methods import collapse as col
from epm_mpi.analysis.methods import fits
from epm_mpi.analysis.methods import flow as fl
from epm_mpi.analysis.output import relations
from epm_mpi.observables import FLOW_FIELDS

CONF = 0.99  # see test_analysis_fits.py


def test_collapse_recovers_known_df():
    rng = np.random.default_rng(41)
    Ls = [16, 32, 64, 128]
    d_f, tau = 1.3, 1.25
    H = collapsing_histograms(rng, Ls, d_f, tau, n_real=12, n_per_real=10000)
    e_df, e_tau = col.collapse_estimate(H, S_EDGES, Ls, Resampler(60, CONF, 1), [f"L{L}" for L in Ls],
                                        window=Window(1.0, None))
    assert e_df.lo <= d_f <= e_df.hi and abs(e_df.value - d_f) < 0.08, (e_df.value, e_df.lo, e_df.hi)
    assert e_tau.lo <= tau <= e_tau.hi and abs(e_tau.value - tau) < 0.05, (e_tau.value, e_tau.lo, e_tau.hi)
    assert e_df.extra["quality"] < 3  # chi^2 per overlapping point of a collapse within errors


def test_collapse_quality_is_minimal_near_truth():
    rng = np.random.default_rng(42)
    Ls = [16, 64]
    H = collapsing_histograms(rng, Ls, 1.4, 1.2, n_real=1, n_per_real=40000)
    curves = col._curves([h.sum(axis=0) for h in H], [S_EDGES] * 2, Window(1.0, None), col.MIN_COUNT)
    q = lambda a: col.collapse_quality(curves, np.log(Ls), a, 1.2)  # noqa: E731
    assert q(1.4) < q(1.1) and q(1.4) < q(1.7)


def test_collapse_with_per_size_edges_and_fixed_tau():
    rng = np.random.default_rng(43)
    Ls = [16, 32, 64]
    H = collapsing_histograms(rng, Ls, 1.2, 1.3, n_real=1, n_per_real=20000)
    p = col.fit_collapse([h.sum(axis=0) for h in H], [S_EDGES] * 3, Ls, Window(1.0, None), tau=1.3)
    assert abs(p["exponent"] - 1.2) < 0.08 and p["tau"] == 1.3


def test_collapse_single_L_raises():
    rng = np.random.default_rng(44)
    H = collapsing_histograms(rng, [32], 1.3, 1.25, n_real=4, n_per_real=100)
    with pytest.raises(AnalysisError, match="at least 2 distinct L"):
        col.collapse_estimate(H * 2, S_EDGES, [32, 32], Resampler(20), ["a", "b"])


def test_collapse_empty_histogram_raises():
    rng = np.random.default_rng(45)
    H = collapsing_histograms(rng, [16], 1.3, 1.25, n_real=4, n_per_real=500)
    H.append(np.zeros_like(H[0]))
    with pytest.raises(AnalysisError, match="L = 32 is empty"):
        col.fit_collapse([h.sum(axis=0) for h in H], S_EDGES, [16, 32])


# --- nu and Sigma_c --------------------------------------------------------------------------

def _extremal_blocks(rng, L, nu, sigma_c, k, n_real, n=2000, blocks=5, trend=0.0):
    """Signal blocks of n_real realisations with deltaSigma = 0.2 L^(-1/nu), <Sigma> = Sigma_c + k deltaSigma."""
    std = 0.2 * L ** (-1 / nu)
    mean = sigma_c + k * std
    return np.stack([signal_blocks_from_samples(
        [rng.normal(mean + trend * b, std, n // blocks) for b in range(blocks)]) for _ in range(n_real)])


def test_nu_and_sigma_c():
    rng = np.random.default_rng(51)
    Ls = np.array([16, 32, 64, 128, 256])
    nu, sc, k = 1.4, 0.57, -1.5
    sbs = [_extremal_blocks(rng, L, nu, sc, k, 10) for L in Ls]
    from epm_mpi.analysis.exponents.critical_stress import _sig_stats

    def stat(idx):
        st = [_sig_stats(s, i) for s, i in zip(sbs, idx)]
        f = fits.fit_nu_sigma_c(Ls, [x["sigma_mean"] for x in st], [x["sigma_std"] for x in st])
        return f["nu"], f["sigma_c"]
    e_nu, e_sc = Resampler(200, CONF, 2).run(("nu", "Sigma_c"), stat, [(f"L{L}", 10) for L in Ls])
    assert e_nu.lo <= nu <= e_nu.hi and abs(e_nu.value - nu) < 0.1, (e_nu.value, e_nu.lo, e_nu.hi)
    assert e_sc.lo <= sc <= e_sc.hi and abs(e_sc.value - sc) < 0.005, (e_sc.value, e_sc.lo, e_sc.hi)


def test_nu_single_size_raises():
    with pytest.raises(AnalysisError, match="2 distinct"):
        fits.fit_nu_sigma_c([32], [0.5], [0.01])


# --- beta from the flow curve ----------------------------------------------------------------

def _flow(rng, sigma, sigma_c, beta, n_real, noise=0.03, W=5):
    rate = 0.8 * (sigma - sigma_c) ** beta
    fw = np.zeros((n_real, W, len(FLOW_FIELDS)))
    fw[:, :, 0] = 100.0
    fw[:, :, 1] = 100.0 * rate * (1 + noise * rng.standard_normal((n_real, W)))
    fw[:, :, 2] = 100.0 * sigma
    return fw


def _flow_stat(fws, sigma_c, window=Window()):
    def stat(idx):
        pts = np.array([(f[i][:, :, 2].sum() / f[i][:, :, 0].sum(), f[i][:, :, 1].sum() / f[i][:, :, 0].sum())
                        for f, i in zip(fws, idx)])
        r = fl.fit_herschel_bulkley(pts[:, 0], pts[:, 1], sigma_c, window)
        return (r["beta"],) if sigma_c is not None else (r["beta"], r["sigma_c"])
    return stat


def test_beta_given_sigma_c():
    rng = np.random.default_rng(61)
    sc, beta = 0.57, 1.5
    sig = np.array([0.6, 0.65, 0.7, 0.8, 0.9, 1.0])
    fws = [_flow(rng, s, sc, beta, 8) for s in sig]
    e = Resampler(200, CONF, 3).run("beta", _flow_stat(fws, sc), [(f"s{s}", 8) for s in sig])
    assert e.lo <= beta <= e.hi and abs(e.value - beta) < 0.05, (e.value, e.lo, e.hi)


def test_beta_and_sigma_c_free():
    rng = np.random.default_rng(62)
    sc, beta = 0.57, 1.5
    sig = np.array([0.6, 0.63, 0.67, 0.72, 0.8, 0.9, 1.0])
    fws = [_flow(rng, s, sc, beta, 8, noise=0.01) for s in sig]
    eb, es = Resampler(100, CONF, 3).run(("beta", "Sigma_c"), _flow_stat(fws, None), [(f"s{s}", 8) for s in sig])
    assert eb.lo <= beta <= eb.hi and abs(eb.value - beta) < 0.1, (eb.value, eb.lo, eb.hi)
    assert es.lo <= sc <= es.hi and abs(es.value - sc) < 0.01


def test_beta_no_point_above_sigma_c_raises():
    with pytest.raises(AnalysisError, match="Sigma > Sigma_c"):
        fl.fit_herschel_bulkley([0.5, 0.55], [0.01, 0.02], 0.6)


# --- scaling relations -----------------------------------------------------------------------

def test_scaling_relations_values():
    assert relations.tau_prediction(0.5, 1.5, 2) == pytest.approx(2 - (1 / 3) * (2 / 1.5))
    assert relations.beta_prediction(0.6, 1.1, 2) == pytest.approx(1 + 0.6 / 0.9)
    assert relations.nu_prediction(1.1, 2) == pytest.approx(1 / 0.9)


def test_derived_estimate_keeps_replicates():
    resampler = Resampler(50, 0.9, 0)
    a = resampler.run("a", lambda idx: float(np.mean(np.arange(10.0)[idx[0]])), [("f", 10)])
    p = resampler.derived("2a", lambda x: 2 * x, [a])
    assert p.value == pytest.approx(2 * a.value)
    assert p.lo == pytest.approx(2 * a.lo) and p.hi == pytest.approx(2 * a.hi)


# --- stationarity ----------------------------------------------------------------------------

def _res(sb, path="x.h5"):
    from epm_mpi.scene import scene_from_dict
    return {"path": path, "scene": scene_from_dict({"run": {"blocks": sb.shape[1]}}),
            "realisations": {"signal_blocks": sb}, "ragged": {}}


def test_stationarity_trend_is_reported_with_file_name():
    rng = np.random.default_rng(71)
    sb = _extremal_blocks(rng, 32, 1.4, 0.57, 0.0, 6, n=5000, blocks=10, trend=0.002)
    w = stationarity_warnings(_res(sb, "runs/ext_L32.h5"))
    assert w and "runs/ext_L32.h5" in w[0] and "warm-up" in w[0] and "mean stress" in w[0]


def test_stationary_signal_gives_no_warning():
    false_alarms = 0
    for seed in range(20):
        rng = np.random.default_rng([72, seed])
        sb = _extremal_blocks(rng, 32, 1.4, 0.57, 0.0, 6, n=5000, blocks=10)
        false_alarms += bool(stationarity_warnings(_res(sb)))
    assert false_alarms <= 1


def test_stationarity_with_one_block_says_not_checked():
    rng = np.random.default_rng(73)
    sb = _extremal_blocks(rng, 32, 1.4, 0.57, 0.0, 4, n=500, blocks=1)
    w = stationarity_warnings(_res(sb))
    assert w and "not checked" in w[0]


def test_collapse_without_size_dependence_is_an_error():
    # the same cut-off at both sizes: d_f -> 0, outside the search range -> no number
    rng = np.random.default_rng(46)
    H = [collapsing_histograms(rng, [100], 1.0, 1.25, n_real=1, n_per_real=20000)[0] for _ in range(2)]
    with pytest.raises(AnalysisError, match="edge of the search range"):
        col.fit_collapse([h.sum(axis=0) for h in H], S_EDGES, [16, 32], Window(1.0, None))
