"""nu and Sigma_c, from the extremal files.

Per extremal file, <Sigma>, deltaSigma and <DeltaSigma> (:func:`signal_statistics`); over the sizes, one fit
against L (:func:`nu_and_sigma_c`: deltaSigma(L) ~ L^(-1/nu), <Sigma> extrapolated linearly in deltaSigma to
Sigma_c), on the files inside ``--window L`` (:class:`ExtremalSizes`, which :mod:`.theta` and :mod:`.beta`
read too). :func:`goodness_of_L_fits`: the chi2/dof of each fit against L (nu, Sigma_c and theta from
<DeltaSigma>(L)), which widens its interval.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import numpy as np

from ...observables import signal_stats
from ..common import AnalysisError, NotApplicable, label, need
from ..methods import fits
from ..methods.bootstrap import Estimate, Resampler
from ..report import Exponents, Report

#: nu and Sigma_c as the model paper measures them.
PAPER = {"nu": "deltaSigma(L) ~ L^(-1/nu) (extremal)",
         "Sigma_c": "<Sigma>(L) extrapolated to deltaSigma -> 0 (extremal)"}

POOR_FIT = 4.0         # chi2/dof of a fit against L above which it is flagged


def _sig_stats(sb: np.ndarray, idx) -> dict:
    blocks = sb[idx].reshape(-1, sb.shape[-1])
    st = signal_stats(blocks)
    if not math.isfinite(st["sigma_mean"]):
        raise AnalysisError("no avalanche in the recorded stress signal")
    return st


@dataclass
class ExtremalSizes:
    """The extremal files fitted against L: their sizes and signal blocks, in increasing L."""

    Ls: np.ndarray
    blocks: list            # signal_blocks (n_real, blocks, fields), per file
    keys: list              # file labels (the resampler's keys)

    @property
    def groups(self) -> list[tuple[str, int]]:
        return list(zip(self.keys, [b.shape[0] for b in self.blocks]))

    def nu_sigma_c(self, idx) -> tuple[float, float]:
        """(nu, Sigma_c) from the resampled realisations ``idx`` of every file."""
        st = [_sig_stats(b, i) for b, i in zip(self.blocks, idx)]
        f = fits.fit_nu_sigma_c(self.Ls, [x["sigma_mean"] for x in st], [x["sigma_std"] for x in st])
        return f["nu"], f["sigma_c"]


@dataclass
class SignalStatistics:
    """<Sigma>, deltaSigma and <DeltaSigma> of one extremal file."""

    sigma_mean: Estimate
    sigma_std: Estimate
    mean_increment: Estimate

    def rows(self) -> list[Estimate]:
        return [self.sigma_mean, self.sigma_std, self.mean_increment]


@dataclass
class CriticalStress:
    """nu and Sigma_c from one fit of the extremal signal against L (sharing replicates)."""

    nu: Estimate
    sigma_c: Estimate


def signal_statistics(res: dict, resampler: Resampler) -> SignalStatistics:
    """<Sigma>, deltaSigma and <DeltaSigma> of one extremal file, bootstrapped over its realisations."""
    sb = need(res, "signal_blocks", "the extremal stress signal")
    L = res["scene"].lattice.L
    out = resampler.run(("<Sigma>", "deltaSigma", "<DeltaSigma>"), partial(_signal_point, sb),
                        [(label(res), sb.shape[0])], method="extremal stress signal, strain-weighted",
                        source=f"extremal L={L}")
    for e in out:
        e.extra["L"] = L
    return SignalStatistics(*out)


def _signal_point(sb: np.ndarray, idx) -> list[float]:
    st = _sig_stats(sb, idx[0])
    return [st["sigma_mean"], st["sigma_std"], st["mean_increment"]]


def nu_and_sigma_c(sizes: ExtremalSizes, resampler: Resampler) -> CriticalStress:
    """nu from deltaSigma(L) ~ L^(-1/nu), Sigma_c from the linear extrapolation of <Sigma> in deltaSigma."""
    Ls = sizes.Ls
    if np.unique(Ls).size < 2:
        raise NotApplicable(f"extremal files at one size only (L = {sorted(set(Ls.astype(int).tolist()))}); "
                            f"nu and Sigma_c need at least 2")
    nu, sigma_c = resampler.run(
        ("nu", "Sigma_c"), sizes.nu_sigma_c, sizes.groups,
        method="deltaSigma ~ L^(-1/nu); <Sigma> = Sigma_c + k deltaSigma (linear extrapolation)",
        window={"L": [float(Ls.min()), float(Ls.max())]},
        source="extremal, L = " + ",".join(str(int(v)) for v in Ls))
    return CriticalStress(nu=nu, sigma_c=sigma_c)


def goodness_of_L_fits(rep: Report, Ls: np.ndarray, exps: Exponents) -> None:
    """The chi2/dof of each fit against L, with the bootstrap errors of the per-L values; recorded in the
    estimate, which is widened by sqrt(chi2/dof) when above 1, and a warning above POOR_FIT."""
    per = {}
    for e in rep.rows:
        if e.name in ("<Sigma>", "deltaSigma", "<DeltaSigma>") and e.replicates is not None:
            per.setdefault(e.name, {})[e.extra.get("L")] = (e.value, float(np.nanstd(e.replicates, ddof=1)))
    need_ = [per.get(k, {}) for k in ("<Sigma>", "deltaSigma", "<DeltaSigma>")]
    if any(set(int(v) for v in Ls) - set(m) for m in need_):
        return

    def val(k, i):
        return np.array([per[k][int(L)][i] for L in Ls])

    def logs(k):
        return np.log(val(k, 0)), val(k, 1) / val(k, 0)

    lnL = np.log(Ls)
    checks = (("nu: deltaSigma(L) ~ L^(-1/nu)", exps.nu, lnL, *logs("deltaSigma")),
              ("Sigma_c: <Sigma> linear in deltaSigma", exps.sigma_c, val("deltaSigma", 0), val("<Sigma>", 0),
               val("<Sigma>", 1)),
              ("theta: <DeltaSigma>(L) ~ L^(-d/(1+theta))", exps.theta_increment, lnL, *logs("<DeltaSigma>")))
    for what, estimate, x, y, sy in checks:
        c = fits.line_chi2_dof(x, y, sy)
        rep.data.setdefault("chi2_dof", {})[what.split(":")[0]] = c
        if estimate is not None:
            estimate.apply_scale_factor("chi2/dof", c)
        if math.isfinite(c) and c > POOR_FIT:
            rep.warnings.append(f"{what} misses the points by more than their errors over L = "
                                f"{','.join(str(int(v)) for v in Ls)} (chi2/dof = {c:.3g}): corrections to scaling; "
                                f"its interval is widened by sqrt(chi2/dof) = {math.sqrt(c):.3g}; "
                                f"drop the smallest L (--window L={int(Ls[1])}:)")


def paper_row(exps: Exponents) -> dict:
    """The paper's nu and Sigma_c: the fit against L of the extremal files."""
    return {"nu": exps.nu, "Sigma_c": exps.sigma_c}
