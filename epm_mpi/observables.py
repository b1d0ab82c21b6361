"""What a realisation measures: fixed-shape, mergeable arrays.

An :class:`Observables` is a dict of numpy arrays whose shapes depend only on
the scene, so realisations can be stacked (realisation x bin) for resampling
and merged by addition. The engine knows nothing of these: the protocol
driver feeds them the avalanche rows and snapshots the engine produces.

Arrays, by recorded observable (``scene.record``):

* always: ``counts`` = [events, avalanches, kicks, loads], ``totals`` =
  [recorded plastic strain per site, recorded time, wall seconds],
  ``sigma_drift`` (largest |relative change| of the mean stress while it
  should be conserved, fixed stress only, else nan), ``flowing`` (1 if the
  recorded part ended inside an avalanche that never stopped).
* ``S``: ``S_counts`` on ``edges['S']`` with an underflow and an overflow bin
  (first and last entries).
* ``T``: ``T_counts`` likewise, T from the first yield to the last, so T = 0
  (one-event avalanches) is underflow; and ``T_onset_counts``, the duration
  from the onset (the load or kick that made a site unstable, or the forced
  yield) to the last yield, after which no site is unstable: a one-event
  avalanche lasts its waiting time (Exp(1) after an extremal load), so only
  the ~1e-3 of waits below the first edge (1e-3) are underflow.
* ``px``: ``px_counts`` of x over all sites at each snapshot, on
  ``edges['x']`` plus underflow (x < px_xmin, including x = 0) and overflow;
  ``px_snapshots``.
* ``signal`` (extremal): ``signal_blocks`` (blocks x SIGNAL_FIELDS), sums over
  the avalanches whose onset falls in each strain block.
* ``flow``: ``flow_windows`` (windows x FLOW_FIELDS).
* ``avalanches``: ragged per-avalanche columns ``aval_S``, ``aval_T``,
  ``aval_sigma0``, ``aval_drive``, ``aval_T_onset`` (kept in recording order).
* ``cycle_period`` (when ``model.eps = 0``): the period, in avalanches, of a
  repeating sequence of (S, drive) detected in the recorded part, 0 if none.
  With eps = 0 the automaton can lock into periodic dynamics (SPEC §1); with
  eps > 0 exact repetition is not expected and the check is skipped.
"""
from __future__ import annotations

import math

import numpy as np

from .engine import layout
from .scene import Scene

SIGNAL_FIELDS = ("n", "dgamma", "int_sigma", "int_sigma2", "increment", "increment2",
                 "onset", "onset2", "drop", "drop2")
FLOW_FIELDS = ("time", "dgamma", "int_sigma_dt", "events")
RAGGED = ("aval_S", "aval_T", "aval_sigma0", "aval_drive", "aval_T_onset")


def log_edges(lo: float, hi: float, per_decade: int) -> np.ndarray:
    n = max(1, math.ceil(round(math.log10(hi / lo) * per_decade, 9)))
    return lo * 10.0 ** (np.arange(n + 1) / per_decade)


def scene_edges(scene: Scene) -> dict:
    """Bin edges fixed by the scene alone, so every realisation shares them."""
    bpd = scene.observables.bins_per_decade
    N = scene.N
    return {
        "S": log_edges(1e-2, 10.0 ** math.ceil(math.log10(N) + 4), bpd),
        "T": log_edges(1e-3, 1e8, bpd),
        "x": log_edges(scene.observables.px_xmin, 10.0, bpd),
    }


def bin_counts(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Counts with an underflow (v < edges[0]) and an overflow (v >= edges[-1]) bin."""
    idx = np.searchsorted(edges, values, side="right")
    return np.bincount(idx, minlength=edges.size + 1).astype(np.int64)


class Observables:
    def __init__(self, scene: Scene):
        self.record = scene.record
        self.edges = scene_edges(scene)
        a = {
            "counts": np.zeros(4, np.int64),
            "totals": np.zeros(3),
            "sigma_drift": np.full(1, np.nan),
            "flowing": np.zeros(1, np.int64),
        }
        if "S" in self.record:
            a["S_counts"] = np.zeros(self.edges["S"].size + 1, np.int64)
        if "T" in self.record:
            a["T_counts"] = np.zeros(self.edges["T"].size + 1, np.int64)
            a["T_onset_counts"] = np.zeros(self.edges["T"].size + 1, np.int64)
        if "px" in self.record:
            a["px_counts"] = np.zeros(self.edges["x"].size + 1, np.int64)
            a["px_snapshots"] = np.zeros(1, np.int64)
        if "signal" in self.record:
            a["signal_blocks"] = np.zeros((scene.run.blocks, len(SIGNAL_FIELDS)))
        if "flow" in self.record:
            a["flow_windows"] = np.zeros((scene.observables.flow_windows, len(FLOW_FIELDS)))
        if scene.model.eps == 0:
            a["cycle_period"] = np.zeros(1, np.int64)
            self.cycles = CycleDetector(max_period=min(4 * scene.N, 20000))
        else:
            self.cycles = None
        self.arrays = a
        self.ragged = {k: [] for k in RAGGED} if "avalanches" in self.record else {}
        self._N = scene.N
        self._block = scene.run.strain / scene.run.blocks

    # --- feeding (called by the protocol driver) ---
    def add_avalanches(self, rows: np.ndarray, gamma_start: float) -> None:
        """rows: engine buffer rows (columns layout.B_*), gamma0 in sum-units."""
        if rows.shape[0] == 0:
            return
        S, T, s0, drive = rows[:, layout.B_S], rows[:, layout.B_T], rows[:, layout.B_SIGMA0], rows[:, layout.B_DRIVE]
        T_onset = rows[:, layout.B_T_ONSET]
        a = self.arrays
        if "S_counts" in a:
            a["S_counts"] += bin_counts(S, self.edges["S"])
        if "T_counts" in a:
            a["T_counts"] += bin_counts(T, self.edges["T"])
            a["T_onset_counts"] += bin_counts(T_onset, self.edges["T"])
        if "signal_blocks" in a:
            dgam = S / self._N
            onset_strain = (rows[:, layout.B_GAMMA0] - gamma_start) / self._N
            blk = np.clip((onset_strain / self._block).astype(np.int64), 0, a["signal_blocks"].shape[0] - 1)
            # Sigma(gamma) falls with slope -1 during an avalanche: integrate the linear descent.
            cols = np.stack([np.ones_like(S), dgam, dgam * (s0 - dgam / 2),
                             dgam * (s0 * s0 - s0 * dgam + dgam * dgam / 3),
                             drive, drive * drive, s0, s0 * s0, dgam, dgam * dgam], axis=1)
            np.add.at(a["signal_blocks"], blk, cols)
        if self.ragged:
            for k, col in zip(RAGGED, (S, T, s0, drive, T_onset)):
                self.ragged[k].append(col.copy())
        if self.cycles is not None:
            p = self.cycles.add(S, drive)
            if p:
                a["cycle_period"][0] = p

    def add_px(self, x: np.ndarray) -> None:
        self.arrays["px_counts"] += bin_counts(x, self.edges["x"])
        self.arrays["px_snapshots"][0] += 1

    def add_flow(self, window: int, time: float, dgamma: float, int_sigma_dt: float, events: int) -> None:
        self.arrays["flow_windows"][window] += (time, dgamma, int_sigma_dt, events)

    # --- output ---
    def to_dict(self) -> dict:
        out = {k: v.copy() for k, v in self.arrays.items()}
        for k, parts in self.ragged.items():
            out[k] = np.concatenate(parts) if parts else np.zeros(0)
        return out


class CycleDetector:
    """Detects a sequence of avalanches that repeats exactly (three periods in a row)."""

    def __init__(self, max_period: int):
        self.max_period = max_period
        self.recent = np.zeros(0, np.int64)

    @staticmethod
    def _hash(S, drive):
        # values quantised well above rounding noise, well below any physical difference
        a = np.round(np.asarray(S) * 1e9).astype(np.int64)
        b = np.round(np.asarray(drive) * 1e12).astype(np.int64)
        return a * np.int64(1_000_003) ^ b

    def add(self, S, drive) -> int:
        h = np.concatenate([self.recent, self._hash(S, drive)])[-3 * self.max_period:]
        self.recent = h
        n = h.size
        if n < 3:
            return 0
        last = h[-1]
        cand = n - 1 - np.flatnonzero(h[:-1] == last)[::-1]  # periods, smallest first
        for p in cand[: 64]:
            if 3 * p > n:
                break
            if np.array_equal(h[-p:], h[-2 * p:-p]) and np.array_equal(h[-p:], h[-3 * p:-2 * p]):
                return int(p)
        return 0


def merge(dicts: list[dict]) -> dict:
    """Merge per-realisation observables: histograms and sums add, ragged columns concatenate."""
    out = {}
    for k in dicts[0]:
        if k in RAGGED:
            out[k] = np.concatenate([d[k] for d in dicts])
        elif k == "cycle_period":
            out[k] = np.array([max(int(d[k][0]) for d in dicts)])
        elif k == "sigma_drift":
            out[k] = np.array([np.nanmax([d[k][0] for d in dicts])]) if not all(
                np.isnan(d[k][0]) for d in dicts) else np.full(1, np.nan)
        else:
            out[k] = sum(d[k] for d in dicts)
    return out


def density(counts: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Probability density on the bins (under/overflow excluded from the bins, included in the norm)."""
    total = counts.sum()
    if total == 0:
        return np.zeros(edges.size - 1)
    return counts[1:-1] / (total * np.diff(edges))


def signal_stats(blocks: np.ndarray) -> dict:
    """Extremal stress-signal statistics from (summed) signal blocks."""
    t = blocks.sum(axis=0)
    f = dict(zip(SIGNAL_FIELDS, t))
    n, g = f["n"], f["dgamma"]
    if n == 0 or g == 0:
        return {"sigma_mean": math.nan, "sigma_std": math.nan, "mean_increment": math.nan,
                "mean_drop": math.nan, "sigma_onset_mean": math.nan}
    mean = f["int_sigma"] / g
    var = max(f["int_sigma2"] / g - mean * mean, 0.0)
    return {"sigma_mean": mean, "sigma_std": math.sqrt(var), "mean_increment": f["increment"] / n,
            "mean_drop": f["drop"] / n, "sigma_onset_mean": f["onset"] / n}
