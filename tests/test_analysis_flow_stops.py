"""Flow-curve points near Sigma_c: stops, kicks, and which fixed-stress files are points (issue 22).

docs/analysis.md (*Stops and kicks*): at fixed stress near Sigma_c a finite system stops now and then and is
kicked on; no time passes at rest or during the kicks, so gamma_dot = strain per site / time is the rate of
that intermittent flow. Each flow point's rows carry its stops and kicks (sums of the recorded ``counts``);
with a Sigma_c (--sigma-c, or the extremal extrapolation) a fixed-stress file is a point iff Sigma > Sigma_c,
without one iff most realisations flowed to the end. Checked on tiny real runs, 2D L = 16 (Sigma_c of the
2D model ~ 0.522): at Sigma = 0.53 every realisation stops some twenty times in a recorded strain of 5, at
0.56 they flow.
"""
import json

import numpy as np
import pytest

from epm_mpi import store
from epm_mpi.analysis import Resampler, fit_main, results_from_realisations
from epm_mpi.analysis.exponents.flow_points import is_flow_point, stops_and_kicks
from epm_mpi.analysis.pipeline import Options, analyse
from epm_mpi.analysis.common import Window
from epm_mpi.protocols import run_realisation
from epm_mpi.scene import scene_from_dict

from analysis_synth import extremal_files

SIGMA_C = 0.5219  # the 2D extremal extrapolation (campaigns/flow_sigma_c_2d.toml)
N_REAL = 4
EVENTS, AVALANCHES, KICKS, LOADS = range(4)  # the per-realisation "counts"


def fixed_stress(sigma, L=16):
    return scene_from_dict({}, [f"lattice.L={L}", "protocol.kind=fixed_stress", f"protocol.sigma={sigma}",
                                "run.warmup_strain=5", "run.strain=5", f"run.realisations={N_REAL}",
                                "observables.record=flow,avalanches", "observables.flow_windows=4"])


@pytest.fixture(scope="module")
def runs():
    """(L, Sigma) -> (scene, run_realisation outputs)."""
    out = {}
    for L, sigmas in ((16, (0.51, 0.53, 0.545, 0.56, 0.58, 0.6)), (8, (0.53, 0.545, 0.56, 0.58, 0.6))):
        for s in sigmas:
            sc = fixed_stress(s, L)
            out[L, s] = sc, [run_realisation(sc, i) for i in range(N_REAL)]
    return out


@pytest.fixture(scope="module")
def files(runs):
    """(L, Sigma) -> results dict, labelled fs<L>_<Sigma>."""
    return {(L, s): results_from_realisations(sc, outs, f"fs{L}_{s}") for (L, s), (sc, outs) in runs.items()}


def rows_of(rep, key):
    return [e for e in rep.rows if e.name in ("Sigma (flow)", "gamma_dot") and e.source.endswith(key)]


def test_no_time_passes_at_rest_or_during_kicks(files):
    """The recorded time is the sum of the avalanches' durations from their onset (the kick) to their last
    yield: between the end of one avalanche and the start of the next the clock does not run."""
    r = files[16, 0.53]
    R = r["realisations"]
    assert (R["counts"][:, AVALANCHES] >= 10).all() and (R["counts"][:, KICKS] >= R["counts"][:, AVALANCHES]).all()
    assert (R["flowing"] == 0).all()
    for i, t_onset in enumerate(r["ragged"]["aval_T_onset"]):
        assert len(t_onset) == R["counts"][i, AVALANCHES]
        assert R["totals"][i, 1] == pytest.approx(np.sum(t_onset), rel=1e-12)


def test_stops_and_kicks_of_a_flow_point_are_the_recorded_counts(runs, files, tmp_path, capsys):
    r = files[16, 0.53]
    R = r["realisations"]
    c, strain = R["counts"], R["totals"][:, 0].sum()
    stops, kicks = int(c[:, AVALANCHES].sum()), int(c[:, KICKS].sum())
    assert stops > 40 and kicks > stops  # it stops (about 20 times per realisation), and is kicked on
    want = {"stops": stops, "kicks": kicks, "recorded_strain": pytest.approx(strain, rel=1e-12),
            "stops_per_strain": pytest.approx(stops / strain, rel=1e-12),
            "kicks_per_stop": pytest.approx(kicks / stops, rel=1e-12), "realisations_stopped": N_REAL,
            "flowing_fraction": 0.0, "n_real": N_REAL}
    assert stops_and_kicks(r) == want
    flowing = files[16, 0.6]
    assert stops_and_kicks(flowing)["stops"] == 0 and stops_and_kicks(flowing)["flowing_fraction"] == 1.0
    rep = analyse([r, flowing], Options(sigma_c=SIGMA_C), Resampler(20, 0.9, 0))
    (e_S, e_g) = rows_of(rep, "fs16_0.53")
    for e in (e_S, e_g):
        assert {k: e.extra[k] for k in want} == want
    # and in fit --json, from files
    paths = []
    for key in ((16, 0.53), (16, 0.6)):
        sc, outs = runs[key]
        p = tmp_path / f"fs{key[0]}_{key[1]}.h5"
        store.write_results(p, sc, outs, np.arange(len(outs)))
        paths.append(str(p))
    fit_main(paths + ["--n-resamples", "20", "--json", "--sigma-c", str(SIGMA_C)])
    d = json.loads(capsys.readouterr().out)
    mine = [e for e in d["estimates"] if e["name"] == "gamma_dot" and "fs16_0.53" in e["source"]]
    assert len(mine) == 1
    assert mine[0]["extra"]["stops"] == stops and mine[0]["extra"]["kicks"] == kicks
    assert mine[0]["extra"]["stops_per_strain"] == pytest.approx(stops / strain, rel=1e-12)


def test_a_file_without_counts_is_still_a_point(files):
    r = dict(files[16, 0.53])
    r["realisations"] = {k: v for k, v in r["realisations"].items() if k != "counts"}
    info = stops_and_kicks(r)
    assert info["stops"] is None and info["kicks"] is None and "counts" in info["stops_note"]
    rep = analyse([r], Options(sigma_c=SIGMA_C), Resampler(20, 0.9, 0))
    (e_S, e_g) = rows_of(rep, "fs16_0.53")
    assert e_g.extra["stops"] is None and e_g.value > 0


def test_with_a_sigma_c_every_fixed_stress_file_above_it_is_a_point(files):
    stopping, below, flowing = files[16, 0.53], files[16, 0.51], files[16, 0.6]
    assert (below["realisations"]["counts"][:, AVALANCHES] > 0).all()
    # the rule on its own
    assert is_flow_point(stopping, SIGMA_C) and not is_flow_point(below, SIGMA_C)
    assert not is_flow_point(stopping, 0.535)      # Sigma <= Sigma_c: not a point, whatever it does
    assert not is_flow_point(flowing, 0.6) and is_flow_point(flowing, 0.59)
    # without a Sigma_c: the flowing rule
    assert not is_flow_point(stopping, None) and not is_flow_point(below, None) and is_flow_point(flowing, None)
    # in the analysis: given Sigma_c
    rep = analyse([below, stopping, flowing], Options(sigma_c=SIGMA_C), Resampler(20, 0.9, 0))
    assert sorted(rep.data["flow"][:, 1].round(6)) == [0.53, 0.6]
    assert rep.data["flow_sigma_c"] == SIGMA_C
    assert any("Sigma <= Sigma_c = 0.5219" in w and "fs16_0.51" in w for w in rep.warnings)
    assert any("stop in most realisations" in w and "fs16_0.53" in w for w in rep.warnings)
    # Sigma_c from the extremal extrapolation (synthetic extremal files, Sigma_c = 0.52)
    ext = extremal_files(np.random.default_rng(1), [16, 32, 64], 1.2, 0.52)
    rep = analyse(ext + [below, stopping, flowing], Options(), Resampler(20, 0.9, 0))
    assert rep.data["flow_sigma_c"] == pytest.approx(0.52, abs=0.005)
    assert sorted(rep.data["flow"][:, 1].round(6)) == [0.53, 0.6]
    # no Sigma_c at all: the old rule, both resting files left out
    rep = analyse([below, stopping, flowing], Options(), Resampler(20, 0.9, 0))
    assert rep.data["flow"][:, 1].round(6).tolist() == [0.6]
    assert rep.data["flow_sigma_c"] is None
    assert any("do not flow" in w and "2 file(s)" in w for w in rep.warnings)


def test_the_fits_name_the_points_that_stopped(files):
    """beta near Sigma_c and the flow collapse warn, naming the points they use that stopped."""
    ext = extremal_files(np.random.default_rng(2), [8, 16, 32], 1.2, SIGMA_C)
    opt = Options(sigma_c=SIGMA_C, windows={"flownear": Window(None, 0.1), "flowcollapse": Window(None, 0.1)})
    rep = analyse(ext + [r for (L, s), r in files.items() if s > 0.52], opt, Resampler(20, 0.9, 0))
    stopped = [k for k, r in ((r["path"], r) for r in files.values())
               if r["scene"].protocol.sigma > 0.52 and stops_and_kicks(r)["stops"] > 0]
    assert "fs16_0.53" in stopped and "fs16_0.6" not in stopped
    near = next(w for w in rep.warnings if w.startswith("beta near Sigma_c:") and "stopped" in w)
    coll = next(w for w in rep.warnings if w.startswith("beta [flow collapse]:") and "stopped" in w)
    assert len(stopped) > 3  # the first three with their figures, the others by name
    for w in (near, coll):
        assert f"{len(stopped)} of its 10 points stopped" in w
        named = [k for k in stopped if k + " (L=" in w]
        assert len(named) == 3 and all(k in w for k in stopped)
        assert "fs16_0.6" not in w and "fs8_0.6 " not in w and not w.endswith("fs8_0.6")
    e = next(e for e in rep.rows if e.name == "beta" and e.extra.get("from") == "HB near Sigma_c")
    assert len(e.extra["stopped_points"]) == len(stopped)
