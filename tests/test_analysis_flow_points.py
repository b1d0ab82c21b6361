"""The flow-curve points of ``fit``: Sigma and gamma_dot are the recorded strain and stress over the recorded time.

docs/analysis.md: each file with ``flow_windows`` is one point, Sigma = integral Sigma dt / time and
gamma_dot = plastic strain per site / time, summed over windows and realisations. Checked three ways on
tiny flowing fixed-stress scenes (2D, L = 8, Sigma above threshold): the engine's raw windows against the
numpy reference automaton's (tests/reference.py) window by window; ``analyse``'s points and ``fit --json``'s
rows against sums over those windows; and gamma_dot against the reference's own per-event plastic strain
and event times, without any window.
"""
import json

import numpy as np
import pytest

from epm_mpi import store
from epm_mpi.analysis import Resampler, fit_main, results_from_realisations
from epm_mpi.analysis.pipeline import Options, analyse
from epm_mpi.observables import FLOW_FIELDS
from epm_mpi.protocols import run_realisation
from epm_mpi.scene import scene_from_dict

from reference import reference_run

SIGMAS = (0.7, 0.9)
N_REAL = 3
TIME, DGAMMA, INT_SIGMA_DT, EVENTS = (FLOW_FIELDS.index(k) for k in ("time", "dgamma", "int_sigma_dt", "events"))


def flow_scene(sigma):
    return scene_from_dict({}, ["lattice.L=8", "protocol.kind=fixed_stress", f"protocol.sigma={sigma}",
                                "run.warmup_strain=1", "run.strain=3", f"run.realisations={N_REAL}",
                                "observables.record=flow", "observables.flow_windows=4"])


@pytest.fixture(scope="module")
def points():
    """Per Sigma: (scene, engine outputs per realisation, reference runs per realisation)."""
    out = {}
    for s in SIGMAS:
        sc = flow_scene(s)
        out[s] = (sc, [run_realisation(sc, i) for i in range(N_REAL)], [reference_run(sc, i) for i in range(N_REAL)])
    return out


def reference_rate(refs, N):
    """Recorded plastic strain per site over recorded time, from the reference's events (no windows)."""
    strain = time = 0.0
    for ref in refs:
        a = ref["automaton"]
        first = len(a.times) - len(ref["event_times"])  # the first recorded event
        assert first > 0
        strain += ref["event_dgamma"].sum() / N
        time += ref["event_times"][-1] - a.times[first - 1]  # recording starts and ends at an event
    return strain / time


def test_engine_flow_windows_equal_the_reference(points):
    for s, (sc, outs, refs) in points.items():
        for i, (out, ref) in enumerate(zip(outs, refs)):
            w = out["flow_windows"]
            assert w.shape == ref["flow_windows"].shape == (4, len(FLOW_FIELDS)), (s, i)
            np.testing.assert_allclose(w, ref["flow_windows"], rtol=1e-10, err_msg=f"Sigma {s} realisation {i}")
            assert (w[:, EVENTS] > 20).all() and (w[:, TIME] > 0).all()
            # the windows tile the recorded part: strain 3 in four windows of 0.75 (each ends at the event
            # that crosses its end), and in the reference the sums are its recorded strain and time
            np.testing.assert_allclose(w[:, DGAMMA], 0.75, atol=2.0 / sc.N)
            np.testing.assert_allclose(ref["flow_windows"][:, DGAMMA].sum(), ref["strain"], rtol=1e-12)
            np.testing.assert_allclose(ref["flow_windows"][:, TIME].sum(), ref["time"], rtol=1e-12)


def test_fit_flow_points_are_recorded_strain_and_stress_over_recorded_time(points):
    res = [results_from_realisations(sc, outs, f"fs{s}") for s, (sc, outs, _) in points.items()]
    rep = analyse(res, Options(), Resampler(20, 0.9, 0))
    flow = rep.data["flow"]  # (L, Sigma, gamma_dot) per file, by L then label
    assert flow.shape == (len(SIGMAS), 3)
    rows = [e for e in rep.rows if e.name in ("Sigma (flow)", "gamma_dot")]
    rates = []
    for k, (s, (sc, outs, refs)) in enumerate(points.items()):
        fw = np.stack([o["flow_windows"] for o in outs])  # (realisation, window, field)
        T = fw[:, :, TIME].sum()
        gamma_dot, Sigma = fw[:, :, DGAMMA].sum() / T, fw[:, :, INT_SIGMA_DT].sum() / T
        L, S_fit, g_fit = flow[k]
        assert L == 8
        assert S_fit == pytest.approx(Sigma, rel=1e-13) and g_fit == pytest.approx(gamma_dot, rel=1e-13)
        # fixed stress conserves Sigma: the time average is the protocol's sigma, to rounding
        assert S_fit == pytest.approx(s, abs=1e-12)
        # the reference: its windows, and its events with no window at all
        rw = np.stack([r["flow_windows"] for r in refs])
        assert g_fit == pytest.approx(rw[:, :, DGAMMA].sum() / rw[:, :, TIME].sum(), rel=1e-10)
        assert g_fit == pytest.approx(reference_rate(refs, sc.N), rel=1e-10)
        # the pooled ratio of sums, not a mean of per-window or per-realisation rates (they differ here)
        assert abs(np.mean(fw[:, :, DGAMMA] / fw[:, :, TIME]) / g_fit - 1) > 1e-6
        # the table's rows carry the same point values
        (e_S,) = [e for e in rows if e.name == "Sigma (flow)" and e.source.endswith(f"fs{s}")]
        (e_g,) = [e for e in rows if e.name == "gamma_dot" and e.source.endswith(f"fs{s}")]
        assert e_S.value == S_fit and e_g.value == g_fit and e_g.lo <= g_fit <= e_g.hi
        rates.append(g_fit)
    assert rates[1] > rates[0] > 0  # the flow curve rises with Sigma


def test_fit_json_reports_the_same_points_from_files(points, tmp_path, capsys):
    paths = []
    for s, (sc, outs, _) in points.items():
        p = tmp_path / f"fs{s}.h5"
        store.write_results(p, sc, outs, np.arange(len(outs)))
        paths.append(str(p))
    fit_main(paths + ["--n-resamples", "20", "--json"])
    d = json.loads(capsys.readouterr().out)
    for s, (sc, outs, refs) in points.items():
        mine = [e for e in d["estimates"] if e["name"] in ("Sigma (flow)", "gamma_dot") and f"fs{s}.h5" in e["source"]]
        got = {e["name"]: e["value"] for e in mine}
        assert len(mine) == 2
        rw = np.stack([r["flow_windows"] for r in refs])
        T = rw[:, :, TIME].sum()
        assert got["gamma_dot"] == pytest.approx(rw[:, :, DGAMMA].sum() / T, rel=1e-10)
        assert got["Sigma (flow)"] == pytest.approx(rw[:, :, INT_SIGMA_DT].sum() / T, rel=1e-10)
        assert got["Sigma (flow)"] == pytest.approx(s, abs=1e-12)


def test_a_file_that_rests_between_avalanches_is_no_flow_point(points):
    """Fixed stress below Sigma_c recording flow windows (for the stationarity check of its recorded part):
    its realisations rest, so its windows are not a flow-curve point; the flowing files still are."""
    quiet = scene_from_dict({}, ["lattice.L=8", "protocol.kind=fixed_stress", "protocol.sigma=0.3",
                                 "run.warmup_strain=1", "run.strain=3", f"run.realisations={N_REAL}",
                                 "observables.record=S,flow", "observables.flow_windows=4"])
    outs = [run_realisation(quiet, i) for i in range(N_REAL)]
    assert all(o["flowing"][0] == 0 for o in outs)
    res = [results_from_realisations(sc, o, f"fs{s}") for s, (sc, o, _) in points.items()]
    rep = analyse(res + [results_from_realisations(quiet, outs, "quiet")], Options(), Resampler(20, 0.9, 0))
    assert rep.data["flow"].shape == (len(SIGMAS), 3)
    assert 0.3 not in set(rep.data["flow"][:, 1].round(6))
    assert any("do not flow" in w for w in rep.warnings)
