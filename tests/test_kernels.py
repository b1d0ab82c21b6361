"""Sum rules and shape of the propagators (SPEC §1, §5): the first tests of an EPM."""
import math

import numpy as np
import pytest

from epm_mpi import kernels

from reference import eshelby_symbol, propagator

SIZES_2D = [2, 3, 4, 7, 16, 33]
SIZES_3D = [2, 3, 4, 8, 9]


@pytest.mark.parametrize("disc", ["continuum", "lattice"])
@pytest.mark.parametrize("L", SIZES_2D)
def test_eshelby_2d_sum_rules(L, disc):
    G = kernels.propagator(2, L, "eshelby", disc)
    assert abs(math.fsum(G.ravel())) < 1e-15
    # every line and every column sums to zero: the kx = 0 and ky = 0 modes vanish
    np.testing.assert_allclose(G.sum(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(G.sum(axis=1), 0.0, atol=1e-12)
    # even and symmetric under x <-> y, as G(k) is
    np.testing.assert_allclose(G, G.T, atol=1e-13)
    np.testing.assert_allclose(G, np.roll(G[::-1, ::-1], 1, axis=(0, 1)), atol=1e-13)


@pytest.mark.parametrize("disc", ["continuum", "lattice"])
@pytest.mark.parametrize("L", SIZES_3D)
def test_eshelby_3d_sum_rules(L, disc):
    G = kernels.propagator(3, L, "eshelby", disc)
    assert abs(math.fsum(G.ravel())) < 1e-15
    # planes normal to x and to y sum to zero ...
    np.testing.assert_allclose(G.sum(axis=(1, 2)), 0.0, atol=1e-12)
    np.testing.assert_allclose(G.sum(axis=(0, 2)), 0.0, atol=1e-12)
    # ... planes normal to z do not: G(kx=0, ky=0, kz) = -1, so a z-plane sums to the
    # inverse transform of -1 (off the k=0 mode) in z, rescaled by the G(0) = -1 normalisation.
    pz = G.sum(axis=(0, 1))
    assert np.max(np.abs(pz)) > 1e-3
    # symmetric under x <-> y, even in each coordinate
    np.testing.assert_allclose(G, G.transpose(1, 0, 2), atol=1e-13)
    np.testing.assert_allclose(G, np.roll(G[::-1, :, :], 1, axis=0), atol=1e-13)
    np.testing.assert_allclose(G, np.roll(G[:, :, ::-1], 1, axis=2), atol=1e-13)


def test_eshelby_3d_matches_fourier_form():
    L = 8
    G = kernels.propagator(3, L, "eshelby", "continuum")
    Ghat = np.fft.fftn(G).real
    k = 2 * np.pi * np.fft.fftfreq(L)
    kx, ky, kz = np.meshgrid(k, k, k, indexing="ij")
    k2 = kx ** 2 + ky ** 2 + kz ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        ref = -(4 * kx ** 2 * ky ** 2 + kz ** 2 * k2) / k2 ** 2
    ref[0, 0, 0] = 0.0
    scale = Ghat[1, 0, 1] / ref[1, 0, 1]  # the G(0) = -1 normalisation
    np.testing.assert_allclose(Ghat, scale * ref, atol=1e-12)
    np.testing.assert_allclose(np.fft.fftn(G).imag, 0.0, atol=1e-12)


@pytest.mark.parametrize("disc", ["continuum", "lattice"])
@pytest.mark.parametrize("d,L", [(2, 4), (2, 7), (2, 16), (3, 4), (3, 5), (3, 8)])
def test_eshelby_matches_its_closed_form_symbol_mode_by_mode(d, L, disc):
    """fftn(G) = c * G(k) of SPEC §1 on every mode, with one c; G(0) = -1 follows from the Fourier side.

    The symbol is written out independently in tests/reference.py (full FFT grid, k_a^2 or
    2 - 2 cos k_a). G(0) is the mean of G(k) over the modes, so G(0) = -1 is checked as
    c * mean(G(k)) = -1, not by reading back the value the code sets.
    """
    G = kernels.propagator(d, L, "eshelby", disc)
    F = np.fft.fftn(G)
    np.testing.assert_allclose(F.imag, 0.0, atol=1e-12)  # G is even: a real symbol
    ref = eshelby_symbol(d, L, disc)
    sel = np.abs(ref) > 1e-3
    c = np.median(F.real[sel] / ref[sel])
    np.testing.assert_allclose(F.real, c * ref, atol=1e-12, rtol=1e-12)
    assert abs(c * ref.mean() + 1.0) < 1e-12  # G(r = 0) = (1/N) sum_k G(k) = -1


@pytest.mark.parametrize("d,L", [(2, 8), (3, 6)])
def test_lattice_and_continuum_kernels_differ(d, L):
    """model.discretisation changes the kernel: on the short-range part by more than rounding, not on the sum rules."""
    a = kernels.propagator(d, L, "eshelby", "continuum")
    b = kernels.propagator(d, L, "eshelby", "lattice")
    assert np.max(np.abs(a - b)) > 1e-3
    np.testing.assert_allclose(a, propagator(d, L, "eshelby", "continuum"), atol=1e-14)
    np.testing.assert_allclose(b, propagator(d, L, "eshelby", "lattice"), atol=1e-14)


@pytest.mark.parametrize("d,L", [(2, 3), (2, 8), (3, 3), (3, 4)])
def test_laplacian_symbol(d, L):
    """SPEC §5's kernel in Fourier space: -1 + (1/2d) sum of the 2d neighbours = -(1/2d) sum_a (2 - 2 cos k_a)."""
    F = np.fft.fftn(kernels.propagator(d, L, "laplacian"))
    k = 2 * np.pi * np.fft.fftfreq(L)
    ks = np.meshgrid(*([k] * d), indexing="ij")
    ref = -sum(2 - 2 * np.cos(q) for q in ks) / (2 * d)
    np.testing.assert_allclose(F.real, ref, atol=1e-13)
    np.testing.assert_allclose(F.imag, 0.0, atol=1e-13)


@pytest.mark.parametrize("d,L", [(2, 4), (3, 3)])
def test_meanfield_symbol(d, L):
    """-1 on the site and 1/(N-1) on every other: G(k) = -N/(N-1) off k = 0, and 0 at k = 0 (Sigma conserved)."""
    N = L ** d
    F = np.fft.fftn(kernels.propagator(d, L, "meanfield"))
    ref = np.full((L,) * d, -N / (N - 1))
    ref[(0,) * d] = 0.0
    np.testing.assert_allclose(F.real, ref, atol=1e-13)
    np.testing.assert_allclose(F.imag, 0.0, atol=1e-13)


def test_eshelby_2d_far_field_cos4phi():
    L = 256
    G = kernels.propagator(2, L, "eshelby", "continuum")
    ratios = []
    for r in (10, 14, 20):
        for phi in np.linspace(0, np.pi / 2, 9):
            x, y = int(round(r * np.cos(phi))), int(round(r * np.sin(phi)))
            rr, ph = math.hypot(x, y), math.atan2(y, x)
            c = math.cos(4 * ph)
            if abs(c) > 0.6:
                ratios.append(G[x % L, y % L] * rr ** 2 / c)
    ratios = np.array(ratios)
    # one amplitude A with G = A cos(4 phi) / r^2, to within 15% at these distances on the lattice
    assert np.all(np.sign(ratios) == np.sign(ratios[0]))
    assert np.std(ratios) / abs(np.mean(ratios)) < 0.15


@pytest.mark.parametrize("d,L", [(2, 2), (2, 8), (3, 2), (3, 5)])
def test_fixed_strain_variant_lowers_sigma_by_dgamma_over_N(d, L):
    G = kernels.propagator(d, L, "eshelby", fixed_strain=True)
    N = L ** d
    assert abs(math.fsum(G.ravel()) + 1.0) < 1e-13  # one unit event lowers sum(sigma) by 1, Sigma by 1/N
    np.testing.assert_allclose(G - kernels.propagator(d, L, "eshelby"), -1.0 / N, atol=1e-15)


@pytest.mark.parametrize("d,L", [(2, 2), (2, 5), (3, 3), (3, 4)])
def test_laplacian(d, L):
    G = kernels.propagator(d, L, "laplacian")
    assert G.flat[0] == -1.0
    assert abs(G.sum()) < 1e-15
    nn = sum(G[tuple(np.roll([1] + [0] * (d - 1), a))] for a in range(d))
    if L > 2:
        assert np.count_nonzero(G) == 2 * d + 1
        assert np.isclose(nn, d / (2 * d))
    assert np.all(G.ravel()[1:] >= 0)  # monotonic: every other site is pushed towards threshold


def test_meanfield():
    L = 64
    N = L * L
    G = kernels.propagator(2, L, "meanfield")
    assert G.flat[0] == -1.0
    assert abs(math.fsum(G.ravel())) < 1e-15
    np.testing.assert_allclose(G.ravel()[1:], 1 / (N - 1))
    eta = kernels.meanfield_noise(2, L, std=0.5, seed=3)
    assert abs(math.fsum(eta.ravel())) < 1e-15
    assert 0.45 < eta.std() * math.sqrt(N) < 0.55
    # no space: no correlation between neighbours
    assert abs(np.corrcoef(eta[1:-1, 0], eta[2:, 0])[0, 1]) < 0.2
    np.testing.assert_array_equal(eta, kernels.meanfield_noise(2, L, std=0.5, seed=3))
    assert not np.array_equal(eta, kernels.meanfield_noise(2, L, std=0.5, seed=4))


def test_conserved_modes_mask():
    m2 = kernels.conserved_modes(2, 8, "eshelby")
    assert m2[0, :].all() and m2[:, 0].all() and m2.sum() == 8 + 5 - 1
    m3 = kernels.conserved_modes(3, 6, "eshelby")
    # kz = 0 plane: kx = 0 or ky = 0 axes
    assert m3[0, :, 0].all() and m3[:, 0, 0].all()
    assert m3.sum() == 6 + 6 - 1
    assert kernels.conserved_modes(2, 8, "laplacian").sum() == 1


def test_engine_layout_rows_are_shifted_propagator():
    L = 5
    G = kernels.propagator(2, L)
    from epm_mpi.scene import scene_from_dict
    G_doubled = kernels.engine_propagator(scene_from_dict({}, ["lattice.L=5"]))
    assert G_doubled.shape == (1, L, 2 * L)
    for i2 in range(L):
        np.testing.assert_array_equal(G_doubled[0, 2, L - i2: 2 * L - i2], np.roll(G[2], i2))


def _images(G):
    """G read at every image of r under the kernel's symmetries: each axis flip, and the swap of x and y."""
    out = []
    d = G.ndim
    for flips in range(2 ** d):
        H = G
        for a in range(d):
            if flips >> a & 1:
                H = np.roll(np.flip(H, axis=a), 1, axis=a)  # H(r) = G(-r_a)
        out += [H, np.swapaxes(H, 0, 1)]
    return out


@pytest.mark.parametrize("kernel,disc", [("eshelby", "continuum"), ("eshelby", "lattice"), ("laplacian", "continuum")])
@pytest.mark.parametrize("d,L", [(2, 2), (2, 8), (2, 64), (3, 4), (3, 12)])
def test_even_L_propagators_are_exactly_symmetric(kernel, disc, d, L):
    """Every axis flip and the x-y swap leave G unchanged to the last bit (kernels.symmetrised): the deferred
    far field's folded table then holds exactly the direct path's values; the sum rules survive it."""
    G = kernels.propagator(d, L, kernel, disc)
    for k, H in enumerate(_images(G)):
        assert np.array_equal(H, G), f"image {k} differs by {np.abs(H - G).max():.3g}"
    assert G.flat[0] == -1.0 and abs(math.fsum(G.ravel())) < 1e-15


@pytest.mark.parametrize("d,L", [(2, 7), (3, 5)])
def test_odd_L_propagators_are_symmetric_to_the_zero_sum_residue(d, L):
    G = kernels.propagator(d, L)
    for H in _images(G):
        np.testing.assert_allclose(H, G, rtol=0, atol=1e-15)
