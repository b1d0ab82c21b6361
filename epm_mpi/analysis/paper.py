"""The table as the model paper measures it: per exponent, its method (:data:`PAPER_METHODS`) and the row
measured so (:func:`add_paper_rows`; ``Report.paper``, which ``table.by_exponent`` puts first).
"""
from __future__ import annotations

from .report import Exponents, Options, Report
from .theta import pick_theta

#: Each exponent as the model paper (Lin, Lerner, Rosso, Wyart, PNAS 2014; SPEC §4) measures it.
PAPER_METHODS = {
    "theta": "line through log P(x) against log x at fixed stress, largest L, Sigma nearest Sigma_c (window: "
             "above the plateau, to 0.1; error from the line fit)",
    "tau": "fixed stress at Sigma_c: ML fit where rho(S) of the two largest sizes overlap",
    "d_f": "collapse of rho(S, L) (extremal) with tau fixed to the fixed-stress tau",
    "z": "collapse of rho(T, L) (extremal)",
    "nu": "deltaSigma(L) ~ L^(-1/nu) (extremal)",
    "Sigma_c": "<Sigma>(L) extrapolated to deltaSigma -> 0 (extremal)",
    "beta": "flow-curve collapse gamma_dot L^(beta/nu) vs (Sigma - Sigma_c) L^(1/nu) near Sigma_c, several sizes "
            "(Herschel-Bulkley on the unrounded points beside)",
}


def add_paper_rows(rep: Report, exps: Exponents, opt: Options) -> None:
    """``rep.paper``: per exponent, the row measured the paper's way (accepted, or shown refused), or None."""
    z = next((e for e in rep.rows if e.name == "z" and e.extra.get("from", "").startswith("collapse")), None)
    # theta the paper's way is the line through log P(x) at the largest L with P(x) (whatever --theta-from picks
    # for the tau relation); refused there, the row is missing and says why (not another form or size)
    Lmax = max((e.extra["L"] for e in exps.theta_px), default=None)
    line = [e for e in exps.theta_px if e.extra.get("form") == "loglog" and e.extra["L"] == Lmax]
    found = {"theta": pick_theta(Exponents(theta_px=line, sigma_c=exps.sigma_c), Options(theta_from="px",
                                                                                        sigma_c=opt.sigma_c))
             if line else None, "tau": exps.tau, "z": z,
             "nu": exps.nu, "Sigma_c": exps.sigma_c}
    for k in PAPER_METHODS:
        if k not in rep.paper or rep.paper[k] is None:
            rep.paper[k] = found.get(k)
