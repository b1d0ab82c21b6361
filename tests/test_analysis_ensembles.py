"""Two ensembles of one scene compared realisation by realisation (epm_mpi.analysis.ensembles), and the two
studies built on it (scripts/study_campaigns_independence.py, scripts/study_campaigns_shortcuts.py), on a
branched and an independent ensemble of 2D fixed stress at L = 8."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from epm_mpi import cli, store
from epm_mpi.analysis import ensembles

ROOT = Path(__file__).resolve().parents[1]
SCENE = ["--set", "lattice.L=8", "--set", "protocol.kind=fixed_stress", "--set", "protocol.sigma=0.5",
         "--set", 'observables.record=["S","px"]', "-q"]
RUN = ["--set", "run.realisations=4", "--set", "run.strain=2"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("ensembles")
    eq, b, f = d / "eq.h5", d / "branched.h5", d / "independent.h5"
    assert cli.main(["equilibrate", *SCENE, "--min-strain-per-L", "0.5", "-o", str(eq)]) == 0
    assert cli.main(["run", *SCENE, *RUN, "--set", f"run.branch_from={eq}", "-o", str(b)]) == 0
    assert cli.main(["run", *SCENE, *RUN, "-o", str(f)]) == 0
    return str(b), str(f)


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_observables_of_each_realisation_and_the_table_of_a_pair(files):
    (p,) = ensembles.pairs(list(files), lambda res: ensembles.per_realisation(res, (1e-3, 0.1)))
    res = store.read_results(files[0])
    R = res["realisations"]
    assert np.allclose(p.first_obs["<S>"], R["totals"][:, 0] * 64 / R["counts"][:, 1], rtol=1e-12)
    assert np.allclose(p.first_obs["strain rate"], R["totals"][:, 0] / R["totals"][:, 1], rtol=1e-12)
    assert list(p.first_obs) == ["<S>", "strain rate", "P(x) slope"] and p.first_obs["<S>"].size == 4
    # <ln S> by hand from the S histogram of realisation 0 (under- and overflow left out)
    e, c = res["edges"]["S"], R["S_counts"][0, 1:-1]
    want = sum(n * np.log(np.sqrt(lo * hi)) for n, lo, hi in zip(c, e[:-1], e[1:])) / c.sum()
    assert ensembles.mean_log_size(res)[0] == pytest.approx(want, rel=1e-12)
    rows = ensembles.compared(p.first_obs, p.second_obs, lambda a, b: {"d": float(a.mean() - b.mean())})
    assert list(rows) == list(p.first_obs)
    lines = ensembles.table_lines(rows, [("diff", 10, lambda r: f"{r['d']:.3g}")])
    assert len(lines) == 4 and len({len(x) for x in lines}) == 1  # right-aligned: every line ends together
    assert lines[1].startswith("  <S>") and lines[1].endswith(f"{rows['<S>']['d']:.3g}")
    with pytest.raises(ValueError, match="pairs"):
        next(ensembles.pairs(list(files[:1]), lambda res: {}))


def test_the_two_studies_run_on_the_shared_comparison(files, tmp_path, capsys):
    b, f = files
    ind = _script("study_campaigns_independence")
    assert ind.main([b, f, "--json", str(tmp_path / "i.json")]) == 0
    out = json.loads((tmp_path / "i.json").read_text())
    (pair,) = out["pairs"]
    assert pair["name"] == "2D fixed_stress L=8 Sigma=0.5" and set(pair["observables"]) == {
        "<S>", "strain rate", "P(x) slope"}
    assert all(r["n_branched"] == r["n_independent"] == 4 for r in pair["observables"].values())
    assert ind.main([f, b]) == 2  # the branched file first
    sc = _script("study_campaigns_shortcuts")
    capsys.readouterr()
    assert sc.main([b, b, "--json", str(tmp_path / "s.json")]) == 0
    text = capsys.readouterr().out
    (pair,) = json.loads((tmp_path / "s.json").read_text())["pairs"]
    assert set(pair["observables"]) == {"<S>", "strain rate", "P(x) slope", "<ln S>"} and pair["holds"]
    assert all(r["diff_over_se"] == 0.0 for r in pair["observables"].values())
    assert "  observable" in text and "  <ln S>" in text and "holds: True" in text
