"""The estimates, one module per exponent or pair: :mod:`.critical_stress` (nu and Sigma_c), :mod:`.theta`,
:mod:`.tau`, :mod:`.cutoff` (d_f and z), :mod:`.beta` (with :mod:`.flow_points`, the flow-curve points it
fits). Each holds its estimators, the rule that accepts or refuses them, and its row of the table as the
model paper measures it (``PAPER``, ``paper_row``). The numerics they call are :mod:`..methods`.
"""
from __future__ import annotations

from ..report import Exponents, Options, Report
from . import beta, critical_stress, cutoff, tau, theta

#: Each exponent as the model paper (Lin, Lerner, Rosso, Wyart, PNAS 2014; SPEC §4) measures it, in table order.
PAPER_METHODS = {**theta.PAPER, **tau.PAPER, **cutoff.PAPER, **critical_stress.PAPER, **beta.PAPER}


def add_paper_rows(rep: Report, exps: Exponents, opt: Options) -> None:
    """``rep.paper``: per exponent, the row measured the paper's way (accepted, or shown refused), or None;
    a row an estimate already set (d_f, beta) is kept."""
    found = {**cutoff.paper_row(rep), **theta.paper_row(exps, opt), **tau.paper_row(exps),
             **critical_stress.paper_row(exps)}
    for k in PAPER_METHODS:
        if k not in rep.paper or rep.paper[k] is None:
            rep.paper[k] = found.get(k)
