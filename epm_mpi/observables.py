"""What a realisation measures: fixed-shape, mergeable arrays, each observable declared once.

An :class:`Observables` is a dict of numpy arrays whose shapes depend only on
the scene, so realisations can be stacked (realisation x bin) for resampling
and merged across realisations. The engine knows nothing of these: the
protocol driver feeds them the avalanche rows and snapshots the engine
produces.

Every observable is one :class:`Observable` in :data:`DECLARED`: when a scene
has it, its arrays (:class:`ObservableArray`: name, shape rule, dtype, merge
rule, description), and how it is fed. The store writes, the merge rules merge
and the descriptions describe exactly these arrays; a declaration without a
description or with an unknown merge rule fails at import, naming the array.

Add an observable (checklist; ``docs/architecture.md`` says more):
  1. its name in ``registry.OBSERVABLES`` and in the ``allowed_record`` of the protocols that can record it;
  2. an ``Observable`` in :data:`DECLARED` below: its arrays, and a feed function if it reads avalanche rows
     (else the protocol driver feeds it: ``add_px`` / ``add_flow`` show how);
  3. its estimates, if any, in the analysis module of their exponent, routed by ``analysis/pipeline.py``
     (docs/architecture.md, "Add an estimate"); a test in ``tests/test_store.py``.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import registry
from .engine import layout
from .scene import Scene

#: The powers of S and of T (from the onset) summed in the signal blocks: <X^(k+1)>/<X^k> for k = 1..4 reads
#: the cut-off at four levels (analysis/exponents/cutoff.py) and needs X^1 .. X^5 exactly, not from the binned
#: histograms. Files written before they were recorded have only the ten first columns (SIGNAL_FIELDS_V1).
SIGNAL_POWERS = 5
SIGNAL_FIELDS_V1 = ("n", "dgamma", "int_sigma", "int_sigma2", "increment", "increment2",
                    "onset", "onset2", "drop", "drop2")
SIGNAL_FIELDS = SIGNAL_FIELDS_V1 + tuple(f"S{j}" for j in range(1, SIGNAL_POWERS + 1)) \
    + tuple(f"T{j}" for j in range(1, SIGNAL_POWERS + 1))
FLOW_FIELDS = ("time", "dgamma", "int_sigma_dt", "events")


class DeclarationError(TypeError):
    """An observable or array declared incompletely (raised at import, naming it)."""


#: Digits of the decimal arithmetic of the bin edges: far more than a double holds, so that rounding the
#: decimal value to the nearest double is the only rounding that matters.
EDGE_DIGITS = 40


def log_edges(lo: float, hi: float, per_decade: int) -> np.ndarray:
    """``per_decade`` logarithmic bins per decade from ``lo`` up to at least ``hi``: edge k is the decimal number
    lo * 10^(k / per_decade), ``lo`` taken as the shortest decimal that reads back as it (1e-2 is 0.01), computed
    in decimal arithmetic and rounded once to the nearest double.

    Why decimal: numpy's vectorised power takes another SIMD path on AVX-512 than on AVX2, and the two gave edges
    one ulp apart (the S edge 69 was 79432.82347242821 on one, ...822 on the other), so files written on two CPUs
    had different edges. CPython's decimal module is integer arithmetic, the same on every machine."""
    return np.array(_decimal_edges(float(lo), float(hi), int(per_decade)), dtype=np.float64)


@functools.lru_cache(maxsize=64)
def _decimal_edges(lo: float, hi: float, per_decade: int) -> tuple[float, ...]:
    import decimal
    n = max(1, math.ceil(round(math.log10(hi / lo) * per_decade, 9)))
    ctx = decimal.Context(prec=EDGE_DIGITS, rounding=decimal.ROUND_HALF_EVEN)
    base = decimal.Decimal(repr(lo))
    ten, b = decimal.Decimal(10), decimal.Decimal(per_decade)
    return tuple(float(ctx.multiply(base, ctx.power(ten, ctx.divide(decimal.Decimal(k), b)))) for k in range(n + 1))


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


# ---------------------------------------------------------------- merge rules
def _merge_sum(parts: list) -> np.ndarray:
    return sum(parts)


def _merge_concatenate(parts: list) -> np.ndarray:
    return np.concatenate(parts)


def _merge_max(parts: list) -> np.ndarray:
    return np.array([max(int(p[0]) for p in parts)])


def _merge_nanmax(parts: list) -> np.ndarray:
    if all(np.isnan(p[0]) for p in parts):
        return np.full(1, np.nan)
    return np.array([np.nanmax([p[0] for p in parts])])


#: How the arrays of several realisations become one (the ``/merged`` group, ``merge``): by rule name.
MERGE_RULES: dict[str, Callable[[list], np.ndarray]] = {
    "sum": _merge_sum,                # histograms, counts and sums add
    "concatenate": _merge_concatenate,  # per-avalanche columns, in realisation order
    "max": _merge_max,                # a one-entry integer: the largest over realisations
    "nanmax": _merge_nanmax,          # a one-entry float: the largest non-nan, nan if all are nan
}
#: The rule of arrays kept per realisation only (the store's bookkeeping rows): never merged.
PER_REALISATION = "per_realisation"


@dataclass(frozen=True)
class ArraySpec:
    """One array of a realisation's results, declared once: everything the writers and ``merge`` ask of it.

    ``shape`` maps (scene, edges) to the array's shape, or is None for a ragged per-avalanche column
    (stored flat with ``<name>_offsets``). ``browse``, if given, maps the merged array to scalar attributes
    of its ``/merged`` dataset, for browsing (recomputable from the array)."""

    name: str
    dtype: type
    shape: Callable[[Scene, dict], tuple] | None
    merge: str  # a key of MERGE_RULES, or PER_REALISATION
    description: str  # the ``description`` attribute of its datasets
    fill: float = 0
    browse: Callable[[np.ndarray], dict] | None = None

    def __post_init__(self):
        if not isinstance(self.description, str) or not self.description.strip():
            raise DeclarationError(f"array {self.name!r}: no description (the `description` attribute of its "
                                   f"datasets)")
        if self.merge != PER_REALISATION and self.merge not in MERGE_RULES:
            raise DeclarationError(f"array {self.name!r}: merge rule {self.merge!r} is not one of "
                                   f"{', '.join(MERGE_RULES)}, {PER_REALISATION}")
        if (self.shape is None) != (self.merge == "concatenate"):
            raise DeclarationError(f"array {self.name!r}: a ragged column (shape None) and only it merges by "
                                   f"concatenation")

    @property
    def ragged(self) -> bool:
        return self.shape is None

    def empty(self, scene: Scene, edges: dict) -> np.ndarray:
        return np.full(self.shape(scene, edges), self.fill, self.dtype)


@dataclass(frozen=True)
class AvalancheRows:
    """Finished avalanches as the engine wrote them (columns ``layout.B_*``), by name."""

    S: np.ndarray
    T: np.ndarray
    sigma0: np.ndarray
    drive: np.ndarray
    gamma0: np.ndarray  # summed plastic strain at onset
    T_onset: np.ndarray
    gamma_start: float  # summed plastic strain where recording started

    @classmethod
    def from_buffer(cls, rows: np.ndarray, gamma_start: float) -> "AvalancheRows":
        return cls(S=rows[:, layout.B_S], T=rows[:, layout.B_T], sigma0=rows[:, layout.B_SIGMA0],
                   drive=rows[:, layout.B_DRIVE], gamma0=rows[:, layout.B_GAMMA0],
                   T_onset=rows[:, layout.B_T_ONSET], gamma_start=gamma_start)


@dataclass(frozen=True)
class ObservableSpec:
    """One observable: its arrays, when a scene has it, and how it is fed.

    ``name`` is what ``observables.record`` names (registry.OBSERVABLES), unless ``when`` is given: then
    the scene has it whenever ``when(scene)`` holds, recorded or not. ``feed`` takes the avalanche rows of
    each engine chunk; an observable without one is fed by the protocol driver, as ``fed_by`` says."""

    name: str
    doc: str
    arrays: tuple[ArraySpec, ...]
    feed: Callable[["Observables", AvalancheRows], None] | None = None
    fed_by: str = ""
    when: Callable[[Scene], bool] | None = None

    def __post_init__(self):
        if (self.feed is None) == (not self.fed_by):
            raise DeclarationError(f"observable {self.name!r}: give either a feed function (avalanche rows) or "
                                   f"fed_by (what else feeds it), not both or neither")
        if not self.arrays:
            raise DeclarationError(f"observable {self.name!r}: no arrays")

    def present(self, scene: Scene) -> bool:
        return self.when(scene) if self.when is not None else self.name in scene.record


# ---------------------------------------------------------------- feeds (avalanche rows)
def _feed_S(obs: "Observables", av: AvalancheRows) -> None:
    obs.arrays["S_counts"] += bin_counts(av.S, obs.edges["S"])


def _feed_T(obs: "Observables", av: AvalancheRows) -> None:
    obs.arrays["T_counts"] += bin_counts(av.T, obs.edges["T"])
    obs.arrays["T_onset_counts"] += bin_counts(av.T_onset, obs.edges["T"])


def _feed_signal(obs: "Observables", av: AvalancheRows) -> None:
    blocks = obs.arrays["signal_blocks"]
    S, s0, drive = av.S, av.sigma0, av.drive
    dgam = S / obs.N
    onset_strain = (av.gamma0 - av.gamma_start) / obs.N
    blk = np.clip((onset_strain / obs.block_strain).astype(np.int64), 0, blocks.shape[0] - 1)
    # Sigma(gamma) falls with slope -1 during an avalanche: integrate the linear descent.
    T = av.T_onset
    cols = np.stack([np.ones_like(S), dgam, dgam * (s0 - dgam / 2),
                     dgam * (s0 * s0 - s0 * dgam + dgam * dgam / 3),
                     drive, drive * drive, s0, s0 * s0, dgam, dgam * dgam]
                    + [S ** j for j in range(1, SIGNAL_POWERS + 1)]
                    + [T ** j for j in range(1, SIGNAL_POWERS + 1)], axis=1)
    np.add.at(blocks, blk, cols)


def _feed_avalanches(obs: "Observables", av: AvalancheRows) -> None:
    # copies: the rows are a view of the engine's buffer, which the next chunk overwrites
    for name, col in (("aval_S", av.S), ("aval_T", av.T), ("aval_sigma0", av.sigma0), ("aval_drive", av.drive),
                      ("aval_T_onset", av.T_onset)):
        obs.ragged[name].append(col.copy())


def _feed_cycles(obs: "Observables", av: AvalancheRows) -> None:
    p = obs.cycles.add(av.S, av.drive)
    if p:
        obs.arrays["cycle_period"][0] = p


def _one(scene, edges):
    return (1,)


def _bins(axis: str):
    """Shape rule of a histogram on ``edges[axis]`` with its underflow and overflow bins."""
    return lambda scene, edges: (edges[axis].size + 1,)


def _browse_signal(blocks: np.ndarray) -> dict:
    return {k: float(v) for k, v in signal_stats(np.asarray(blocks)).items()}


#: Every observable, in the order its arrays are created, written and merged.
DECLARED: tuple[ObservableSpec, ...] = (
    ObservableSpec(
        "always", "what every realisation records: counts, recorded strain and time, conservation, flowing",
        (ArraySpec("counts", np.int64, lambda scene, edges: (4,), "sum",
                   "[events, avalanches, kicks, loads] in the recorded part"),
         ArraySpec("totals", np.float64, lambda scene, edges: (3,), "sum",
                   "[recorded plastic strain per site, recorded time, wall seconds]"),
         ArraySpec("sigma_drift", np.float64, _one, "nanmax",
                   "largest relative change of the conserved mean stress (fixed stress; nan elsewhere)",
                   fill=np.nan),
         ArraySpec("flowing", np.int64, _one, "sum",
                   "1 if the recorded part ended inside an avalanche that never stopped")),
        fed_by="the protocol driver (protocols.py) writes them at the end of each chunk",
        when=lambda scene: True),
    ObservableSpec(
        "S", "avalanche sizes, histogram",
        (ArraySpec("S_counts", np.int64, _bins("S"), "sum",
                   "avalanche sizes counted on edges/S, with underflow (first) and overflow (last) bins"),),
        feed=_feed_S),
    # T runs from the first yield to the last, so T = 0 (one-event avalanches) is underflow. T_onset runs from
    # the onset (the load or kick that made a site unstable, or the forced yield) to the last yield, after
    # which no site is unstable: a one-event avalanche lasts its waiting time (Exp(1) after an extremal
    # load), so only the ~1e-3 of waits below the first edge (1e-3) are underflow.
    ObservableSpec(
        "T", "avalanche durations, histograms: first to last yield, and onset to last yield",
        (ArraySpec("T_counts", np.int64, _bins("T"), "sum",
                   "avalanche durations counted on edges/T, with underflow (first, includes T=0) and overflow "
                   "bins"),
         ArraySpec("T_onset_counts", np.int64, _bins("T"), "sum",
                   "avalanche durations from the onset (the load, kick or forced yield that started it) to the "
                   "last yield, counted on edges/T, with underflow and overflow bins")),
        feed=_feed_T),
    ObservableSpec(
        "px", "the distribution of distances to yield x, at snapshots",
        (ArraySpec("px_counts", np.int64, _bins("x"), "sum",
                   "x = 1 - sigma_i of all sites at each snapshot, counted on edges/x plus underflow/overflow"),
         ArraySpec("px_snapshots", np.int64, _one, "sum", "number of P(x) snapshots")),
        fed_by="Observables.add_px, at rest every observables.px_interval of strain (protocols.py)"),
    ObservableSpec(
        "signal", "the extremal stress signal: sums per strain block over the avalanches starting in it",
        (ArraySpec("signal_blocks", np.float64, lambda scene, edges: (scene.run.blocks, len(SIGNAL_FIELDS)),
                   "sum", "per strain block sums, columns " + ", ".join(SIGNAL_FIELDS),
                   browse=_browse_signal),),
        feed=_feed_signal),
    ObservableSpec(
        "flow", "time-averaged stress and strain rate per strain window",
        (ArraySpec("flow_windows", np.float64,
                   lambda scene, edges: (scene.observables.flow_windows, len(FLOW_FIELDS)), "sum",
                   "per strain window sums, columns " + ", ".join(FLOW_FIELDS)),),
        fed_by="Observables.add_flow, at the end of each strain window (protocols.py)"),
    ObservableSpec(
        "avalanches", "every avalanche, raw, in recording order",
        (ArraySpec("aval_S", np.float64, None, "concatenate",
                   "avalanche sizes in recording order (ragged: see <name>_offsets)"),
         ArraySpec("aval_T", np.float64, None, "concatenate", "avalanche durations in recording order (ragged)"),
         ArraySpec("aval_sigma0", np.float64, None, "concatenate", "mean stress at avalanche onset (ragged)"),
         ArraySpec("aval_drive", np.float64, None, "concatenate", "drive that started each avalanche (ragged)"),
         ArraySpec("aval_T_onset", np.float64, None, "concatenate",
                   "avalanche durations from the onset (load, kick or forced yield) to the last yield, in "
                   "recording order (ragged)")),
        feed=_feed_avalanches),
    # With eps = 0 the automaton can lock into periodic dynamics (SPEC §1); with eps > 0 exact repetition
    # is not expected and the check is skipped.
    ObservableSpec(
        "cycles", "the period of an exactly repeating sequence of avalanches (model.eps = 0 only)",
        (ArraySpec("cycle_period", np.int64, _one, "max",
                   "period, in avalanches, of a repeating sequence of (S, drive) in the recorded part, 0 if "
                   "none"),),
        feed=_feed_cycles, when=lambda scene: scene.model.eps == 0),
)


def _index(declared: tuple[ObservableSpec, ...]) -> dict[str, ArraySpec]:
    """Array name -> declaration; DeclarationError if the declarations and the registry disagree."""
    recordable = {o.name for o in declared if o.when is None}
    if recordable != set(registry.OBSERVABLES):
        raise DeclarationError(f"observables recordable in a scene ({', '.join(sorted(recordable))}) differ from "
                               f"registry.OBSERVABLES ({', '.join(registry.OBSERVABLES)}): declare each once, here "
                               f"and there")
    out = {}
    for o in declared:
        for a in o.arrays:
            if a.name in out:
                raise DeclarationError(f"array {a.name!r} declared twice (observable {o.name!r})")
            out[a.name] = a
    return out


#: Array name -> its declaration, for every array an observable can write.
ARRAYS: dict[str, ArraySpec] = _index(DECLARED)
#: The ragged per-avalanche columns (stored flat with offsets).
RAGGED = tuple(name for name, a in ARRAYS.items() if a.ragged)


class Observables:
    """One realisation's arrays: those of every declared observable its scene has, zeroed, then fed."""

    def __init__(self, scene: Scene):
        self.record = scene.record
        self.edges = scene_edges(scene)
        self.present = tuple(o for o in DECLARED if o.present(scene))
        self.arrays = {a.name: a.empty(scene, self.edges) for o in self.present for a in o.arrays if not a.ragged}
        self.ragged = {a.name: [] for o in self.present for a in o.arrays if a.ragged}
        self._feeds = tuple(o.feed for o in self.present if o.feed is not None)
        self.cycles = CycleDetector(max_period=min(4 * scene.N, 20000)) if "cycle_period" in self.arrays else None
        self.N = scene.N
        self.block_strain = scene.run.strain / scene.run.blocks  # the strain of one signal block

    # --- feeding (called by the protocol driver) ---
    def add_avalanches(self, rows: np.ndarray, gamma_start: float) -> None:
        """rows: engine buffer rows (columns layout.B_*), gamma0 in sum-units."""
        if rows.shape[0] == 0:
            return
        av = AvalancheRows.from_buffer(rows, gamma_start)
        for feed in self._feeds:
            feed(self, av)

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
    """Merge per-realisation observables, each array by its declared rule (``ArraySpec.merge``)."""
    out = {}
    for k in dicts[0]:
        spec = ARRAYS.get(k)
        if spec is None or spec.merge == PER_REALISATION:
            raise DeclarationError(f"{k!r}: not a declared observable array, no merge rule (observables.DECLARED)")
        out[k] = MERGE_RULES[spec.merge]([d[k] for d in dicts])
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


def signal_moment_sums(blocks: np.ndarray, what: str) -> np.ndarray | None:
    """Per realisation, the sums of X^0 .. X^SIGNAL_POWERS (X = S, or T from the onset) over its avalanches,
    from (n_real, blocks, fields) signal blocks: (n_real, SIGNAL_POWERS + 1). None when the file predates
    these columns (its blocks have only SIGNAL_FIELDS_V1): the caller falls back to the histogram."""
    b = np.asarray(blocks, float)
    if b.ndim != 3 or b.shape[2] < len(SIGNAL_FIELDS):
        return None
    f = {k: i for i, k in enumerate(SIGNAL_FIELDS)}
    cols = [f["n"]] + [f[f"{what}{j}"] for j in range(1, SIGNAL_POWERS + 1)]
    return b.sum(axis=1)[:, cols]
