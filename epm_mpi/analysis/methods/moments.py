"""The cut-off exponent (d_f, or z) from moment ratios: <X^(k+1)>/<X^k> ~ L^d_f whatever tau, from the
per-realisation sums of the powers of X (raw samples or histograms).
"""
from __future__ import annotations

import math

import numpy as np

from ..common import AnalysisError, geometric_centres
from .bootstrap import Estimate, Resampler
from .fits import line_chi2_dof

MOMENT_POWERS = 6  # sums of S^0 .. S^5 per realisation: ratios <S^(k+1)>/<S^k> for k = 1 .. 4
#: The ratios read, from the shoulder of the cut-off (k = 1) to its far tail (k = 4).
MOMENT_KS = (1, 2, 3, 4)


def moment_sums_from_samples(samples: list[np.ndarray]) -> np.ndarray:
    """(n_real, MOMENT_POWERS): per realisation, the sums of S^j over its avalanches (raw samples)."""
    return np.array([[np.sum(np.asarray(x, float) ** j) for j in range(MOMENT_POWERS)] for x in samples],
                    float).reshape(-1, MOMENT_POWERS)


def moment_sums_from_counts(counts: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """The same from per-realisation histograms (n_real, bins + 2), every avalanche at its bin's geometric
    centre. Underflow (S below the first edge, e.g. T = 0) adds nothing to the powers j >= 1; overflow
    would be lost, so it is refused."""
    counts = np.asarray(counts, float)
    if counts.ndim != 2 or counts.shape[1] != edges.size + 1:
        raise AnalysisError(f"moment ratios: expected histograms of shape (n_real, {edges.size + 1}), "
                            f"got {counts.shape}")
    if counts[:, -1].any():
        raise AnalysisError(f"moment ratios: {int(counts[:, -1].sum())} avalanche(s) above the last bin edge "
                            f"{edges[-1]:.3g}; their moments are unknown")
    c = geometric_centres(edges)
    return counts[:, 1:-1] @ np.stack([c ** j for j in range(MOMENT_POWERS)], axis=1)


def _log_ratio(sums: np.ndarray, idx, k: int) -> float:
    t = sums[idx].sum(axis=0)
    if not t[k] > 0:
        raise AnalysisError(f"moment ratios: no avalanche of nonzero size in a resample (sum of S^{k} = 0)")
    return math.log(t[k + 1] / t[k])


def moment_ratio_estimate(sums: list[np.ndarray], Ls, k: int, resampler: Resampler, keys: list[str],
                          name: str = "d_f", what: str = "S") -> Estimate:
    """d_f (or z) as the log-log slope of <S^(k+1)>/<S^k> against L.

    With rho(S, L) = S^-tau f(S/L^d_f) and k + 1 > tau, <S^k> ~ L^(d_f (k + 1 - tau)), so the ratio grows
    as L^d_f whatever tau; it is dominated by the avalanches near the cut-off and needs no window in S.
    ``sums``: per L, (n_real, MOMENT_POWERS) from :func:`moment_sums_from_samples` or ``_counts``.
    Bootstrap over realisations (stratified by L); the goodness of fit of the line, with the bootstrap
    errors of the per-L log ratios, widens the interval (``Estimate.apply_scale_factor``)."""
    if not 1 <= k <= MOMENT_POWERS - 2:
        raise AnalysisError(f"moment ratios: k = {k} is not one of 1..{MOMENT_POWERS - 2}")
    Ls = np.asarray(Ls, float)
    if np.unique(Ls).size < 2:
        raise AnalysisError(f"{name} from moment ratios needs at least 2 distinct L, got L = "
                            f"{sorted(set(int(v) for v in Ls))}")
    logL = np.log(Ls)

    def stat(idx):
        y = [_log_ratio(s, i, k) for s, i in zip(sums, idx)]
        return float(np.polyfit(logL, y, 1)[0])

    groups = list(zip(keys, [s.shape[0] for s in sums]))
    est = resampler.run(name, stat, groups,
                        method=f"<{what}^{k + 1}>/<{what}^{k}> ~ L^{name}, log-log least squares",
                        window={"L": [float(Ls.min()), float(Ls.max())], what: "all"},
                        source="L = " + ",".join(str(int(v)) for v in Ls))
    y = np.array([_log_ratio(s, np.arange(s.shape[0]), k) for s in sums])
    with np.errstate(all="ignore"):
        sy = []
        for (key, n), s in zip(groups, sums):
            reps = []
            for i in resampler.indices(key, n):
                try:
                    reps.append(_log_ratio(s, i, k))
                except AnalysisError:
                    pass
            sy.append(float(np.std(reps, ddof=1)) if len(reps) > 1 else math.nan)
    est.apply_scale_factor("chi2/dof", line_chi2_dof(logL, y, np.array(sy)))
    order = np.argsort(Ls)
    est.extra["by_pair"] = [{"L": [float(Ls[a]), float(Ls[b])], "value": float((y[b] - y[a]) / (logL[b] - logL[a])),
                             "err": float(math.hypot(sy[a], sy[b]) / (logL[b] - logL[a]))}
                            for a, b in zip(order[:-1], order[1:])]
    est.extra.update({"from": f"moments k={k}", "k": k, "L": Ls, "log_ratio": y, "log_ratio_err": np.array(sy)})
    return est
