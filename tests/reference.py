"""A slow, obviously-correct numpy version of the automaton (SPEC §1-2).

No bookkeeping tricks: the physical stress field is stored as is, the full
propagator is rolled onto the yielding site, the unstable set is recomputed
from x = 1 - sigma <= 0 after every update, Sigma is the mean of the field.
The propagators are built here from their definitions (the closed-form
Fourier symbol of SPEC §1 for eshelby, SPEC §5 for laplacian and meanfield),
not taken from ``epm_mpi.kernels``. It draws from the same Generator, in the
same order, as the engine documents (engine/core.py), so for the same
(scene, index) both must yield the same sites in the same order.

The only input shared with the package is data, not physics: the initial
field (``protocols.initial_stress``), the realisation seed, and the quenched
random field eta of the meanfield kernel (``kernels.meanfield_noise``).

``reference_yields`` gives the order of yielding sites; ``reference_run``
runs a scene as the protocol driver documents (warm-up to the first rest past
``run.warmup_strain``, then recording until the first rest past ``run.strain``)
and returns per-event times and, per recorded avalanche, S, T, the onset
stress and the drive.
"""
import math

import numpy as np

from epm_mpi import kernels
from epm_mpi.protocols import initial_stress, realisation_seed


def _q2(d, L, discretisation):
    """k_a^2 on the full FFT grid, one broadcastable array per axis (continuum or lattice form)."""
    out = []
    for a in range(d):
        k = 2 * np.pi * np.fft.fftfreq(L)  # k = 2 pi n / L, n in [-L/2, L/2)
        q2 = k ** 2 if discretisation == "continuum" else 2.0 - 2.0 * np.cos(k)
        shape = [1] * d
        shape[a] = L
        out.append(q2.reshape(shape))
    return out


def eshelby_symbol(d, L, discretisation="continuum"):
    """SPEC §1: G(k) = -4 kx^2 ky^2 / k^4 (2D), -(4 kx^2 ky^2 + kz^2 k^2) / k^4 (3D), G(0) = 0."""
    q = _q2(d, L, discretisation)
    k2 = sum(q)
    num = 4 * q[0] * q[1] + (q[2] * k2 if d == 3 else 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        G = -num / k2 ** 2
    G = np.broadcast_to(G, (L,) * d).copy()
    G[(0,) * d] = 0.0
    return G


def propagator(d, L, kernel="eshelby", discretisation="continuum", fixed_strain=False):
    """G(r) from its definition; eshelby normalised so that the yielding site drops by dgamma."""
    N = L ** d
    if kernel == "eshelby":
        G = np.fft.ifftn(eshelby_symbol(d, L, discretisation)).real
        G = G / -G[(0,) * d]
    elif kernel == "laplacian":  # SPEC §5: -1 on the site, +1/(2d) on each of its 2d neighbours
        G = np.zeros((L,) * d)
        G[(0,) * d] = -1.0
        for a in range(d):
            for step in (1, -1):
                idx = [0] * d
                idx[a] = step % L
                G[tuple(idx)] += 1.0 / (2 * d)
    elif kernel == "meanfield":  # deterministic part: what the site loses is shared by the N - 1 others
        G = np.full((L,) * d, 1.0 / (N - 1))
        G[(0,) * d] = -1.0
    else:
        raise ValueError(kernel)
    return G - 1.0 / N if fixed_strain else G


#: The protocols this reference has a rule for (SPEC §2), written out here and not read from the package's
#: registry: a newly registered protocol needs its own rule below before the engine is compared with it.
KNOWN_PROTOCOLS = ("extremal", "fixed_stress", "fixed_rate")


class Automaton:
    """The stress field of one realisation and the rules of SPEC §1-2, applied literally."""

    def __init__(self, scene, index):
        self.scene = scene
        d, L, N = scene.lattice.d, scene.lattice.L, scene.N
        self.d, self.L, self.N = d, L, N
        self.kind = scene.protocol.kind
        if self.kind not in KNOWN_PROTOCOLS:
            raise NotImplementedError(f"the reference has no rule for protocol {self.kind!r}")
        self.rng = np.random.Generator(np.random.PCG64(realisation_seed(scene, index)))
        self.sigma = initial_stress(scene, self.rng).reshape((L,) * d)
        m = scene.model
        self.fixed_strain = self.kind in ("extremal", "fixed_rate")
        self.G_yield = propagator(d, L, m.kernel, m.discretisation, self.fixed_strain)
        self.G_kick = propagator(d, L, m.kernel, m.discretisation, False)
        self.annealed = m.kernel == "meanfield"
        self.eta = kernels.meanfield_noise(d, L, m.meanfield_std, scene.run.seed) if self.annealed else None
        self.eps, self.A = m.eps, scene.protocol.A
        self.target = max(1, round(scene.protocol.fraction * N))
        self.forced = -1  # a site brought exactly to threshold by a load, until the field next changes
        self.time = 0.0
        self.gamma = 0.0  # total plastic strain, sum over sites
        self.int_sigma_dt = 0.0
        self.counts = dict(events=0, avalanches=0, kicks=0, loads=0)
        self.sites, self.times, self.dgammas, self.sigmas = [], [], [], []  # per event; Sigma before and after
        self.rows = []  # closed avalanches: dict(S, T, sigma0, drive, events, gamma0, time0)
        self.av = None
        if self.unstable().size:  # the initial relaxation is an avalanche like any other
            self.av = dict(S=0.0, t_first=None, t_last=None, sigma0=self.Sigma(), drive=0.0, events=0,
                           gamma0=0.0, time0=0.0)

    def Sigma(self):
        return float(self.sigma.mean())

    def unstable(self):
        u = (1.0 - self.sigma).ravel() <= 0
        if self.forced >= 0:
            u[self.forced] = True
        return np.flatnonzero(u)

    def _shifted(self, K, site):
        return np.roll(K, np.unravel_index(site, self.sigma.shape), axis=tuple(range(self.d)))

    def apply(self, site, amp, K):
        self.sigma = self.sigma + amp * self._shifted(K, site)
        if self.annealed:  # SPEC §5: a fresh unstructured random kick per event
            self.sigma = self.sigma + amp * self._shifted(self.eta, int(self.rng.random() * self.N))
        self.forced = -1

    def load_weakest(self, stable_only):
        """Raise every stress until the weakest (stable) site is exactly at threshold; return the rise."""
        flat = self.sigma.ravel().copy()
        if stable_only:
            flat[self.unstable()] = -np.inf
        j = int(np.argmax(flat))
        rise = 1.0 - flat[j]
        self.sigma = self.sigma + rise
        self.forced = j
        self.counts["loads"] += 1
        return rise

    def yield_site(self, site, e):
        dg = float(self.sigma.ravel()[site]) + e
        before = self.Sigma()
        self.apply(site, dg, self.G_yield)
        self.gamma += dg
        self.counts["events"] += 1
        self.sites.append(site)
        self.times.append(self.time)
        self.dgammas.append(dg)
        self.sigmas.append((before, self.Sigma()))
        if self.av is not None:
            av = self.av
            av["S"] += dg
            av["events"] += 1
            if av["t_first"] is None:
                av["t_first"] = self.time
            av["t_last"] = self.time

    def _start(self, drive):
        self.av = dict(S=0.0, t_first=None, t_last=None, sigma0=self.Sigma(), drive=float(drive), events=0,
                       gamma0=self.gamma, time0=self.time)

    def close(self):
        av, self.av = self.av, None
        t1 = av["t_last"] if av["t_last"] is not None else self.time
        t0 = av["t_first"] if av["t_first"] is not None else self.time
        self.rows.append(dict(S=av["S"], T=t1 - t0, sigma0=av["sigma0"], drive=av["drive"], events=av["events"],
                              gamma0=av["gamma0"], time0=av["time0"]))
        self.counts["avalanches"] += 1

    def restart(self):
        """At rest (not fixed_rate): start the next avalanche by the protocol's drive (SPEC §2)."""
        if self.kind == "extremal":
            self._start(self.load_weakest(stable_only=False))  # the onset stress includes the load
        elif self.scene.protocol.kick == "weakest":
            j = int(np.argmax(self.sigma))
            self._start(1.0 - float(self.sigma.ravel()[j]))
            self.counts["kicks"] += 1
            self.yield_site(j, self.eps * (2.0 * self.rng.random() - 1.0))
        elif self.scene.protocol.kick == "propagator_same_centre" and not self.annealed:
            # the variant: one centre, kicked n times at once (the smallest n with n A G(r_ij) >= x_j)
            i = int(self.rng.random() * self.N)
            n = 0
            while self.unstable().size == 0:
                g = self._shifted(self.G_kick, i).ravel()
                x = (1.0 - self.sigma).ravel()
                m = max(1, math.ceil(np.min(x[g > 0] / (self.A * g[g > 0]))))
                self.apply(i, m * self.A, self.G_kick)
                n += m
            self.counts["kicks"] += n
            self._start(n)
        else:
            # SPEC §2(a), the paper's rule: every kick has its own uniformly random centre (one
            # rng.random() each, drawn before the kick), kicks until some site is unstable
            n = 0
            while self.unstable().size == 0:
                self.apply(int(self.rng.random() * self.N), self.A, self.G_kick)
                n += 1
            self.counts["kicks"] += n
            self._start(n)

    def event(self):
        """One Gillespie event: waiting time Exp(n), then a uniformly chosen unstable site yields."""
        u = self.unstable()
        n = u.size
        wait = -math.log1p(-self.rng.random()) / n
        self.int_sigma_dt += self.Sigma() * wait
        self.time += wait
        site = int(u[int(self.rng.random() * n)])
        self.yield_site(site, self.eps * (2.0 * self.rng.random() - 1.0))

    def top_up(self):
        """fixed_rate: load the weakest stable site until round(fraction N) sites are unstable."""
        while self.unstable().size < self.target:
            self.load_weakest(stable_only=True)

    def run_until(self, rest_target, limit_target, max_events=None):
        """Advance as the engine's run_chunk does; return 'rest', 'limit' or 'events'."""
        ev0 = self.counts["events"]
        while True:
            if max_events is not None and self.counts["events"] - ev0 >= max_events:
                return "events"
            if self.unstable().size == 0:
                if self.kind == "fixed_rate":
                    if self.av is None:
                        self._start(0.0)
                    self.top_up()
                    continue
                if self.av is not None:
                    self.close()
                if self.gamma >= rest_target:
                    return "rest"
                if self.gamma >= limit_target:
                    return "limit"
                self.restart()
                continue
            if self.gamma >= limit_target:
                return "limit"
            self.event()
            if self.kind == "fixed_rate":
                self.top_up()


def reference_yields(scene, index, n_events):
    """The first ``n_events`` yielding sites of realisation ``index``, in order."""
    a = Automaton(scene, index)
    a.run_until(math.inf, math.inf, max_events=n_events)
    return np.array(a.sites[:n_events])


def reference_run(scene, index):
    """Run realisation ``index`` as the protocol driver documents (protocols.py) and return what it records.

    Warm-up ends at the first rest with gamma >= run.warmup_strain (or, flowing,
    once past it plus a slack); recording ends at the first rest with gamma >=
    run.strain past its start. Recorded avalanches are those that start while
    recording. Returns a dict: the avalanche rows (S, T, sigma0, drive, events),
    the recorded counts, strain and time, every event's time and dgamma, the
    flow windows (time, strain, integral of Sigma dt, events) when "flow" is
    recorded, Sigma of the field before and after every recorded event
    (``event_sigma``, shape (events, 2)), and
    the automaton itself (its final field).
    """
    sc = scene
    N, r = sc.N, sc.run
    flow = "flow" in sc.record
    a = Automaton(sc, index)

    def slack(span):
        return 0.0 if a.kind == "fixed_rate" else N * max(2.0, 0.1 * span)

    W = r.warmup_strain * N
    a.run_until(W, W + slack(r.warmup_strain))
    g0, t0, c0, ev_start, rows0 = a.gamma, a.time, dict(a.counts), a.counts["events"], len(a.rows)
    end = g0 + r.strain * N
    wsize = r.strain * N / sc.observables.flow_windows
    window, windows = 0, []
    mark = (a.time, a.gamma, a.int_sigma_dt, a.counts["events"])
    while True:
        limit = end + slack(r.strain)
        if flow:
            limit = min(limit, g0 + (window + 1) * wsize)
        why = a.run_until(end, limit)
        if flow and (a.gamma >= g0 + (window + 1) * wsize or a.gamma >= end):
            now = (a.time, a.gamma, a.int_sigma_dt, a.counts["events"])
            if window < sc.observables.flow_windows:
                windows.append((now[0] - mark[0], (now[1] - mark[1]) / N, now[2] - mark[2], now[3] - mark[3]))
            window += 1
            mark = now
        if a.gamma >= end and (why == "rest" or (why == "limit" and (flow or a.kind == "fixed_rate"))
                               or a.gamma >= limit):
            break
    rows = [row for row in a.rows[rows0:] if row["gamma0"] >= g0]
    col = {k: np.array([row[k] for row in rows]) for k in ("S", "T", "sigma0", "drive", "events")}
    return dict(aval=col, counts={k: a.counts[k] - c0[k] for k in a.counts}, strain=(a.gamma - g0) / N,
                time=a.time - t0, event_times=np.array(a.times[ev_start:]), 
                event_sigma=np.array(a.sigmas[ev_start:]),
                event_dgamma=np.array(a.dgammas[ev_start:]), flow_windows=np.array(windows), automaton=a)
