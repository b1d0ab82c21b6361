"""Post-processing: critical exponents with bootstrap intervals, scaling relations, figures. Three rooms, each
importing only the ones before it (``tests/test_imports.py``):

* :mod:`.methods`: the numerics on plain arrays, no results dict and no report: :mod:`~.methods.bootstrap`
  (resampling of realisations), :mod:`~.methods.fits` (the ML power laws of theta and tau, the line through
  log P(x), fits against L), :mod:`~.methods.overlap` (the overlap rule of tau), :mod:`~.methods.collapse`
  (the rho(S, L) / rho(T, L) collapse), :mod:`~.methods.moments` (moment ratios), :mod:`~.methods.flow`
  (Herschel-Bulkley, the flow-curve collapse), :mod:`~.methods.systematics` and
  :mod:`~.methods.flow_systematics` (the systematic-interval rule), :mod:`~.methods.stationarity`;
* :mod:`.exponents`: one module per exponent or pair, each with its estimators, the rule that accepts or
  refuses them and its paper row: :mod:`~.exponents.critical_stress` (nu, Sigma_c), :mod:`~.exponents.theta`,
  :mod:`~.exponents.tau`, :mod:`~.exponents.cutoff` (d_f and z), :mod:`~.exponents.beta` (with
  :mod:`~.exponents.flow_points`, the flow-curve points);
* :mod:`.output`: :mod:`~.output.table` (text / JSON / Markdown), :mod:`~.output.relations` (the scaling
  relations), :mod:`~.output.figures` (every PNG of ``plot`` and ``campaign fit --figures``).

At the root: :mod:`.common` (errors, windows, results dicts), :mod:`.report` (the options, report and
exponents the estimates share), :mod:`.pipeline` (the router: which estimates each file feeds, ``analyse``),
:mod:`.ensembles` (two ensembles of one scene compared realisation by realisation: the branching studies),
:mod:`.main` (``fit`` and ``plot`` command lines). See docs/analysis.md and docs/architecture.md.
"""
from .common import AnalysisError, NotApplicable, Window, parse_window, results_from_realisations
from .main import fit_main, plot_main
from .methods.bootstrap import Estimate, Resampler
from .methods.stationarity import stationarity_warnings

__all__ = ["AnalysisError", "NotApplicable", "Estimate", "Resampler", "Window", "parse_window",
           "results_from_realisations", "stationarity_warnings", "fit_main", "plot_main"]
