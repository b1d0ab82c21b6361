"""One realisation of a scene: initial state, warm-up, recording.

:class:`Realisation` drives the numba engine (``engine.core.run_chunk``, called
through ``engine.interface`` with its named state and parameters) in chunks and
feeds what it returns to :class:`~epm_mpi.observables.Observables`.
Between chunks it is a plain set of arrays (``get_state`` /
``Realisation.from_state``), which is all a checkpoint needs; the random
stream of realisation ``index`` is ``SeedSequence(run.seed,
spawn_key=(index,))``, so a realisation is fully determined by (scene, index)
and never by which process runs it.

Protocol rules (SPEC §2), as implemented:

* extremal: at rest, lower the stored threshold to the weakest site (every
  stress rises by x_min, recorded as the increment) and mark it unstable; yields
  use the fixed-strain kernel G - 1/N (each lowers Sigma by dgamma/N).
* fixed_stress: kernel G. At rest, ``kick=propagator`` adds A G(r - i), each
  kick at a new uniformly random centre i, until a site is unstable (SPEC
  §2(a); the kicks are not yields: no plastic strain, not part of S);
  ``kick=weakest`` makes the weakest site yield (dgamma = sigma + eps), which
  is the avalanche's first event; ``kick=propagator_same_centre`` is the
  variant that kicks one random centre again and again.
* fixed_rate: fixed-strain kernel; whenever fewer than round(fraction*N)
  sites are unstable, every stress is raised until the weakest stable site
  reaches threshold (the stress is never lowered). Flow samples are
  (time, strain, integral of Sigma dt) per strain window.

Initial state (``model.init = uniform``): sigma_i = init_sigma + u_i with u_i
uniform in [-init_width, init_width], after removing from u every Fourier
mode the kernel conserves (SPEC §1: for eshelby the kx = 0 / ky = 0 axes in
2D, every line and column sum; the kz = 0 planes' x- and y-axes in 3D) and
its mean. Those modes are never changed by the dynamics, so this choice
means no realisation carries a quenched bias in them.

Checklists (docs/architecture.md): add a protocol -- registry.py; add an engine argument --
engine/interface.py; add a fast path -- a scene setting, its switch here, bench.py, tests against exact.
"""
from __future__ import annotations

import json
import logging
import math
import time as _time

import numpy as np

from . import kernels, registry
from .engine import core, farfield, fft, interface
from .engine.interface import EngineBuffers, EngineParams, EngineState
from .observables import Observables
from .scene import Scene, stress_scales

log = logging.getLogger(__name__)


def _engine_codes() -> dict[str, int]:
    """protocol name -> its engine code (registry.ProtocolSpec.engine_code, a constant of engine/core.py)."""
    missing = [p.name for p in registry.PROTOCOLS.values() if not isinstance(getattr(core, p.engine_code, None), int)]
    if missing:
        raise registry.RegistryError(f"protocol(s) {missing} are registered but have no engine branch: "
                                     "engine/core.py defines no constant of that engine_code")
    return {p.name: getattr(core, p.engine_code) for p in registry.PROTOCOLS.values()}


_KIND = _engine_codes()
_KICK = {"propagator": core.KICK_PROPAGATOR, "weakest": core.KICK_WEAKEST,
         "propagator_same_centre": core.KICK_SAME_CENTRE}
BUFFER_ROWS = 4096
_COUNTS = [core.EVENTS, core.AVALANCHES, core.KICKS, core.LOADS]


# Checkpoint keys (the file format, restart.STATE_KEYS; they stay as old files have them) -> EngineState fields.
_STATE_KEYS = {"s": "stress", "gpl": "plastic_strain", "unst": "unstable", "tree": "fenwick", "rowc": "row_counts",
               "sc": "scalars", "ic": "int_scalars"}
# Keys of a checkpoint's run metadata -> Realisation attributes ("mark0": the marks when recording started).
_META_KEYS = {"stage": "stage", "gamma_start": "gamma_start", "next_px": "next_px", "window": "window",
              "window_mark": "window_mark", "sigma_ref": "sigma_ref", "wall": "wall", "mark0": "at_record_start",
              "warmup_span": "warmup_span", "gamma_origin": "gamma_origin"}


class EngineError(RuntimeError):
    """The dynamics could not go on (for example no avalanche after engine.max_kicks kicks)."""


def realisation_seed(scene: Scene, index: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(scene.run.seed, spawn_key=(index,))


def initial_stress(scene: Scene, rng: np.random.Generator) -> np.ndarray:
    """The default initial field: uniform fluctuations with no content in the conserved modes."""
    d, L = scene.lattice.d, scene.lattice.L
    u = scene.model.init_width * (2.0 * rng.random(scene.N) - 1.0)
    mask = kernels.conserved_modes(d, L, scene.model.kernel, scene.model.discretisation)
    return kernels.project_conserved(u.reshape((L,) * d), mask, scene.init_sigma).ravel()


class Realisation:
    """One realisation: the engine's ``state`` (advanced in place), its ``params`` and ``buffers``
    (engine/interface.py), the stage of the run, and the observables fed from them."""

    def __init__(self, scene: Scene, index: int, trace: int = 0, _state: dict | None = None, branch=None,
                 start=None):
        self.scene = scene
        self.index = int(index)
        d, L = scene.lattice.d, scene.lattice.L
        shape3 = (1, L, L) if d == 2 else (L, L, L)
        self.N = scene.N
        propagator = kernels.engine_propagator(scene).reshape(-1)
        self.dtype = np.dtype(scene.engine.precision)
        self.spec = registry.protocol(scene.protocol.kind)
        self.dynamics = scene.engine.dynamics
        p = scene.protocol
        self.params = EngineParams(
            propagator=propagator, shape=shape3, protocol=_KIND[self.spec.name], kick=_KICK[p.kick],
            kick_amplitude=p.A, eps=scene.model.eps, fixed_strain=self.spec.boundary == "fixed_strain",
            annealed=scene.model.kernel == "meanfield", n_target=max(1, round(p.fraction * self.N)),
            max_kicks=scene.engine.max_kicks, stepped=self.dynamics != "exact", dt=scene.engine.dt,
            fft_threshold=0, threads=scene.engine.threads)
        # per-step yield buffers of the time-stepped dynamics (placeholders for exact)
        n_y = self.N if self.dynamics != "exact" else 1
        self.buffers = EngineBuffers(avalanches=np.zeros((BUFFER_ROWS, core.N_B)), trace=np.zeros(trace, np.int64),
                                     yield_site=np.zeros(n_y, np.int64), yield_dgamma=np.zeros(n_y),
                                     yield_centre=np.zeros(n_y, np.int64))
        self.top_window = np.full(1, 0.01)  # fixed_rate FFT steps: width of the top-up's gathering (a speed hint)
        row_arrays = core.row_arrays(propagator, self.N, shape3[2])  # the state's, once it is made
        self.far = None  # the deferred far field (engine/farfield.py), derived data rebuilt at every chunk
        if farfield.chosen(scene):
            self.far = farfield.FarField(propagator, shape3, self.dtype, threads=scene.engine.threads,
                                         planning=scene.engine.fft_planning)
        if self.dynamics != "exact":
            K = kernels.meanfield_noise(d, L, scene.model.meanfield_std, scene.run.seed) if self.params.annealed \
                else kernels.scene_propagator(scene)
            self.conv = fft.Convolver(K, scene.engine.threads, scene.engine.fft_planning, scene.engine.precision)
            self.params = self.params.replace(fft_threshold=self._fft_threshold(*row_arrays))
        self.cmask = kernels.conserved_modes(d, L, scene.model.kernel, scene.model.discretisation)
        self.obs = Observables(scene)
        if branch is not None and start is not None:
            raise ValueError("a realisation starts from a branch or from an equilibration's start, not both")
        if _state is None and branch is not None:
            if not callable(getattr(branch, "discard_strain", None)):  # a TiledStart has none: it goes as start=
                raise TypeError(f"branch: a branching.Branch (an equilibrated state), not {type(branch).__name__}")
            origin = self._from_arrays(branch.arrays, *row_arrays)
            self._start_run(branch.discard_strain(self.scene), origin=origin)
        elif _state is None and start is not None:
            # an equilibration's start (branching.TiledStart): its block rule, not a warm-up, decides when
            # it is stationary, so nothing is discarded here
            self._start_run(0.0, origin=self._from_arrays(start.arrays, *row_arrays))
        elif _state is None:
            self._fresh(*row_arrays)
        else:
            self._restore(_state, *row_arrays)  # the row bounds are not stored: unknown (inf) until each row is next read

    # --- state ---
    def _fresh(self, row_counts: np.ndarray, row_bounds: np.ndarray):
        s = self.scene
        rng = np.random.Generator(np.random.PCG64(realisation_seed(s, self.index)))
        sigma = initial_stress(s, rng)
        self.state = EngineState.empty(sigma.astype(self.dtype), row_counts, row_bounds, rng)
        sc, ic = self.state.scalars, self.state.int_scalars
        sc[core.THR] = 1.0
        sc[core.DELTA] = 1e-3
        sc[core.SBASE] = math.fsum(self.state.stress.astype(np.float64)) / self.N
        self._check_finite("the initial stress field")
        ic[core.NUNST] = interface.rebuild_unstable(self.state, 1.0)
        if ic[core.NUNST] > 0:
            # the initial relaxation is an avalanche like any other (it is never recorded, but a
            # system above Sigma_c that never stops is then reported as flowing)
            ic[core.IN_AVALANCHE] = 1
            sc[core.AV_SIGMA0] = self.sigma()
        self.cmodes = self._modes()[self.cmask]
        self._start_run(s.run.warmup_strain)

    def _from_arrays(self, st: dict, row_counts: np.ndarray, row_bounds: np.ndarray) -> float:
        """The engine state of ``st`` (``branching.BRANCH_KEYS``: a branch's or a tiled start's arrays) with this
        realisation's own random stream; returns the total plastic strain it starts at."""
        saved = np.asarray(st["rowc"])
        row_counts[: saved.shape[0]] = saved
        rng = np.random.Generator(np.random.PCG64(realisation_seed(self.scene, self.index)))
        self.state = EngineState(
            stress=np.array(st["s"], dtype=self.dtype), plastic_strain=np.array(st["gpl"], dtype=np.float64),
            unstable=np.array(st["unst"], dtype=np.uint8), fenwick=np.array(st["tree"], dtype=np.int32),
            row_counts=row_counts, row_bounds=row_bounds, scalars=np.array(st["sc"], dtype=np.float64),
            int_scalars=np.array(st["ic"], dtype=np.int64), rng=rng)
        self.cmodes = np.array(st["cmodes"], dtype=np.complex128)
        return float(self.state.scalars[core.GAMMA])

    def _start_run(self, warmup_span: float, origin: float = 0.0):
        """The run's bookkeeping before its warm-up (fresh) or decorrelation (branched)."""
        self.next_resync = int(self.state.int_scalars[core.EVENTS]) + self.scene.engine.resync_events
        self.stage = "warmup"
        self.gamma_origin = origin  # total plastic strain (sum units) when this run started
        self.warmup_span = warmup_span  # strain per site of its warm-up (fresh) or decorrelation (branched)
        self.gamma_start = 0.0  # total plastic strain (sum units) when recording starts
        self.next_px = 0.0
        self.window = 0
        self.window_mark = None
        self.sigma_ref = None
        self.wall = 0.0
        self.at_record_start = [0, 0, 0, 0, 0.0]  # events, avalanches, kicks, loads, time when recording starts

    def mean_stress(self) -> float:
        """Sigma from the field itself (not the bookkept value): what conservation tests check."""
        return math.fsum(self.state.stress.astype(np.float64)) / self.N + 1.0 - self.state.scalars[core.THR]

    def sigma(self) -> float:
        return self.state.scalars[core.SBASE] + 1.0 - self.state.scalars[core.THR]

    def x(self) -> np.ndarray:
        """Distance to threshold of every site."""
        return self.state.scalars[core.THR] - self.state.stress.astype(np.float64)

    def stress(self) -> np.ndarray:
        shape = (self.scene.lattice.L,) * self.scene.lattice.d
        return (self.state.stress.astype(np.float64) + (1.0 - self.state.scalars[core.THR])).reshape(shape)

    @property
    def strain(self) -> float:
        """Mean plastic strain per site since the start."""
        return self.state.scalars[core.GAMMA] / self.N

    @property
    def done(self) -> bool:
        return self.stage == "done"

    @property
    def progress(self) -> float:
        total = self.warmup_span + self.scene.run.strain
        return 1.0 if self.done else min(1.0, (self.strain - self.gamma_origin / self.N) / total)

    def get_state(self) -> dict:
        e = self.state
        meta = {key: getattr(self, attr) for key, attr in _META_KEYS.items()}
        meta["rng"] = e.rng.bit_generator.state
        meta["ragged_lengths"] = {k: [len(p) for p in v] for k, v in self.obs.ragged.items()}
        meta["next_resync"] = self.next_resync
        # row_bounds is derived data and, by the deferral invariant, holds no pending update: not saved
        st = {key: getattr(e, field) for key, field in _STATE_KEYS.items()}
        st.update({"cmodes": self.cmodes, "meta": np.array(json.dumps(meta))})
        for k, v in self.obs.to_dict().items():
            st["obs/" + k] = v
        if self.obs.cycles is not None:
            st["cycles_recent"] = self.obs.cycles.recent
        return {k: np.array(v, copy=True) for k, v in st.items()}

    @classmethod
    def from_state(cls, scene: Scene, index: int, state: dict) -> "Realisation":
        return cls(scene, index, _state=state)

    def _restore(self, st, row_counts: np.ndarray, row_bounds: np.ndarray):
        meta = json.loads(str(st["meta"][()] if np.ndim(st["meta"]) == 0 else st["meta"]))
        bg = np.random.PCG64()
        bg.state = meta.pop("rng")
        saved = np.asarray(st["rowc"])
        # a saved state holds no deferred update (the deferral invariant): an older file's fewer rows lack none
        row_counts[: saved.shape[0]] = saved
        self.state = EngineState(
            stress=np.array(st["s"], dtype=self.dtype), plastic_strain=np.array(st["gpl"], dtype=np.float64),
            unstable=np.array(st["unst"], dtype=np.uint8), fenwick=np.array(st["tree"], dtype=np.int32),
            row_counts=row_counts, row_bounds=row_bounds, scalars=np.array(st["sc"], dtype=np.float64),
            int_scalars=np.array(st["ic"], dtype=np.int64), rng=np.random.Generator(bg))
        self.cmodes = np.array(st["cmodes"], dtype=np.complex128)
        lengths = meta.pop("ragged_lengths")
        # checkpoints made before branching existed: a fresh field, warm-up from strain 0
        self.warmup_span, self.gamma_origin = self.scene.run.warmup_strain, 0.0
        for k, v in meta.items():
            setattr(self, _META_KEYS.get(k, k), v)
        for k in self.obs.arrays:
            self.obs.arrays[k][...] = st["obs/" + k]
        if self.obs.cycles is not None:
            self.obs.cycles.recent = np.array(st["cycles_recent"], dtype=np.int64)
        for k in self.obs.ragged:
            flat = np.asarray(st["obs/" + k])
            self.obs.ragged[k] = list(np.split(flat, np.cumsum(lengths[k])[:-1])) if lengths[k] else []

    # --- dynamics ---
    def _chunk(self, rest_target: float, limit_target: float, max_events: int) -> int:
        ic = self.state.int_scalars
        ic[core.NBUF] = 0
        if self.precision_resync and ic[core.EVENTS] >= self.next_resync:
            self.resync()
        if self.precision_resync:
            max_events = max(1, min(max_events, self.next_resync - ic[core.EVENTS]))
        ev0 = ic[core.EVENTS]
        while True:
            left = max(1, int(max_events - (ic[core.EVENTS] - ev0)))
            if self.far is not None:
                try:
                    reason = farfield.run_chunk(self.state, self.params, self.buffers, self.far,
                                                rest_target=rest_target, limit_target=limit_target, max_events=left)
                except farfield.BoundViolation as err:
                    raise EngineError(f"realisation {self.index}: {err}") from err
            else:
                reason = interface.run_chunk(self.state, self.params, self.buffers, rest_target=rest_target,
                                             limit_target=limit_target, max_events=left)
            if reason != core.FFT_STEP:
                break
            self._fft_step()
            if ic[core.EVENTS] - ev0 >= max_events:
                # the event budget holds for FFT steps too: chunks end, so checkpoints and signals are served
                reason = ic[core.REASON] = core.MAX_EVENTS
                break
        self._check_finite(f"the state after {int(ic[core.EVENTS])} events")
        rows = self.buffers.avalanches[: ic[core.NBUF]]
        if self.stage == "record":
            self.obs.add_avalanches(rows[rows[:, core.B_GAMMA0] >= self.gamma_start], self.gamma_start)
        if reason == core.NOT_FINITE:  # _check_finite says why; this only if a future check were weaker
            raise EngineError(f"realisation {self.index}: {core.REASONS[reason]}")
        if reason == core.KICK_LIMIT:
            raise EngineError(f"realisation {self.index}: no avalanche after engine.max_kicks = "
                              f"{self.scene.engine.max_kicks} kicks of amplitude protocol.A = {self.scene.protocol.A}")
        return reason

    def _check_finite(self, what: str) -> None:
        """EngineError unless every stress and every engine scalar is finite.

        A nan or inf stress never reaches a target strain, so a run would go on forever; validation bounds
        the stress scales (scene.stress_scale_limit), this catches whatever still gets through, once per
        chunk (one pass over the field, next to the chunk's millions of events)."""
        sc, stress = self.state.scalars, self.state.stress
        if np.isfinite(sc).all() and np.isfinite(stress).all():
            return
        bad = int(np.count_nonzero(~np.isfinite(stress)))
        scales = ", ".join(f"{k} = {v:g}" for k, v in stress_scales(self.scene))
        raise EngineError(
            f"realisation {self.index}: {what} is not finite ({bad} of {self.N} stresses nan or inf, "
            f"threshold {sc[core.THR]:.6g}, total strain {sc[core.GAMMA]:.6g}): the stress scales "
            f"{scales} (engine.precision = {self.scene.engine.precision}) are beyond what the arithmetic "
            "holds, or the state is damaged")

    def _fft_step(self) -> None:
        b = self.buffers
        ny = int(self.state.int_scalars[core.NY])
        conv = self.conv.sources(core.scatter_sources, b.yield_centre, b.yield_dgamma, ny)
        interface.finish_fft_step(self.state, self.params, b, conv, self.top_window)

    def _fft_threshold(self, row_counts: np.ndarray, row_bounds: np.ndarray) -> int:
        e = self.scene.engine
        if e.dynamics == "stepped":
            return 1
        if e.fft_threshold > 0:
            return int(e.fft_threshold)
        # Cost model, measured once per lattice and process on a scratch state: nothing unstable, every row
        # updated (no room for deferred updates), as in a flowing state.
        scratch = EngineState.empty(np.zeros(self.N, self.dtype), np.zeros_like(row_counts),
                                    core.without_deferral(row_bounds), rng=None)  # draws nothing
        scratch.scalars[core.THR] = 1.0
        # a step of one yield with nothing to load afterwards (extremal, no 1/N, no noise)
        batch_params = self.params.replace(protocol=core.EXTREMAL, fixed_strain=False, annealed=False, n_target=0,
                                           dt=0.0)
        centre, amp = np.zeros(1, np.int64), np.full(1, 1e-12)

        def direct():
            interface.apply_kernel(scratch, self.params, 0, 1e-12)

        def batch():
            conv = self.conv.sources(core.scatter_sources, centre, amp, 1)
            interface.finish_fft_step(scratch, batch_params, self.buffers, conv, self.top_window)

        direct(), batch()  # compile and plan before timing
        return fft.measured_fft_threshold((self.params.shape, self.dtype.str, e.threads, e.fft_planning), direct,
                                         batch)

    @property
    def precision_resync(self) -> bool:
        return self.dtype == np.float32 and self.scene.engine.resync_events > 0

    def _modes(self) -> np.ndarray:
        L, d = self.scene.lattice.L, self.scene.lattice.d
        return np.fft.rfftn(self.state.stress.astype(np.float64).reshape((L,) * d), axes=tuple(range(d)))

    def resync(self) -> None:
        """Restore the conserved modes of the stored field (float32 rounding drifts them).

        They are exactly invariant in stored units for every protocol (the
        uniform shifts live in ``thr``), so their initial content is the truth;
        the mean is SBASE (which the meanfield kernel moves on purpose).
        """
        L, d = self.scene.lattice.L, self.scene.lattice.d
        F = self._modes()
        F[self.cmask] = self.cmodes
        F.flat[0] = self.state.scalars[core.SBASE] * self.N
        self.state.stress[:] = np.fft.irfftn(F, s=(L,) * d, axes=tuple(range(d))).ravel()
        self.state.int_scalars[core.NUNST] = interface.rebuild_unstable(self.state, self.state.scalars[core.THR])
        self.next_resync = int(self.state.int_scalars[core.EVENTS]) + self.scene.engine.resync_events

    def _slack(self, span: float) -> float:
        return self.spec.slack(self.N, span)

    def advance(self, max_events: int | None = None) -> bool:
        """Run one chunk (at most ``max_events`` events); return True when the realisation is done."""
        if self.done:
            return True
        t0 = _time.perf_counter()
        r, o = self.scene.run, self.scene.observables
        max_events = max_events or self.scene.engine.chunk_events
        N = self.N
        if self.stage == "warmup":
            target = self.gamma_origin + self.warmup_span * N
            reason = self._chunk(target, target + self._slack(self.warmup_span), max_events)
            if reason in (core.REST, core.STRAIN_LIMIT):
                self._start_recording()
        else:
            end = self.gamma_start + r.strain * N
            rest_t, limit_t = end, end + self._slack(r.strain)
            run_limit = limit_t
            if "px" in self.obs.record:
                rest_t = min(rest_t, self.next_px)
            # flow windows close at their strain, mid-avalanche or not; after the last one the run ends as it
            # would without them (at rest, or flowing past the slack), so "flow" changes no other observable
            windows_open = "flow" in self.obs.record and self.window < o.flow_windows
            if windows_open:
                limit_t = min(limit_t, self._window_end())
            reason = self._chunk(rest_t, limit_t, max_events)
            g = self.state.scalars[core.GAMMA]
            if reason == core.REST and "px" in self.obs.record and g >= self.next_px:
                self.obs.add_px(self.x())
                self.next_px = g + o.px_interval * N
            if windows_open and (g >= self._window_end() or g >= end):
                self._close_window()
            self._track_drift()
            if g >= end:
                ends_flow = reason == core.STRAIN_LIMIT and not self.spec.rests
                if reason == core.REST or ends_flow or g >= run_limit:
                    self._finish(reason)
        self.wall += _time.perf_counter() - t0
        if self.done:
            self.obs.arrays["totals"][2] = self.wall
        return self.done

    def drive(self, rest_target: float, limit_target: float) -> tuple[int, np.ndarray]:
        """Unrecorded dynamics (an equilibration's) until rest with the total plastic strain (summed units)
        at least ``rest_target``, or until it reaches ``limit_target`` mid-avalanche: (reason, the rows of
        the avalanches finished on the way)."""
        rows = []
        while True:
            reason = self._chunk(rest_target, limit_target, self.scene.engine.chunk_events)
            rows.append(self.buffers.avalanches[: self.state.int_scalars[core.NBUF]].copy())
            if reason in (core.REST, core.STRAIN_LIMIT):
                return reason, np.concatenate(rows)

    def branch_arrays(self) -> dict:
        """The engine state a branch starts from (``branching.BRANCH_KEYS``): no run metadata, no
        observables, no random stream (each branch draws its own)."""
        e = self.state
        st = {key: getattr(e, field) for key, field in _STATE_KEYS.items()}
        st["cmodes"] = self.cmodes
        return {k: np.array(v, copy=True) for k, v in st.items()}

    def run(self) -> Observables:
        while not self.advance():
            pass
        return self.obs

    def _start_recording(self):
        sc, ic = self.state.scalars, self.state.int_scalars
        self.stage = "record"
        self.gamma_start = float(sc[core.GAMMA])
        self.next_px = self.gamma_start
        self.at_record_start = [int(v) for v in ic[_COUNTS]] + [float(sc[core.TIME])]
        self.window = 0
        self.window_mark = self._flow_mark()
        # the kernel without 1/N conserves the mean stress: its drift measures the arithmetic
        self.sigma_ref = self.mean_stress() if self.spec.boundary == "fixed_stress" else None

    def _flow_mark(self):
        sc = self.state.scalars
        return [float(sc[core.TIME]), float(sc[core.GAMMA]), float(sc[core.INT_SIGMA_DT]),
                int(self.state.int_scalars[core.EVENTS])]

    def _window_end(self) -> float:
        w = self.scene.run.strain * self.N / self.scene.observables.flow_windows
        return self.gamma_start + (self.window + 1) * w

    def _close_window(self):
        now = self._flow_mark()
        t0, g0, i0, e0 = self.window_mark
        if self.window < self.scene.observables.flow_windows:
            self.obs.add_flow(self.window, now[0] - t0, (now[1] - g0) / self.N, now[2] - i0, now[3] - e0)
        self.window += 1
        self.window_mark = now

    def _track_drift(self):
        if self.sigma_ref is None:
            return
        ref = self.sigma_ref
        drift = abs(self.mean_stress() - ref) / max(abs(ref), 1e-300)
        cur = self.obs.arrays["sigma_drift"][0]
        self.obs.arrays["sigma_drift"][0] = drift if math.isnan(cur) else max(cur, drift)

    def _finish(self, reason):
        a = self.obs.arrays
        sc, ic = self.state.scalars, self.state.int_scalars
        a["counts"][:] = ic[_COUNTS] - np.array(self.at_record_start[:4])
        a["totals"][0] = (sc[core.GAMMA] - self.gamma_start) / self.N
        a["totals"][1] = sc[core.TIME] - self.at_record_start[4]
        # Flowing: the run ends inside an avalanche that has already made every site yield about once.
        in_avalanche = ic[core.IN_AVALANCHE] == 1 and reason != core.REST
        a["flowing"][0] = int(not self.spec.rests or
                              (in_avalanche and sc[core.GAMMA] - sc[core.AV_GAMMA0] >= self.N))
        if a.get("cycle_period", [0])[0]:
            log.warning("realisation %d: periodic dynamics, the avalanche sequence repeats with period %d "
                        "(model.eps = 0 allows it; eps > 0 breaks it)", self.index, a["cycle_period"][0])
        self.stage = "done"


def run_realisation(scene: Scene, index: int) -> dict:
    """Run realisation ``index`` of ``scene`` from scratch; return its observables as arrays."""
    return Realisation(scene, index).run().to_dict()
