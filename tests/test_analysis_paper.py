"""The table measured the way the model paper measures it (issue 22): tau from the overlap of sizes, the
rho(S, L) collapse with tau fixed, beta near Sigma_c and the flow-curve collapse. Synthetic data with known
exponents (tests/analysis_synth.py); each estimator must recover them, and refuse where the issue says."""
import math

import numpy as np
import pytest

from analysis_synth import (S_EDGES, collapsing_histograms, extremal_files, fixed_stress_sizes, flow_files,
                            flow_rate, results_dict, scene)
from epm_mpi.analysis import Resampler, Window
from epm_mpi.analysis.methods import collapse as col
from epm_mpi.analysis.methods import flow as fl
from epm_mpi.analysis.methods import overlap as ov
from epm_mpi.analysis.methods.bootstrap import Estimate
from epm_mpi.analysis.common import AnalysisError, Refused
from epm_mpi.analysis.pipeline import Options, analyse
from epm_mpi.analysis.exponents.tau import tau_from_overlap
from epm_mpi.analysis.output.table import format_text, to_dict, to_markdown

CONF = 0.99  # see test_analysis_fits.py
TAU, D_F = 1.3, 1.5


@pytest.fixture(scope="module")
def three_sizes():
    """Fixed stress at one Sigma, L = 64, 128, 256: S^-1.3 from S = 1, cut-off exp(-(S / L^1.5)^2)."""
    return fixed_stress_sizes(np.random.default_rng(5), [64, 128, 256], TAU, D_F, n_real=16, n=20000)


def _overlap_rows(rep):
    return [e for e in rep.rows if e.name == "tau" and e.extra.get("from") == "overlap"]


# --- tau from the overlap of sizes ------------------------------------------------------------

def test_overlap_window_recovers_tau_with_three_sizes(three_sizes):
    rep = analyse(three_sizes, Options(), Resampler(200, CONF, 0))
    e = rep.paper["tau"]
    assert e is not None and e.extra["from"] == "overlap" and e.extra["L_pair"] == [128, 256]
    assert e.lo <= TAU <= e.hi and abs(e.value - TAU) < 0.02, (e.value, e.lo, e.hi)
    lo, hi = e.window["S"]
    # the rule: from the few-event floor (ten events) to below the cut-off of L = 128 (S_c = 1448), a
    # decade or more, and not into it: there rho(128) falls under rho(256) by more than the errors
    assert lo == pytest.approx(10.0) and 100 <= hi <= 1448, e.window
    pulls = np.array(e.extra["pulls"])
    inside = (pulls[:, 0] >= lo * (1 - 1e-9)) & (pulls[:, 1] <= hi * (1 + 1e-9))
    assert np.sum(np.abs(pulls[inside, 2]) >= 2) <= 2 and np.all(np.abs(pulls[pulls[:, 0] > 2 * 1448, 2]) > 2)
    assert "bootstrap" in e.extra["pull_errors"] and "Poisson" in e.extra["pull_errors"]
    held = e.extra["window_norm_held"]  # the window with rho normalised per avalanche only, for comparison
    assert isinstance(held, str) or held[0] >= lo
    # the scan of the window ends, beside the value: every end moved, each fit near the truth here
    assert set(e.extra["window_moved"]) == {"S_min/2", "S_min x2", "S_max/2", "S_max x2"}
    assert len(e.extra["window_scan"]) == 8 and all(abs(s["tau"] - TAU) < 0.05 for s in e.extra["window_scan"])
    assert "S_max x2: " in to_markdown(rep)
    # the pair below (64, 128) is a row of its own (for the drift with L); the single-size rule stays, named
    Ls = sorted(x.extra["L"] for x in _overlap_rows(rep))
    assert Ls == [128, 256]
    single = [x for x in rep.rows if x.name == "tau" and x.extra.get("from") == "single size"]
    assert sorted(x.extra["L"] for x in single) == [128, 256]
    # the by-exponent table puts the paper's row first
    by = [r for r in to_dict(rep)["by_exponent"] if r["exponent"] == "tau"]
    assert by[0]["role"] == "paper" and by[0]["estimate"]["value"] == e.value and by[0]["status"] == "accepted"
    assert {r["estimate"]["extra"].get("from") for r in by[1:]} >= {"single size", "overlap"}


def test_overlap_with_one_size_refuses(three_sizes):
    with pytest.raises(Refused, match="one size only.*another L at this Sigma"):
        tau_from_overlap(three_sizes[2:], Options(), Resampler(50))
    # in a fit: listed (skipped, not an error: a single-size fit stays a valid call), the single-size tau given
    rep = analyse(three_sizes[2:], Options(), Resampler(50))
    assert rep.paper["tau"] is None and not _overlap_rows(rep)
    assert any("overlap" in m and "one size only" in m for m in rep.skipped)
    assert rep.get("tau").extra["from"] == "single size"


def test_overlap_under_a_decade_refuses_naming_the_window():
    # L = 32 and 64: the cut-off of 32 (S_c = 181) makes the curves part well before S = 100
    fs = fixed_stress_sizes(np.random.default_rng(6), [32, 64], TAU, D_F, n_real=16, n=20000)
    rep = analyse(fs, Options(), Resampler(100))
    assert not _overlap_rows(rep)
    (msg,) = [m for m in rep.errors if "overlap" in m]
    assert "refused" in msg and "less than a factor 10" in msg and "--window Soverlap=LO:HI" in msg
    # the window set by hand is used as given, with its pulls reported
    given = analyse(fs, Options(windows={"Soverlap": Window(10.0, 100.0)}), Resampler(100))
    (e,) = _overlap_rows(given)
    assert e.window == {"S": [10.0, 100.0]} and "given" in e.extra["window_rule"] and e.extra["pulls"]


def test_overlap_refuses_where_a_single_size_is_far_off():
    # an exponential cut-off at S_c = L: the default single-size window [10, L] runs into it and is biased
    # by +0.2; the overlap of 128 and 256 is refused (the curves part at S ~ 40) instead of giving a number
    fs = fixed_stress_sizes(np.random.default_rng(8), [128, 256], TAU, 1.0, n_real=16, n=20000, sharpness=1.0)
    rep = analyse(fs, Options(), Resampler(50))
    assert not _overlap_rows(rep) and any("overlap" in m and "less than a factor 10" in m for m in rep.errors)
    assert rep.get("tau", "L=256").value > TAU + 0.1


def _mean_pull_z(e):
    """The mean pull in the window in units of its error, 1/sqrt(bins), if the pulls are unit Gaussians."""
    p = np.array(e.extra["pulls"])
    lo, hi = e.window["S"]
    x = p[(p[:, 0] >= lo * (1 - 1e-9)) & (p[:, 1] <= hi * (1 + 1e-9)), 2]
    return float(np.mean(x) * np.sqrt(x.size))


def test_overlap_needs_the_free_normalisation():
    # per avalanche, rho(S, L) depends on L through the cut-off (here by ~4%): with the normalisation held,
    # every pull in the window is pushed one way (the sizes "disagree" by the normalisation alone, and
    # with more avalanches would disagree everywhere); fitted, the pulls are centred (docs/analysis.md)
    fs = fixed_stress_sizes(np.random.default_rng(9), [128, 256], TAU, D_F, n_real=16, n=20000)
    from epm_mpi.analysis.exponents.tau import _size_data
    a, b = (_size_data(r) for r in fs)
    R = Resampler(100, CONF, 0)
    free = ov.tau_overlap_estimate(a, b, R)
    assert abs(free.extra["norm_ratio"] - 1) > 0.02 and free.lo <= TAU <= free.hi
    held = ov.tau_overlap_estimate(a, b, R, free_norm=False)
    assert held.extra["norm_ratio"] == 1.0
    assert abs(_mean_pull_z(free)) < 2 and abs(_mean_pull_z(held)) > 3, (_mean_pull_z(free), _mean_pull_z(held))


def test_overlap_from_histograms_only_agrees_with_raw_samples():
    fs = fixed_stress_sizes(np.random.default_rng(10), [128, 256], TAU, D_F, n_real=16, n=20000, raw=False)
    e = tau_from_overlap(fs, Options(), Resampler(100, CONF, 0))
    assert "histogram" in e.method and e.lo <= TAU <= e.hi and abs(e.value - TAU) < 0.02


def test_overlap_runs_end_on_a_systematic_departure_only():
    cand = np.ones(12, bool)
    bad = np.zeros(12, bool)
    bad[[3, 6, 7]] = True            # fluctuations: one bin, then two neighbours
    bad[9:] = True                   # the cut-off: every bin from 9 on
    assert ov._runs(cand, bad, 3) == [(0, 9)]
    assert ov._runs(cand, bad, 2) == [(0, 6), (8, 9)]
    assert ov._runs(cand, bad, 1) == [(0, 3), (4, 6), (8, 9)]
    cand[5] = False                  # a bin without enough counts ends a run too
    assert ov._runs(cand, bad, 3) == [(0, 5), (8, 9)]  # a run neither starts nor ends on a bad bin


# --- the rho(S, L) collapse with tau fixed --------------------------------------------------

def _fixed_tau(value, width=0.01, n=60):
    """An Estimate of tau with Gaussian replicates (what a fixed-stress fit hands the collapse)."""
    reps = value + width * np.random.default_rng(0).standard_normal(n)
    return Estimate("tau", value, value - 2 * width, value + 2 * width, 0.95, n, replicates=reps,
                    extra={"from": "overlap"}, source="synthetic")


def test_collapse_with_tau_fixed_recovers_df():
    # the rescaling L^(d_f tau) rho(S, L) vs S / L^d_f: with tau fixed, a wrong power of L in the rescaling
    # (e.g. L^(d_f tau + 0.3)) cannot be absorbed by tau and moves d_f and the chi2 (planted once: fails)
    rng = np.random.default_rng(47)
    Ls = [16, 32, 64, 128]
    H = collapsing_histograms(rng, Ls, 1.3, 1.25, n_real=12, n_per_real=10000)
    e = col.collapse_estimate_tau_fixed(H, S_EDGES, Ls, Resampler(60, CONF, 1), [f"L{L}" for L in Ls],
                                        _fixed_tau(1.25), window=Window(1.0, None))
    assert e.lo <= 1.3 <= e.hi and abs(e.value - 1.3) < 0.03, (e.value, e.lo, e.hi)
    assert e.extra["quality"] < 3 and e.extra["tau_fixed"] == 1.25
    # the uncertainty of tau is carried: replicate r takes tau's replicate r
    narrow = col.collapse_estimate_tau_fixed(H, S_EDGES, Ls, Resampler(60, CONF, 1), [f"L{L}" for L in Ls],
                                             _fixed_tau(1.25, width=1e-6), window=Window(1.0, None))
    assert narrow.value == pytest.approx(e.value) and narrow.hi - narrow.lo < e.hi - e.lo
    # a wrong tau makes the curves miss each other
    wrong = col.fit_collapse([h.sum(axis=0) for h in H], S_EDGES, Ls, Window(1.0, None), tau=1.45)
    assert wrong["quality"] > 3 * e.extra["quality"]


def _extremal_S(rng, Ls, d_f, tau, n_real=8, n=6000, tau_by_L=None):
    out = []
    for j, L in enumerate(Ls):
        t = tau if tau_by_L is None else tau_by_L[j]
        (h,) = collapsing_histograms(rng, [L], d_f, t, n_real, n)
        out.append(results_dict(scene("extremal", L), f"ext_L{L}.h5", realisations={"S_counts": h},
                                edges={"S": S_EDGES}))
    return out


def test_paper_df_in_a_fit_uses_the_fixed_stress_tau(three_sizes):
    ext = _extremal_S(np.random.default_rng(48), [16, 32, 64, 128], 1.3, TAU)
    rep = analyse(ext + three_sizes, Options(), Resampler(60, CONF, 0))
    e = rep.paper["d_f"]
    assert e is not None and e.extra["from"] == "collapse, tau fixed" and not e.refused
    assert e.extra["tau_fixed"] == rep.paper["tau"].value and "L=256" in e.extra["tau_from"]
    assert e.lo <= 1.3 <= e.hi and abs(e.value - 1.3) < 0.04, (e.value, e.lo, e.hi)
    assert {"S_min x2"} <= set(e.extra["window_moved"]) and any(k.startswith("tau lo") for k in e.extra["window_moved"])
    # beside it: the free collapse and the moment ratios
    froms = {x.extra.get("from") for x in rep.rows if x.name == "d_f"}
    assert {"collapse, tau fixed", "collapse", "moments k=1", "moments k=2"} <= froms
    by = [r for r in to_dict(rep)["by_exponent"] if r["exponent"] == "d_f"]
    assert by[0]["role"] == "paper" and by[0]["estimate"]["extra"]["from"] == "collapse, tau fixed"


def test_refused_collapse_with_tau_fixed_is_shown_not_used(three_sizes):
    ext = _extremal_S(np.random.default_rng(49), [16, 32, 64, 128], 1.3, TAU, n=20000,
                      tau_by_L=[1.15, 1.25, 1.35, 1.45])
    rep = analyse(ext + three_sizes, Options(), Resampler(30))
    (shown,) = [x for x in rep.rows if x.name == "d_f" and x.extra["from"] == "collapse, tau fixed (refused)"]
    assert shown.refused and shown.gof["value"] > 10 and math.isfinite(shown.value)
    assert rep.paper["d_f"] is shown and rep.get("d_f", "tau fixed") is None
    assert any("with tau fixed: refused" in m and "systematic-interval rule" in m for m in rep.errors)
    # the scaling relations use the moment ratio instead
    # (the relations at each level of the cut-off follow it, each naming its level)
    ((rel, nu_rel),) = [(rel, p) for rel, p, _ in rep.predictions if rel.startswith("nu") and "(d_f:" in rel]
    assert "moments k=2" in nu_rel.source and rel == "nu = 1/(d-d_f) (d_f: moments k=2)"
    text = format_text(rep)
    assert "d_f [collapse, tau fixed (refused)]" in text and "refused" in text


# --- beta near Sigma_c and the flow-curve collapse ------------------------------------------

SC, BETA, NU = 0.52, 1.6, 1.2
DXS = [0.003, 0.006, 0.012, 0.025, 0.05, 0.1, 0.2, 0.3]


def test_hb_near_sigma_c_recovers_beta_where_the_whole_curve_does_not():
    # Herschel-Bulkley near Sigma_c, bending far from it (local exponent beta - dx/(1 + dx)), at three sizes
    # without finite-size rounding (that is the collapse's test, below)
    rng = np.random.default_rng(61)
    ext = extremal_files(rng, [16, 32, 64, 128, 256], NU, SC)
    flows = flow_files(rng, [64, 128, 256], DXS, SC, BETA, None, noise=0.01, far=1.0)
    rep = analyse(ext + flows, Options(), Resampler(200, CONF, 0))
    # the row of beta is the flow collapse (docs/analysis.md); HB near Sigma_c over every size is beside it
    assert rep.paper["beta"].extra["from"].startswith("flow collapse")
    e = next(x for x in rep.rows if x.name == "beta" and x.extra.get("from") == "HB near Sigma_c")
    # the default window: from the width of Sigma_c's interval (nearer, Sigma - Sigma_c is not resolved)
    width = rep.get("Sigma_c").hi - rep.get("Sigma_c").lo
    assert e.window["Sigma-Sigma_c"] == [pytest.approx(width), fl.NEAR_HI] and "default" in e.extra["window_rule"]
    assert e.lo <= BETA <= e.hi and abs(e.value - BETA) < 0.06, (e.value, e.lo, e.hi)
    # 4 or 5 points per size (the one at 0.05 is in or out as Sigma_c is estimated above or below 0.52)
    assert e.extra["n"] in (12, 15) and set(e.extra["beta_per_L"]) == {"64", "128", "256"}
    # Sigma_c came from the extremal files, replicate by replicate: its interval is in beta's
    sc = rep.get("Sigma_c")
    assert sc.lo <= SC <= sc.hi and "extremal" in e.extra["sigma_c_from"]
    # the scan of the upper end shows the bend: beta falls as the window reaches far from Sigma_c
    scan = {round(s["Sigma-Sigma_c"][1], 4): s["beta"] for s in e.extra["window_scan"]}
    assert scan[0.1] < scan[0.05] < scan[0.025] + 0.02
    # the old fit at the largest L over every point misses beta
    old = next(x for x in rep.rows if x.name == "beta" and x.extra.get("from") == "HB, largest L")
    assert not old.lo <= BETA <= old.hi and old.value < BETA - 0.03
    # the scaling relation compares with the paper's beta
    from epm_mpi.analysis.output.relations import scaling_relations
    from epm_mpi.analysis.report import Exponents
    rels = scaling_relations(Exponents(beta=old, beta_near=e), 2, Options())
    assert next(r for r in rels if r.relation.startswith("beta")).measured is e


def test_points_nearer_sigma_c_than_its_interval_are_no_hb_points():
    """A fixed-stress run "at Sigma_c" (a tau run recording flow windows) is above the fitted Sigma_c when the
    extrapolation comes out a little lower: a flow point, but its log(Sigma - Sigma_c) is noise; the HB fits
    (near Sigma_c over every size, and at the largest L) leave it out by default."""
    rng = np.random.default_rng(63)
    ext = extremal_files(rng, [16, 32, 64, 128, 256], NU, SC)
    flows = flow_files(rng, [64, 128, 256], DXS, SC, BETA, None, noise=0.01, far=1.0)
    rep = analyse(ext + flows, Options(), Resampler(50, CONF, 0))
    sc = rep.get("Sigma_c")
    # at Sigma_c + 0.9 width, flowing (the rate of Sigma - Sigma_c = 0.003: a point that would pull the fit)
    at = flow_files(rng, [64, 128, 256], [0.003], sc.value + 0.9 * (sc.hi - sc.lo) - 0.003, BETA, None, noise=0.01,
                    far=1.0)
    rep2 = analyse(ext + flows + at, Options(), Resampler(50, CONF, 0))
    for name in ("HB near Sigma_c", "HB, largest L"):
        e1, e2 = (next(x for x in r.rows if x.name == "beta" and x.extra.get("from") == name) for r in (rep, rep2))
        assert e2.value == pytest.approx(e1.value, rel=1e-9), name
    near = [next(x for x in r.rows if x.name == "beta" and x.extra.get("from") == "HB near Sigma_c") for r in (rep, rep2)]
    assert near[1].extra["used"] == near[0].extra["used"]
    # and in every bootstrap replicate, where Sigma_c is resampled and would let them in now and then
    for e in near:
        assert e.lo <= BETA <= e.hi and e.hi - e.lo < 0.3, (e.lo, e.hi)
    e1, e2 = (next(x for x in r.rows if x.name == "beta" and x.extra.get("from") == "HB, largest L") for r in (rep, rep2))
    assert e2.hi - e2.lo < 2 * (e1.hi - e1.lo), ((e1.lo, e1.hi), (e2.lo, e2.hi))
    # the points are there, as flow points
    assert len(rep2.data["flow"]) == len(rep.data["flow"]) + 3


def test_hb_near_refuses_a_default_window_without_points():
    rng = np.random.default_rng(62)
    ext = extremal_files(rng, [16, 32, 64], NU, SC)
    flows = flow_files(rng, [64], [0.1, 0.2, 0.3], SC, BETA, NU)
    rep = analyse(ext + flows, Options(), Resampler(50))
    assert not any(x.name == "beta" and x.extra.get("from") == "HB near Sigma_c" for x in rep.rows)
    assert any(m.startswith("beta near Sigma_c: refused") and "--window flownear=:HI" in m for m in rep.errors)
    wide = analyse(ext + flows, Options(windows={"flownear": Window(None, 0.5)}), Resampler(50))
    hb = next(x for x in wide.rows if x.name == "beta" and x.extra.get("from") == "HB near Sigma_c")
    assert "given" in hb.extra["window_rule"]


def test_flow_collapse_recovers_beta_with_nu_and_sigma_c_from_extremal():
    # finite-size rounding near Sigma_c (gamma_dot L^(beta/nu) = G((Sigma - Sigma_c) L^(1/nu))): the
    # collapse with nu and Sigma_c from the extremal signal recovers beta; nu and Sigma_c are recovered there
    rng = np.random.default_rng(63)
    ext = extremal_files(rng, [16, 32, 64, 128, 256], NU, SC)
    flows = flow_files(rng, [64, 128, 256], DXS[:6], SC, BETA, NU, noise=0.02)
    rep = analyse(ext + flows, Options(), Resampler(100, CONF, 0))
    nu, sc = rep.get("nu"), rep.get("Sigma_c")
    assert nu.lo <= NU <= nu.hi and sc.lo <= SC <= sc.hi
    (c,) = [x for x in rep.rows if x.name == "beta" and x.extra.get("from") == "flow collapse"]
    assert c.lo <= BETA <= c.hi and abs(c.value - BETA) < 0.1 and c.extra["quality"] < 3, (c.value, c.lo, c.hi)
    # nu's interval is carried: beta refitted at its ends is reported, and lies inside beta's interval
    moved = c.extra["window_moved"]
    assert {k.split(" =")[0] for k in moved} == {"nu lo", "nu hi", "Sigma_c lo", "Sigma_c hi"}
    assert all(c.lo <= v <= c.hi for k, v in moved.items() if k.startswith("nu"))
    # where rounding matters the near-Sigma_c fit says so: (Sigma - Sigma_c) L^(1/nu) of order 1
    assert rep.paper["beta"] is c   # the row of beta
    near = next(x for x in rep.rows if x.name == "beta" and x.extra.get("from") == "HB near Sigma_c")
    assert near.extra["x_min"] < 1
    assert any(w.startswith("beta near Sigma_c: its window reaches") for w in rep.warnings)


def test_flow_collapse_fits_beta_nu_and_sigma_c_together():
    rng = np.random.default_rng(64)
    Ls, sig, rate = [], [], []
    for L in (64, 128, 256):
        for dx in DXS[:6]:
            Ls.append(L)
            sig.append(SC + dx)
            rate.append(flow_rate(SC + dx, L, SC, BETA, NU) * (1 + 0.01 * rng.standard_normal()))
    var = np.full(len(Ls), 0.01 ** 2)
    free = fl.fit_flow_collapse(Ls, sig, rate, var, None, None)
    assert abs(free["beta"] - BETA) < 0.1 and abs(free["nu"] - NU) < 0.1 and abs(free["sigma_c"] - SC) < 0.003
    fixed = fl.fit_flow_collapse(Ls, sig, rate, var, SC, NU)
    assert abs(fixed["beta"] - BETA) < 0.05 and fixed["quality"] < 3
    # one size: nothing to collapse
    with pytest.raises(AnalysisError, match="one size"):
        fl.fit_flow_collapse([64] * 6, sig[:6], rate[:6], var[:6], SC, NU)


def test_flow_collapse_quality_is_the_size_collapse_in_flow_variables():
    # gamma_dot L^(beta/nu) vs dx L^(1/nu) is L^(d_f tau) rho vs S / L^d_f with d_f = -1/nu, tau = -beta;
    # checked against the rescaled curves compared directly (linear interpolation; the default is PCHIP)
    rng = np.random.default_rng(65)
    Ls = np.repeat([64.0, 256.0], 5)
    sig = SC + np.tile([0.005, 0.01, 0.02, 0.04, 0.08], 2)
    rate = flow_rate(sig, Ls, SC, BETA, NU) * (1 + 0.02 * rng.standard_normal(10))
    var = np.full(10, 0.02 ** 2)
    curves, kept = fl.flow_curves(Ls, sig, rate, var, SC, interp="linear")
    q = fl.flow_collapse_quality(curves, np.log(kept), BETA, NU)
    X = np.log(sig - SC) + np.log(Ls) / NU
    Y = np.log(rate) + BETA / NU * np.log(Ls)
    tot, n = 0.0, 0
    for i, j in ((0, 1), (1, 0)):
        mi, mj = Ls == kept[i], Ls == kept[j]
        m = (X[mj] >= X[mi].min()) & (X[mj] <= X[mi].max())
        tot += np.sum((Y[mj][m] - np.interp(X[mj][m], X[mi], Y[mi])) ** 2 / (2 * 0.02 ** 2))
        n += m.sum()
    assert q == pytest.approx(tot / n)


def test_paired_replicates_carry_an_input_through():
    r = Resampler(50, 0.9, 0)
    a = r.run("a", lambda idx: float(np.mean(np.arange(10.0)[idx[0]])), [("f", 10)])
    b = r.run("b", lambda idx, av: 3 * av + 0 * len(idx[0]), [("g", 5)], paired=[a])
    assert b.value == pytest.approx(3 * a.value) and np.allclose(b.replicates, 3 * a.replicates)
    a.replicates[:5] = np.nan  # a failed input replicate is a failed replicate here
    assert r.run("c", lambda idx, av: av, [("g", 5)], paired=[a]).n_failed == 5


def test_the_new_windows_are_command_line_windows():
    from epm_mpi.analysis import main
    p = main._Parser(prog="fit")
    main._common(p)
    args = p.parse_args(["x.h5", "--window", "Soverlap=10:200", "--window", "flownear=:0.08",
                         "--window", "flowcollapse=0.004:0.06"])
    opt, _ = main._setup(args)
    assert opt.windows == {"Soverlap": Window(10.0, 200.0), "flownear": Window(None, 0.08),
                           "flowcollapse": Window(0.004, 0.06)}


def test_theta_of_the_paper_is_p_of_x_at_the_largest_L_and_the_sigma_nearest_sigma_c():
    from epm_mpi.analysis.report import Exponents, Options
    from epm_mpi.analysis.exponents.theta import pick_theta
    th = lambda v, L, s, form: Estimate("theta", v, v - .01, v + .01, .95, 10,  # noqa: E731
                                        extra={"L": L, "sigma": s, "form": form, "from": "px"})
    px = [th(0.60, 256, 0.50, "offset"), th(0.63, 256, 0.5219, "power"), th(0.64, 256, 0.5219, "offset"),
          th(0.70, 128, 0.5219, "offset")]
    sc = Estimate("Sigma_c", 0.5219, 0.5218, 0.5220, .95, 10)
    assert pick_theta(Exponents(theta_px=px, sigma_c=sc), Options(theta_from="px")).value == 0.64
    # without a Sigma_c: the largest Sigma at the largest L
    assert pick_theta(Exponents(theta_px=px), Options(theta_from="px")).value == 0.64
