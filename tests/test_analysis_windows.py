"""Windows: parsing and snapping to bins (property-based)."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from epm_mpi.analysis import AnalysisError, Window, parse_window
from epm_mpi.analysis.common import bins_in_window
from epm_mpi.observables import log_edges

EDGES = log_edges(1e-6, 10.0, 10)


@settings(max_examples=200, deadline=None)
@given(st.floats(-6.5, 1.5), st.floats(0.05, 8.0))
def test_snapped_bins_lie_inside_the_window(log_lo, width):
    w = Window(10 ** log_lo, 10 ** (log_lo + width))
    # independently: the edges inside the window (to the same relative tolerance); a whole bin needs two
    inside = [i for i, e in enumerate(EDGES) if w.lo * (1 - 1e-9) <= e <= w.hi * (1 + 1e-9)]
    if len(inside) < 2:
        with pytest.raises(AnalysisError, match="no whole bin"):
            bins_in_window(EDGES, w)
        return
    k0, k1 = bins_in_window(EDGES, w)
    assert (k0, k1) == (inside[0], inside[-1])
    assert EDGES[k0] >= w.lo * (1 - 1e-9) and EDGES[k1] <= w.hi * (1 + 1e-9)
    # maximal: the neighbouring bins would stick out
    assert k0 == 0 or EDGES[k0 - 1] < w.lo * (1 - 1e-9)
    assert k1 == EDGES.size - 1 or EDGES[k1 + 1] > w.hi * (1 + 1e-9)


@pytest.mark.parametrize("text, lo, hi", [("S=1:1e3", 1.0, 1e3), ("x=:0.1", None, 0.1), ("L=16:", 16.0, None)])
def test_parse_window(text, lo, hi):
    name, w = parse_window(text)
    assert name == text.split("=")[0] and w.lo == lo and w.hi == hi


@pytest.mark.parametrize("text", ["S", "S=1", "S=a:b", "S=3:1", "S=nan:1"])
def test_parse_window_rejects(text):
    with pytest.raises(AnalysisError):
        parse_window(text)


def test_window_outside_range_names_the_edges():
    with pytest.raises(AnalysisError, match=r"\[1e-06, 10\]"):
        bins_in_window(EDGES, Window(100.0, 1000.0))
    assert np.isfinite(EDGES).all()
