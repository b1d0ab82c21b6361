"""Propagators G(r): the stress a unit plastic event at the origin adds at r.

All kernels are real-space arrays of shape (L,)*d, indexed by the separation
r = (j - i) mod L along each axis (axis order x, y[, z]; the last axis is
contiguous), normalised so that G(0) = -1: the yielding site drops by exactly
dgamma.

* ``eshelby``  : SPEC §1, from its Fourier form, built with planned pyfftw real
  transforms. ``discretisation`` chooses k^2 on the FFT grid:
  ``continuum`` (default) k_a = 2 pi n_a / L, k_a^2 as is;
  ``lattice``   k_a^2 -> 2 - 2 cos k_a (the lattice Laplacian's symbol).
  Both vanish on the same modes, so both have the same conserved modes; they
  differ in the short-range part, which moves non-universal numbers (Sigma_c).
* ``laplacian``: the depinning neighbour (SPEC §5), G(0) = -1, +1/(2d) on the
  2d nearest neighbours.
* ``meanfield``: the event kernel is G(0) = -1, 1/(N-1) at every other site,
  plus eta(r - R): eta a zero-sum Gaussian field of standard deviation
  ``std/sqrt(N)`` (drawn once from the scene seed) and R a centre drawn
  afresh for every event, so every event kicks every site by a new,
  spatially unstructured random amount (Hebraud-Lequeux). ``propagator``
  returns the deterministic part (the average over R), ``meanfield_noise``
  the field eta. A quenched random G(r) (no R) was tried first: a pair of
  sites then kicks each other by the same amount at every yield, and P(x) did
  not become linear. In Hebraud-Lequeux terms alpha = std^2 / 2; for
  alpha >= 1/2 (std >= 1) there is no yield stress, hence the default 0.5.

``fixed_strain=True`` gives G - 1/N (each event lowers Sigma by dgamma/N).
"""
from __future__ import annotations

import functools
import math

import numpy as np
import pyfftw

from .scene import Scene

_PLANNER = "FFTW_ESTIMATE"  # kernels are built once; measuring plans would cost more than it saves


def exact_cos(x: float) -> float:
    """cos of the double ``x`` (|x| <= 4), rounded once to the nearest double: its Taylor series in 50-digit
    decimal arithmetic on the exact binary value of ``x``. numpy's vectorised cos takes another SIMD path on
    AVX-512 than on AVX2 and the two differ in the last bit for some arguments; the lattice symbol has only
    L distinct values, so the propagator can afford a cos that is the same on every machine."""
    import decimal
    if not abs(x) <= 4.0:
        raise ValueError(f"exact_cos: |x| = {abs(x)!r} > 4 (the series is summed for the FFT grid's |k| <= pi)")
    ctx = decimal.Context(prec=50)
    x2 = ctx.multiply(decimal.Decimal(x), decimal.Decimal(x))  # Decimal(float) is the exact binary value
    term, total, n = decimal.Decimal(1), decimal.Decimal(1), 0
    tiny = decimal.Decimal("1e-45")
    while abs(term) > tiny:
        n += 2
        term = ctx.minus(ctx.divide(ctx.multiply(term, x2), decimal.Decimal(n * (n - 1))))  # ctx: 50 digits
        total = ctx.add(total, term)
    return float(total)


def _rfft_grid_q2(d: int, L: int, discretisation: str) -> list[np.ndarray]:
    """k_a^2 (or its lattice form) for each axis, broadcastable on the rfftn grid."""
    out = []
    for a in range(d):
        n = L // 2 + 1 if a == d - 1 else L
        k = 2 * np.pi * (np.arange(n) if a == d - 1 else np.fft.fftfreq(L) * L) / L
        q2 = k ** 2 if discretisation == "continuum" else 2.0 - 2.0 * np.array([exact_cos(v) for v in k])
        shape = [1] * d
        shape[a] = n
        out.append(q2.reshape(shape))
    return out


def eshelby_fourier(d: int, L: int, discretisation: str = "continuum") -> np.ndarray:
    """G(k) of SPEC §1 on the rfftn grid (before real-space normalisation), G(0) = 0."""
    q2 = _rfft_grid_q2(d, L, discretisation)
    k2 = sum(q2)
    if d == 2:
        num = 4.0 * q2[0] * q2[1]
    else:
        num = 4.0 * q2[0] * q2[1] + q2[2] * k2
    with np.errstate(invalid="ignore", divide="ignore"):
        G = -num / k2 ** 2
    G.flat[0] = 0.0
    return np.ascontiguousarray(np.broadcast_to(G, k2.shape), dtype=np.float64)


def _irfftn(Ghat: np.ndarray, shape: tuple) -> np.ndarray:
    a = pyfftw.empty_aligned(Ghat.shape, dtype="complex128")
    plan = pyfftw.builders.irfftn(a, s=shape, axes=tuple(range(len(shape))), planner_effort=_PLANNER)
    a[...] = Ghat
    return np.array(plan(), dtype=np.float64)


def _exact_zero_sum(G: np.ndarray) -> None:
    """Put the rounding residue of sum(G) on the farthest site, so sum(G) == 0 to ~1e-20.

    Mean-stress conservation over 1e7 events rests on this.
    """
    far = tuple(s // 2 for s in G.shape)
    G[far] -= math.fsum(G.ravel())


def symmetrised(G: np.ndarray) -> np.ndarray:
    """G with every value taken from its orbit's representative under the kernel's symmetries: each axis
    flip r_a -> -r_a and the swap of the two shear axes x, y (SPEC §1's xy-shear kernel has them in 2D and
    3D; so has the laplacian). The transform leaves rounding-level asymmetry (~1e-17); made exact here, once,
    the deferred far field (engine/farfield.py) can read a folded table of 1/8 (2D) or 1/16 (3D) of the
    lattice and get the very values the direct path reads from the full one. For odd L the zero-sum residue
    (put on the farthest site afterwards, which no flip fixes there) leaves G symmetric only to ~1e-20."""
    L = G.shape[0]
    f = np.minimum(np.arange(L), L - np.arange(L))
    fx, fy = f[:, None], f[None, :]
    hi, lo = np.maximum(fx, fy), np.minimum(fx, fy)
    if G.ndim == 2:
        return np.ascontiguousarray(G[hi, lo])
    return np.ascontiguousarray(G[hi[:, :, None], lo[:, :, None], f[None, None, :]])


def conserved_modes(d: int, L: int, kernel: str, discretisation: str = "continuum") -> np.ndarray:
    """Boolean mask on the rfftn grid of the modes no yield or kick can change, k = 0 included."""
    shape = (L,) * (d - 1) + (L // 2 + 1,)
    if kernel == "eshelby":
        Ghat = eshelby_fourier(d, L, discretisation)
        mask = np.abs(Ghat) < 1e-12
    else:
        mask = np.zeros(shape, dtype=bool)
    mask.flat[0] = True
    return mask


@functools.lru_cache(maxsize=16)
def _build(d: int, L: int, kernel: str, discretisation: str, meanfield_std: float, seed: int) -> np.ndarray:
    N = L ** d
    shape = (L,) * d
    if kernel == "eshelby":
        G = _irfftn(eshelby_fourier(d, L, discretisation), shape)
        G /= -G.flat[0]
        G.flat[0] = -1.0
        G = symmetrised(G)
        _exact_zero_sum(G)
    elif kernel == "laplacian":
        G = np.zeros(shape)
        G.flat[0] = -1.0
        for a in range(d):
            for step in (1, -1):
                idx = [0] * d
                idx[a] = step % L
                G[tuple(idx)] += 1.0 / (2 * d)
    elif kernel == "meanfield":
        G = np.full(shape, 1.0 / (N - 1))
        G.flat[0] = -1.0
        _exact_zero_sum(G)
    elif kernel == "meanfield_noise":
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2 ** 32 + 7,)))
        G = rng.normal(0.0, meanfield_std / math.sqrt(N), size=shape)
        G -= G.mean()
        _exact_zero_sum(G)
    else:
        raise ValueError(f"model.kernel = {kernel!r}: one of eshelby, laplacian, meanfield")
    G.setflags(write=False)
    return G


def propagator(d: int, L: int, kernel: str = "eshelby", discretisation: str = "continuum",
               fixed_strain: bool = False, meanfield_std: float = 0.5, seed: int = 0) -> np.ndarray:
    """Real-space propagator G(r) (a read-only array, cached per process)."""
    G = _build(d, L, kernel, discretisation, float(meanfield_std), int(seed) if kernel == "meanfield" else 0)
    if fixed_strain:
        G = G - 1.0 / G.size
    return G


def meanfield_noise(d: int, L: int, std: float = 0.5, seed: int = 0) -> np.ndarray:
    """The zero-sum random field eta of the meanfield kernel (read-only, cached)."""
    return _build(d, L, "meanfield_noise", "continuum", float(std), int(seed))


def scene_propagator(scene: Scene, fixed_strain: bool = False) -> np.ndarray:
    return propagator(scene.lattice.d, scene.lattice.L, scene.model.kernel, scene.model.discretisation,
                      fixed_strain, scene.model.meanfield_std, scene.run.seed)


@functools.lru_cache(maxsize=16)
def _doubled(d, L, kernel, discretisation, meanfield_std, seed, dtype) -> np.ndarray:
    """The engine's layout: shape (n0, n1, 2*n2) with G_doubled[a, b, c] = G[a, b, c mod n2].

    For ``meanfield`` the engine applies the noise field eta this way and the
    deterministic part as a threshold shift (see engine/core.py).

    A yield at column i2 then updates each target row with the contiguous slice
    G_doubled[a, b, n2 - i2 : 2*n2 - i2], one vectorisable run per row. In 2D the array
    is given a leading axis of length 1 so 2D and 3D share one code path.
    """
    G = _build(d, L, "meanfield_noise" if kernel == "meanfield" else kernel, discretisation, meanfield_std, seed)
    G3 = G.reshape((1,) * (3 - d) + G.shape)
    G_doubled = np.ascontiguousarray(np.concatenate([G3, G3], axis=2), dtype=dtype)
    G_doubled.setflags(write=False)
    return G_doubled


def engine_propagator(scene: Scene) -> np.ndarray:
    m = scene.model
    return _doubled(scene.lattice.d, scene.lattice.L, m.kernel, m.discretisation, float(m.meanfield_std),
                    int(scene.run.seed) if m.kernel == "meanfield" else 0, scene.engine.precision)


def project_conserved(field: np.ndarray, mask: np.ndarray, mean: float) -> np.ndarray:
    """Remove ``field``'s content in the conserved modes ``mask`` and set its mean to ``mean``."""
    shape = field.shape
    a = pyfftw.empty_aligned(shape, dtype="float64")
    fwd = pyfftw.builders.rfftn(a, axes=tuple(range(len(shape))), planner_effort=_PLANNER)
    a[...] = field
    F = fwd().copy()
    F[mask] = 0.0
    out = _irfftn(F, shape)
    out += mean
    return out
