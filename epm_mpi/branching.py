"""Equilibrate once, branch many.

A fresh random field creeps towards the stationary state for a strain that grows with L (SPEC §2), and
every realisation of a table used to pay that warm-up again. A stationary state forgets a perturbation
much faster (docs/campaigns.md, "Branching": the field overlap of two branches and the per-realisation
observables, measured). So one *equilibration* run per scene warms a fresh field up until a stated block
rule says stationary and saves its engine state (a state file, :func:`epm_mpi.store.write_state_file`);
each realisation of the ensemble then starts from that state (``run.branch_from``) with its own random
stream ``SeedSequence(run.seed, spawn_key=(i,))``, discards ``run.decorrelation_strain`` and records. A
realisation is then determined by (scene, index, branch state), whichever rank runs it.

The equilibration rule (:class:`Rule`): run blocks of ``block`` strain; after each block, split the last
``tested`` = 3/4 of the run so far into ``sub_blocks`` equal pieces and fit a straight line to each block
series against the piece index (least squares); stop once no series trends by more than ``z_max`` standard
errors of the slope, and the run is at least ``min_blocks`` blocks and ``min_strain_per_L`` L of strain
long (a floor: the fresh-field warm-up the 2D table's block check found enough at every L). The series: the
mean stress at the onset of the avalanches (extremal), the strain rate and the mean of ln S over the avalanches (fixed stress:
the mean of S itself is too heavy-tailed to show the creep), the strain rate and the flow stress (fixed
rate). Testing a fixed fraction of the run, rather than a fixed number of recent blocks, keeps the window
growing with the run, so a slow creep is not hidden by a window too short to see it; with the last half
only, fixed-stress states at L = 128 stopped at strain 20-30 while still creeping (docs/campaigns.md).
The stationarity record (every block's sums, each check's z) goes into the state file.

This module knows nothing of MPI; files go through :mod:`epm_mpi.store`.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from . import registry, store
from .engine import core
from .scene import Scene, SceneError, settings
from .trend import block_trend

#: The arrays of a state file (protocols._STATE_KEYS and the conserved modes).
BRANCH_KEYS = ("s", "gpl", "unst", "tree", "rowc", "sc", "ic", "cmodes")
#: The equilibration draws from SeedSequence(run.seed, spawn_key=(EQUILIBRATION_INDEX,)): no realisation
#: index (at most 2^62, scene.validate) shares its stream.
EQUILIBRATION_INDEX = 2 ** 63 - 1
#: run.decorrelation_strain when unset (nan), per (protocol, d): the rule of docs/campaigns.md ("Branching")
#: applied to the measured decorrelation of branches.
DECORRELATION_STRAIN = {("extremal", 2): 2.0, ("extremal", 3): 2.0, ("fixed_stress", 2): 2.0,
                        ("fixed_stress", 3): 2.0, ("fixed_rate", 2): 2.0, ("fixed_rate", 3): 2.0}
#: Settings a branch may change from its equilibration: those of the initial field (the branch does not
#: use one), and every run, observables and engine setting (what is recorded, and how it is computed).
FREE = ("model.init", "model.init_width", "model.init_sigma")
SHARED_SECTIONS = ("lattice", "model", "protocol")


def default_decorrelation(scene: Scene) -> float:
    return DECORRELATION_STRAIN[(scene.protocol.kind, scene.lattice.d)]


def decorrelation_strain(scene: Scene) -> float:
    r = scene.run.decorrelation_strain
    return default_decorrelation(scene) if math.isnan(r) else r


@dataclass
class Rule:
    """When an equilibration is stationary (module docstring)."""

    block: float = field(default=math.nan, metadata={"doc": "strain per site of one block; nan = max(0.25, L/256)"})
    sub_blocks: int = field(default=10, metadata={"doc": "pieces of the tested part of the run, fitted for a trend"})
    tested: float = field(default=0.75, metadata={"doc": "the tested part: this last fraction of the run so far"})
    z_max: float = field(default=2.0, metadata={"doc": "largest trend allowed, in standard errors of the slope"})
    min_blocks: int = field(default=20, metadata={"doc": "blocks run before the first test"})
    min_strain_per_L: float = field(default=1.0, metadata={
        "doc": "and strain run before the first test, per unit of L: 1.0 = the fresh-field warm-up that the 2D "
               "table's block check found enough at every L (0.25 L was not); the trend test decides beyond it"})
    max_strain: float = field(default=math.nan, metadata={"doc": "give up (not stationary) past this strain per "
                                                                 "site; nan = 8 L + 40"})

    def block_strain(self, L: int) -> float:
        return max(0.25, L / 256) if math.isnan(self.block) else self.block

    def strain_cap(self, L: int) -> float:
        return 8.0 * L + 40.0 if math.isnan(self.max_strain) else self.max_strain

    def validate(self, L: int) -> None:
        b, cap = self.block_strain(L), self.strain_cap(L)
        if not (math.isfinite(b) and b > 0):
            raise SceneError("equilibration.block", self.block, "a strain > 0 (or nan: max(0.25, L/256))")
        if self.sub_blocks < 3:
            raise SceneError("equilibration.sub_blocks", self.sub_blocks, "an integer >= 3 (a line through "
                             "fewer points has no error)")
        if not (math.isfinite(self.z_max) and self.z_max > 0):
            raise SceneError("equilibration.z_max", self.z_max, "a number > 0")
        if not 0 < self.tested <= 1:
            raise SceneError("equilibration.tested", self.tested, "a fraction in (0, 1]")
        if self.min_blocks * self.tested < self.sub_blocks:
            raise SceneError("equilibration.min_blocks", self.min_blocks,
                             f"at least sub_blocks / tested = {self.sub_blocks / self.tested:g} (the tested part "
                             "is split into sub_blocks pieces)")
        if not (math.isfinite(self.min_strain_per_L) and self.min_strain_per_L >= 0):
            raise SceneError("equilibration.min_strain_per_L", self.min_strain_per_L, "a number >= 0")
        if not (math.isfinite(cap) and cap >= max(self.min_blocks * b, self.min_strain_per_L * L)):
            raise SceneError("equilibration.max_strain", self.max_strain,
                             f"a strain >= min_blocks * block and min_strain_per_L * L "
                             f"= {max(self.min_blocks * b, self.min_strain_per_L * L):g}")


def _series_names(kind: str) -> tuple[str, ...]:
    return {"extremal": ("onset stress <Sigma>",), "fixed_stress": ("strain rate", "mean log avalanche size"),
            "fixed_rate": ("strain rate", "flow stress <Sigma>")}[kind]


def _block_sums(kind: str, rows: np.ndarray, mark0: list, mark1: list, N: int) -> list[list[float]]:
    """(numerator, denominator) of each series over one block, from the engine's marks (time, summed
    strain, integral of Sigma dt) before and after it and the avalanches finished in it."""
    dt, dg, dint = mark1[0] - mark0[0], (mark1[1] - mark0[1]) / N, mark1[2] - mark0[2]
    n = float(rows.shape[0])
    if kind == "extremal":
        return [[float(rows[:, core.B_SIGMA0].sum()), n]]
    if kind == "fixed_stress":  # ln S: the mean of a heavy-tailed S is too noisy to show the creep
        # scalar log and an exactly rounded sum: numpy's vectorised log differs in the last bit between AVX2
        # and AVX-512, and the rule's record (and, at a tie, where it stops) would follow the CPU
        return [[dg, dt], [math.fsum(map(math.log, np.maximum(rows[:, core.B_S], 1e-300).tolist())), n]]
    return [[dg, dt], [dint, dt]]


def _trend(sums: np.ndarray, pieces: int) -> float:
    """|slope| / its standard error of num/den over ``pieces`` equal pieces of the blocks ``sums``
    ((blocks, 2)); nan when a piece has no denominator (a series the run does not have, e.g. no
    avalanche ends in a flowing state)."""
    parts = np.array_split(sums, pieces)
    num = np.array([p[:, 0].sum() for p in parts])
    den = np.array([p[:, 1].sum() for p in parts])
    if not (den > 0).all():
        return math.nan
    slope, err, _ = block_trend(num / den)
    if not math.isfinite(slope):
        return math.nan
    if err == 0:
        return 0.0 if slope == 0 else math.inf
    return abs(slope) / err


class Stopped(Exception):
    """An equilibration stopped at a block boundary on request, its progress saved. How to resume it is the
    entry point's to say (`equilibrate --restart`; `campaign run` again)."""

    def __init__(self, path, strain: float):
        super().__init__(f"equilibration stopped at strain {strain:.6g}; its progress is saved in {path}")
        self.path, self.strain = path, strain


class StartState(Protocol):
    """The engine arrays (:data:`BRANCH_KEYS`) a :class:`~epm_mpi.protocols.Realisation` starts from instead of
    a fresh field. Two kinds, given to it by two different arguments, since they are not interchangeable:

    - ``branch=``, a :class:`Branch`: an equilibrated state the realisations of an ensemble start from
      (``run.branch_from``), each with its own stream; it discards ``run.decorrelation_strain`` before
      recording.
    - ``start=``, a :class:`TiledStart`: the *start of an equilibration* from a state of L/2, tiled; its arrays
      are not a stationary state of L, so nothing may record from it; the equilibration's block rule decides
      when it is stationary, and nothing is discarded."""

    arrays: dict  # BRANCH_KEYS -> array


@dataclass
class TiledStart:
    """An equilibration's start from the stationary state of L/2, tiled 2^d times (issue 28 (b)); a
    :class:`StartState` for :func:`equilibrate` only (not a :class:`Branch`: see :class:`StartState`).

    Why it is a fair start: the stored stress, the plastic strain and the unstable flags are copied tile by
    tile, so every per-site statistic (the mean stress, P(x), the fraction at rest) is the source's at once;
    the strain per site and the time carry over, and the summed counters scale by 2^d. The conserved modes
    (SPEC §1: the line sums in 2D, the plane sums normal to x and y in 3D) of the tiled field are those of
    the source on the even modes of L, times 2^d, and zero on the odd ones: every line of L crosses two
    tiles, so its sum is twice the source's. A source with no conserved content beyond the mean (the
    default initial field) gives a start with none either, so the choice SPEC §1 asks to be deliberate
    stays the default's. What tiling does not give is the long-wavelength content of L (modes odd in L):
    the equilibration's block rule decides when that has relaxed."""

    path: str  # the source's state file
    scene: Scene  # the source's scene (lattice L/2)
    arrays: dict  # BRANCH_KEYS -> array, tiled to L
    digest: str  # the source's digest
    record: dict  # the source's stationarity record

    def describe(self) -> dict:
        return {"kind": "tiled", "source": self.path, "source_digest": self.digest,
                "source_L": self.scene.lattice.L, "source_strain": self.record.get("strain"),
                "source_dynamics": self.scene.engine.dynamics, "source_precision": self.scene.engine.precision}


def tile_arrays(arrays: dict, d: int, L_small: int) -> dict:
    """The state arrays of L = 2 L_small made of 2^d copies of ``arrays`` (see :class:`TiledStart`); the
    Fenwick tree, the row counts and the conserved modes are left to be rebuilt from the field."""
    reps = (2,) * d
    shape = (L_small,) * d

    def tiled(a):
        return np.ascontiguousarray(np.tile(np.asarray(a).reshape(shape), reps).reshape(-1))
    sc = np.array(arrays["sc"], dtype=np.float64, copy=True)
    ic = np.array(arrays["ic"], dtype=np.int64, copy=True)
    n = 2 ** d
    for k in (core.GAMMA, core.AV_S, core.AV_GAMMA0):  # sums over sites
        sc[k] *= n
    for k in (core.EVENTS, core.AVALANCHES, core.KICKS, core.AV_EVENTS, core.LOADS, core.NUNST):
        ic[k] *= n
    return {"s": tiled(arrays["s"]), "gpl": tiled(arrays["gpl"]), "unst": tiled(arrays["unst"]),
            "tree": np.zeros((2 * L_small) ** d + 1, np.int32), "rowc": np.zeros((0, 1), np.int32), "sc": sc, "ic": ic,
            "cmodes": np.zeros(0, np.complex128)}


def tiled_start(path, scene: Scene, field: str = "equilibration.start") -> TiledStart:
    """The tiled start of ``scene``'s equilibration from the state file ``path`` (of L/2); SceneError naming
    the source (as ``field``) when it is not a stationary state of this scene at L/2."""
    try:
        st = store.read_state_file(path)
    except store.StateFileError as exc:
        raise SceneError(field, str(path), f"a state file written by `equilibrate` ({exc})") \
            from None
    src, L = st["scene"], scene.lattice.L
    if L % 2 or src.lattice.L * 2 != L:
        raise SceneError(field, str(path), f"the state of L = {L // 2} (L/2 of this L = {L}); "
                         f"it holds L = {src.lattice.L}")
    here = scene.replace(lattice=dataclasses.replace(scene.lattice, L=src.lattice.L))
    diff = differences(src, here)
    if diff:
        raise SceneError(field, str(path), "a state of this lattice (at L/2), model and "
                         "protocol; it differs in " + "; ".join(diff))
    if not st["record"].get("stationary", False):
        raise SceneError(field, str(path), "a stationary state (its equilibration did not pass "
                         "the block rule)")
    return TiledStart(path=str(path), scene=src, arrays=tile_arrays(st["arrays"], scene.lattice.d, src.lattice.L),
                      digest=st["digest"], record=st["record"])


def checkpoint_path(state_file):
    """Where the equilibration that writes ``state_file`` saves its progress (beside a run's checkpoint
    directory, ``<output>.checkpoint/``)."""
    from .restart import default_dir
    return default_dir(state_file) / "equilibration.npz"


class EquilibrationCheckpoint:
    """The progress of one equilibration on disk, saved at a block boundary: the realisation's full state
    (``Realisation.get_state``: field, counters, random stream) and the rule's record so far (every block's
    sums and every check). A run resumed from it takes the very blocks the uninterrupted run takes, so the
    state file it writes has the same arrays, digest and record (but ``wall``, which adds up the sessions)."""

    FORMAT = "epm_mpi-equilibration-checkpoint"
    FORMAT_VERSION = 1

    def __init__(self, path):
        from pathlib import Path
        self.path = Path(path)

    def exists(self) -> bool:
        return self.path.exists()

    def save(self, real, progress: dict) -> None:
        from .restart import _atomic_savez
        self.path.parent.mkdir(parents=True, exist_ok=True)
        head = {"format": self.FORMAT, "format_version": self.FORMAT_VERSION, "scene_toml": real.scene.to_toml(),
                **progress}
        arrays = {"state/" + k: v for k, v in real.get_state().items()}
        arrays["progress"] = np.array(json.dumps(head))
        _atomic_savez(self.path, arrays)

    def _read(self, with_state: bool) -> tuple[dict, dict]:
        """(the saved progress, the realisation's state arrays, empty unless ``with_state``); ValueError naming
        the file when it is damaged or of another format."""
        from .restart import _DAMAGED
        try:
            with np.load(self.path, allow_pickle=False) as z:  # members are read on access: the head alone is cheap
                head = json.loads(str(z["progress"][()]))
                state = ({k[len("state/"):]: z[k] for k in z.files if k.startswith("state/")} if with_state
                         else {})
        except _DAMAGED as exc:
            raise ValueError(f"{self.path}: damaged equilibration checkpoint ({type(exc).__name__}: {exc})") \
                from None
        if not isinstance(head, dict) or head.get("format") != self.FORMAT \
                or head.get("format_version") != self.FORMAT_VERSION:
            h = head if isinstance(head, dict) else {}
            raise ValueError(f"{self.path}: not an epm_mpi equilibration checkpoint of format version "
                             f"{self.FORMAT_VERSION} (format {h.get('format')!r}, version "
                             f"{h.get('format_version')!r})")
        return head, state

    def progress(self) -> dict:
        """What the saved equilibration has done: ``strain``, the strain per site run since its start (a tiled
        start carries its source's strain, which is not counted), and ``wall``, the seconds of every session
        so far; read without the state arrays. ValueError naming the file when it is damaged, of another
        format or lacks them."""
        head, _ = self._read(with_state=False)
        try:
            return {"strain": float(head["strain"]) - float(head.get("strain0", 0.0)), "wall": float(head["wall"])}
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{self.path}: equilibration checkpoint without its progress ({type(exc).__name__}: "
                             f"{exc})") from None

    def load(self, scene: Scene, rule: "Rule"):
        """(the Realisation, its progress) saved for ``scene`` and ``rule``; ValueError naming the file and
        what differs when it is not this equilibration's (another scene, rule or format, or damaged)."""
        from .protocols import Realisation
        from .restart import scene_differences
        from .scene import scene_from_toml
        head, state = self._read(with_state=True)
        diff = scene_differences(scene_from_toml(head["scene_toml"]), scene, labels=("checkpoint", "now"))
        if json.dumps(head.get("rule")) != json.dumps(dataclasses.asdict(rule)):  # nan == nan here
            diff.append(f"equilibration rule: {head.get('rule')} (checkpoint) vs {dataclasses.asdict(rule)} (now)")
        if diff:
            raise ValueError(f"{self.path}: saved by another equilibration; " + "; ".join(diff))
        return Realisation.from_state(scene, EQUILIBRATION_INDEX, state), head

    def discard(self) -> None:
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
        try:
            self.path.parent.rmdir()  # the <state>.checkpoint directory, when nothing else is in it
        except OSError:
            pass


def equilibrate(scene: Scene, rule: Rule | None = None, report=None, checkpoint: EquilibrationCheckpoint | None
                = None, resume: bool = False, stop=None, save_every: float = 0.0, start: TiledStart | None = None):
    """Warm a fresh field up until ``rule`` says stationary: (the Realisation, its stationarity record).

    ``report(record)`` is called after every block (progress). The run goes on to rest where the protocol
    rests, so that branches start at rest.

    Long equilibrations: with a ``checkpoint``, the progress is saved at a block boundary every
    ``save_every`` seconds (0: only when stopped), and whenever ``stop()`` returns true, after which
    :class:`Stopped` is raised; ``resume`` continues from the saved progress (ValueError when it belongs
    to another scene or rule). Blocks are the unit of the rule, so a resumed run is the uninterrupted one.

    ``start``: a :class:`TiledStart` instead of a fresh field; the rule's floor and cap then count the
    strain from that start."""
    from .protocols import Realisation
    rule = rule or Rule()
    L, N = scene.lattice.L, scene.N
    rule.validate(L)
    b, cap = rule.block_strain(L), rule.strain_cap(L)
    kind = scene.protocol.kind
    names = _series_names(kind)
    t0 = time.perf_counter()
    blocks: list[list[list[float]]] = []
    checks: list[dict] = []
    stationary = False
    wall0 = 0.0  # the wall time of earlier sessions
    began = start.describe() if start is not None else {"kind": "fresh"}
    if resume and checkpoint is not None and checkpoint.exists():
        real, head = checkpoint.load(scene, rule)
        blocks, checks, wall0 = head["blocks"], head["checks"], float(head["wall"])
        strain0, began = float(head.get("strain0", 0.0)), head.get("start", began)
    else:
        real = _tiled_realisation(scene, start) if start is not None else Realisation(scene, EQUILIBRATION_INDEX)
        strain0 = real.strain  # the floor and the cap count from the start (a tiled one carries its source's)
    last_save = time.perf_counter()

    def save():
        checkpoint.save(real, {"rule": dataclasses.asdict(rule), "blocks": blocks, "checks": checks,
                               "wall": wall0 + time.perf_counter() - t0, "strain": real.strain,
                               "strain0": strain0, "start": began})

    while True:
        if checkpoint is not None and stop is not None and stop():
            save()
            raise Stopped(checkpoint.path, real.strain)
        if checkpoint is not None and save_every > 0 and time.perf_counter() - last_save >= save_every:
            save()
            last_save = time.perf_counter()
        mark0 = real._flow_mark()
        target = real.state.scalars[core.GAMMA] + b * N
        _, rows = real.drive(target, target)  # a block ends at its strain, mid-avalanche or not
        blocks.append(_block_sums(kind, rows, mark0, real._flow_mark(), N))
        if len(blocks) >= rule.min_blocks and real.strain - strain0 >= rule.min_strain_per_L * L:
            part = np.asarray(blocks[int(len(blocks) * (1 - rule.tested)):], float)  # (blocks, series, 2)
            z = {nm: _trend(part[:, k, :], rule.sub_blocks) for k, nm in enumerate(names)}
            tested = {k: v for k, v in z.items() if math.isfinite(v) or v == math.inf}
            checks.append({"strain": real.strain, "z": z})
            stationary = bool(tested) and all(v <= rule.z_max for v in tested.values())
        if report is not None:
            report({"strain": real.strain, "blocks": len(blocks), "last": checks[-1] if checks else None})
        if stationary or real.strain - strain0 >= cap:
            break
    if registry.protocol(kind).rests:
        g = real.state.scalars[core.GAMMA]
        real.drive(g, g + 0.5 * N)  # to rest, unless it flows
    record = {"rule": dataclasses.asdict(rule), "block_strain": b, "strain_cap": cap, "series": list(names),
              "blocks": blocks, "checks": checks, "stationary": stationary, "strain": real.strain,
              "events": int(real.state.int_scalars[core.EVENTS]), "wall": wall0 + time.perf_counter() - t0,
              "at_rest": int(real.state.int_scalars[core.NUNST]) == 0,
              "start": began,
              "dynamics": scene.engine.dynamics, "precision": scene.engine.precision}
    return real, record


def _tiled_realisation(scene: Scene, start: TiledStart):
    """A Realisation of ``scene`` holding the tiled field (its ``start``, drawing the equilibration's stream),
    its unstable set, tree, row counts and conserved modes rebuilt from it."""
    from .engine import interface
    from .protocols import Realisation
    real = Realisation(scene, EQUILIBRATION_INDEX, start=start)
    st = real.state
    st.row_counts[...] = 0
    nunst = interface.rebuild_unstable(st, float(st.scalars[core.THR]))
    if nunst != int(start.arrays["unst"].sum()):
        raise RuntimeError(f"tiled start: {nunst} unstable sites rebuilt from the field, the source's flags say "
                           f"{int(start.arrays['unst'].sum())}")
    st.int_scalars[core.NUNST] = nunst
    real.cmodes = real._modes()[real.cmask]
    return real


def write_state(path, scene: Scene, real, record: dict) -> str:
    """Save an equilibration's state and record; returns the digest."""
    eq = scene.replace(run=dataclasses.replace(scene.run, realisations=1, first_realisation=0))
    return store.write_state_file(path, eq, real.branch_arrays(), record)


@dataclass
class Branch:
    """An equilibrated state that realisations start from (a :class:`StartState`)."""

    path: str  # the state file
    scene: Scene  # the equilibration's scene
    arrays: dict  # BRANCH_KEYS -> array
    digest: str  # sha256 of the arrays (store.state_digest)
    record: dict  # the equilibration's stationarity record

    def discard_strain(self, scene: Scene) -> float:
        """``run.decorrelation_strain`` of the branch's scene (its default when unset)."""
        return decorrelation_strain(scene)

    def provenance(self) -> dict:
        """What a results file records of its branch state (root attributes)."""
        r = self.record
        return {"branch_digest": self.digest,
                "branch_equilibration": {"path": self.path, "scene_toml": self.scene.to_toml(),
                                         "strain": r.get("strain"), "events": r.get("events"),
                                         "wall": r.get("wall"), "stationary": r.get("stationary"),
                                         "rule": r.get("rule"), "last_check": (r.get("checks") or [None])[-1],
                                         "start": r.get("start", {"kind": "fresh"})}}


def shortcuts(provenance: dict) -> list[str]:
    """What a branch's equilibration did other than a fresh field under the branch's own dynamics (from a
    results file's ``branch_equilibration``): approximate dynamics, float32, a tiled start."""
    from .scene import scene_from_toml
    out = []
    try:
        eng = scene_from_toml(provenance["scene_toml"]).engine
    except (KeyError, TypeError, ValueError, SceneError):
        return ["equilibration scene unreadable"]
    if eng.dynamics != "exact":
        out.append(f"equilibrated with engine.dynamics = {eng.dynamics}")
    if eng.precision != "float64":
        out.append(f"equilibrated in {eng.precision}")
    st = provenance.get("start") or {"kind": "fresh"}
    if st.get("kind") == "tiled":
        out.append(f"equilibration started from the L = {st.get('source_L')} state tiled")
    return out


def summary(attrs: dict, scene: Scene) -> dict | None:
    """Where a branched file's realisations started (``run.branch_from``): the state file, its digest, the
    equilibration's strain and verdict, and what it did other than a fresh exact float64 warm-up (the
    shortcuts); None for a file that did not branch."""
    if not scene.run.branch_from and "branch_digest" not in attrs:
        return None
    eq = attrs.get("branch_equilibration")
    try:
        eq = json.loads(eq) if isinstance(eq, str) else (eq or {})
    except ValueError:
        eq = {}
    return {"branch_from": scene.run.branch_from or eq.get("path"),
            "digest": attrs.get("branch_digest"),
            "equilibration_strain": store._num(eq["strain"]) if isinstance(eq.get("strain"), (int, float)) else None,
            "stationary": eq.get("stationary"),
            "decorrelation_strain": store._num(decorrelation_strain(scene)),
            "shortcuts": shortcuts(eq) if eq else ["no equilibration record in the file"]}


def differences(eq: Scene, scene: Scene) -> list[str]:
    """The settings in which a branch's scene departs from its equilibration where it must not."""
    from .restart import scene_differences
    free = FREE + tuple(f"{sec}.{k}" for sec, k, *_ in settings() if sec not in SHARED_SECTIONS)
    return scene_differences(eq, scene, labels=("state file", "here"), ignore=free)


def load(scene: Scene) -> Branch | None:
    """The branch state of ``scene`` (None without run.branch_from); SceneError naming run.branch_from when
    the file is missing, is not a state file, or was equilibrated with another lattice, model or protocol."""
    path = scene.run.branch_from
    if not path:
        return None
    try:
        st = store.read_state_file(path)
    except store.StateFileError as exc:
        raise SceneError("run.branch_from", path, f"must be a state file written by `equilibrate` ({exc})") \
            from None
    missing = [k for k in BRANCH_KEYS if k not in st["arrays"]]
    if missing:
        raise SceneError("run.branch_from", path, f"a state file lacking {', '.join(missing)} cannot be branched")
    diff = differences(st["scene"], scene)
    if diff:
        raise SceneError("run.branch_from", path, "a state equilibrated with this scene's lattice, model and "
                         "protocol; it differs in " + "; ".join(diff))
    if not st["record"].get("stationary", False):
        raise SceneError("run.branch_from", path, f"a stationary state; its equilibration stopped at strain "
                         f"{st['record'].get('strain')} by max_strain without passing the block rule: equilibrate "
                         f"again with a larger --max-strain")
    if st["arrays"]["s"].size != scene.N:
        raise SceneError("run.branch_from", path, f"a state of N = {scene.N} sites (it has {st['arrays']['s'].size})")
    return Branch(path=str(path), scene=st["scene"], arrays=st["arrays"], digest=st["digest"], record=st["record"])
