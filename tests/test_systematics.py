"""The systematic interval of a collapse: the spread over size subsets and the window scan (docs/analysis.md).

Synthetic rho(S, L) = S^-tau exp(-S / S_c(L)) with S_c = L^d_f (1 + a L^-omega): the rule's interval must
cover the true d_f, and with the correction removed (a = 0) it must shrink. Houdayer-Hartmann's S_min + 1
range is computed beside: with the correction it misses the true d_f (why it is not the rule).
"""
import numpy as np
import pytest

from epm_mpi.analysis.common import Window
from epm_mpi.analysis.methods import collapse as col
from epm_mpi.analysis.methods.systematics import (Systematic, collapse_quality_interval, collapse_systematic,
                                          systematic_interval)

from analysis_synth import S_EDGES

D_F, TAU, OMEGA = 1.1, 1.3, 1.0
LS = (16, 32, 64, 128, 256)


def _hist(rng, L, a, n=2e7):
    """Poisson counts of n avalanches: S^-tau exp(-S/S_c) for S >= 1, normalised to the pure power law (the
    mass the cut-off removes goes to the underflow, so the small-S part is L-independent)."""
    sc = L ** D_F * (1 + a * L ** -OMEGA)
    e = S_EDGES
    mass = np.zeros(e.size - 1)
    for k in range(e.size - 1):
        lo, hi = max(e[k], 1.0), e[k + 1]
        if hi <= lo:
            continue
        s = np.geomspace(lo, hi, 40)
        mass[k] = np.trapezoid(s ** -TAU * np.exp(-s / sc), s) * (TAU - 1)
    m = np.concatenate([[max(0.0, 1 - mass.sum())], mass, [0.0]])
    return rng.poisson(n * m).astype(float)


def _data(a, seed=5):
    rng = np.random.default_rng(seed)
    return {L: _hist(rng, L, a) for L in LS}, {L: S_EDGES for L in LS}


W = Window(10.0, None)


def _row(h, e):
    return col.fit_collapse([h[L] for L in LS], [e[L] for L in LS], list(LS), W, tau=TAU)["exponent"]


def test_the_interval_covers_d_f_with_a_correction_and_shrinks_without():
    h, e = _data(a=3.0)
    v = _row(h, e)
    s = collapse_systematic(h, e, W, v, noise=0.005, tau=TAU)
    assert s.accepted, s.reason
    assert s.lo <= D_F <= s.hi, (s.lo, s.hi, s.pairs)
    pairs = [p[2] for p in s.pairs]
    assert abs(pairs[-1] - D_F) < abs(pairs[0] - D_F)          # the pairs approach d_f
    hh = collapse_quality_interval(h, e, W, v, tau=TAU)
    assert not hh[0] <= D_F <= hh[1]                           # the S_min + 1 range misses it
    h0, e0 = _data(a=0.0)
    s0 = collapse_systematic(h0, e0, W, _row(h0, e0), noise=0.005, tau=TAU)
    assert s0.accepted, s0.reason
    assert s0.lo <= D_F <= s0.hi
    assert (s0.hi - s0.lo) < 0.5 * (s.hi - s.lo)


def _fake(values):
    """A fit returning a given value per subset of sizes."""
    return lambda sizes, key: values.get(sizes, values.get("scan")) if key is None else values["scan"]


def test_refused_when_the_pairs_do_not_converge():
    v = {(8, 16): 1.0, (16, 32): 1.02, (32, 64): 1.1, (8, 16, 32, 64): 1.05, (16, 32, 64): 1.06,
         (8, 16, 32): 1.01, "scan": 1.05}
    s = systematic_interval(_fake(v), [8, 16, 32, 64], 1.05, noise=0.01, scan={"x2": 2})
    assert not s.accepted and "do not converge" in s.reason
    assert s.lo == pytest.approx(1.0) and s.hi == pytest.approx(1.18)   # the last step extends it


def test_refused_when_the_full_set_lies_outside_its_pairs():
    v = {(8, 16): 1.0, (16, 32): 1.02, (32, 64): 1.03, (8, 16, 32, 64): 1.2, "scan": 1.2}
    s = systematic_interval(_fake(v), [8, 16, 32, 64], 1.2, noise=0.01)
    assert not s.accepted and "outside the range of its pairs" in s.reason


def test_two_sizes_are_refused_with_the_scan_stated():
    v = {(8, 16): 1.0, "scan": 1.04}
    s = systematic_interval(_fake(v), [8, 16], 1.0, noise=0.01, scan={"lo x2": 2})
    assert isinstance(s, Systematic) and not s.accepted and "add a size" in s.reason
    assert (s.lo, s.hi) == (1.0, 1.04)


def test_three_sizes_convergence_untested_but_accepted():
    v = {(8, 16): 1.0, (16, 32): 1.02, "scan": 1.01}
    s = systematic_interval(_fake(v), [8, 16, 32], 1.01, noise=0.01, scan={"a": 1})
    assert s.accepted and "untested" in s.reason
    assert s.hi == pytest.approx(1.04)
