"""Post-processing: critical exponents with bootstrap intervals, scaling relations, figures.

Modules: :mod:`.bootstrap` (resampling of realisations), :mod:`.fits` (theta,
tau), :mod:`.overlap` (tau from the overlap of sizes), :mod:`.collapse` (d_f, z,
nu, Sigma_c, beta, scaling relations), :mod:`.flow` (beta near Sigma_c, the
flow-curve collapse),
:mod:`.stationarity`, :mod:`.pipeline` (results files -> estimates),
:mod:`.table` (text / JSON / Markdown), :mod:`.plots` (PNG figures),
:mod:`.main` (``fit`` and ``plot`` command lines). See docs/analysis.md.
"""
from .bootstrap import Estimate, Resampler
from .common import AnalysisError, NotApplicable, Window, parse_window, results_from_realisations
from .main import fit_main, plot_main
from .stationarity import stationarity_warnings

__all__ = ["AnalysisError", "NotApplicable", "Estimate", "Resampler", "Window", "parse_window",
           "results_from_realisations", "stationarity_warnings", "fit_main", "plot_main"]
