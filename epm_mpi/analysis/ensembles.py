"""Two ensembles of one scene compared realisation by realisation: the part the studies of branching share.

Branched realisations against independent ones (docs/campaigns.md, "Independence, measured":
scripts/study_campaigns_independence.py compares their variances), and the branches of a shortcut
equilibration against those of the exact one ("Cheaper equilibrations": scripts/study_campaigns_shortcuts.py
compares their means and variances). Both take their files in pairs, reduce each realisation to the
observables the table rests on (:func:`per_realisation`), compare each observable of the pair by their own
test (:func:`compared`) and print one table per pair (:func:`table_lines`); the tests themselves are each
study's own.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import NamedTuple

import numpy as np

from ..observables import signal_stats
from .common import Window
from .methods import fits


def per_realisation(res: dict, px_window) -> dict:
    """name -> array over the realisations of the results ``res`` (``store.read_results``): <S> (recorded
    strain over avalanches, times N); with signal blocks <Sigma>, deltaSigma (the std of the stress signal)
    and <DeltaSigma>; at fixed stress the strain rate (recorded strain over recorded time); with P(x) counts
    its slope (theta of x^theta by maximum likelihood on ``px_window`` = (xmin, xmax))."""
    R = res["realisations"]
    N = res["scene"].N
    strain, time = R["totals"][:, 0], R["totals"][:, 1]
    aval = R["counts"][:, 1].astype(float)
    out = {"<S>": np.where(aval > 0, strain * N / np.maximum(aval, 1), np.nan)}
    if "signal_blocks" in R:
        st = [signal_stats(b) for b in R["signal_blocks"]]
        out["<Sigma>"] = np.array([s["sigma_mean"] for s in st])
        out["deltaSigma"] = np.array([s["sigma_std"] for s in st])
        out["<DeltaSigma>"] = np.array([s["mean_increment"] for s in st])
    if res["scene"].protocol.kind == "fixed_stress":
        out["strain rate"] = strain / time
    if "px_counts" in R:
        w = Window(*px_window)
        out["P(x) slope"] = np.array([fits.fit_px_power(c, res["edges"]["x"], w)["theta"] for c in R["px_counts"]])
    return out


def mean_log_size(res: dict) -> np.ndarray:
    """<ln S> of each realisation from its S histogram (bin centres geometric; the under- and overflow bins
    left out): less heavy-tailed than <S>, the series the equilibration rule tests at fixed stress."""
    e = res["edges"]["S"]
    centres = np.sqrt(e[1:] * e[:-1])
    c = res["realisations"]["S_counts"][:, 1:-1].astype(float)
    return (c * np.log(centres)).sum(1) / np.maximum(c.sum(1), 1)


class Pair(NamedTuple):
    first: str  # the path of the pair's first file (branched; the control)
    second: str  # and of its second (independent; the shortcut)
    res_first: dict  # their results (store.read_results)
    res_second: dict
    first_obs: dict  # their observables (name -> array over realisations)
    second_obs: dict


def pairs(files: list[str], observe: Callable[[dict], dict]) -> Iterator[Pair]:
    """Each pair of ``files`` (first, second, first, second, ...; an even number), read, with the observables
    ``observe(results)`` of each."""
    from .. import store
    if len(files) % 2:
        raise ValueError(f"files come in pairs; {len(files)} given")
    for a, b in zip(files[::2], files[1::2]):
        ra, rb = store.read_results(a), store.read_results(b)
        yield Pair(a, b, ra, rb, observe(ra), observe(rb))


def compared(first: dict, second: dict, compare: Callable[[np.ndarray, np.ndarray], dict]) -> dict:
    """name -> ``compare(first[name], second[name])`` for each observable both have, in ``first``'s order."""
    return {k: compare(first[k], second[k]) for k in first if k in second}


def scene_name(scene) -> str:
    """How a pair is headed: '2D fixed_stress L=64 Sigma=0.5219' (Sigma at fixed stress only)."""
    return f"{scene.lattice.d}D {scene.protocol.kind} L={scene.lattice.L}" + (
        f" Sigma={scene.protocol.sigma:g}" if scene.protocol.kind == "fixed_stress" else "")


#: A column of :func:`table_lines`: (its head, its width, the cell of one compared observable).
Column = tuple[str, int, Callable[[dict], str]]


def table_lines(rows: dict, columns: list[Column], name_width: int = 13) -> list[str]:
    """The table of one pair, indented by two: a head line, then one line per observable (``rows``, from
    :func:`compared`), each cell right-aligned in its column."""
    head = f"  {'observable':{name_width}s} " + " ".join(f"{h:>{w}s}" for h, w, _ in columns)
    return [head] + [f"  {k:{name_width}s} " + " ".join(f"{cell(r):>{w}s}" for _, w, cell in columns)
                     for k, r in rows.items()]
