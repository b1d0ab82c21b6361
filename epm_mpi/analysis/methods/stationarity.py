"""Is the recorded part of a run stationary?

The recorded strain is split into ``run.blocks`` equal strain blocks
(``signal_blocks`` rows, extremal) or ``observables.flow_windows`` windows
(``flow_windows`` rows, fixed stress / fixed rate). For each block series --
the mean stress and the avalanche rate (avalanches per unit strain) of the
extremal signal; the mean stress and the strain rate of flow windows -- we fit
a straight line against the block index in every realisation. The trend is
the mean slope over realisations, its error the standard error of that mean
(realisations are independent). With fewer than 3 realisations the error is
the least-squares error of the slope of the realisation-averaged series. A
trend larger than ``z_max`` (default 3) times its error is reported: the change
across the recorded part, in units of its error, naming the file and
suggesting a longer warm-up.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.stats import norm
from scipy.stats import t as t_dist

from ...observables import FLOW_FIELDS, SIGNAL_FIELDS
from ...trend import block_trend
from ..common import label

Z_MAX = 3.0
_S = {k: i for i, k in enumerate(SIGNAL_FIELDS)}
_F = {k: i for i, k in enumerate(FLOW_FIELDS)}


def _ratio(num, den):
    with np.errstate(all="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def block_series(res: dict) -> dict:
    """name -> (n_real, blocks) series checked for a trend, for whatever the file recorded."""
    reals = res.get("realisations", {})
    out = {}
    if "signal_blocks" in reals:
        sb = np.asarray(reals["signal_blocks"], float)
        g = sb[:, :, _S["dgamma"]]
        out["mean stress <Sigma>"] = _ratio(sb[:, :, _S["int_sigma"]], g)
        width = res["scene"].run.strain / sb.shape[1] if "scene" in res else 1.0
        out["avalanche rate"] = sb[:, :, _S["n"]] / width
    if "flow_windows" in reals:
        fw = np.asarray(reals["flow_windows"], float)
        t = fw[:, :, _F["time"]]
        out["flow stress <Sigma>"] = _ratio(fw[:, :, _F["int_sigma_dt"]], t)
        out["strain rate"] = _ratio(fw[:, :, _F["dgamma"]], t)
    return out


def check(res: dict, z_max: float = Z_MAX) -> list[dict]:
    """Per series: {'series', 'slope', 'err', 'z', 'change', 'blocks', 'trend'}."""
    rows = []
    for name, v in block_series(res).items():
        slope, err, dof = block_trend(v)
        nb = v.shape[1]
        scale = float(np.nanmax(np.abs(v))) if np.isfinite(v).any() else 0.0
        if math.isfinite(slope) and abs(slope) <= 1e-9 * max(scale, 1e-300):
            z = 0.0  # no trend at all (e.g. a constant series, whose error is 0 too)
        elif err and math.isfinite(err) and err > 0:
            z = abs(slope) / err
        else:
            z = math.inf if math.isfinite(slope) else math.nan
        # the error comes from few realisations (or blocks): compare with the Student-t quantile
        # that has the same tail probability as z_max standard deviations of a normal.
        thr = float(t_dist.ppf(norm.cdf(z_max), dof)) if dof >= 1 else math.inf
        rows.append({"series": name, "slope": slope, "err": err, "z": z, "change": slope * (nb - 1),
                     "change_err": err * (nb - 1), "blocks": nb, "threshold": thr,
                     "trend": bool(math.isfinite(slope) and z > thr)})
    return rows


def stationarity_warnings(results: dict, z_max: float = Z_MAX) -> list[str]:
    """Warnings (strings naming the file) for every block series with a significant trend."""
    name = label(results)
    out = []
    series = check(results, z_max)
    if not series:
        return out
    warm = ""
    scene = results.get("scene")
    if scene is not None:
        warm = f" (now run.warmup_strain = {scene.run.warmup_strain:g} at L = {scene.lattice.L})"
    for r in series:
        if not math.isfinite(r["slope"]):
            out.append(f"{name}: stationarity of the {r['series']} not checked ({r['blocks']} strain block(s); "
                       f"need >= 3: raise run.blocks / observables.flow_windows)")
        elif r["trend"]:
            out.append(f"{name}: the {r['series']} drifts by {r['change']:+.3g} ± {r['change_err']:.2g} across "
                       f"{r['blocks']} strain blocks ({r['z']:.1f} sigma): the recorded part is not stationary; "
                       f"use a longer warm-up{warm}")
    return out
