"""The HDF5 results file: writer, reader and summary.

This module owns h5py. The layout is documented in docs/results-format.md
and is a contract with the analysis code (``epm_mpi.analysis``), which reads
files through :func:`read_results` only.

Two writers give the same file contents:

* :func:`write_results` -- one process (the root rank, after a gather) writes
  everything; the default with the registry (serial) h5py.
* :func:`write_results_collective` -- every rank opens the file with the
  ``mpio`` driver and writes its own realisation rows; then the root rank
  reopens it serially to add the merged arrays. Used only when
  ``h5py.get_config().mpi`` is true.

``merge`` (:mod:`epm_mpi.merge`) writes the rows of several files of one
ensemble with :func:`write_results` again, so a merged file is the file one
run of all its indices writes.
"""
from __future__ import annotations

import datetime as _dt
import json
import math
from pathlib import Path

import numpy as np

from . import observables as _obs
from .restart import replacing  # noqa: F401 - write to a temporary name, rename on success (state files, merge)
from .scene import Scene, SceneError, kick_rule_of_old_files, scene_from_toml

FORMAT = "epm_mpi-results"
#: 2: fixed-stress ``kick = propagator`` kicks a new random centre each time (SPEC §2(a)); a version-1 file of
#: such a scene ran the same-centre rule and is read back with ``kick = propagator_same_centre``.
FORMAT_VERSION = 2

#: The rows the store adds to every realisation's observables, kept per realisation only (never merged).
BOOKKEEPING = (
    _obs.ArraySpec("index", np.int64, lambda scene, edges: (), _obs.PER_REALISATION,
                   "realisation index i; its random stream is SeedSequence(seed_entropy[i], spawn_key=(i,))"),
    _obs.ArraySpec("seed_entropy", np.uint64, lambda scene, edges: (), _obs.PER_REALISATION,
                   "root seed (run.seed) of each realisation's SeedSequence"),
    _obs.ArraySpec("seed_state", np.uint32, lambda scene, edges: (4,), _obs.PER_REALISATION,
                   "SeedSequence(seed_entropy, spawn_key=(index,)).generate_state(4): a fingerprint of the stream"),
    _obs.ArraySpec("wall_time", np.float64, lambda scene, edges: (), _obs.PER_REALISATION,
                   "wall-clock seconds spent on each realisation (accumulated over restarts)"),
    _obs.ArraySpec("events", np.int64, lambda scene, edges: (), _obs.PER_REALISATION,
                   "plastic events in the recorded part of each realisation"),
)
#: The ``description`` attribute of every dataset, from the declarations (a name without one is a KeyError).
DESCRIPTIONS = {a.name: a.description for a in BOOKKEEPING + tuple(_obs.ARRAYS.values())}


class ResultsError(ValueError):
    """A results file that cannot be read: missing, truncated, corrupt or not an epm_mpi file."""


def package_version() -> str:
    from . import __version__
    return __version__


def has_mpio() -> bool:
    """True when the installed h5py is built against parallel HDF5 (``driver='mpio'`` works)."""
    import h5py
    return bool(h5py.get_config().mpi)


# ---------------------------------------------------------------- writing
def _scene_attr(v):
    if isinstance(v, (list, tuple)):
        import h5py
        return np.array([str(s) for s in v], dtype=h5py.string_dtype())
    return v


def _root_meta(scene: Scene, meta: dict | None) -> dict:
    meta = dict(meta or {})
    attrs = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "epm_mpi_version": package_version(),
        "scene_toml": scene.to_toml(),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "n_ranks": int(meta.pop("n_ranks", 1)),
    }
    for k, v in meta.items():
        if v is None:
            continue
        attrs[k] = json.dumps(v) if isinstance(v, (dict, list, tuple)) else v
    return attrs


def _split(dicts: list[dict]):
    names = list(dicts[0]) if dicts else []
    fixed = [k for k in names if k not in _obs.RAGGED]
    ragged = [k for k in names if k in _obs.RAGGED]
    return fixed, ragged


def _write_header(f, scene: Scene, attrs: dict, indices: np.ndarray) -> None:
    for k, v in attrs.items():
        f.attrs[k] = v
    g = f.create_group("scene")
    for sec, vals in scene.to_dict(every=True).items():
        sg = g.create_group(sec)
        for k, v in vals.items():
            sg.attrs[k] = _scene_attr(v)
    e = f.create_group("edges")
    for k, v in _obs.scene_edges(scene).items():
        e.create_dataset(k, data=v)
    r = f.create_group("realisations")
    r.attrs["n_realisations"] = len(indices)
    # which indices the file holds, for browsing and for `merge` (/realisations/index is the full list)
    r.attrs["first_realisation"] = int(indices[0]) if len(indices) else scene.run.first_realisation
    seeds = [np.random.SeedSequence(scene.run.seed, spawn_key=(int(i),)) for i in indices]
    for name, data in (("index", np.asarray(indices, np.int64)),
                       ("seed_entropy", np.full(len(indices), scene.run.seed, np.uint64)),
                       ("seed_state", np.array([s.generate_state(4) for s in seeds], np.uint32).reshape(-1, 4))):
        r.create_dataset(name, data=data).attrs["description"] = DESCRIPTIONS[name]


def _write_merged(f, dicts: list[dict]) -> None:
    m = f.create_group("merged")
    if not dicts:
        return
    for k, v in _obs.merge(dicts).items():
        ds = m.create_dataset(k, data=np.asarray(v))
        ds.attrs["description"] = DESCRIPTIONS[k]
        browse = _obs.ARRAYS[k].browse
        if browse is not None:
            for name, val in browse(np.asarray(v)).items():
                ds.attrs[name] = val


def write_results(path, scene: Scene, per_realisation_dicts: list[dict], indices, meta: dict | None = None) -> Path:
    """Write one results file from every realisation's ``Observables.to_dict()`` (serial h5py).

    ``indices[k]`` is the realisation index of ``per_realisation_dicts[k]``;
    rows are stored in increasing index order. ``meta`` may carry
    ``n_ranks`` and further scalar/JSON-able root attributes. The file is
    written to ``path`` directly: callers wanting atomicity write to a
    temporary name and rename (see :func:`epm_mpi.ensemble.run_to_file`).
    """
    import h5py
    order = np.argsort(np.asarray(indices, np.int64), kind="stable")
    idx = np.asarray(indices, np.int64)[order]
    dicts = [per_realisation_dicts[k] for k in order]
    attrs = _root_meta(scene, meta)
    fixed, ragged = _split(dicts)
    with h5py.File(path, "w") as f:
        _write_header(f, scene, attrs, idx)
        r = f["realisations"]
        for k in fixed:
            ds = r.create_dataset(k, data=np.stack([np.asarray(d[k]) for d in dicts]))
            ds.attrs["description"] = DESCRIPTIONS[k]
        for k in ragged:
            parts = [np.asarray(d[k]) for d in dicts]
            offsets = np.concatenate([[0], np.cumsum([p.size for p in parts])]).astype(np.int64)
            ds = r.create_dataset(k, data=np.concatenate(parts) if parts else np.zeros(0))
            ds.attrs["description"] = DESCRIPTIONS[k]
            r.create_dataset(k + "_offsets", data=offsets)
        _write_per_realisation_extras(r, dicts)
        _write_merged(f, dicts)
    return Path(path)


def _write_per_realisation_extras(r, dicts):
    wall = np.array([float(d["totals"][2]) for d in dicts]) if dicts else np.zeros(0)
    events = np.array([int(d["counts"][0]) for d in dicts], np.int64) if dicts else np.zeros(0, np.int64)
    r.create_dataset("wall_time", data=wall).attrs["description"] = DESCRIPTIONS["wall_time"]
    r.create_dataset("events", data=events).attrs["description"] = DESCRIPTIONS["events"]


def write_results_collective(comm, path, scene: Scene, local: dict, meta: dict | None = None) -> Path:
    """Every rank writes its own rows with the ``mpio`` driver (needs ``h5py.get_config().mpi``).

    ``comm`` is an mpi4py communicator; ``local`` maps realisation index ->
    observables dict for the realisations this rank ran. Dataset creation is
    collective (every rank learns every shape through an allgather of
    small shape records); data writes are independent, one rank per row.
    Then the root rank reopens the file serially and adds /merged, so the
    contents equal :func:`write_results`'s.
    """
    import h5py
    if not has_mpio():
        raise RuntimeError("h5py was built without MPI: use write_results after a gather")
    n = scene.run.realisations
    mine = sorted(local)
    # shapes/dtypes of every fixed array and ragged lengths per realisation, known to all ranks
    shapes = comm.allgather({i: {k: (np.asarray(v).shape, np.asarray(v).dtype.str) for k, v in local[i].items()}
                             for i in mine})
    allinfo = {}
    for part in shapes:
        allinfo.update(part)
    indices = np.array(sorted(allinfo), np.int64)
    if indices.size != n or not np.array_equal(indices, np.asarray(scene.realisation_indices, np.int64)):
        raise RuntimeError(f"collective write: {indices.size} realisations gathered, scene has {n} "
                           f"(indices {scene.run.first_realisation}..{scene.run.first_realisation + n - 1})")
    row = {int(i): k for k, i in enumerate(indices)}
    first = allinfo[int(indices[0])]
    fixed = [k for k in first if k not in _obs.RAGGED]
    ragged = [k for k in first if k in _obs.RAGGED]
    attrs = comm.bcast(_root_meta(scene, meta) if comm.Get_rank() == 0 else None, root=0)
    with h5py.File(path, "w", driver="mpio", comm=comm) as f:
        _write_header(f, scene, attrs, indices)
        r = f["realisations"]
        dsets = {}
        for k in fixed:
            shape, dt = first[k]
            dsets[k] = r.create_dataset(k, shape=(n,) + tuple(shape), dtype=np.dtype(dt))
            dsets[k].attrs["description"] = DESCRIPTIONS[k]
        offsets = {}
        for k in ragged:
            lengths = [allinfo[int(i)][k][0][0] for i in indices]
            offsets[k] = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
            dsets[k] = r.create_dataset(k, shape=(int(offsets[k][-1]),), dtype=np.dtype(first[k][1]))
            dsets[k].attrs["description"] = DESCRIPTIONS[k]
            r.create_dataset(k + "_offsets", data=offsets[k])
        wall = r.create_dataset("wall_time", shape=(n,), dtype=np.float64)
        wall.attrs["description"] = DESCRIPTIONS["wall_time"]
        ev = r.create_dataset("events", shape=(n,), dtype=np.int64)
        ev.attrs["description"] = DESCRIPTIONS["events"]
        f.create_group("merged")
        for i in mine:
            j = row[i]
            d = local[i]
            for k in fixed:
                dsets[k][j] = np.asarray(d[k])
            for k in ragged:
                a, b = offsets[k][j], offsets[k][j + 1]
                if b > a:
                    dsets[k][a:b] = np.asarray(d[k])
            wall[j] = float(d["totals"][2])
            ev[j] = int(d["counts"][0])
    comm.Barrier()
    if comm.Get_rank() == 0:
        with h5py.File(path, "a") as f:
            res = _read_realisations(f, path)
            dicts = _dicts_from(res[0], res[1], len(indices))
            del f["merged"]
            _write_merged(f, dicts)
    comm.Barrier()
    return Path(path)


# ---------------------------------------------------------------- reading
def _read_realisations(f, path):
    r = f["realisations"]
    n = int(r["index"].shape[0])
    stacked, ragged = {}, {}
    for k in r:
        if k.endswith("_offsets"):
            continue
        if k in _obs.RAGGED:
            off = r[k + "_offsets"][()]
            flat = r[k][()]
            if off.shape != (n + 1,) or off[-1] != flat.size:
                raise ResultsError(f"{path}: /realisations/{k}_offsets does not match /realisations/{k}")
            ragged[k] = [flat[off[j]:off[j + 1]] for j in range(n)]
        else:
            a = r[k][()]
            if a.ndim == 0 or a.shape[0] != n:
                raise ResultsError(f"{path}: /realisations/{k} has shape {a.shape}, expected ({n}, ...)")
            stacked[k] = a
    return stacked, ragged


def realisation_dicts(res: dict) -> list[dict]:
    """Each realisation's observables (as ``Observables.to_dict()`` gave them to the writer), in row order,
    from a results dict of :func:`read_results`: what a writer needs to write the rows again."""
    return _dicts_from(res["realisations"], res["ragged"], int(res["realisations"]["index"].shape[0]))


def _dicts_from(stacked, ragged, n):
    skip = {a.name for a in BOOKKEEPING}
    out = []
    for j in range(n):
        d = {k: v[j] for k, v in stacked.items() if k not in skip}
        d.update({k: v[j] for k, v in ragged.items()})
        out.append(d)
    return out


def _open_for_reading(p: Path, error, what: str):
    """The open h5py file ``p``, or ``error`` naming it: missing, a directory, not HDF5."""
    import h5py
    if not p.exists():
        raise error(f"{p}: no such file")
    if p.is_dir():
        raise error(f"{p}: is a directory, not {what}")
    try:
        return h5py.File(p, "r")
    except OSError as exc:
        raise error(f"{p}: not a readable HDF5 file (truncated, corrupt or another format): {exc}") from None


def read_results(path) -> dict:
    """Read a results file into plain numpy arrays.

    Returns ``{'path', 'scene' (Scene), 'scene_dict', 'attrs', 'realisations'
    {name: (n_real, ...) array, including index, seed_entropy, wall_time,
    events}, 'ragged' {name: [array per realisation]}, 'merged' {name: array},
    'edges' {'S', 'T', 'x'}}``. Raises :class:`ResultsError` naming the file
    and the problem when it is missing, truncated, corrupt or not ours.
    """
    p = Path(path)
    f = _open_for_reading(p, ResultsError, "a results file")
    try:
        with f:
            attrs = {k: _plain(v) for k, v in f.attrs.items()}
            fmt = attrs.get("format")
            if fmt != FORMAT:
                raise ResultsError(f"{p}: not an epm_mpi results file (root attribute format = {fmt!r}, "
                                   f"expected {FORMAT!r})")
            ver = attrs.get("format_version")
            if not isinstance(ver, (int, np.integer)) or ver > FORMAT_VERSION or ver < 1:
                raise ResultsError(f"{p}: results format_version {ver!r} not supported (this epm_mpi reads "
                                   f"1..{FORMAT_VERSION})")
            for grp in ("realisations", "merged", "edges", "scene"):
                if grp not in f:
                    raise ResultsError(f"{p}: group /{grp} is missing (incomplete file)")
            if "index" not in f["realisations"]:
                raise ResultsError(f"{p}: /realisations/index is missing (incomplete file)")
            try:
                scene = scene_from_toml(attrs.get("scene_toml", ""))
                if ver < 2:
                    scene = kick_rule_of_old_files(scene)
            except (SceneError, ValueError) as exc:
                raise ResultsError(f"{p}: the stored scene (attribute scene_toml) cannot be read: {exc}") from None
            stacked, ragged = _read_realisations(f, p)
            merged = {k: f["merged"][k][()] for k in f["merged"]}
            edges = {k: f["edges"][k][()] for k in f["edges"]}
    except ResultsError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as exc:
        raise ResultsError(f"{p}: damaged results file ({type(exc).__name__}: {exc})") from None
    for k in ("S", "T", "x"):
        if k not in edges:
            raise ResultsError(f"{p}: /edges/{k} is missing")
    return {"path": str(p), "scene": scene, "scene_dict": scene.to_dict(), "attrs": attrs,
            "realisations": stacked, "ragged": ragged, "merged": merged, "edges": edges}


def _plain(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray):
        return [x.decode() if isinstance(x, bytes) else x for x in v.tolist()]
    if isinstance(v, np.generic):
        return v.item()
    return v


# ---------------------------------------------------------------- summary
def _num(x):
    if x is None:
        return None
    x = float(x)
    return None if not math.isfinite(x) else x


def _jsonable_scene(d):
    return {s: {k: (_num(v) if isinstance(v, float) else v) for k, v in sec.items()} for s, sec in d.items()}


def _flowing_rate(out: dict, real: dict) -> None:
    """gamma_dot of the flowing realisations without flow windows: recorded strain per site over recorded time.

    Only the flowing ones: a realisation that came to rest spent no time between its avalanches, so its
    strain over time is no steady rate. The spread is over those realisations."""
    flowing = np.asarray(real["flowing"]).reshape(-1).astype(bool) if "flowing" in real else None
    if flowing is None or "totals" not in real:
        return
    tot = np.asarray(real["totals"])[flowing]
    ok = tot[:, 1] > 0
    g, t = tot[ok, 0], tot[ok, 1]
    if not t.size:
        return
    out["strain_rate"] = _num(g.sum() / t.sum())
    out["strain_rate_std"] = _num(np.std(g / t)) if t.size > 1 else None
    out["strain_rate_of"] = int(t.size)


def summarize(res: dict) -> dict:
    """The summary of a results dict (from :func:`read_results`): JSON-ready (nan -> None)."""
    scene: Scene = res["scene"]
    m, e, real = res["merged"], res["edges"], res["realisations"]
    n = int(real["index"].shape[0])
    counts = m.get("counts", np.zeros(4, np.int64))
    totals = m.get("totals", np.zeros(3))
    out = {
        "scene": _jsonable_scene(scene.to_dict(every=True)),
        "n_realisations": n,
        "first_realisation": int(real["index"][0]) if n else None,
        "last_realisation": int(real["index"][-1]) if n else None,
        "n_ranks": res["attrs"].get("n_ranks"),
        "events": int(counts[0]),
        "avalanches": int(counts[1]),
        "kicks": int(counts[2]),
        "loads": int(counts[3]),
        "strain": _num(totals[0]),
        "time": _num(totals[1]),
        "wall_time": _num(np.sum(real["wall_time"])) if "wall_time" in real else None,
        "flowing": int(np.sum(m["flowing"])) if "flowing" in m else 0,
        "sigma_mean": None, "sigma_std": None, "mean_increment": None, "sigma_onset_mean": None,
        "mean_S": None,
        "sigma_drift": _num(m["sigma_drift"][0]) if "sigma_drift" in m else None,
    }
    N = scene.N
    if "signal_blocks" in m:
        st = _obs.signal_stats(m["signal_blocks"])
        for k in ("sigma_mean", "sigma_std", "mean_increment", "sigma_onset_mean"):
            out[k] = _num(st[k])
        out["mean_drop"] = _num(st["mean_drop"])
        b = m["signal_blocks"].sum(axis=0)
        if b[0] > 0:
            out["mean_S"] = _num(N * b[1] / b[0])
        blocks = m["signal_blocks"]
        with np.errstate(invalid="ignore", divide="ignore"):
            out["sigma_blocks"] = [_num(v) for v in blocks[:, 2] / blocks[:, 1]]
    elif "aval_S" in m and m["aval_S"].size:
        out["mean_S"] = _num(np.mean(m["aval_S"]))
    elif counts[1] > 0:
        # S sums dgamma over an avalanche: recorded strain * N / avalanches
        out["mean_S"] = _num(np.sum(real["totals"][:, 0]) * N / counts[1])
    if "flow_windows" in m:
        fw = m["flow_windows"]
        t, dg, isd = fw[:, 0], fw[:, 1], fw[:, 2]
        ok = t > 0
        sig = np.where(ok, isd / np.where(ok, t, 1), np.nan)
        rate = np.where(ok, dg / np.where(ok, t, 1), np.nan)
        out["flow"] = {"sigma": [_num(v) for v in sig], "rate": [_num(v) for v in rate]}
        if out["sigma_mean"] is None and t.sum() > 0:
            out["sigma_mean"] = _num(isd.sum() / t.sum())
            # spread of the time-averaged stress over realisations and windows
            rw = real["flow_windows"]
            with np.errstate(invalid="ignore", divide="ignore"):
                s_rw = (rw[..., 2] / rw[..., 0]).ravel()
            s_rw = s_rw[np.isfinite(s_rw)]
            out["sigma_std"] = _num(np.std(s_rw)) if s_rw.size > 1 else None
        out["strain_rate"] = _num(dg.sum() / t.sum()) if t.sum() > 0 else None
    if out["flowing"] and "strain_rate" not in out:
        _flowing_rate(out, real)
    if out["sigma_mean"] is None and scene.protocol.kind == "fixed_stress":
        out["sigma_mean"] = float(scene.protocol.sigma)  # imposed and conserved (see sigma_drift)
    for name, key, ek in (("S_hist", "S_counts", "S"), ("T_hist", "T_counts", "T"), ("px", "px_counts", "x")):
        if key in m:
            out[name] = {"edges": [float(v) for v in e[ek]],
                         "density": [float(v) for v in _obs.density(m[key], e[ek])],
                         "underflow": int(m[key][0]), "overflow": int(m[key][-1])}
    return out


AVALANCHE_RECORDS = ("S", "T", "px", "avalanches", "signal")


def measurement_warnings(scene: Scene, avalanches: int, flowing: int, n: int) -> list[str]:
    """Why a finished file may measure nothing: it records avalanche statistics but none was recorded, or
    every realisation flowed (so nothing but the flow it does not record was seen)."""
    if n == 0:
        return []
    rec = scene.record
    sigma = (f" (protocol.sigma = {scene.protocol.sigma:g}: above Sigma_c the stress never comes to rest; lower "
             "it, or record \"flow\")") if scene.protocol.kind == "fixed_stress" else ""
    flowed = f"every realisation flowed ({flowing} of {n})"
    empty = [r for r in rec if r in AVALANCHE_RECORDS]
    if avalanches == 0 and empty:
        return [f"no avalanche was recorded in {n} realisation{'s' if n != 1 else ''}"
                + (f", {flowed}" if flowing == n else "")
                + f": {', '.join(empty)} {'is' if len(empty) == 1 else 'are'} empty{sigma}"]
    if flowing == n and "flow" not in rec:
        return [f"{flowed} and observables.record = {list(rec)} has no \"flow\": the avalanches recorded come "
                f"from before the flow set in{sigma}"]
    return []


def file_measurement_warnings(path) -> list[str]:
    """:func:`measurement_warnings` of a results file from its scene and merged counts only (a production
    file's per-realisation arrays are not read)."""
    import h5py
    with h5py.File(path, "r") as f:
        scene = scene_from_toml(_plain(f.attrs["scene_toml"]))
        counts = f["merged/counts"][()] if "merged/counts" in f else np.zeros(4, np.int64)
        flowing = int(np.sum(f["merged/flowing"][()])) if "merged/flowing" in f else 0
        n = int(f["realisations/index"].shape[0])
    return measurement_warnings(scene, int(counts[1]), flowing, n)



# ---------------------------------------------------------------- state files (branching)
STATE_FORMAT = "epm_mpi-state"
STATE_FORMAT_VERSION = 1


class StateFileError(ValueError):
    """A state file that cannot be read: missing, damaged, not an epm_mpi state file, digest mismatch."""


def state_digest(arrays: dict) -> str:
    """sha256 over the state arrays (name, dtype, shape and bytes, in name order): what a branch starts from."""
    import hashlib
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode() + b"\0" + a.dtype.str.encode() + repr(a.shape).encode() + a.tobytes())
    return h.hexdigest()


def write_state_file(path, scene: Scene, arrays: dict, record: dict) -> str:
    """Write an equilibrated state (``arrays``: name -> array) with the scene that made it and its
    ``record`` (JSON-able: the stationarity record of the equilibration); atomically (temporary name, then
    rename). Returns the digest."""
    import h5py
    p = Path(path)
    digest = state_digest(arrays)
    with replacing(p) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format"] = STATE_FORMAT
        f.attrs["format_version"] = STATE_FORMAT_VERSION
        f.attrs["epm_mpi_version"] = package_version()
        f.attrs["scene_toml"] = scene.to_toml()
        f.attrs["created"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        f.attrs["digest"] = digest
        f.attrs["record"] = json.dumps(record)
        g = f.create_group("state")
        for k, v in arrays.items():
            g.create_dataset(k, data=np.asarray(v))
    return digest


def read_state_file(path) -> dict:
    """``{'path', 'scene', 'arrays', 'digest', 'record', 'attrs'}`` of a state file; StateFileError naming the
    file and the problem (the digest is recomputed: a damaged or edited state is refused)."""
    p = Path(path)
    f = _open_for_reading(p, StateFileError, "a state file")
    try:
        with f:
            attrs = {k: _plain(v) for k, v in f.attrs.items()}
            if attrs.get("format") != STATE_FORMAT:
                what = "a results file" if attrs.get("format") == FORMAT else f"format {attrs.get('format')!r}"
                raise StateFileError(f"{p}: not an epm_mpi state file ({what}; expected format {STATE_FORMAT!r}, "
                                     f"written by `python -m epm_mpi equilibrate`)")
            ver = attrs.get("format_version")
            if not isinstance(ver, (int, np.integer)) or not 1 <= ver <= STATE_FORMAT_VERSION:
                raise StateFileError(f"{p}: state format_version {ver!r} not supported (this epm_mpi reads "
                                     f"1..{STATE_FORMAT_VERSION})")
            if "state" not in f:
                raise StateFileError(f"{p}: group /state is missing (incomplete file)")
            arrays = {k: f["state"][k][()] for k in f["state"]}
            scene = scene_from_toml(attrs.get("scene_toml", ""))
            record = json.loads(attrs.get("record", "{}"))
    except StateFileError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError, SceneError) as exc:
        raise StateFileError(f"{p}: damaged state file ({type(exc).__name__}: {exc})") from None
    digest = state_digest(arrays)
    if digest != attrs.get("digest"):
        raise StateFileError(f"{p}: the state's digest {digest[:12]} differs from the one written "
                             f"({str(attrs.get('digest'))[:12]}): the file is damaged or was edited")
    return {"path": str(p), "scene": scene, "arrays": arrays, "digest": digest, "record": record, "attrs": attrs}
