"""Checkpoints: the unfinished and finished realisations of one run, on disk.

A checkpoint is a directory (by default ``<output>.checkpoint/`` next to the
results file) holding

* ``scene.toml`` -- the scene the run was started with; a restart with a
  different scene is refused, naming the settings that differ;
* ``info.json`` -- format name and version, number of realisations and the
  first index (``run.first_realisation``; the scene is what is checked);
* ``state-<index>.npz`` -- the full state of an unfinished realisation
  (``Realisation.get_state()``: stress field, engine counters, random
  generator state, observables so far), written between two engine chunks;
* ``done-<index>.npz`` -- the observables of a finished realisation.

Files are keyed by realisation index, never by rank: a run checkpointed on
four ranks can be resumed on one. Every file is written to a temporary name
and renamed, so a process killed mid-write (even with SIGKILL) leaves the
previous checkpoint intact. Because a realisation is resumed exactly at the
chunk boundary where it was saved and its random stream is part of the
state, a resumed run gives the same numbers as one never interrupted.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import zipfile
import zlib
from pathlib import Path

import numpy as np

from .scene import Scene, SceneError, kick_rule_of_old_files, scene_from_toml

FORMAT = "epm_mpi-checkpoint"
#: 2: fixed-stress ``kick = propagator`` kicks a new random centre each time (SPEC §2(a)); a version-1
#: checkpoint of such a scene ran the same-centre rule and is read as ``propagator_same_centre``; and the
#: observables gained T_onset_counts / aval_T_onset, so version-1 checkpoints recording T are refused.
FORMAT_VERSION = 2

#: What a damaged .npz raises inside numpy/zipfile (empty, truncated, garbage, bad CRC).
_DAMAGED = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error)
#: Arrays every saved realisation state carries (``Realisation.get_state``). The keys are the file format and
#: keep the engine's short names: "s" stress, "gpl" plastic strain, "unst" unstable flags, "ic" integer scalars
#: (protocols._STATE_KEYS maps each to its EngineState field).
STATE_KEYS = ("s", "gpl", "unst", "ic", "meta")


class CheckpointError(RuntimeError):
    """A checkpoint directory that cannot be used (foreign, damaged, other scene)."""


def default_dir(output: str | os.PathLike) -> Path:
    """The checkpoint directory that belongs to results file ``output``."""
    p = Path(output)
    return p.with_name(p.name + ".checkpoint")


def _atomic_savez(path: Path, arrays: dict) -> None:
    try:
        with replacing(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        if not exc.filename:  # name the checkpoint file in the message
            raise OSError(exc.errno, f"{exc.strerror or exc} (writing checkpoint file)", str(path)) from exc
        raise


@contextlib.contextmanager
def replacing(path: Path):
    """A temporary name beside ``path`` (``.NAME.tmp-PID``) to write to: renamed onto ``path`` when the block
    ends normally, removed when it raises, so a reader never sees a half-written file."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def atomic_text(path: Path, text: str) -> None:
    with replacing(path) as tmp:
        tmp.write_text(text)


def scene_differences(a: Scene, b: Scene, labels=("checkpoint", "now"), ignore=()) -> list[str]:
    """``section.key: a (labels[0]) vs b (labels[1])`` for every setting that differs, but those in
    ``ignore`` (``section.key`` names)."""
    da, db = a.to_dict(every=True), b.to_dict(every=True)
    out = []
    for sec in da:
        for k, va in da[sec].items():
            if f"{sec}.{k}" in ignore:
                continue
            vb = db[sec][k]
            same = va == vb or (isinstance(va, float) and isinstance(vb, float) and va != va and vb != vb)
            if not same:
                out.append(f"{sec}.{k}: {va!r} ({labels[0]}) vs {vb!r} ({labels[1]})")
    return out


class Checkpoint:
    """One run's checkpoint directory. Every rank may use it; each writes only its own realisations."""

    def __init__(self, directory: str | os.PathLike, scene: Scene):
        self.dir = Path(directory)
        self.scene = scene

    # --- life cycle (root only) ---
    @classmethod
    def create(cls, directory, scene: Scene, branch_digest: str | None = None) -> "Checkpoint":
        """Start a fresh checkpoint (an existing one in ``directory`` is discarded). ``branch_digest``: the
        state file's digest of a branched run, checked again on resume."""
        d = Path(directory)
        if d.exists():
            cls.discard(d)
        d.mkdir(parents=True)
        atomic_text(d / "scene.toml", scene.to_toml())
        info = {"format": FORMAT, "format_version": FORMAT_VERSION, "realisations": scene.run.realisations,
                "first_realisation": scene.run.first_realisation}
        if branch_digest is not None:
            info["branch_digest"] = branch_digest
        atomic_text(d / "info.json", json.dumps(info))
        return cls(d, scene)

    @classmethod
    def resume(cls, directory, scene: Scene, branch_digest: str | None = None) -> "Checkpoint":
        """Open an existing checkpoint for ``scene``; CheckpointError if it belongs to another scene."""
        d = Path(directory)
        if not d.is_dir():
            raise CheckpointError(f"{d}: not a checkpoint directory")
        try:
            info = json.loads((d / "info.json").read_text())
            saved = (d / "scene.toml").read_text()
        except (OSError, ValueError) as exc:
            raise CheckpointError(f"{d}: not a usable epm_mpi checkpoint ({exc})") from None
        if not isinstance(info, dict):
            raise CheckpointError(f"{d}/info.json: not an epm_mpi checkpoint description (a JSON "
                                  f"{type(info).__name__}, expected an object)")
        if info.get("format") != FORMAT:
            raise CheckpointError(f"{d}: not an epm_mpi checkpoint (format {info.get('format')!r}, "
                                  f"expected {FORMAT!r})")
        ver = info.get("format_version")
        if not isinstance(ver, int) or isinstance(ver, bool) or not 1 <= ver <= FORMAT_VERSION:
            raise CheckpointError(f"{d}: checkpoint format_version {ver!r} not supported (this epm_mpi "
                                  f"reads 1..{FORMAT_VERSION})")
        try:
            old = scene_from_toml(saved)
        except (SceneError, ValueError) as exc:
            raise CheckpointError(f"{d}/scene.toml: cannot be read back ({exc})") from None
        if ver < 2:
            old = kick_rule_of_old_files(old)
        diff = scene_differences(old, scene)
        if diff:
            hint = ""
            if old.protocol.kick != scene.protocol.kick and old.protocol.kick == "propagator_same_centre" and ver < 2:
                hint = (" (this checkpoint was made before format version 2, when kick = propagator kicked one "
                        "centre repeatedly; that rule is now protocol.kick = propagator_same_centre, under which "
                        "it can be resumed: --set protocol.kick=propagator_same_centre; the paper's rule, a new "
                        "centre per kick, needs a fresh run)")
            raise CheckpointError(f"{d}: checkpoint was written for a different scene; "
                                  + "; ".join(diff) + hint)
        if info.get("branch_digest") != branch_digest:
            raise CheckpointError(f"{d}: checkpoint was started from the branch state of digest "
                                  f"{str(info.get('branch_digest'))[:12]}, but run.branch_from = "
                                  f"{scene.run.branch_from!r} now holds {str(branch_digest)[:12]}: the state file "
                                  f"changed; run again without --restart")
        if ver < 2 and "T" in scene.record:
            raise CheckpointError(f"{d}: checkpoint format_version 1 was made before durations from the onset "
                                  f"(T_onset_counts) were recorded; its partial histograms cannot be completed: "
                                  f"run again without --restart")
        ck = cls(d, scene)
        ck.check_files()
        return ck

    def check_files(self) -> None:
        """Open every saved file (cheap: the zip directory and the array names, not the data).

        CheckpointError naming the first file that is empty, truncated, not an .npz, lacks the arrays of
        a realisation state, or belongs to a realisation index the scene does not have."""
        own = self.scene.realisation_indices if self.scene is not None else None
        for kind in ("state", "done"):
            for path in sorted(self.dir.glob(f"{kind}-*.npz")):
                try:
                    index = int(path.stem.split("-", 1)[1])
                except ValueError:
                    raise CheckpointError(f"{path}: not a checkpoint file name ({kind}-<index>.npz)") from None
                if own is not None and index not in own:
                    raise CheckpointError(f"{path}: realisation {index} is outside this scene's "
                                          f"{own.start}..{own.stop - 1}")
                try:
                    with np.load(path, allow_pickle=False) as z:
                        names = set(z.files)
                except _DAMAGED as exc:
                    raise CheckpointError(f"{path}: damaged checkpoint file (empty, truncated or not "
                                          f"an .npz archive: {type(exc).__name__}: {exc})") from None
                if kind == "state" and not set(STATE_KEYS) <= names:
                    raise CheckpointError(f"{path}: not a realisation state (missing "
                                          f"{', '.join(sorted(set(STATE_KEYS) - names))})")

    @staticmethod
    def exists(directory) -> bool:
        return (Path(directory) / "info.json").exists()

    @staticmethod
    def discard(directory) -> None:
        d = Path(directory)
        if not d.exists():
            return
        if d.is_dir() and ((d / "info.json").exists() or not any(d.iterdir())):
            shutil.rmtree(d)
        else:
            raise CheckpointError(f"{d}: exists but is not an epm_mpi checkpoint; not removing it")

    # --- per realisation (any rank) ---
    def _state_path(self, index: int) -> Path:
        return self.dir / f"state-{index:06d}.npz"

    def _done_path(self, index: int) -> Path:
        return self.dir / f"done-{index:06d}.npz"

    def save_state(self, index: int, state: dict) -> None:
        _atomic_savez(self._state_path(index), state)

    def load_state(self, index: int) -> dict | None:
        return self._load(self._state_path(index))

    def save_done(self, index: int, observables: dict) -> None:
        _atomic_savez(self._done_path(index), observables)
        try:
            self._state_path(index).unlink()
        except FileNotFoundError:
            pass

    def load_done(self, index: int) -> dict | None:
        return self._load(self._done_path(index))

    def _load(self, path: Path) -> dict | None:
        if not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except _DAMAGED as exc:
            raise CheckpointError(f"{path}: damaged checkpoint file ({type(exc).__name__}: {exc})") from None

    def status(self) -> dict:
        """{'done': [indices], 'partial': [indices]} found on disk."""
        done = sorted(int(p.stem.split("-")[1]) for p in self.dir.glob("done-*.npz"))
        partial = sorted(int(p.stem.split("-")[1]) for p in self.dir.glob("state-*.npz"))
        return {"done": done, "partial": partial}
