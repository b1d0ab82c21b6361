"""The trend of a series of strain blocks: the slope per block of a (realisations, blocks) series and its standard
error (:func:`block_trend`).

Two rules test it: the equilibration rule of ``branching.py`` (is the warm-up stationary yet?) and the
stationarity check of the analysis (``analysis/stationarity.py``: is a file's recorded part stationary?). It
sits below both, numpy only, so that the ensemble layer does not reach into the post-processing for it.
"""
from __future__ import annotations

import math

import numpy as np


def block_trend(values: np.ndarray) -> tuple[float, float, int]:
    """(slope per block, its standard error, degrees of freedom) of a (n_real, blocks) series."""
    v = np.asarray(values, float)
    if v.ndim == 1:
        v = v[None, :]
    n_real, nb = v.shape
    b = np.arange(nb, dtype=float)
    if nb < 3:
        return math.nan, math.nan, 0
    if n_real >= 3:
        slopes = []
        for row in v:
            ok = np.isfinite(row)
            if ok.sum() >= 3:
                slopes.append(np.polyfit(b[ok], row[ok], 1)[0])
        if len(slopes) >= 3:
            s = np.asarray(slopes)
            return float(s.mean()), float(s.std(ddof=1) / math.sqrt(s.size)), s.size - 1
    m = np.nanmean(v, axis=0)
    ok = np.isfinite(m)
    if ok.sum() < 3:
        return math.nan, math.nan, 0
    x, y = b[ok], m[ok]
    coef = np.polyfit(x, y, 1)
    resid = y - np.polyval(coef, x)
    sxx = float(np.sum((x - x.mean()) ** 2))
    se = math.sqrt(float(np.sum(resid ** 2)) / (x.size - 2) / sxx)
    return float(coef[0]), se, x.size - 2
