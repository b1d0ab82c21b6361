"""A slow, obviously-correct numpy version of the automaton (SPEC §1-2).

No bookkeeping tricks: the physical stress field is stored as is, the full
propagator is rolled onto the yielding site, the unstable set is recomputed
from x = 1 - sigma <= 0 after every update. It draws from the same Generator,
in the same order, as the engine documents (engine/core.py), so for the same
(scene, index) both must yield the same sites in the same order.
"""
import math

import numpy as np

from epm_mpi import kernels
from epm_mpi.protocols import initial_stress, realisation_seed


def reference_yields(scene, index, n_events, max_steps=10 ** 6):
    d, L, N = scene.lattice.d, scene.lattice.L, scene.N
    kind = scene.protocol.kind
    rng = np.random.Generator(np.random.PCG64(realisation_seed(scene, index)))
    sigma = initial_stress(scene, rng).reshape((L,) * d)
    fixed_strain = kind in ("extremal", "fixed_rate")
    G = kernels.scene_propagator(scene, fixed_strain=fixed_strain)
    eps, A = scene.model.eps, scene.protocol.A
    target = max(1, round(scene.protocol.fraction * N))
    forced = -1  # a site brought exactly to threshold by a load, until the field next changes
    out = []

    def unstable():
        u = (1.0 - sigma).ravel() <= 0
        if forced >= 0:
            u[forced] = True
        return np.flatnonzero(u)

    annealed = scene.model.kernel == "meanfield"
    eta = kernels.meanfield_noise(d, L, scene.model.meanfield_std, scene.run.seed)

    def shifted(K, site):
        return np.roll(K, np.unravel_index(site, sigma.shape), axis=tuple(range(d)))

    def apply(site, amp, kernel_fixed_strain=fixed_strain):
        nonlocal sigma, forced
        K = G if kernel_fixed_strain else kernels.scene_propagator(scene)
        sigma = sigma + amp * shifted(K, site)
        if annealed:  # SPEC §5: a fresh unstructured random kick per event
            sigma = sigma + amp * shifted(eta, int(rng.random() * N))
        forced = -1

    def load_weakest(stable_only):
        nonlocal sigma, forced
        flat = sigma.ravel().copy()
        if stable_only:
            flat[unstable()] = -np.inf
        j = int(np.argmax(flat))
        sigma = sigma + (1.0 - flat[j])
        forced = j

    def yield_site(site, e):
        dg = sigma.ravel()[site] + e
        apply(site, dg)
        out.append(site)

    for _ in range(max_steps):
        if len(out) >= n_events:
            break
        u = unstable()
        if kind == "fixed_rate":
            while u.size < target:
                load_weakest(stable_only=True)
                u = unstable()
        if u.size == 0:
            if kind == "extremal":
                load_weakest(stable_only=False)
            elif scene.protocol.kick == "weakest":
                j = int(np.argmax(sigma))
                yield_site(j, eps * (2.0 * rng.random() - 1.0))
            elif scene.protocol.kick == "propagator_same_centre" and not annealed:
                # the variant: one centre, kicked n times at once (n A G(r_ij) >= x_j for some j)
                i = int(rng.random() * N)
                while unstable().size == 0:
                    g = shifted(kernels.scene_propagator(scene), i).ravel()
                    x = (1.0 - sigma).ravel()
                    n = max(1, math.ceil(np.min(x[g > 0] / (A * g[g > 0]))))
                    apply(i, n * A, kernel_fixed_strain=False)
            else:
                # SPEC §2(a), the paper's rule: every kick has its own uniformly random centre (one
                # rng.random() each, drawn before the kick), kicks until some site is unstable
                while unstable().size == 0:
                    apply(int(rng.random() * N), A, kernel_fixed_strain=False)
            continue
        n = u.size
        _wait = -math.log1p(-rng.random()) / n
        site = int(u[int(rng.random() * n)])
        yield_site(site, eps * (2.0 * rng.random() - 1.0))
    return np.array(out)
