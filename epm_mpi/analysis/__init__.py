"""Post-processing: critical exponents with bootstrap intervals, scaling relations, figures.

The estimates, one module per exponent family, each with its estimators, constants and typed results:
:mod:`.critical_stress` (nu, Sigma_c), :mod:`.theta`, :mod:`.tau` (single size, overlap of sizes),
:mod:`.cutoff` (d_f and z: collapses with tau free or fixed, moment ratios), :mod:`.flow_points` (which files
are flow-curve points, their stops and kicks), :mod:`.beta` (HB at the largest L, near Sigma_c, the flow
collapse), :mod:`.relations` (scaling relations), :mod:`.paper` (the rows measured the model paper's way);
:mod:`.pipeline` classifies the files and routes each to the estimates it feeds (``analyse``), sharing the
options, the report and the exponents of :mod:`.report`.

Below them, the numerics on plain arrays: :mod:`.bootstrap` (resampling of realisations), :mod:`.fits`
(theta, tau), :mod:`.overlap` (the overlap rule), :mod:`.collapse` (collapses, fits against L, HB, the
relations' formulas), :mod:`.flow` (HB near Sigma_c, the flow-curve collapse), :mod:`.stationarity`;
:mod:`.ensembles` (two ensembles of one scene compared realisation by realisation: the branching studies).
Beside them: :mod:`.table` (text / JSON / Markdown), :mod:`.plots` (PNG figures), :mod:`.main` (``fit`` and
``plot`` command lines). See docs/analysis.md and docs/architecture.md.
"""
from .bootstrap import Estimate, Resampler
from .common import AnalysisError, NotApplicable, Window, parse_window, results_from_realisations
from .main import fit_main, plot_main
from .stationarity import stationarity_warnings

__all__ = ["AnalysisError", "NotApplicable", "Estimate", "Resampler", "Window", "parse_window",
           "results_from_realisations", "stationarity_warnings", "fit_main", "plot_main"]
