"""Integration: tiny real scenes through run_realisation -> results dicts -> analyse / fit / plot."""
import json
import os

import numpy as np
import pytest

from epm_mpi.analysis import AnalysisError, Resampler, fit_main, plot_main, results_from_realisations
from epm_mpi.analysis import stationarity_warnings
from epm_mpi.analysis.pipeline import Options, analyse
from epm_mpi.analysis.output.table import format_text, to_json, to_markdown
from epm_mpi.protocols import run_realisation
from epm_mpi.scene import scene_from_dict


def _scene(**sections):
    return scene_from_dict(sections)


@pytest.fixture(scope="module")
def tiny():
    out = {}
    for L in (8, 16):
        s = _scene(lattice={"L": L}, protocol={"kind": "extremal"},
                   run={"warmup_strain": 2, "strain": 3, "realisations": 4},
                   observables={"record": ["S", "T", "signal", "avalanches"]})
        out[f"ext{L}"] = (s, [run_realisation(s, i) for i in range(4)])
    s = _scene(lattice={"L": 16}, protocol={"kind": "fixed_stress", "sigma": 0.45},
               run={"warmup_strain": 2, "strain": 2, "realisations": 4},
               observables={"record": ["S", "T", "px", "avalanches"]})
    out["fs16"] = (s, [run_realisation(s, i) for i in range(4)])
    for sig in (0.6, 0.7, 0.8):
        s = _scene(lattice={"L": 16}, protocol={"kind": "fixed_stress", "sigma": sig},
                   run={"warmup_strain": 1, "strain": 1, "realisations": 3}, observables={"record": ["flow"]})
        out[f"flow{sig}"] = (s, [run_realisation(s, i) for i in range(3)])
    return out


def test_analyse_real_tiny_scenes(tiny):
    res = [results_from_realisations(s, d, name) for name, (s, d) in tiny.items()]
    default = analyse(res, Options(), Resampler(30, 0.9, 0))
    # L = 16: the default tau window [10, 16] spans less than a decade: refused, naming the window to set
    assert default.get("tau") is None
    assert any("tau" in m and "refused" in m and "--window S=" in m for m in default.errors)
    from epm_mpi.analysis.common import Window
    rep = analyse(res, Options(windows={"S": Window(1.0, None)}), Resampler(30, 0.9, 0))
    names = {e.name for e in rep.rows}
    assert {"<Sigma>", "deltaSigma", "<DeltaSigma>", "nu", "Sigma_c", "tau", "beta"} <= names
    # collapses of such tiny runs may be unconstrained: then an error with the reason, never a number
    for what, sym in (("S", "d_f"), ("T", "z")):
        assert sym in names or any(f"rho({what}, L)" in m for m in rep.errors)
    for e in rep.rows:
        assert np.isfinite(e.value) and e.lo <= e.hi
    tau = rep.get("tau", "fixed_stress")
    assert tau.window == {"S": [1.0, 16.0]}
    assert len(rep.predictions) + len([m for m in rep.skipped if m.startswith("prediction")]) == 3
    d = json.loads(to_json(rep))
    assert d["estimates"] and d["scaling_relations"]
    assert "| tau |" in to_markdown(rep)
    assert "scaling relations" in format_text(rep)
    for r in res:
        assert isinstance(stationarity_warnings(r), list)


def test_binned_tau_when_no_raw_samples(tiny):
    s, d = tiny["fs16"]
    dd = [{k: v for k, v in x.items() if not k.startswith("aval_")} for x in d]
    r = results_from_realisations(s, dd, "fs16-hist")
    from epm_mpi.analysis.common import Window
    rep = analyse([r], Options(windows={"S": Window(1.0, None)}), Resampler(30))
    e = rep.get("tau")
    assert e is not None and "histogram" in e.method


def test_too_few_realisations_is_an_error_not_a_number(tiny):
    s, d = tiny["ext8"]
    r = results_from_realisations(s, d[:2], "two")
    rep = analyse([r], Options(), Resampler(30))
    assert not rep.rows
    assert any("2 realisation" in m for m in rep.errors)


def test_fit_window_outside_data_reported(tiny):
    from epm_mpi.analysis.common import Window
    s, d = tiny["fs16"]
    r = results_from_realisations(s, d, "fs")
    rep = analyse([r], Options(windows={"S": Window(1e6, 1e7)}), Resampler(30))
    assert any("[1e+06, 1e+07]" in m for m in rep.errors)


def test_no_files_raises():
    with pytest.raises(AnalysisError):
        analyse([], Options(), Resampler(30))


def _write(tmp_path, tiny, names):
    from epm_mpi import store
    paths = []
    for n in names:
        s, d = tiny[n]
        p = tmp_path / f"{n}.h5"
        store.write_results(p, s, d, np.arange(len(d)))
        paths.append(str(p))
    return paths


def test_fit_main_and_plot_main_on_files(tiny, tmp_path, capsys):
    paths = _write(tmp_path, tiny, ["ext8", "ext16", "fs16", "flow0.6", "flow0.7", "flow0.8"])
    rc = fit_main(paths + ["--n-resamples", "20", "--window", "S=1:10"])
    cap = capsys.readouterr()
    out = cap.out
    errors = [ln for ln in cap.err.splitlines() if ln.startswith("error: ")]
    # exit 1 exactly when some estimate failed, and then it says which; never a silent failure
    assert rc == (1 if errors else 0), cap.err
    assert "deltaSigma" in out and "S in [1, 10]" in out
    rc = fit_main(paths[:2] + ["--n-resamples", "20", "--json"])
    d = json.loads(capsys.readouterr().out)
    assert any(e["name"] == "nu" for e in d["estimates"])
    md, js = tmp_path / "t.md", tmp_path / "t.json"
    fit_main(paths[:2] + ["--n-resamples", "20", "--markdown-file", str(md), "--json-file", str(js)])
    assert md.read_text().startswith("**Estimates**") and json.loads(js.read_text())["estimates"]
    assert "deltaSigma" in capsys.readouterr().out
    # a flag before the files must not swallow a result file as an output path
    rc = fit_main(["--json"] + paths[:2] + ["--n-resamples", "20"])
    cap = capsys.readouterr()
    assert rc == (1 if "error: " in cap.err else 0), cap.err
    assert any(e["name"] == "nu" for e in json.loads(cap.out)["estimates"])
    assert fit_main(paths[:2] + ["--json-file", paths[0]]) == 2
    assert os.path.getsize(paths[0]) > 1000
    outdir = tmp_path / "figs"
    assert plot_main(paths + ["--n-resamples", "20", "-o", str(outdir)]) == 0
    figs = sorted(os.listdir(outdir))
    for f in ("signal.png", "rho_S.png", "rho_T.png", "px.png", "sigma_L.png", "flow.png", "tau_fit.png"):
        assert f in figs


def test_fit_main_help_returns_zero(capsys):
    assert fit_main(["--help"]) == 0
    assert "--window" in capsys.readouterr().out


def test_fit_main_bad_input(tmp_path, capsys):
    assert fit_main([str(tmp_path / "missing.h5")]) == 2
    assert "missing.h5" in capsys.readouterr().err
    assert fit_main([str(tmp_path / "x.h5"), "--window", "bogus"]) == 2
    assert "NAME=LO:HI" in capsys.readouterr().err
    assert fit_main([str(tmp_path / "x.h5"), "--window", "nope=1:2"]) == 2


def test_stationarity_on_real_runs_flags_missing_warmup():
    out = {}
    for w in (0.0, 10.0):
        s = _scene(lattice={"L": 16}, protocol={"kind": "extremal"},
                   run={"warmup_strain": w, "strain": 5, "realisations": 6, "blocks": 10})
        out[w] = stationarity_warnings(results_from_realisations(s, [run_realisation(s, i) for i in range(6)],
                                                                 f"runs/warm{w:g}.h5"))
    assert out[0.0] and "runs/warm0.h5" in out[0.0][0] and "warm-up" in out[0.0][0]
    assert out[10.0] == []


def _synthetic_extremal(Ls, nu, sigma_c, k, n_real, curvature=0.0, seed=0):
    from analysis_synth import signal_blocks_from_samples
    rng = np.random.default_rng(seed)
    out = []
    for L in Ls:
        std = 0.2 * L ** (-1 / nu) * (1 + curvature * 8.0 / L)
        mean = sigma_c + k * std
        sb = np.stack([signal_blocks_from_samples([rng.normal(mean, std, 2000) for _ in range(5)],
                                                  [rng.exponential(0.3 * L ** -1.25, 2000) for _ in range(5)])
                       for _ in range(n_real)])
        s = _scene(lattice={"L": L}, protocol={"kind": "extremal"}, run={"blocks": 5})
        out.append({"path": f"syn_L{L}.h5", "scene": s, "realisations": {"signal_blocks": sb}, "ragged": {},
                    "edges": {}})
    return out


def test_fits_against_L_flag_corrections_to_scaling():
    Ls = [8, 16, 32, 64]
    clean = analyse(_synthetic_extremal(Ls, 1.4, 0.57, -1.5, 12), Options(), Resampler(50))
    nu = clean.get("nu")
    assert nu.lo <= 1.4 <= nu.hi
    assert not any("chi2/dof" in w for w in clean.warnings)
    bent = analyse(_synthetic_extremal(Ls, 1.4, 0.57, -1.5, 12, curvature=1.0), Options(), Resampler(50))
    assert any(w.startswith("nu:") and "chi2/dof" in w for w in bent.warnings)


def test_each_estimate_is_a_function_with_a_typed_result(tiny):
    """The estimate functions, called alone, give the rows analyse puts in the table; they refuse by raising."""
    from epm_mpi.analysis.exponents import critical_stress, cutoff, tau as tau_mod
    from epm_mpi.analysis.common import NotApplicable, Refused, Window
    res = {name: results_from_realisations(s, d, name) for name, (s, d) in tiny.items()}
    wide = Options(windows={"S": Window(1.0, None)})
    rep = analyse(list(res.values()), wide, Resampler(30, 0.9, 0))
    st = critical_stress.signal_statistics(res["ext16"], Resampler(30, 0.9, 0))
    assert isinstance(st, critical_stress.SignalStatistics)
    assert [e.name for e in st.rows()] == ["<Sigma>", "deltaSigma", "<DeltaSigma>"]
    row = rep.get("<Sigma>", "L=16")
    assert (st.sigma_mean.value, st.sigma_mean.lo, st.sigma_mean.hi) == (row.value, row.lo, row.hi)
    tau = tau_mod.tau_of_file(res["fs16"], wide, Resampler(30, 0.9, 0))
    assert tau.value == rep.get("tau", "fixed_stress").value and tau.extra["L"] == 16
    with pytest.raises(Refused, match="--window S="):
        tau_mod.tau_of_file(res["fs16"], Options(), Resampler(30, 0.9, 0))
    one = critical_stress.ExtremalSizes(Ls=np.array([8.0]), blocks=[res["ext8"]["realisations"]["signal_blocks"]],
                                        keys=["ext8"])
    with pytest.raises(NotApplicable, match="one size"):
        critical_stress.nu_and_sigma_c(one, Resampler(30, 0.9, 0))
    # durations from the onset, when every file has them
    assert cutoff.counts_of(cutoff.DURATION_AXIS, [res["ext8"], res["ext16"]]) == "T_onset_counts"
    assert cutoff.counts_of(cutoff.SIZE_AXIS, [res["ext8"], res["ext16"]]) == "S_counts"
    # the estimates measured as the model paper measures them (issue 22)
    with pytest.raises(Refused, match="one size only"):
        tau_mod.tau_from_overlap([res["fs16"]], wide, Resampler(30, 0.9, 0))
    _paper_estimates_alone()


def _paper_estimates_alone():
    """tau_from_overlap, collapse_tau_fixed, beta_near_sigma_c and flow_collapse alone give analyse's rows
    (synthetic data large enough for each to give a number; their inputs are analyse's own estimates)."""
    from epm_mpi.analysis import Estimate
    from epm_mpi.analysis.exponents import beta, cutoff, flow_points, tau as tau_mod
    from analysis_synth import S_EDGES, collapsing_histograms, extremal_files, fixed_stress_sizes, flow_files
    rng = np.random.default_rng(21)
    fs = fixed_stress_sizes(rng, [128, 256], 1.3, 1.5, n_real=8, n=20000)
    ext = extremal_files(rng, [16, 32, 64, 128], 1.2, 0.52)
    for r, h in zip(ext, collapsing_histograms(rng, [16, 32, 64, 128], 1.3, 1.3, n_real=12, n_per_real=6000)):
        r["realisations"]["S_counts"] = h
        r["edges"]["S"] = S_EDGES
    flows = flow_files(rng, [64, 128, 256], [0.003, 0.006, 0.012, 0.025, 0.05], 0.52, 1.6, 1.2)
    opt, seed = Options(), (40, 0.9, 0)
    rep = analyse(ext + fs + flows, opt, Resampler(*seed))

    def same(a, b):
        assert isinstance(a, Estimate) and (a.name, a.value, a.lo, a.hi) == (b.name, b.value, b.lo, b.hi)

    tau = tau_mod.tau_from_overlap(fs, opt, Resampler(*seed))
    same(tau, rep.paper["tau"])
    d_f = cutoff.collapse_tau_fixed(ext, rep.paper["tau"], opt, Resampler(*seed))
    row = rep.paper["d_f"]  # the levels' rule (cutoff.apply_levels) may have widened it after: compare before
    assert "levels" in row.extra and "shape_test" in row.extra
    lo, hi = row.extra.get("ci_before_levels", [row.lo, row.hi])
    assert (d_f.name, d_f.value, d_f.lo, d_f.hi) == (row.name, row.value, lo, hi)
    points = flow_points.FlowPoints(windows=[r["realisations"]["flow_windows"] for r in flows],
                             keys=[r["path"] for r in flows], Ls=np.array([r["scene"].lattice.L for r in flows], float))
    nu, sigma_c = rep.get("nu"), rep.get("Sigma_c")
    same(beta.beta_near_sigma_c(points, sigma_c, opt, Resampler(*seed), nu),
         next(e for e in rep.rows if e.extra.get("from") == "HB near Sigma_c"))
    same(beta.flow_collapse(points, nu, sigma_c, opt, Resampler(*seed)), rep.paper["beta"])


def test_two_extremal_files_at_one_size_use_the_larger_ensemble_and_say_so(tiny):
    """A tiling source's stub (campaigns/extremal_3d_96.toml: its L = 48 is one short realisation) beside the
    size's own ensemble: the larger one is fitted, whichever comes first, and a warning names both."""
    import dataclasses
    s, d = tiny["ext8"]
    full = results_from_realisations(s, d, "full_L8.h5")
    stub_scene = s.replace(run=dataclasses.replace(s.run, realisations=1, strain=1.0))
    stub = results_from_realisations(stub_scene, d[:1], "stub_L8.h5")
    other = results_from_realisations(*tiny["ext16"], "ext16")
    opt, rs = Options(), Resampler(30, 0.9, 0)
    for order in ([stub, full, other], [full, stub, other]):
        rep = analyse(order, opt, rs)
        ds = rep.get("deltaSigma")
        assert ds is not None
        assert not any("two extremal files" in m for m in rep.errors)
        w = [m for m in rep.warnings if "two extremal files at L = 8" in m]
        assert len(w) == 1 and "full_L8.h5 (4 realisations x 3 strain) is used" in w[0] and "stub_L8.h5" in w[0]
    a = analyse([full, other], opt, rs).get("<Sigma>")
    b = analyse([stub, full, other], opt, rs).get("<Sigma>")
    assert a.value == b.value and a.lo == b.lo and a.hi == b.hi  # the stub takes no part in the fit
