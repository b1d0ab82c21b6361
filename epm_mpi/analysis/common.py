"""Shared pieces of the analysis: the error type, windows, access to results dicts.

A *results dict* is what ``store.read_results(path)`` returns (or what
:func:`results_from_realisations` builds in memory)::

    {'path': str, 'scene': Scene, 'scene_dict': dict, 'attrs': dict,
     'realisations': {name: ndarray (n_real, ...)},
     'ragged': {name: [ndarray per realisation]},
     'merged': {name: ndarray}, 'edges': {'S', 'T', 'x'}}

The estimators themselves take plain arrays; only thin wrappers read these dicts.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..observables import RAGGED, merge, scene_edges


class AnalysisError(ValueError):
    """An input the analysis cannot turn into a number (says what and which value)."""


class Refused(AnalysisError):
    """The data give a number, but one the analysis will not report (the fit does not describe the data,
    or the default window is too narrow); the message names the window or option to change.

    ``shown``: estimates that were computed before the refusal and are to be shown anyway, marked refused
    (a collapse whose chi2 is too large keeps its value and chi2 in the table; nothing reads it as a result)."""

    def __init__(self, message: str, shown: list | None = None):
        super().__init__(message)
        self.shown = list(shown or [])


class NotApplicable(AnalysisError):
    """The data needed by an estimator are simply not there (e.g. no extremal file)."""


#: Smallest number of independent realisations per file a bootstrap error is computed from.
MIN_REALISATIONS = 3

#: Default lower end of every fit over avalanche sizes and durations (tau, the collapses): ten microscopic
#: units. One yield contributes S = dgamma ~ 1 and lasts ~ 1 (an Exp(1) wait), so below ~10 an avalanche
#: is one or a few events, a regime with no reason to follow the critical scaling form.
MICROSCOPIC = 10.0


@dataclass(frozen=True)
class Window:
    """A closed interval [lo, hi] of the fit variable; None means unbounded on that side."""

    lo: float | None = None
    hi: float | None = None

    def __post_init__(self):
        for v in (self.lo, self.hi):
            if v is not None and not math.isfinite(v):
                raise AnalysisError(f"fit window bound {v!r} is not a finite number")
        if self.lo is not None and self.hi is not None and not self.lo < self.hi:
            raise AnalysisError(f"fit window [{self.lo:g}, {self.hi:g}] is empty: need lo < hi")

    def resolve(self, lo: float, hi: float) -> "Window":
        """Fill unbounded sides with defaults."""
        return Window(lo if self.lo is None else self.lo, hi if self.hi is None else self.hi)

    def as_dict(self) -> dict:
        return {"lo": self.lo, "hi": self.hi}

    def __str__(self) -> str:
        f = lambda v: "" if v is None else f"{v:.4g}"  # noqa: E731
        return f"[{f(self.lo)}, {f(self.hi)}]"


def parse_window(text: str) -> tuple[str, Window]:
    """``name=lo:hi`` (either side may be empty) -> (name, Window)."""
    if "=" not in text or ":" not in text.split("=", 1)[1]:
        raise AnalysisError(f"--window {text!r}: expected NAME=LO:HI (e.g. tau=1:1e3, either bound may be empty)")
    name, rng = text.split("=", 1)
    lo_s, hi_s = rng.split(":", 1)
    try:
        lo = float(lo_s) if lo_s.strip() else None
        hi = float(hi_s) if hi_s.strip() else None
    except ValueError:
        raise AnalysisError(f"--window {text!r}: bounds must be numbers") from None
    return name.strip(), Window(lo, hi)


def bins_in_window(edges: np.ndarray, window: Window) -> tuple[int, int]:
    """Indices [k0, k1) of the bins (of ``edges``) lying wholly inside ``window``.

    Raises AnalysisError when no bin fits (window outside the binned range)."""
    lo = -np.inf if window.lo is None else window.lo * (1 - 1e-9)
    hi = np.inf if window.hi is None else window.hi * (1 + 1e-9)
    ok = (edges[:-1] >= lo) & (edges[1:] <= hi)
    if not ok.any():
        raise AnalysisError(f"fit window {window} contains no whole bin of the histogram, whose edges span "
                            f"[{edges[0]:.3g}, {edges[-1]:.3g}]")
    k = np.flatnonzero(ok)
    return int(k[0]), int(k[-1]) + 1


# --- results dicts -------------------------------------------------------------------------------

def results_from_realisations(scene, per_real: list[dict], path: str = "<memory>") -> dict:
    """Build a results dict (same layout as ``store.read_results``) from ``run_realisation`` outputs."""
    if not per_real:
        raise AnalysisError("no realisations given")
    realisations, ragged = {}, {}
    for k in per_real[0]:
        if k in RAGGED:
            ragged[k] = [np.asarray(d[k]) for d in per_real]
        else:
            realisations[k] = np.stack([np.asarray(d[k]) for d in per_real])
    return {"path": path, "scene": scene, "scene_dict": scene.to_dict(), "attrs": {},
            "realisations": realisations, "ragged": ragged, "merged": merge(per_real),
            "edges": scene_edges(scene)}


def label(res: dict) -> str:
    return str(res.get("path", "<memory>"))


def fixed_stress_source(res: dict) -> str:
    """The source of a fixed-stress file's rows (tau and theta from P(x))."""
    scene = res["scene"]
    return f"fixed_stress L={scene.lattice.L} Sigma={scene.protocol.sigma:g}"


def n_realisations(res: dict) -> int:
    reals = res.get("realisations", {})
    for v in reals.values():
        return int(np.shape(v)[0])
    for v in res.get("ragged", {}).values():
        return len(v)
    return 0


def need(res: dict, key: str, what: str) -> np.ndarray:
    """The stacked per-realisation array ``key`` or NotApplicable naming the file."""
    reals = res.get("realisations", {})
    if key not in reals:
        raise NotApplicable(f"{label(res)}: no '{key}' recorded (needed for {what})")
    return np.asarray(reals[key])


def need_ragged(res: dict, key: str, what: str) -> list[np.ndarray]:
    rag = res.get("ragged", {})
    if key not in rag:
        raise NotApplicable(f"{label(res)}: no raw '{key}' samples recorded (needed for {what}; "
                            f"record 'avalanches')")
    return [np.asarray(a, dtype=float) for a in rag[key]]


def check_realisations(n: int, where: str, minimum: int = MIN_REALISATIONS) -> None:
    if n < minimum:
        raise AnalysisError(f"{where}: {n} realisation(s); a bootstrap error over realisations needs "
                            f"at least {minimum}")


def geometric_centres(edges: np.ndarray) -> np.ndarray:
    return np.sqrt(edges[:-1] * edges[1:])
