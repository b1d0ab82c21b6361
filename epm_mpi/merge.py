"""Putting an ensemble split over several jobs back together.

A run computes the realisation indices ``run.first_realisation ..
run.first_realisation + run.realisations - 1`` of its scene, and realisation
``i`` depends on ``(scene, i)`` alone. So the rows of jobs that ran disjoint
index ranges of one scene are exactly the rows that one run of the union
would have computed. :func:`merge_files` writes them with the writer that
``run`` uses (:func:`epm_mpi.store.write_results`), which recomputes
``/merged`` with :func:`epm_mpi.observables.merge` (each array by the
merge rule its observable declares) over all rows in index order: the
merged file equals the one-run file dataset for dataset, bit for bit (wall
times and provenance attributes aside). Adding the inputs' ``/merged``
arrays instead would not: floating-point sums depend on their order.

Extending an ensemble later is the same operation: merge the file of 0..15
with a run of ``first_realisation = 16``. The union must be contiguous,
since a single run computes a contiguous range; a gap is refused, naming the
missing indices and the run that fills them.

Refused with :class:`MergeError`, before anything is written: an input that
is not a readable results file, or whose rows are not its scene's index
range; inputs whose scenes differ in anything but ``run.first_realisation``
and ``run.realisations`` (each differing setting is named); overlapping
indices; a gap; an output that exists.
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from . import store
from .restart import scene_differences
from .scene import Scene

#: The settings that only say which part of an ensemble a file holds.
INDEX_RANGE = ("run.first_realisation", "run.realisations")
#: Root attributes of a branched run (branching.Branch.provenance): the state file's digest, not its path,
#: says which state the parts started from.
BRANCH_ATTRS = ("branch_digest", "branch_equilibration")


def ensemble_differences(a: Scene, b: Scene, labels=("first", "second")) -> list[str]:
    """The settings in which two scenes differ beyond the index range (and where the branch state file
    lies: its digest is compared instead): empty for parts of one ensemble."""
    return scene_differences(a, b, labels=labels, ignore=INDEX_RANGE + ("run.branch_from",))


class MergeError(ValueError):
    """Results files that cannot be merged into the one-run file (nothing was written)."""


@dataclasses.dataclass
class Part:
    path: str
    res: dict

    @property
    def scene(self) -> Scene:
        return self.res["scene"]

    @property
    def first(self) -> int:
        return self.scene.run.first_realisation

    @property
    def last(self) -> int:
        return self.first + self.scene.run.realisations - 1


def _read(path) -> Part:
    try:
        res = store.read_results(path)
    except store.ResultsError as exc:
        raise MergeError(f"{exc}; not merged") from None
    idx = np.asarray(res["realisations"]["index"])
    own = res["scene"].realisation_indices
    if not np.array_equal(idx, np.arange(own.start, own.stop, dtype=idx.dtype)):
        have = f"{idx.size} rows" + (f", indices {idx[0]}..{idx[-1]}" if idx.size else "")
        raise MergeError(f"{path}: holds {have}, but its scene computes indices {own.start}..{own.stop - 1} "
                         f"(run.first_realisation = {own.start}, run.realisations = {len(own)}): not a file "
                         f"that `run` or `merge` wrote")
    return Part(str(path), res)


def plan(paths) -> tuple[Scene, list[Part], list[str]]:
    """Read and check the inputs: (scene of the one run, parts in index order, warnings). MergeError if refused."""
    if not paths:
        raise MergeError("no results files to merge")
    parts = [_read(p) for p in paths]
    ref = parts[0]
    for p in parts[1:]:
        diff = ensemble_differences(ref.scene, p.scene, labels=(ref.path, p.path))
        if diff:
            raise MergeError(f"{p.path} is not part of the ensemble of {ref.path}: their scenes differ beyond "
                             f"the index range; " + "; ".join(diff))
        da, db = ref.res["attrs"].get("branch_digest"), p.res["attrs"].get("branch_digest")
        if da != db:
            what = {None: "a fresh field"}
            raise MergeError(f"{p.path} is not part of the ensemble of {ref.path}: they start from different "
                             f"states ({what.get(da, 'branch state ' + str(da)[:12])} in {ref.path}, "
                             f"{what.get(db, 'branch state ' + str(db)[:12])} in {p.path})")
        for group in ("realisations", "ragged"):
            a, b = set(ref.res[group]), set(p.res[group])
            if a != b:
                raise MergeError(f"{p.path} and {ref.path} hold different per-realisation datasets "
                                 f"({', '.join(sorted(a ^ b))} in one only): written by incompatible epm_mpi "
                                 f"versions ({ref.res['attrs'].get('epm_mpi_version')}, "
                                 f"{p.res['attrs'].get('epm_mpi_version')})")
        # e.g. signal_blocks gained the sums of S^j and T^j: an older file's rows are narrower
        for k in sorted(set(ref.res["realisations"]) & set(p.res["realisations"])):
            sa, sb = np.shape(ref.res["realisations"][k])[1:], np.shape(p.res["realisations"][k])[1:]
            if sa != sb:
                raise MergeError(f"{p.path} and {ref.path} hold /realisations/{k} rows of different shapes "
                                 f"({sb} and {sa}): written by incompatible epm_mpi versions "
                                 f"({p.res['attrs'].get('epm_mpi_version')}, "
                                 f"{ref.res['attrs'].get('epm_mpi_version')}); rerun the older part")
    parts.sort(key=lambda p: p.first)
    for a, b in zip(parts, parts[1:]):
        if b.first <= a.last:
            raise MergeError(f"{a.path} (realisations {a.first}..{a.last}) and {b.path} (realisations "
                             f"{b.first}..{b.last}) overlap in {b.first}..{min(a.last, b.last)}: each index "
                             f"must come from one file")
        if b.first > a.last + 1:
            raise MergeError(f"realisations {a.last + 1}..{b.first - 1} are missing between {a.path} (ending at "
                             f"{a.last}) and {b.path} (starting at {b.first}): one run computes a contiguous "
                             f"range, so the union must be contiguous; run them with --set "
                             f"run.first_realisation={a.last + 1} --set run.realisations={b.first - a.last - 1} "
                             f"and merge that file too")
    first, total = parts[0].first, sum(p.scene.run.realisations for p in parts)
    run = dataclasses.replace(ref.scene.run, first_realisation=first, realisations=total)
    scene = ref.scene.replace(run=run)
    warnings = []
    versions = sorted({str(p.res["attrs"].get("epm_mpi_version")) for p in parts})
    if len(versions) > 1:
        warnings.append(f"the files were written by epm_mpi {', '.join(versions)}: the merge equals one run "
                        f"only if those versions compute the same numbers")
    return scene, parts, warnings


def _provenance(parts: list[Part]) -> list[dict]:
    """One entry per job that computed rows of the merged file (a merged input lists its own jobs)."""
    out = []
    for p in parts:
        a = p.res["attrs"]
        if "merged_from" in a:
            try:
                out.extend(json.loads(a["merged_from"]))
                continue
            except (TypeError, ValueError):
                pass
        out.append({"path": p.path, "first_realisation": p.first, "realisations": p.scene.run.realisations,
                    **{k: a[k] for k in ("created", "epm_mpi_version", "n_ranks", "writer", "run_wall_time")
                       if k in a}})
    return out


def merge_files(paths, output) -> tuple[Path, list[str]]:
    """Merge results files of one scene into ``output`` (which must not exist); return (output, warnings).

    MergeError (nothing written) if refused; OSError if writing fails (the partial file is removed)."""
    out = Path(output)
    if out.exists() or out.is_symlink():
        raise MergeError(f"{out} exists; merge never replaces a file: remove it or choose another output")
    if not out.parent.is_dir():
        raise MergeError(f"{out.parent}: output directory does not exist")
    if not os.access(out.parent, os.W_OK | os.X_OK):
        raise MergeError(f"{out.parent}: output directory is not writable")
    scene, parts, warnings = plan(paths)
    dicts, indices = [], []
    for p in parts:
        dicts.extend(store.realisation_dicts(p.res))
        indices.extend(int(i) for i in p.res["realisations"]["index"])
    jobs = _provenance(parts)
    walls = [j.get("run_wall_time") for j in jobs]
    meta = {"n_ranks": max(int(j.get("n_ranks", 1)) for j in jobs), "writer": "merge", "merged_from": jobs,
            "run_wall_time": float(sum(walls)) if all(isinstance(w, (int, float)) for w in walls) else None}
    for k in BRANCH_ATTRS:
        if k in parts[0].res["attrs"]:
            v = parts[0].res["attrs"][k]
            meta[k] = json.loads(v) if k == "branch_equilibration" else v
    with store.replacing(out) as tmp:
        store.write_results(tmp, scene, dicts, indices, meta)
        if out.exists():
            raise MergeError(f"{out} appeared while merging; it is left untouched and nothing was written")
    return out, warnings
