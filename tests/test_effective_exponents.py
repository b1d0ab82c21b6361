"""scripts/figure_effective_exponents.py: the correction-to-scaling fit draws an extrapolation only when its
chi2 accepts it (issue 38), and the level series are read from a table's by-pair rows."""
from __future__ import annotations

import importlib.util
import json

import pytest

from mpi_helpers import REPO

spec = importlib.util.spec_from_file_location("eff", REPO / "scripts" / "figure_effective_exponents.py")
eff = importlib.util.module_from_spec(spec)
spec.loader.exec_module(eff)


def _pts(values, Ls=(32, 64, 128, 256), err=0.002):
    return [(a, b, v, err) for (a, b), v in zip(zip(Ls, Ls[1:]), values)]


def test_an_exact_correction_to_scaling_series_is_extrapolated_to_its_limit():
    Ls = (32, 64, 128, 256, 512)
    vals = [1.2 - 3.0 / (a * b) ** 0.5 for a, b in zip(Ls, Ls[1:])]
    f = eff.correction_fit(_pts(vals, Ls), "d_f level 1/2")
    assert f["accepted"] and f["a"] == pytest.approx(1.2, abs=1e-9) and f["a_ci"][0] < 1.2 < f["a_ci"][1]


def test_a_series_that_moves_both_ways_gets_no_extrapolation():
    f = eff.correction_fit(_pts([1.338, 1.419, 1.383], (24, 32, 48, 64), err=0.006), "tau overlap (pair)")
    assert not f["accepted"] and "chi2" in f["why"] and f["p"] < 0.05
    assert not eff.correction_fit(_pts([1.0, 1.1]), "z level 1/e")["accepted"]  # no degree of freedom


def test_levels_and_moments_are_read_from_the_tables_by_pair_rows(tmp_path):
    rows = [{"name": "d_f", "method": "S_1/e: where S^tau rho(S) falls to 1/e of its peak, ~ L^d_f",
             "extra": {"by_pair": [{"L": [8.0, 12.0], "value": 1.1, "ci": [1.0, 1.2]}]}},
            {"name": "z", "method": "<T^3>/<T^2> ~ L^z, log-log least squares",
             "extra": {"by_pair": [{"L": [8.0, 12.0], "value": 0.6, "err": 0.01}]}},
            {"name": "nu", "method": "deltaSigma ~ L^(-1/nu)", "extra": {}}]
    p = tmp_path / "t.json"
    p.write_text(json.dumps({"tables": [{"table": rows}]}))
    s = eff.level_series(p)
    assert set(s) == {"d_f level 1/e", "z moments k=2"}
    assert s["d_f level 1/e"][0][2] == 1.1 and s["d_f level 1/e"][0][3] == pytest.approx(0.1 / 1.96)
