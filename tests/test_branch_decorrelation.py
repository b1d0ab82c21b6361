"""scripts/study_campaigns_decorrelation.py: the overlaps on synthetic fields, and one tiny measurement end to end."""
from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from epm_mpi import branching, kernels
from epm_mpi.scene import scene_from_dict

_PATH = Path(__file__).resolve().parents[1] / "scripts" / "study_campaigns_decorrelation.py"
_spec = importlib.util.spec_from_file_location("study_campaigns_decorrelation", _PATH)
bd = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bd)

L = 32
CMASK = kernels.conserved_modes(2, L, "eshelby")


def _all(ov):
    return [ov["overall"], ov["free"], *(s for s in ov["shells"] if s["modes"] > 0)]


def test_identical_fields_overlap_one_everywhere():
    f = np.random.default_rng(1).normal(size=(L, L))
    ov = bd.overlaps([f, f, f], exclude=CMASK)
    assert ov["pairs"] == [(0, 1), (0, 2), (1, 2)]
    for st in _all(ov):
        assert st["mean"] == pytest.approx(1.0, abs=1e-12) and st["std"] == pytest.approx(0.0, abs=1e-12)


def test_a_field_and_its_negative_overlap_minus_one():
    f = np.random.default_rng(2).normal(size=(L, L))
    for st in _all(bd.overlaps([f, -f], exclude=CMASK)):
        assert st["mean"] == pytest.approx(-1.0, abs=1e-12)


def test_independent_fields_overlap_zero():
    f = np.random.default_rng(3).normal(size=(6, L, L))
    ov = bd.overlaps(f, exclude=CMASK)
    assert abs(ov["overall"]["mean"]) < 0.05 and abs(ov["free"]["mean"]) < 0.05
    for sh in ov["shells"]:
        if sh["modes"] >= 50:
            assert abs(sh["mean"]) < 0.1, sh


def test_fourier_sum_is_the_real_space_overlap_and_shells_cover_every_mode():
    """Parseval with the conjugate-pair weights: nothing excluded, the Fourier overlap is the real-space one,
    for an odd L too (no Nyquist column); the shells hold every mode but k = 0 once."""
    rng = np.random.default_rng(4)
    for n, d in ((32, 2), (15, 2), (8, 3)):
        common = rng.normal(size=(n,) * d)
        f = [common + rng.normal(size=(n,) * d) for _ in range(3)]
        ov = bd.overlaps(f)
        assert np.allclose(ov["free"]["per_pair"], ov["overall"]["per_pair"], atol=1e-12, rtol=0)
        assert sum(s["modes"] for s in ov["shells"]) == (n ** (d - 1)) * (n // 2 + 1) - 1
        assert ov["shells"][0]["lo"] == 1 and math.isinf(ov["shells"][-1]["hi"])


def test_one_shared_long_wavelength_mode_shows_in_the_first_shell_only():
    rng = np.random.default_rng(5)
    x, y = np.meshgrid(np.arange(L), np.arange(L), indexing="ij")
    shared = np.cos(2 * np.pi * (x + y) / L + 0.3)  # n = (1, 1): |n| = 1.41, not a conserved mode
    f = [shared + rng.normal(size=(L, L)) for _ in range(6)]
    ov = bd.overlaps(f, exclude=CMASK)
    first, rest = ov["shells"][0], ov["shells"][1:]
    assert first["lo"] == 1 and first["modes"] == 2  # (1, 1) and (-1, 1): (0, 1), (1, 0) are conserved
    assert first["mean"] > 0.95
    assert all(abs(s["mean"]) < 0.2 for s in rest), [s["mean"] for s in rest]
    assert ov["conserved_share"][0] < 0.1


def test_branches_start_identical_and_decorrelate(tmp_path):
    sc = scene_from_dict({"lattice": {"L": 16}})
    real, record = branching.equilibrate(sc)
    assert record["stationary"]
    path = tmp_path / "eq.h5"
    branching.write_state(path, sc, real, record)
    res = bd.measure(path, branches=3, strains=[0.05, 0.5, 2.0])
    rows = res["rows"]
    assert [r["strain"] for r in rows] == [0.0, 0.05, 0.5, 2.0]
    assert rows[0]["q"]["mean"] == pytest.approx(1.0, abs=1e-12)  # one state
    assert all(r["twin_q"] == pytest.approx(1.0, abs=1e-12) for r in rows)  # same index, same dynamics
    by2 = next(r for r in rows if r["strain"] == 2.0)
    assert by2["q"]["mean"] < 0.5
    for r in rows:  # every branch stopped at the grid strain (overshoot: the last event)
        assert all(r["strain"] <= b["reached"] < r["strain"] + 0.05 for b in r["branches"])
    assert res["longest"]["modes"] == 2 and len(res["longest"]["q"]) == len(rows)
    assert "S1" in bd.table(res)
    json.dumps(bd._json_safe(res))  # what --json writes
