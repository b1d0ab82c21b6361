"""FFT batch updates: all yields of a time step applied as one convolution.

Plans are made once per (shape, threads, planner effort, precision) per process
with planned pyfftw real transforms (single precision for a float32 state) and
shared by every realisation; FFTW wisdom is kept in ``$EPM_MPI_CACHE`` (default
``~/.cache/epm_mpi``) so later runs skip the measuring.
"""
from __future__ import annotations

import math
import os
import pickle
import statistics
import time
from pathlib import Path

import numpy as np
import pyfftw

_PLANS: dict = {}
_COST: dict = {}


def _wisdom_file() -> Path:
    return Path(os.environ.get("EPM_MPI_CACHE", Path.home() / ".cache" / "epm_mpi")) / "fftw_wisdom.pickle"


def _load_wisdom() -> None:
    try:
        with open(_wisdom_file(), "rb") as f:
            pyfftw.import_wisdom(pickle.load(f))
    except (OSError, pickle.PickleError, EOFError, ValueError, TypeError):
        pass  # no wisdom yet, or unreadable: plan from scratch


def _save_wisdom() -> None:
    try:
        p = _wisdom_file()
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(f".{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            pickle.dump(pyfftw.export_wisdom(), f)
        os.replace(tmp, p)
    except OSError:
        pass  # a read-only home only costs planning time


class _Plans:
    def __init__(self, shape: tuple, threads: int, planning: str, precision: str):
        _load_wisdom()
        axes = tuple(range(len(shape)))
        effort = "FFTW_" + planning.upper()
        self.real = pyfftw.empty_aligned(shape, dtype=precision)
        self.fwd = pyfftw.builders.rfftn(self.real, axes=axes, threads=threads, planner_effort=effort,
                                         avoid_copy=True)
        # the product is taken in place and the inverse reads the forward's own output: one spectrum-sized
        # array fewer to stream at every call (measured 3-7% of the pair at 2D L = 512-1024)
        self.spec = self.fwd.output_array
        self.inv = pyfftw.builders.irfftn(self.spec, s=shape, axes=axes, threads=threads,
                                          planner_effort=effort, avoid_copy=True)
        self.n = int(np.prod(shape))
        _save_wisdom()


def plans(shape: tuple, threads: int = 1, planning: str = "measure", precision: str = "float64") -> _Plans:
    key = (tuple(shape), int(threads), planning, precision)
    if key not in _PLANS:
        _PLANS[key] = _Plans(*key)
    return _PLANS[key]


class Convolver:
    """field -> K * field (periodic convolution) for one kernel K, with shared plans.

    A real, even kernel (every propagator here except the meanfield noise)
    has a real transform, and the product then is half the work. The sources
    of a time step are scattered straight into the plan's input and cleared
    again afterwards, so a step with a few hundred yields pays no full-lattice
    copy or clearing pass: the input stays zero between calls.
    """

    def __init__(self, K: np.ndarray, threads: int = 1, planning: str = "measure", precision: str = "float64"):
        self.shape = K.shape
        self.p = plans(K.shape, threads, planning, precision)
        # The kernel's transform is taken once in double precision (rounded once for a float32
        # state's single-precision plans), with the 1/N of the inverse folded in: execute() skips a pass.
        Khat = np.fft.rfftn(np.asarray(K, np.float64)) / self.p.n
        self.p.real[...] = 0.0  # the input stays zero between calls (pyfftw's arrays start uninitialised)
        scale = np.abs(Khat).max()
        Khat = Khat.real.copy() if np.abs(Khat.imag).max() <= 1e-13 * scale else Khat
        self.Khat = Khat.astype(self.p.spec.real.dtype if np.isrealobj(Khat) else self.p.spec.dtype)
        self._flat = self.p.real.reshape(-1)

    def __call__(self, field: np.ndarray) -> np.ndarray:
        p = self.p
        p.real[...] = field.reshape(self.shape)
        out = self._transform()
        p.real[...] = 0.0
        return out

    def sources(self, scatter, centre: np.ndarray, amp: np.ndarray, n: int) -> np.ndarray:
        """K * (sum_k amp_k delta(centre_k)) via ``scatter(flat_input, centre, amp, n)`` (numba)."""
        scatter(self._flat, centre, amp, n)
        out = self._transform()
        self._flat[centre[:n]] = 0.0
        return out

    def _transform(self) -> np.ndarray:
        p = self.p
        p.fwd.execute()
        np.multiply(p.spec, self.Khat, out=p.spec)
        p.inv.execute()
        return p.inv.output_array.reshape(-1)


def measured_fft_threshold(key, time_direct, time_fft, repeats: int = 5) -> int:
    """Yields per step above which one FFT batch beats direct updates, measured once per lattice.

    ``time_direct()`` applies one direct update, ``time_fft()`` one FFT batch
    (transform, product, inverse, add and unstable-set rebuild); the medians of
    ``repeats`` calls give the cost model cost_direct * n = cost_fft.
    """
    if key not in _COST:
        td, tf = [], []
        for _ in range(repeats):
            t = time.perf_counter()
            time_direct()
            td.append(time.perf_counter() - t)
            t = time.perf_counter()
            time_fft()
            tf.append(time.perf_counter() - t)
        cd, cf = statistics.median(td), statistics.median(tf)
        _COST[key] = (max(1, math.ceil(cf / max(cd, 1e-12))), cd, cf)
    return _COST[key][0]

