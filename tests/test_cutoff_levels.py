"""d_f read at every level of the cut-off, and the test of one-parameter scaling (issue 36): a synthetic
rho(S, L) = S^-tau exp(-(S / L^d_f)^a) whose cut-off (a) keeps its shape (a fixed) and (b) widens with L
(a falling with L). In (a) every level recovers d_f and the shape test passes; in (b) it flags the drift,
with the slope the known shape predicts, and the rule widens the row's interval over the levels."""
from __future__ import annotations

import math

import numpy as np
import pytest

from analysis_synth import S_EDGES, power_samples, results_dict, scene
from epm_mpi.analysis.common import MICROSCOPIC
from epm_mpi.analysis.exponents import cutoff
from epm_mpi.analysis.methods import levels as lv
from epm_mpi.analysis.methods.bootstrap import Estimate, Resampler
from epm_mpi.analysis.output.relations import scaling_relations
from epm_mpi.analysis.report import Exponents, Options
from epm_mpi.observables import bin_counts

D_F, TAU = 1.5, 1.3
LS = [16, 32, 64, 128]
N_RES = 100


def fixed(L):
    return 2.0


def widening(L):
    return 2.0 * (16 / L) ** 0.5


def _files(sharpness, seed=3, n_real=8, n=20000):
    rng = np.random.default_rng(seed)
    out = []
    for L in LS:
        H = np.stack([bin_counts(power_samples(rng, n, TAU, 1.0, L ** D_F, sharpness(L)), S_EDGES)
                      for _ in range(n_real)])
        out.append(results_dict(scene("extremal", L), f"ext_L{L}.h5", realisations={"S_counts": H},
                                edges={"S": S_EDGES}))
    return out


def _tau():
    return Estimate("tau", TAU, TAU - 0.01, TAU + 0.01, 0.95, N_RES, replicates=np.full(N_RES, TAU))


def _levels(sharpness):
    return cutoff.levels_by_axis(_files(sharpness), cutoff.SIZE_AXIS, _tau(), Options(), Resampler(N_RES, seed=1))


def _expected_shape_slope(sharpness) -> float:
    """The slope against log L of log(S_0.01 / S_0.5) (the width the issue asks tested, stated here, not read
    from the module) of the synthetic curve C exp(-(S/s_c)^a), its peak read at the lower end S = 10 (the
    curve falls from there)."""
    far, near = 0.01, 0.5

    def log_s(q, L):
        a, sc = sharpness(L), L ** D_F
        return math.log(sc) + math.log((MICROSCOPIC / sc) ** a - math.log(q)) / a
    w = [log_s(far, L) - log_s(near, L) for L in LS]
    return float(np.polyfit(np.log(LS), w, 1)[0])


@pytest.fixture(scope="module")
def fixed_shape():
    return _levels(fixed)


@pytest.fixture(scope="module")
def widening_shape():
    return _levels(widening)


def test_a_fixed_shape_gives_d_f_at_every_level(fixed_shape):
    est, shape = fixed_shape
    assert set(est) == set(lv.LEVELS) | set(lv.BANDS)
    for key, e in est.items():
        assert abs(e.value - D_F) < 0.04, (key, e.value, e.lo, e.hi)
        assert e.lo <= e.value <= e.hi and len(e.extra["by_pair"]) == len(LS) - 1
    assert not shape["drifts"], shape
    assert shape["slope_ci"][0] <= 0 <= shape["slope_ci"][1]
    assert abs(shape["slope"] - _expected_shape_slope(fixed)) < 0.05


def test_a_widening_cut_off_is_flagged_with_the_slope_of_its_shape(widening_shape):
    est, shape = widening_shape
    assert shape["drifts"], shape
    want = _expected_shape_slope(widening)
    assert want > 0.5
    # the width tested is the far level over the near one: its drift is the one the synthetic shape has
    assert abs(shape["slope"] - want) < 0.1, (shape["slope"], want, shape["width"])
    assert shape["width"] == "S_0.01 / S_1/2"
    # the levels spread: the far tail reads a larger d_f than the shoulder
    assert est["0.01"].value - est["1/2"].value > 0.5
    assert est["far tail"].value > est["shoulder"].value + 0.4


def _row(value):
    e = Estimate("d_f", value, value - 0.02, value + 0.02, 0.95, N_RES, replicates=np.full(N_RES, value))
    e.extra["from"] = "collapse, tau fixed"
    return e


def test_the_rule_widens_the_row_over_the_levels_only_when_the_shape_drifts(fixed_shape, widening_shape):
    for (est, shape), drifts in ((fixed_shape, False), (widening_shape, True)):
        rows = list(est.values())
        row = _row(est["1/2"].value)
        cutoff.apply_levels(row, rows, shape, cutoff.SIZE_AXIS)
        assert set(row.extra["levels"]) == set(est) and row.extra["shape_test"] is shape
        assert "nearest the 1/2 estimate" in row.extra["level_read"] and "by eye" in row.extra["level_read"]
        if drifts:
            assert row.extra["status"].startswith("the cut-off changes shape with L: d_f depends on the level read")
            assert all(row.lo <= e.value <= row.hi for e in rows)
            assert row.extra["ci_before_levels"] == [est["1/2"].value - 0.02, est["1/2"].value + 0.02]
        else:
            assert "status" not in row.extra and row.hi - row.lo == pytest.approx(0.04)


def test_the_relations_are_computed_at_every_level(widening_shape):
    est, _ = widening_shape
    exps = Exponents(d_f=_row(1.2))
    exps.cutoff_levels["d_f"] = list(est.values())
    rels = scaling_relations(exps, 2, Options())
    nu = [r for r in rels if r.predicted == "nu (predicted)"]
    assert nu[0].relation == "nu = 1/(d-d_f) (d_f: collapse, tau fixed)"
    assert {r.relation for r in nu[1:]} == {f"nu = 1/(d-d_f) (d_f at level {k})" for k in est}
    assert len([r for r in rels if r.predicted == "tau (predicted)"]) == 1 + len(est)
