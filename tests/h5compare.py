"""Results files compared as data: every group, dataset and attribute, wall times and provenance aside.

Shared by the merge tests (a merged file equals one run, bit for bit) and the scene pins (a file equals
the one a pinned commit wrote, by digest).
"""
from __future__ import annotations

import hashlib

import h5py
import numpy as np

#: Root attributes that describe how and when a file was made, not what it holds.
PROVENANCE = {"created", "n_ranks", "distribute", "writer", "run_wall_time", "scene_source", "merged_from",
              "epm_mpi_version"}
#: Datasets whose last column is wall seconds (totals = [strain, time, wall]).
WALL_COLUMN = ("realisations/totals", "merged/totals")


def items(path) -> dict:
    """{name: (kind, attrs, data)} of every group and dataset, the root's provenance attributes dropped and
    wall times cut out (``realisations/wall_time`` keeps its shape only)."""
    out = {}
    with h5py.File(path, "r") as f:
        out["/"] = ("group", {k: v for k, v in f.attrs.items() if k not in PROVENANCE}, None)

        def visit(name, obj):
            attrs = dict(obj.attrs.items())
            if isinstance(obj, h5py.Dataset):
                data = obj[()]
                if name == "realisations/wall_time":
                    data = np.zeros(data.shape, np.uint8)
                elif name in WALL_COLUMN:
                    data = data[..., :2]
                out[name] = ("dataset", attrs, data)
            else:
                out[name] = ("group", attrs, None)
        f.visititems(visit)
    return out


def _attr_bytes(v) -> bytes:
    a = np.asarray(v)
    if a.dtype == object:  # variable-length strings: the values, not pointers
        return repr(a.tolist()).encode()
    return a.dtype.str.encode() + repr(a.shape).encode() + a.tobytes()


def same_attr(a, b) -> bool:
    return np.asarray(a).dtype == np.asarray(b).dtype and _attr_bytes(a) == _attr_bytes(b)


def assert_same_file(path_a, path_b):
    """Every group, dataset and attribute equal bit for bit, but wall times and root provenance."""
    a, b = items(path_a), items(path_b)
    assert sorted(a) == sorted(b)
    for name in a:
        (ka, attrs_a, da), (kb, attrs_b, db) = a[name], b[name]
        assert ka == kb, name
        assert sorted(attrs_a) == sorted(attrs_b), name
        for k in attrs_a:
            assert same_attr(attrs_a[k], attrs_b[k]), f"{name} attribute {k}: {attrs_a[k]!r} vs {attrs_b[k]!r}"
        if ka == "dataset":
            assert da.dtype == db.dtype and da.shape == db.shape, name
            assert np.ascontiguousarray(da).tobytes() == np.ascontiguousarray(db).tobytes(), name


def digests(path) -> dict[str, str]:
    """sha1 of each group's attributes and each dataset (dtype, shape, bytes), by name: a change is named."""
    out = {}
    for name, (kind, attrs, data) in sorted(items(path).items()):
        h = hashlib.sha1(kind.encode())
        for k in sorted(attrs):
            h.update(k.encode() + b"=" + _attr_bytes(attrs[k]))
        if data is not None:
            d = np.ascontiguousarray(data)
            h.update(d.dtype.str.encode() + repr(d.shape).encode() + d.tobytes())
        out[name] = h.hexdigest()
    return out
