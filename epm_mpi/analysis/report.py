"""What one analysis carries from estimate to estimate: its :class:`Options`, the :class:`Report` it fills,
the :class:`Exponents` that later estimates read, and :func:`attempt`, which runs one estimate and records
why it gave no number.

Every estimate module reads these (:mod:`.exponents`, :mod:`.output.relations`); :mod:`.pipeline` makes them
and routes
the files. Nothing here estimates.

An estimate refuses by raising: :class:`~.common.NotApplicable` when its data are absent (*skipped*: listed,
not an error), :class:`~.common.Refused` or :class:`~.common.AnalysisError` when they are present but
unusable (window outside the data, too few realisations, a fit that does not describe them: listed under
*errors* with the reason). A refused collapse carries its estimates (``Refused.shown``): :func:`attempt`
puts them in the table marked refused, and nothing reads them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .common import AnalysisError, NotApplicable, Refused, Window
from .methods.bootstrap import Estimate

#: chi2 per overlapping point above which a collapse is refused: none by default, the systematic-interval rule
#: decides (docs/analysis.md, "Systematic intervals"); --max-collapse-chi2 still refuses above a given Q.
MAX_COLLAPSE_CHI2 = math.inf


@dataclass
class Options:
    windows: dict = field(default_factory=dict)       # name -> Window
    px_forms: tuple = ("loglog", "offset", "power")
    sigma_c: float | None = None                     # given Sigma_c for beta (None: from extremal, else free)
    theta_from: str = "auto"                         # auto | px | increment (for the tau prediction)
    z_max: float = 3.0                               # stationarity threshold (sigma)
    max_collapse_chi2: float = MAX_COLLAPSE_CHI2      # a collapse worse than this is refused

    def window(self, name: str) -> Window:
        return self.windows.get(name, Window())


@dataclass
class Report:
    rows: list = field(default_factory=list)          # Estimate
    predictions: list = field(default_factory=list)   # (relation, predicted Estimate, measured Estimate | None)
    warnings: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    errors: list = field(default_factory=list)
    files: list = field(default_factory=list)
    data: dict = field(default_factory=dict)          # what the figures need

    paper: dict = field(default_factory=dict)          # exponent -> its estimate by the paper's method (or why none)

    def get(self, name: str, source_contains: str = "", include_refused: bool = False) -> Estimate | None:
        """The first row called ``name`` (whose source contains ``source_contains``); refused rows, shown in the
        table with their value and chi2, are not results and are skipped unless ``include_refused``."""
        for e in self.rows:
            if e.name == name and source_contains in e.source and (include_refused or not e.refused):
                return e
        return None


@dataclass
class Exponents:
    """The estimates other estimates read (beta, the goodness of fits, the scaling relations); None: none."""

    nu: Estimate | None = None
    sigma_c: Estimate | None = None
    theta_increment: Estimate | None = None  # theta from <DeltaSigma>(L)
    d_f: Estimate | None = None              # the collapse if accepted, else <S^3>/<S^2>
    d_f_tau: Estimate | None = None          # tau of the rho(S, L) collapse
    z: Estimate | None = None
    beta: Estimate | None = None
    tau_per_file: list = field(default_factory=list)   # tau of each fixed-stress file
    theta_px: list = field(default_factory=list)       # theta from P(x), each file and form
    tau: Estimate | None = None              # tau from the overlap of the two largest sizes, Sigma nearest Sigma_c
    d_f_tau_fixed: Estimate | None = None    # d_f of the rho(S, L) collapse with tau fixed to the fixed-stress tau
    beta_near: Estimate | None = None        # beta from Herschel-Bulkley near Sigma_c, every size
    beta_collapse: Estimate | None = None    # beta from the flow-curve collapse
    cutoff_levels: dict = field(default_factory=dict)  # d_f / z -> its estimates at every level of the cut-off


def attempt(report: Report, what: str, fn, shown: list | None = None):
    """``fn()``, or None with the reason recorded. A refusal carrying estimates (``Refused.shown``: a
    collapse whose chi2 is too large) puts them in the table marked refused, and in ``shown`` if given."""
    try:
        return fn()
    except Refused as exc:
        report.errors.append(f"{what}: refused: {exc}")
        for e in exc.shown:
            e.mark_refused(str(exc))
            report.rows.append(e)
            if shown is not None:
                shown.append(e)
    except NotApplicable as exc:
        report.skipped.append(f"{what}: {exc}")
    except AnalysisError as exc:
        report.errors.append(f"{what}: {exc}")
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:  # numerical failure: say so, go on
        report.errors.append(f"{what}: numerical failure ({type(exc).__name__}: {exc})")
    return None
