"""theta the paper's way: the line through log P(x) against log x, on the rule's window, error from the fit."""
import numpy as np
import pytest

from epm_mpi.analysis.exponents.theta import FORM, loglog_window, theta_loglog_estimate
from epm_mpi.analysis.methods import fits
from epm_mpi.analysis.methods.bootstrap import Resampler
from epm_mpi.analysis.common import Refused, Window
from epm_mpi.analysis.methods.fits import fit_px_loglog

from analysis_synth import X_EDGES

N = 256 * 256


def plateau_masses(theta, x0, edges):
    """Bin masses of the density ∝ x0^theta below x0 and x^theta above, on [0, 1] (a sharp plateau, not
    P0 + c x^theta), with the underflow and overflow entries."""
    def cdf(x):
        x = np.clip(x, 0.0, 1.0)
        return np.where(x < x0, x0 ** theta * x, x0 ** (theta + 1) + (x ** (theta + 1) - x0 ** (theta + 1)) / (theta + 1))
    F = cdf(np.asarray(edges, float))
    m = np.concatenate([[F[0]], np.diff(F), [cdf(1.0) - F[-1]]])
    return m / m.sum()


def _counts(rng, theta, x0, n_real=12, n=2e7):
    """Per-realisation histograms with Poisson counts (n expected per realisation): P(x) of a finite lattice
    is measured on many configurations, so its small-x bins are well filled."""
    m = plateau_masses(theta, x0, X_EDGES)
    return rng.poisson(n * m, size=(n_real, m.size)).astype(float)


def test_plain_power_law_slope_and_error():
    rng = np.random.default_rng(1)
    c = _counts(rng, 0.6, 0.0)
    f = fit_px_loglog(c.sum(axis=0), X_EDGES, Window(1e-3, 0.1))
    assert f["theta"] == pytest.approx(0.6, abs=4 * f["se"] + 0.01)
    assert 0 < f["se"] < 0.05


@pytest.mark.parametrize("theta, x0", [(0.4, 3e-4), (0.6, 1e-3)])
def test_the_row_is_the_power_form_above_the_plateau(theta, x0):
    rng = np.random.default_rng(7)
    c = _counts(rng, theta, x0)
    res = Resampler(n_resamples=60, seed=3)
    e = theta_loglog_estimate(c, X_EDGES, N, res, "synthetic")
    assert e.extra["form"] == FORM
    assert e.lo <= theta <= e.hi, (e.value, e.lo, e.hi)
    assert e.hi - e.lo < 0.02
    assert e.window["x"][0] > x0          # the rule keeps the plateau out of the line
    assert e.window["x"][1] == pytest.approx(0.1)
    # the two forms differ here: the offset form P0 + c x^theta misreads the sharp plateau (too steep)
    off = fits.fit_px_offset(c.sum(axis=0), X_EDGES, Window(1.0 / N, 0.1))["theta"]
    assert off - theta > 0.01
    assert abs(e.value - theta) < 0.25 * (off - theta)
    assert e.extra["bootstrap_ci"][0] < e.value < e.extra["bootstrap_ci"][1]


def test_refused_when_the_plateau_reaches_the_top_of_the_window():
    rng = np.random.default_rng(2)
    c = _counts(rng, 0.6, 0.02, n_real=4)
    with pytest.raises(Refused, match="plateau"):
        loglog_window(c.sum(axis=0), X_EDGES, N)


def test_the_paper_row_of_analyse_is_the_line_not_the_offset_form():
    from analysis_synth import results_dict, scene
    from epm_mpi.analysis.pipeline import analyse
    from epm_mpi.analysis.report import Options
    rng = np.random.default_rng(11)
    files = [results_dict(scene("fixed_stress", L, sigma=0.52), f"fs_L{L}.h5",
                          realisations={"px_counts": _counts(rng, 0.6, x0)}, edges={"x": X_EDGES})
             for L, x0 in ((128, 3e-3), (256, 1e-3))]
    rep = analyse(files, Options(), Resampler(n_resamples=30, seed=1))
    e = rep.paper["theta"]
    assert e is not None and e.extra["form"] == FORM and e.extra["L"] == 256
    assert e.lo <= 0.6 <= e.hi
    off = next(x for x in rep.rows if x.name == "theta" and x.extra.get("form") == "offset" and x.extra["L"] == 256)
    assert off.value - 0.6 > 0.01 and not off.lo <= 0.6 <= off.hi   # the forms differ; the row is the line
