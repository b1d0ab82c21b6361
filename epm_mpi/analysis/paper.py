"""The table as the model paper measures it: per exponent, its method (:data:`PAPER_METHODS`) and the row
measured so (:func:`add_paper_rows`; ``Report.paper``, which ``table.by_exponent`` puts first).
"""
from __future__ import annotations

from .report import Exponents, Options, Report
from .theta import pick_theta

#: Each exponent as the model paper (Lin, Lerner, Rosso, Wyart, PNAS 2014; SPEC §4) measures it.
PAPER_METHODS = {
    "theta": "P(x) ~ x^theta at fixed stress, largest L (offset form first)",
    "tau": "fixed stress at Sigma_c: ML fit where rho(S) of the two largest sizes overlap",
    "d_f": "collapse of rho(S, L) (extremal) with tau fixed to the fixed-stress tau",
    "z": "collapse of rho(T, L) (extremal)",
    "nu": "deltaSigma(L) ~ L^(-1/nu) (extremal)",
    "Sigma_c": "<Sigma>(L) extrapolated to deltaSigma -> 0 (extremal)",
    "beta": "Herschel-Bulkley Sigma = Sigma_c + A gamma_dot^(1/beta) near Sigma_c, several sizes",
}


def add_paper_rows(rep: Report, exps: Exponents, opt: Options) -> None:
    """``rep.paper``: per exponent, the row measured the paper's way (accepted, or shown refused), or None."""
    z = next((e for e in rep.rows if e.name == "z" and e.extra.get("from", "").startswith("collapse")), None)
    # theta the paper's way is P(x) whatever --theta-from picks for the tau relation
    found = {"theta": pick_theta(exps, Options(theta_from="px")) if exps.theta_px else None, "tau": exps.tau, "z": z,
             "nu": exps.nu, "Sigma_c": exps.sigma_c}
    for k in PAPER_METHODS:
        if k not in rep.paper or rep.paper[k] is None:
            rep.paper[k] = found.get(k)
