"""Bootstrap coverage: over many synthetic data sets with a known answer, the 95% interval covers the truth
at the rate docs/analysis.md states ("Known limitations of the bootstrap").

The rate is itself a measurement over finitely many data sets, so each test allows three binomial standard
deviations of the documented figure and of this count combined.
"""
import math

import numpy as np
import pytest

from analysis_synth import power_samples, signal_blocks_from_samples
from epm_mpi.analysis import Resampler, Window
from epm_mpi.analysis.exponents.critical_stress import _sig_stats
from epm_mpi.analysis.methods import fits

N_SETS = 200


def _within(k, n, p_doc, n_doc):
    """k of n covered is consistent with a documented rate p_doc measured over n_doc sets (3 sigma)."""
    sd = math.sqrt(p_doc * (1 - p_doc) * (1 / n + 1 / n_doc))
    return abs(k / n - p_doc) <= 3 * sd + 1e-12


@pytest.mark.slow
def test_tau_interval_coverage_at_32_realisations():
    """docs/analysis.md: 97% at n = 32 (100 data sets of 24 000 avalanches split into n realisations)."""
    tau, n_real, per = 1.3, 32, 24_000 // 32
    w = Window(1.0, 1e4)
    covered = 0
    for s in range(N_SETS):
        rng = np.random.default_rng(1000 + s)
        samples = [power_samples(rng, per, tau) for _ in range(n_real)]
        samples = [x[x <= 1e4] for x in samples]
        e = fits.tau_samples_estimate(samples, w, Resampler(200, 0.95, s), "f")
        covered += e.lo <= tau <= e.hi
    assert _within(covered, N_SETS, 0.97, 100), covered


def _blocks(rng, L, nu, sigma_c, k, n_real, n=2000, blocks=5):
    """deltaSigma = 0.2 L^(-1/nu), <Sigma> = Sigma_c + k deltaSigma (as in test_analysis_collapse.py)."""
    std = 0.2 * L ** (-1 / nu)
    return np.stack([signal_blocks_from_samples([rng.normal(sigma_c + k * std, std, n // blocks)
                                                 for _ in range(blocks)]) for _ in range(n_real)])


@pytest.mark.slow
def test_nu_interval_coverage_at_10_realisations():
    """docs/analysis.md: the 95% interval of nu (five sizes, 10 realisations each) covers the truth in 94%
    of 200 data sets (188 of 200, binomial error 1.7%)."""
    Ls = np.array([16, 32, 64, 128, 256])
    nu, sigma_c, k = 1.4, 0.57, -1.5
    covered = 0
    for s in range(N_SETS):
        rng = np.random.default_rng(5000 + s)
        sbs = [_blocks(rng, L, nu, sigma_c, k, 10) for L in Ls]

        def stat(idx):
            st = [_sig_stats(b, i) for b, i in zip(sbs, idx)]
            return fits.fit_nu_sigma_c(Ls, [x["sigma_mean"] for x in st], [x["sigma_std"] for x in st])["nu"]
        e = Resampler(200, 0.95, s).run("nu", stat, [(f"L{L}", 10) for L in Ls])
        covered += e.lo <= nu <= e.hi
    assert _within(covered, N_SETS, 0.94, 200), covered
