"""Synthetic data with known exponents for the analysis tests (shared helpers, not a test module)."""
from __future__ import annotations

import numpy as np
from scipy.integrate import quad

from epm_mpi.observables import SIGNAL_FIELDS, bin_counts, log_edges

S_EDGES = log_edges(1e-2, 1e8, 10)
X_EDGES = log_edges(1e-6, 10.0, 10)


def power_samples(rng, n, tau, s_min=1.0, cutoff=None, sharpness=1.0):
    """Samples of rho(S) ∝ S^-tau (S >= s_min), times exp(-(S/cutoff)^sharpness) if a cut-off is given."""
    out = []
    have = 0
    while have < n:
        x = s_min * (1 - rng.random(2 * n)) ** (-1 / (tau - 1))
        if cutoff is not None:
            x = x[rng.random(x.size) < np.exp(-(x / cutoff) ** sharpness)]
        out.append(x)
        have += x.size
    return np.concatenate(out)[:n]


def px_samples(rng, n, theta, plateau=0.0):
    """x in [0, 1] with density ∝ plateau + x^theta."""
    w0 = plateau / (plateau + 1 / (theta + 1))
    flat = rng.random(n) < w0
    return np.where(flat, rng.random(n), rng.random(n) ** (1 / (1 + theta)))


def collapsing_histograms(rng, Ls, d_f, tau, n_real, n_per_real, edges=S_EDGES):
    """Per L, (n_real, bins+2) histograms with rho(S, L) = S^-tau exp(-S/L^d_f) *exactly* L-independent
    in normalisation: the mass the cut-off removes is put in the underflow bin, so
    L^(d_f tau) rho(S, L) is a function of S/L^d_f alone for S >= 1."""
    z_inf = 1.0 / (tau - 1)
    out = []
    for L in Ls:
        sc = L ** d_f
        z_L = quad(lambda s: s ** -tau * np.exp(-s / sc), 1, np.inf, limit=200)[0]
        rows = []
        for _ in range(n_real):
            c = bin_counts(power_samples(rng, n_per_real, tau, 1.0, sc), edges)
            c[0] += int(round(n_per_real * (z_inf / z_L - 1)))
            rows.append(c)
        out.append(np.stack(rows))
    return out


def signal_blocks_from_samples(samples_per_block, increments_per_block=None):
    """(blocks, fields) signal blocks from stress samples (each a zero-width avalanche of weight 1)."""
    nb = len(samples_per_block)
    sb = np.zeros((nb, len(SIGNAL_FIELDS)))
    i = {k: j for j, k in enumerate(SIGNAL_FIELDS)}
    for b, s in enumerate(samples_per_block):
        s = np.asarray(s, float)
        w = 1e-3
        sb[b, i["n"]] = s.size
        sb[b, i["dgamma"]] = w * s.size
        sb[b, i["int_sigma"]] = w * s.sum()
        sb[b, i["int_sigma2"]] = w * (s * s).sum()
        sb[b, i["onset"]] = s.sum()
        sb[b, i["onset2"]] = (s * s).sum()
        if increments_per_block is not None:
            inc = np.asarray(increments_per_block[b], float)
            sb[b, i["increment"]] = inc.sum()
            sb[b, i["increment2"]] = (inc * inc).sum()
    return sb


def results_dict(scene, path, realisations=None, ragged=None, edges=None):
    """A results dict (the layout of store.read_results) holding only the given arrays."""
    from epm_mpi.observables import scene_edges
    e = scene_edges(scene)
    e.update(edges or {})
    return {"path": path, "scene": scene, "realisations": realisations or {}, "ragged": ragged or {}, "edges": e}


def scene(kind, L, **protocol):
    from epm_mpi.scene import scene_from_dict
    return scene_from_dict({"lattice": {"L": L}, "protocol": {"kind": kind, **protocol}})


def flow_rate(sigma, L, sigma_c, beta, nu, far=None):
    """A flow curve with finite-size scaling: gamma_dot = L^(-beta/nu) G((Sigma - Sigma_c) L^(1/nu)),
    G(x) = ((x + sqrt(x^2 + 4)) / 2)^beta, so gamma_dot -> (Sigma - Sigma_c)^beta for x >> 1 (Herschel-
    Bulkley, L-independent) and is rounded off near Sigma_c on a finite lattice. ``far``: the curve also
    bends far from Sigma_c, by the factor (1 + dx/far)^-1 (local exponent beta - dx/(far + dx)). ``nu`` None:
    no finite-size rounding, gamma_dot = (Sigma - Sigma_c)^beta at every L (above Sigma_c)."""
    dx = np.asarray(sigma, float) - sigma_c
    if nu is None:
        rate = np.maximum(dx, 0) ** beta
    else:
        x = dx * L ** (1 / nu)
        rate = L ** (-beta / nu) * ((x + np.sqrt(x * x + 4)) / 2) ** beta
    if far is not None:
        rate = rate / (1 + np.maximum(dx, 0) / far)
    return rate


def flow_windows(rng, rate, sigma, n_real, noise=0.03, W=5, time=100.0):
    """(n_real, W, FLOW_FIELDS) flow windows of one point: time, plastic strain with relative noise, int Sigma dt."""
    from epm_mpi.observables import FLOW_FIELDS
    fw = np.zeros((n_real, W, len(FLOW_FIELDS)))
    i = {k: j for j, k in enumerate(FLOW_FIELDS)}
    fw[:, :, i["time"]] = time
    fw[:, :, i["dgamma"]] = time * rate * (1 + noise * rng.standard_normal((n_real, W)))
    fw[:, :, i["int_sigma_dt"]] = time * sigma
    return fw


def flow_files(rng, Ls, dxs, sigma_c, beta, nu, n_real=8, noise=0.03, far=None):
    """Fixed-stress results dicts with flow windows, one per (L, Sigma_c + dx)."""
    out = []
    for L in Ls:
        for dx in dxs:
            s = sigma_c + dx
            fw = flow_windows(rng, flow_rate(s, L, sigma_c, beta, nu, far), s, n_real, noise)
            out.append(results_dict(scene("fixed_stress", L, sigma=round(s, 6)), f"flow_L{L}_dx{dx:g}.h5",
                                    realisations={"flow_windows": fw}))
    return out


def extremal_files(rng, Ls, nu, sigma_c, k=-1.5, n_real=12, amp=0.2):
    """Extremal results dicts with signal blocks: deltaSigma = amp L^(-1/nu), <Sigma> = Sigma_c + k deltaSigma."""
    out = []
    for L in Ls:
        std = amp * L ** (-1 / nu)
        sb = np.stack([signal_blocks_from_samples([rng.normal(sigma_c + k * std, std, 2000) for _ in range(5)],
                                                  [rng.exponential(0.3 * L ** -1.25, 2000) for _ in range(5)])
                       for _ in range(n_real)])
        out.append(results_dict(scene("extremal", L), f"ext_L{L}.h5", realisations={"signal_blocks": sb}))
    return out


def fixed_stress_sizes(rng, Ls, tau, d_f, n_real=16, n=20000, sigma=0.52, sharpness=2.0, raw=True):
    """Fixed-stress results dicts at one Sigma: S^-tau from S = 1 with the cut-off exp(-(S/L^d_f)^sharpness),
    normalised per avalanche (so rho(S, L) depends on L through the cut-off, as measured data do); S_counts
    always, the raw aval_S too when ``raw``."""
    out = []
    for L in Ls:
        per = [power_samples(rng, n, tau, 1.0, L ** d_f, sharpness) for _ in range(n_real)]
        edges = S_EDGES
        real = {"S_counts": np.stack([bin_counts(x, edges) for x in per])}
        out.append(results_dict(scene("fixed_stress", L, sigma=sigma), f"fs_L{L}_S{sigma:g}.h5", realisations=real,
                                ragged={"aval_S": per} if raw else {}, edges={"S": edges}))
    return out
