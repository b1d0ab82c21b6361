"""The defaults of `fit` give a defensible number or refuse it (issue 13): synthetic data with known answers.

Each test plants the fault the default guards against (a one-event regime that does not scale, points that
miss their fit, curves that do not collapse) and checks the default reports the truth, widens or refuses."""
import math

import numpy as np
import pytest

from analysis_synth import S_EDGES, collapsing_histograms, power_samples, results_dict, scene
from epm_mpi.analysis import Resampler, Window
from epm_mpi.analysis.methods import fits, moments
from epm_mpi.analysis.common import MICROSCOPIC
from epm_mpi.analysis.pipeline import Options, analyse
from epm_mpi.analysis.output.table import to_dict, to_markdown
from epm_mpi.observables import bin_counts

CONF = 0.99
TAU = 1.3


def _fixed_stress(rng, L, n_real=16, n=3000, micro=0.4):
    """aval_S: a power law S^-1.3 from S = 3 on, plus a one-event spike (S in [1, 1.5]) holding a fraction
    ``micro`` of the avalanches: the regime the default lower end of the tau window must leave out."""
    per = []
    for _ in range(n_real):
        x = power_samples(rng, n, TAU, s_min=3.0)
        spike = rng.uniform(1.0, 1.5, int(micro * n))
        per.append(np.concatenate([x, spike]))
    return results_dict(scene("fixed_stress", L, sigma=0.5), f"fs_L{L}.h5", ragged={"aval_S": per})


def test_tau_default_window_leaves_out_the_one_event_regime():
    r = _fixed_stress(np.random.default_rng(0), 200)
    resampler = Resampler(100, CONF, 0)
    rep = analyse([r], Options(), resampler)
    e = rep.get("tau")
    assert e.window == {"S": [MICROSCOPIC, 200.0]} and MICROSCOPIC == 10.0
    assert e.lo <= TAU <= e.hi and abs(e.value - TAU) < 0.05, (e.value, e.lo, e.hi)
    # the same data fitted from S = 1 (the old default) miss the truth far outside their interval
    old = analyse([r], Options(windows={"S": Window(1.0, None)}), resampler).get("tau")
    assert not old.lo <= TAU <= old.hi and abs(old.value - TAU) > 0.04
    # what moving the window changes: tau at S_min/2 and 2 S_min, the same fits done independently
    allx = np.concatenate(r["ragged"]["aval_S"])
    assert e.extra["window_moved"]["S_min/2"] == pytest.approx(fits.fit_tau_samples(allx, 5.0, 200.0), abs=1e-9)
    assert e.extra["window_moved"]["S_min x2"] == pytest.approx(fits.fit_tau_samples(allx, 20.0, 200.0), abs=1e-9)
    md = to_markdown(rep)
    assert "S_min/2: " in md and "S_min x2: " in md


def test_tau_refused_when_the_default_window_spans_less_than_a_decade():
    r = _fixed_stress(np.random.default_rng(2), 64, n_real=4, n=500)
    rep = analyse([r], Options(), Resampler(20))
    assert rep.get("tau") is None
    (msg,) = [m for m in rep.errors if "tau" in m]
    assert "refused" in msg and "--window S=LO:HI" in msg and "[10, 64]" in msg
    # a window the user sets is the user's: fitted
    assert analyse([r], Options(windows={"S": Window(3.0, None)}), Resampler(20)).get("tau") is not None


def _extremal_signal(Ls, curvature, n_real=12, seed=0):
    from analysis_synth import signal_blocks_from_samples
    rng = np.random.default_rng(seed)
    out = []
    for L in Ls:
        std = 0.2 * L ** (-1 / 1.4) * (1 + curvature * 8.0 / L)
        sb = np.stack([signal_blocks_from_samples([rng.normal(0.57 - 1.5 * std, std, 2000) for _ in range(5)],
                                                  [rng.exponential(0.3 * L ** -1.25, 2000) for _ in range(5)])
                       for _ in range(n_real)])
        out.append(results_dict(scene("extremal", L), f"syn_L{L}.h5", realisations={"signal_blocks": sb}))
    return out


def test_fits_against_L_widen_their_interval_by_the_scale_factor():
    Ls = [8, 16, 32, 64]
    clean = analyse(_extremal_signal(Ls, 0.0), Options(), Resampler(50))
    bent = analyse(_extremal_signal(Ls, 1.0), Options(), Resampler(50))
    nu_c, nu_b = clean.get("nu"), bent.get("nu")
    assert nu_c.gof["statistic"] == "chi2/dof" and nu_c.gof["value"] < 4 and nu_c.gof["scale"] < 2
    c = nu_b.gof["value"]
    assert c > 20 and nu_b.gof["scale"] == pytest.approx(math.sqrt(c))
    lo0, hi0 = nu_b.gof["ci_unscaled"]
    assert nu_b.hi - nu_b.lo == pytest.approx(math.sqrt(c) * (hi0 - lo0))
    assert nu_b.lo < lo0 and nu_b.hi > hi0
    for name in ("nu", "Sigma_c", "theta"):  # every fit against L carries its goodness of fit
        assert bent.get(name).gof["value"] is not None
    row = [x for x in to_dict(bent)["estimates"] if x["name"] == "nu"][0]
    assert row["ci"] == [nu_b.lo, nu_b.hi] and row["gof"]["scale"] > 4
    assert "CI widened x" in to_markdown(bent)
    # two sizes: no degree of freedom to test, said so, nothing widened
    two = analyse(_extremal_signal([16, 32], 1.0), Options(), Resampler(30)).get("nu")
    assert two.gof["value"] is None and two.gof["scale"] == 1.0


def _collapse_files(rng, Ls, d_f=1.3, tau=1.25, n_real=8, n=6000, micro=0.0, tau_by_L=None):
    """Extremal files with S_counts that collapse exactly for S >= 1 (``collapsing_histograms``), optionally
    with a one-event excess (S in [1, 3]) of ``micro`` times each histogram's total, which does not scale,
    or with a tau that depends on L (``tau_by_L``), so that nothing collapses."""
    out = []
    for j, L in enumerate(Ls):
        t = tau if tau_by_L is None else tau_by_L[j]
        (h,) = collapsing_histograms(rng, [L], d_f, t, n_real, n)
        if micro:
            k = np.flatnonzero((S_EDGES[:-1] >= 1.0) & (S_EDGES[1:] <= 3.0 * (1 + 1e-9)))
            h[:, 1 + k] += np.round(micro * h.sum(axis=1, keepdims=True) / k.size).astype(h.dtype)
        out.append(results_dict(scene("extremal", L), f"ext_L{L}.h5", realisations={"S_counts": h},
                                edges={"S": S_EDGES}))
    return out


def test_collapse_default_window_leaves_out_the_one_event_regime():
    Ls = [16, 32, 64, 128]
    files = _collapse_files(np.random.default_rng(3), Ls, micro=1.0)
    rep = analyse(files, Options(), Resampler(20, CONF, 0))
    e = [x for x in rep.rows if x.name == "d_f" and x.extra.get("from") == "collapse"][0]
    assert e.window["S"] == [MICROSCOPIC, None]
    # within the ~1% low bias of the linear interpolation (docs/analysis.md), and within errors
    assert abs(e.value - 1.3) < 0.03 and e.gof["statistic"] == "chi2/pt" and e.gof["value"] < 3, e
    assert "S_min x2" in e.extra["window_moved"]
    # from S = 1 the one-event excess wrecks the collapse: refused, naming the window
    old = analyse(files, Options(windows={"Scollapse": Window(1.0, None)}), Resampler(20, CONF, 0))
    assert not any(x.name == "d_f" and x.extra.get("from") == "collapse" for x in old.rows)
    assert any("refused" in m and "--window Scollapse=1:" in m for m in old.errors)


def test_collapse_that_does_not_collapse_is_refused_and_moments_reported():
    Ls = [16, 32, 64, 128]
    files = _collapse_files(np.random.default_rng(4), Ls, n=20000, tau_by_L=[1.15, 1.25, 1.35, 1.45])
    rep = analyse(files, Options(), Resampler(20))
    assert not any(x.extra.get("from") == "collapse" for x in rep.rows)
    (msg,) = [m for m in rep.errors if "rho(S, L)" in m]
    assert "refused" in msg and "--window Scollapse=10:" in msg and "--window L=32:" in msg
    assert "moment ratios" in msg
    # the refused collapse is shown, marked, with its value and chi2, and is not what d_f means elsewhere
    assert {x.extra["from"] for x in rep.rows if x.name == "d_f"} == {"collapse (refused)", "moments k=1",
                                                                       "moments k=2", "moments k=3", "moments k=4"}
    (shown,) = [x for x in rep.rows if x.name == "d_f" and x.refused]
    assert shown.gof["statistic"] == "chi2/pt" and shown.gof["value"] > 10
    # refused by the systematic-interval rule (the sizes do not agree), not by its chi2 alone
    assert "systematic-interval rule" in shown.extra["refused"] and "systematic" in shown.extra
    assert rep.get("d_f").extra["from"] == "moments k=1" and rep.get("d_f", include_refused=True) is shown
    assert "d_f [collapse (refused)]" in to_markdown(rep)
    assert [r["status"] for r in to_dict(rep)["by_exponent"] if r["estimate"] and r["estimate"]["extra"].get(
        "from") == "collapse (refused)"] == ["refused", "refused"]  # d_f and tau (collapse)
    # a given --max-collapse-chi2 refuses a collapse the rule accepts, naming the option; the bootstrap
    # interval is widened by sqrt(chi2/pt) (kept beside the systematic interval)
    good = _collapse_files(np.random.default_rng(3), Ls)
    acc = analyse(good, Options(), Resampler(20))
    e = [x for x in acc.rows if x.name == "d_f" and x.extra.get("from") == "collapse"][0]
    q = e.extra["quality"]
    assert e.gof["scale"] == pytest.approx(max(1.0, math.sqrt(q))) and e.extra["systematic"]["accepted"]
    assert e.lo <= e.extra["bootstrap_ci_unscaled"][0] and e.hi >= e.extra["bootstrap_ci_unscaled"][1]
    strict = analyse(good, Options(max_collapse_chi2=q / 2), Resampler(20))
    assert any("refused" in m and "--max-collapse-chi2" in m for m in strict.errors)


def test_moment_ratios_recover_df():
    Ls = [16, 32, 64, 128]
    rng = np.random.default_rng(5)
    H = collapsing_histograms(rng, Ls, 1.3, 1.25, n_real=12, n_per_real=6000)
    sums = [moments.moment_sums_from_counts(h, S_EDGES) for h in H]
    for k in (1, 2):
        e = moments.moment_ratio_estimate(sums, Ls, k, Resampler(100, CONF, 0), [f"L{L}" for L in Ls])
        assert e.lo <= 1.3 <= e.hi and abs(e.value - 1.3) < 0.06, (k, e.value, e.lo, e.hi)
        assert e.gof["value"] < 6  # the bin-centre approximation keeps the line within its errors
    # histogram bin centres against the raw samples they were binned from
    x = [power_samples(rng, 4000, 1.25, 1.0, L ** 1.3) for L in Ls]
    raw = [moments.moment_sums_from_samples([s]) for s in x]
    binned = [moments.moment_sums_from_counts(bin_counts(s, S_EDGES)[None, :], S_EDGES) for s in x]
    slope = lambda s: np.polyfit(np.log(Ls), [np.log(a[0, 3] / a[0, 2]) for a in s], 1)[0]  # noqa: E731
    assert slope(binned) == pytest.approx(slope(raw), abs=0.03)


def test_collapse_and_moments_disagreeing_is_warned():
    Ls = [16, 32, 64, 128]
    rng = np.random.default_rng(6)
    files = _collapse_files(rng, Ls, n_real=8)
    agree = analyse(files, Options(), Resampler(10))
    assert not any("disagree" in w for w in agree.warnings)
    # raw samples recorded beside the histograms are used for the moments; here they scale as L^1.8
    for f, L in zip(files, Ls):
        f["ragged"]["aval_S"] = [power_samples(rng, 3000, 1.25, 1.0, L ** 1.8) for _ in range(8)]
    rep = analyse(files, Options(), Resampler(10))
    m = [x for x in rep.rows if x.name == "d_f" and x.extra.get("from") == "moments k=2"][0]
    assert "aval_S" in m.source and abs(m.value - 1.8) < 0.15
    assert any(w.startswith("d_f: the rho(S, L) collapse") and "disagree" in w for w in rep.warnings)


def test_z_rows_say_which_duration_they_use():
    Ls = [16, 32, 64]
    rng = np.random.default_rng(7)
    H = collapsing_histograms(rng, Ls, 0.8, 1.4, n_real=6, n_per_real=3000)
    files = [results_dict(scene("extremal", L), f"e{L}", realisations={"T_counts": h, "T_onset_counts": h},
                          edges={"T": S_EDGES}) for L, h in zip(Ls, H)]
    rep = analyse(files, Options(), Resampler(10))
    zs = [x for x in rep.rows if x.name == "z"]
    assert zs and all("T_onset_counts: T from the onset (load) to the last yield" in x.source for x in zs)
    del files[0]["realisations"]["T_onset_counts"]  # one older file: every size falls back to T_counts
    zs = [x for x in analyse(files, Options(), Resampler(10)).rows if x.name == "z"]
    assert zs and all("T_counts: T from the first yield to the last" in x.source for x in zs)
