"""Synthetic data with known exponents for the analysis tests (shared helpers, not a test module)."""
from __future__ import annotations

import numpy as np
from scipy.integrate import quad

from epm_mpi.observables import SIGNAL_FIELDS, bin_counts, log_edges

S_EDGES = log_edges(1e-2, 1e8, 10)
X_EDGES = log_edges(1e-6, 10.0, 10)


def power_samples(rng, n, tau, s_min=1.0, cutoff=None):
    """Samples of rho(S) ∝ S^-tau (S >= s_min), times exp(-S/cutoff) if a cut-off is given."""
    out = []
    have = 0
    while have < n:
        x = s_min * (1 - rng.random(2 * n)) ** (-1 / (tau - 1))
        if cutoff is not None:
            x = x[rng.random(x.size) < np.exp(-x / cutoff)]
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
