"""scripts/study_model_sigma_c_question.py (issue 38 item 4): tau on the shared window per file, and the
paper's overlap rule only between sizes of one series (same Sigma, kick and A), read from committed runs."""
from __future__ import annotations

import importlib.util

from mpi_helpers import REPO

from epm_mpi import store
from epm_mpi.analysis.methods.bootstrap import Resampler

spec = importlib.util.spec_from_file_location("sq", REPO / "scripts" / "study_model_sigma_c_question.py")
sq = importlib.util.module_from_spec(spec)
spec.loader.exec_module(sq)
D = REPO / "docs" / "results" / "sigma_c_question_2d"


def test_overlap_pairs_only_sizes_of_one_series():
    files = [str(D / "weakest_L128_sigmaSigma_c.h5"), str(D / "below_L256_sigma0.515.h5"),
             str(D / "weakest_L256_sigmaSigma_c.h5")]
    pairs = sq.overlap_pairs([store.read_results(f) for f in files], Resampler(20))
    # the below-Sigma_c file between them (other Sigma, other kick) neither pairs nor breaks the weakest pair
    assert [(p["L"], p["kick"]) for p in pairs] == [([128, 256], "weakest")]
    assert [f.split("/")[-1] for f in pairs[0]["files"]] == ["weakest_L128_sigmaSigma_c.h5", "weakest_L256_sigmaSigma_c.h5"]


def test_a_row_reports_its_refusal_instead_of_dropping_it():
    r = sq.row(store.read_results(D / "below_L128_sigma0.515.h5"), Resampler(20))
    assert r["tau"] is None and "realisation" in r["refused"] and r["realisations"] == 1 and r["L"] == 128
    w = sq.row(store.read_results(D / "weakest_L128_sigmaSigma_c.h5"), Resampler(20))
    assert w["kick"] == "weakest" and w["realisations"] == 16 and w["ci"][0] < w["tau"] < w["ci"][1]
