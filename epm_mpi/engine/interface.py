"""The engine's interface by name: its state, its parameters, its buffers, and the calls into it.

The numba functions of ``engine/core.py`` keep their positional signatures, so the compiled engine is
the code it was before the containers (the issue-15 benchmark compares them). Python code holds the
arrays and numbers here, by name, and calls the engine only through the functions below: each positional
call is spelled once, so an argument cannot be swapped or left out at a call site.

Checklist, "add an engine argument": a field here (state, parameter or buffer), the parameter of the
numba function, and its place in the one call below that passes it.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from . import core
from .layout import N_IC, N_SC


@dataclass(eq=False)
class EngineState:
    """Everything the engine advances in place (core.py's module docstring explains each array)."""

    stress: np.ndarray  # s: stored stress; sigma_j = s_j + 1 - scalars[THR]
    plastic_strain: np.ndarray  # gpl: plastic strain per site
    unstable: np.ndarray  # unst: uint8, 1 where the site is unstable
    fenwick: np.ndarray  # tree: Fenwick tree over ``unstable`` (N + 1 entries)
    row_counts: np.ndarray  # rowc: int32 per row (layout.RC_*)
    row_bounds: np.ndarray  # rowb: float64 per row (layout.RB_*); derived, never saved
    scalars: np.ndarray  # sc: float64 slots layout.THR, TIME, ...
    int_scalars: np.ndarray  # ic: int64 slots layout.NUNST, IN_AVALANCHE, ...
    rng: np.random.Generator  # the realisation's random stream (only rng.random() is drawn)

    @classmethod
    def empty(cls, stress: np.ndarray, row_counts: np.ndarray, row_bounds: np.ndarray,
              rng: np.random.Generator) -> "EngineState":
        """A state with the given stress field and row arrays, nothing unstable, zero scalars and strain."""
        N = stress.size
        return cls(stress=stress, plastic_strain=np.zeros(N), unstable=np.zeros(N, np.uint8),
                   fenwick=np.zeros(N + 1, np.int32), row_counts=row_counts, row_bounds=row_bounds,
                   scalars=np.zeros(N_SC), int_scalars=np.zeros(N_IC, np.int64), rng=rng)


@dataclass(frozen=True, kw_only=True)
class EngineParams:
    """What the dynamics of one realisation is: fixed while it runs. Keyword-only, and typed on entry.

    The types are the ones numba compiled the engine for: an int where a float was (or the reverse)
    would compile a second specialisation, not change a result; they are coerced so that neither happens.
    """

    propagator: np.ndarray  # G_doubled: each propagator row stored twice (kernels.engine_propagator)
    shape: tuple  # (n0, n1, n2): the lattice as rows of n2 sites (n0 = 1 in 2D)
    protocol: int  # layout.EXTREMAL, FIXED_STRESS, FIXED_RATE (registry.ProtocolSpec.engine_code)
    kick: int  # layout.KICK_*: the rule that restarts a fixed-stress avalanche
    kick_amplitude: float  # protocol.A
    eps: float  # model.eps: half-width of the uniform noise added to each yield's dgamma
    fixed_strain: bool  # the kernel G - 1/N (each yield lowers Sigma by dgamma/N)
    annealed: bool  # meanfield kernel: a fresh noise centre per event
    n_target: int  # fixed_rate: the number of sites held unstable
    max_kicks: int  # engine.max_kicks
    stepped: bool  # time-stepped dynamics (else exact Gillespie events)
    dt: float  # time step of the stepped dynamics
    fft_threshold: int  # yields per step from which a step is one FFT batch
    threads: int = 1  # engine.threads: numba threads sharing each event's rows (core.threaded), >1 on large lattices

    def __post_init__(self):
        for name, kind in (("protocol", int), ("kick", int), ("kick_amplitude", float), ("eps", float),
                           ("fixed_strain", bool), ("annealed", bool), ("n_target", int), ("max_kicks", int),
                           ("stepped", bool), ("dt", float), ("fft_threshold", int), ("threads", int)):
            object.__setattr__(self, name, kind(getattr(self, name)))
        object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))

    def replace(self, **changes) -> "EngineParams":
        return dataclasses.replace(self, **changes)


@dataclass(eq=False)
class EngineBuffers:
    """What the engine writes besides the state: output rows and the yields of a time step."""

    avalanches: np.ndarray  # buf: one row per finished avalanche (layout.B_*), int_scalars[NBUF] of them
    trace: np.ndarray  # the site of each yield, while there is room (tests)
    yield_site: np.ndarray  # ysite: the sites of a time step's yields (stepped dynamics; else a placeholder)
    yield_dgamma: np.ndarray  # ydg: their dgamma
    yield_centre: np.ndarray  # ycentre: where each one's propagator is centred (annealed: a random centre)


def _entry(params: EngineParams, name: str):
    """core's entry point ``name``: the one-thread one, or with params.threads > 1 on a lattice of at least
    core.PARALLEL_MIN_SITES sites the threaded one (core.threaded), numba's thread count set to params.threads
    (at most NUMBA_NUM_THREADS: the cores numba found, unless the environment says otherwise)."""
    if params.threads <= 1 or math.prod(params.shape) < core.PARALLEL_MIN_SITES:
        return getattr(core, name)
    nb.set_num_threads(min(params.threads, nb.config.NUMBA_NUM_THREADS))
    return core.threaded().get(name, getattr(core, name))  # an entry point that never updates has no copy


def run_chunk(state: EngineState, params: EngineParams, buffers: EngineBuffers, *, rest_target: float,
              limit_target: float, max_events: int) -> int:
    """core.run_chunk: advance until a stop condition; its code (layout.REST, STRAIN_LIMIT, ...).

    Targets in total plastic strain (N gamma): stop at rest past ``rest_target``, or anywhere past
    ``limit_target``.
    """
    p, st, b = params, state, buffers
    return _entry(p, "run_chunk")(st.stress, st.plastic_strain, st.unstable, st.fenwick, st.row_counts, st.row_bounds,
                          p.propagator, *p.shape, st.scalars, st.int_scalars, st.rng,
                          p.protocol, p.kick, p.kick_amplitude, p.eps, p.fixed_strain, p.annealed, p.n_target,
                          p.max_kicks, b.avalanches, float(rest_target), float(limit_target), int(max_events),
                          b.trace, p.stepped, p.dt, p.fft_threshold, b.yield_site, b.yield_dgamma,
                          b.yield_centre)


def finish_fft_step(state: EngineState, params: EngineParams, buffers: EngineBuffers, conv: np.ndarray,
                    top_window: np.ndarray) -> None:
    """core.finish_fft_step: apply a step's convolution ``conv`` and finish the step run_chunk left (FFT_STEP)."""
    p, st, b = params, state, buffers
    _entry(p, "finish_fft_step")(st.stress, st.plastic_strain, st.unstable, st.fenwick, st.row_counts, st.row_bounds,
                         p.propagator, st.scalars, st.int_scalars, conv, b.yield_site, b.yield_dgamma, p.dt,
                         p.protocol, p.fixed_strain, p.annealed, p.n_target, top_window)


def apply_kernel(state: EngineState, params: EngineParams, site: int, amp: float) -> None:
    """core.apply_kernel: one event of amplitude ``amp`` at ``site`` at the current threshold."""
    st = state
    st.int_scalars[core.NUNST] = core.apply_kernel(
        st.stress, st.unstable, st.fenwick, st.row_counts, st.row_bounds, params.propagator, *params.shape, site,
        amp, st.scalars[core.THR], st.int_scalars[core.NUNST])


def rebuild_unstable(state: EngineState, threshold: float) -> int:
    """core.rebuild_unstable: the unstable set and row bounds from the stress field; returns their number."""
    st = state
    return core.rebuild_unstable(st.stress, st.unstable, st.fenwick, st.row_counts, st.row_bounds, threshold,
                                 st.stress, False)
