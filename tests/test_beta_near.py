"""beta near Sigma_c: the flow collapse (the row) and HB on the points the size does not round off (beside),
both with the systematic interval of docs/analysis.md, on synthetic flow curves with a known beta and a
finite-size rounding gamma_dot = L^(-beta/nu) G((Sigma - Sigma_c) L^(1/nu))."""
import numpy as np
import pytest

from epm_mpi.analysis.methods import flow as fl
from epm_mpi.analysis.methods.flow_systematics import collapse_systematic, hb_systematic, scaling_x, unrounded_fit
from epm_mpi.analysis.common import Refused, Window

from analysis_synth import flow_rate

SC, BETA, NU = 0.52, 1.5, 1.2


def _points(Ls=(32, 64, 128, 256), dxs=np.geomspace(0.002, 0.1, 14), err=0.005, seed=3):
    rng = np.random.default_rng(seed)
    L, S, R = [], [], []
    for size in Ls:
        for dx in dxs:
            L.append(size)
            S.append(SC + dx)
            R.append(flow_rate(SC + dx, size, SC, BETA, NU) * np.exp(err * rng.standard_normal()))
    return np.array(L, float), np.array(S), np.array(R), np.full(len(L), err)


def test_the_row_flow_collapse_covers_beta_within_a_tenth():
    Ls, S, R, E = _points()
    w = Window(None, 0.1)
    v = fl.fit_flow_collapse(Ls, S, R, E ** 2, SC, NU, w)["beta"]
    s = collapse_systematic(Ls, S, R, E ** 2, SC, NU, w, v, noise=0.01)
    assert s.accepted, s.reason
    assert s.lo <= BETA <= s.hi
    assert s.hi - s.lo <= 0.2 and max(s.hi - BETA, BETA - s.lo) <= 0.1


def test_hb_keeps_only_unrounded_points_and_the_largest_size_when_sizes_disagree():
    Ls, S, R, E = _points()
    w = Window(None, 0.1)
    p = unrounded_fit(Ls, S, R, SC, NU, w, E)
    assert np.all(scaling_x(Ls[p["mask"]], S[p["mask"]], SC, NU) >= p["x_bound"])
    # the rounding bends the curves near Sigma_c: every size's HB fit is below beta, the pooled one too
    assert p["beta"] < BETA
    s = hb_systematic(Ls, S, R, SC, NU, w, p, noise=0.01, log_rate_err=E)
    assert s.lo <= p["beta"] <= s.hi
    # without rounding (nu -> 0: every x huge) HB on every size recovers beta
    R0 = np.array([flow_rate(s_, 1, SC, BETA, None) for s_ in S])
    p0 = unrounded_fit(Ls, S, R0, SC, NU, w, E)
    assert p0["mode"] == "every size" and p0["beta"] == pytest.approx(BETA, abs=0.01)


def test_disagreeing_sizes_fall_back_to_the_largest():
    Ls, S, R, E = _points()
    R = np.where(Ls == 128, R * (S - SC) ** 0.3, R)   # one size with another slope
    p = unrounded_fit(Ls, S, R, SC, NU, Window(None, 0.1), E, x_bound=0.5)
    assert p["mode"] == "L = 256 alone" and "disagree" in p["why"]


def test_refused_when_every_point_is_rounded():
    Ls, S, R, E = _points(dxs=np.geomspace(0.001, 0.005, 6))
    with pytest.raises(Refused, match="rounded off"):
        unrounded_fit(Ls, S, R, SC, NU, Window(None, 0.05), E)
