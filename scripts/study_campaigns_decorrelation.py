"""Study record: docs/campaigns.md, "Independence, measured", (a) How branches decorrelate (issue 21), measured
2026-12-17 on the 2D and 3D states of the branched tables; results in docs/results/branching/decorrelation_*.json.

How branches of one equilibrated state decorrelate with strain (issue 21, "Independence, measured", (a)).

    python scripts/study_campaigns_decorrelation.py STATE.h5 [STATE2.h5 ...] [--branches 4]
        [--strains 0.05,0.1,0.2,0.5,1,2,4] [--no-twin] [--json OUT.json]

For each state file (written by `python -m epm_mpi equilibrate`): the file's own scene with
run.branch_from = the file and run.decorrelation_strain = 0; K branches (realisation indices 0..K-1, each
with its own random stream) are driven, unrecorded, through the strain grid (plastic strain per site after
the branch; 0 is always the first row), each stopping exactly at the grid strain (``real.drive(t, t)``:
mid-avalanche or at rest). At every grid strain:

* the field overlap of two branches, q_ab = <ds_a ds_b> / sqrt(<ds_a^2> <ds_b^2>), ds = sigma - its mean
  (real space, every mode but k = 0), averaged over the pairs a < b, with its spread (std, min, max) over
  the pairs. ``q_free`` is the same overlap without the conserved modes (``kernels.conserved_modes``: the
  modes no yield changes, identical in every branch by construction, so q never falls below their share
  ``conserved_share`` of the variance; q_free can fall to 0);
* the overlap per wavelength shell: Fourier modes grouped by the magnitude |n| of their integer FFT index
  n (wavelength L/|n|) in octaves [1,2), [2,4), [4,8), ...; the last octave starts at or below the Nyquist
  |n| = L/2 and takes every mode above it too (the corners, up to sqrt(d) L/2). From rfftn, weight 2 on
  the modes that stand for a conjugate pair (last index 0 < m < L/2), 1 on the self-conjugate ones; k = 0
  and the conserved modes are left out. The longest-wavelength shell with a free mode is reported on its
  own (``longest``): the long wavelengths are the candidates for a slow variable;
* per branch: Sigma (``real.sigma()``), the strain actually reached, at rest or not; per interval, the
  number of avalanches finished and their mean onset stress; for the last interval the spread of Sigma
  over the branches (at its end, its change over the interval, and the onset-stress means).

A reference is built in: a *twin* of branch 0 (the same index 0 again, so the same random stream) is run
alongside; the dynamics is deterministic per index, so q(branch 0, twin) must be 1 at every strain
(``twin_q``; --no-twin skips it), and every q at strain 0 is 1 (one state). The script stops with an
error when either fails.

Prints one table per state file (rows: strain; columns: q, q_free, q per shell, Sigma spread) with the
machine and the wall time; --json writes everything.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import sys
import time

import numpy as np

DEFAULT_STRAINS = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 4.0)
#: |q_twin - 1| and |q(0) - 1| above this fail the built-in reference (rounding of the sums only).
REFERENCE_TOL = 1e-9


# ---------------------------------------------------------------------------------------------- overlaps
def _grid(d: int, L: int):
    """|n| and the conjugate-pair weight of every mode of the rfftn grid of an (L,)*d field."""
    axes = [np.fft.fftfreq(L) * L] * (d - 1) + [np.arange(L // 2 + 1, dtype=float)]
    n = np.sqrt(sum(a ** 2 for a in np.meshgrid(*axes, indexing="ij")))
    m = np.arange(L // 2 + 1)
    w_last = np.where((m == 0) | ((L % 2 == 0) & (m == L // 2)), 1.0, 2.0)
    w = np.broadcast_to(w_last.reshape((1,) * (d - 1) + (-1,)), n.shape)
    return n, w


def shell_edges(L: int) -> list[tuple[float, float]]:
    """Octaves [1,2), [2,4), ... of |n|; the last starts at or below the Nyquist L/2 and is open above."""
    lo, out = 1, []
    while lo <= L / 2:
        out.append((float(lo), float(2 * lo)))
        lo *= 2
    if out:
        out[-1] = (out[-1][0], math.inf)
    return out


def _pair_stats(vals: list[float]) -> dict:
    v = np.asarray(vals, float)
    ok = v[np.isfinite(v)]
    if ok.size == 0:
        return {"mean": math.nan, "std": math.nan, "min": math.nan, "max": math.nan, "per_pair": vals}
    return {"mean": float(ok.mean()), "std": float(ok.std(ddof=1)) if ok.size > 1 else 0.0,
            "min": float(ok.min()), "max": float(ok.max()), "per_pair": vals}


def _q(c_ab: float, c_aa: float, c_bb: float) -> float:
    den = math.sqrt(c_aa * c_bb)
    return c_ab / den if den > 0 else math.nan


def overlaps(fields, exclude=None) -> dict:
    """Overlaps of every pair a < b of ``fields`` ((K, L, ..., L) or a list of (L,)*d arrays, K >= 2).

    ``exclude``: boolean mask on the rfftn grid of modes to leave out of ``free`` and the shells (the
    conserved modes; k = 0 is always left out). Returns ``pairs``; ``overall`` (real space, sigma minus
    its mean), ``free`` (the modes not excluded, by Parseval the same sum as ``overall`` when nothing is
    excluded), ``conserved_share`` (per field: the share of its variance in the excluded modes), and
    ``shells`` (one entry per octave: lo, hi, wavelengths [L/hi, L/lo], modes = free rfftn modes, and the
    pair statistics). Each statistic is {mean, std, min, max, per_pair} over the pairs."""
    f = np.asarray(fields, dtype=np.float64)
    K, d, L = f.shape[0], f.ndim - 1, f.shape[1]
    if K < 2 or d < 1 or any(s != L for s in f.shape[1:]):
        raise ValueError(f"fields: at least two fields of shape (L,)*d, got {f.shape}")
    pairs = list(itertools.combinations(range(K), 2))
    ds = f.reshape(K, -1) - f.reshape(K, -1).mean(axis=1, keepdims=True)
    C = ds @ ds.T  # real-space covariances (times N)
    overall = _pair_stats([_q(C[a, b], C[a, a], C[b, b]) for a, b in pairs])

    F = np.fft.rfftn(f, axes=tuple(range(1, d + 1))).reshape(K, -1)
    n, w = _grid(d, L)
    n, w = n.ravel(), w.ravel()
    free = n > 0
    if exclude is not None:
        ex = np.asarray(exclude, bool).ravel()
        if ex.size != n.size:
            raise ValueError(f"exclude: a mask of the rfftn grid ({n.size} modes), got {ex.size}")
        free &= ~ex

    def cov(sel):
        G = F[:, sel] * np.sqrt(w[sel])
        return (G @ G.conj().T).real

    Cf = cov(free)
    var_all, var_ex = np.diag(cov(n > 0)), np.diag(cov((n > 0) & ~free))
    share = [float(var_ex[a] / var_all[a]) if var_all[a] > 0 else math.nan for a in range(K)]
    shells = []
    for lo, hi in shell_edges(L):
        sel = free & (n >= lo) & (n < hi)
        Cs = cov(sel)
        st = _pair_stats([_q(Cs[a, b], Cs[a, a], Cs[b, b]) for a, b in pairs])
        shells.append({"lo": lo, "hi": hi, "wavelengths": [L / hi, L / lo], "modes": int(sel.sum()), **st})
    return {"pairs": pairs, "overall": overall,
            "free": _pair_stats([_q(Cf[a, b], Cf[a, a], Cf[b, b]) for a, b in pairs]),
            "conserved_share": share, "shells": shells}


# ---------------------------------------------------------------------------------------------- measure
def machine() -> dict:
    """The machine (epm_mpi.cost.machine: cpu, cores, python, host)."""
    from epm_mpi.cost import machine as cost_machine
    return cost_machine()


def branch_scene(path: str):
    """The state file's own scene, branching from it with no decorrelation strain."""
    from epm_mpi import store
    from epm_mpi.scene import validate
    sc = store.read_state_file(path)["scene"]
    sc = sc.replace(run=dataclasses.replace(sc.run, branch_from=str(path), decorrelation_strain=0.0))
    validate(sc)
    return sc


def measure(path, branches: int = 4, strains=DEFAULT_STRAINS, twin: bool = True, report=None) -> dict:
    """Drive ``branches`` branches of the state file ``path`` through ``strains`` (per site, after the
    branch; 0 is prepended) and return the overlaps and Sigma at each (module docstring).
    ``report(row)`` is called after every grid strain (progress)."""
    from epm_mpi import branching, kernels
    from epm_mpi.engine import core
    from epm_mpi.protocols import Realisation
    if branches < 2:
        raise ValueError("branches: at least 2 (an overlap needs a pair)")
    grid = sorted({0.0, *map(float, strains)})
    if grid[0] < 0:
        raise ValueError(f"strains: >= 0, got {grid[0]}")
    t0 = time.perf_counter()
    sc = branch_scene(str(path))
    br = branching.load(sc)
    d, L, N = sc.lattice.d, sc.lattice.L, sc.N
    cmask = kernels.conserved_modes(d, L, sc.model.kernel, sc.model.discretisation)
    reals = [Realisation(sc, i, branch=br) for i in range(branches)]
    twin_real = Realisation(sc, 0, branch=br) if twin else None
    g0 = float(reals[0].state.scalars[core.GAMMA])
    rows, prev_sigma = [], None
    for s in grid:
        target = g0 + s * N
        t1 = time.perf_counter()
        info = []
        for r in reals + ([twin_real] if twin else []):
            n_av, onset = 0, math.nan
            if target > r.state.scalars[core.GAMMA]:
                reason, av = r.drive(target, target)
                n_av = int(av.shape[0])
                onset = float(av[:, core.B_SIGMA0].mean()) if n_av else math.nan
            info.append({"reached": (float(r.state.scalars[core.GAMMA]) - g0) / N, "sigma": float(r.sigma()),
                         "at_rest": int(r.state.int_scalars[core.NUNST]) == 0, "avalanches": n_av,
                         "onset_sigma": onset})
        ov = overlaps([r.stress() for r in reals], exclude=cmask)
        sig = np.array([x["sigma"] for x in info[:branches]])
        row = {"strain": s, "q": _strip(ov["overall"]), "q_free": _strip(ov["free"]),
               "conserved_share": float(np.mean(ov["conserved_share"])),
               "shells": [_strip(x) for x in ov["shells"]], "pairs": ov["pairs"],
               "q_per_pair": ov["overall"]["per_pair"], "q_free_per_pair": ov["free"]["per_pair"],
               "shell_per_pair": [x["per_pair"] for x in ov["shells"]],
               "branches": info[:branches], "sigma_mean": float(sig.mean()), "sigma_spread": float(sig.std(ddof=1)),
               "sigma_change": None if prev_sigma is None else (sig - prev_sigma).tolist(),
               "wall": time.perf_counter() - t1}
        if twin:
            row["twin"] = info[-1]
            row["twin_q"] = overlaps([reals[0].stress(), twin_real.stress()])["overall"]["mean"]
        rows.append(row)
        prev_sigma = sig
        if report is not None:
            report(row)
    _check_reference(rows, str(path))
    longest = next((k for k, sh in enumerate(rows[0]["shells"]) if sh["modes"] > 0), None)
    last = rows[-1]
    onset_last = np.array([b["onset_sigma"] for b in last["branches"]])
    ch = np.asarray(last["sigma_change"]) if last["sigma_change"] is not None else np.full(branches, np.nan)
    out = {
        "path": str(path), "digest": br.digest, "d": d, "L": L, "N": N, "protocol": sc.protocol.kind,
        "kernel": sc.model.kernel, "discretisation": sc.model.discretisation, "precision": sc.engine.precision,
        "dynamics": sc.engine.dynamics, "branches": branches, "indices": list(range(branches)), "twin": twin,
        "equilibration": {k: br.record.get(k) for k in ("strain", "events", "wall", "stationary", "at_rest")},
        "branch_strain": g0 / N, "conserved_modes": int(cmask.sum()) - 1, "strains": grid, "rows": rows,
        "longest": None if longest is None else {
            **{k: rows[0]["shells"][longest][k] for k in ("lo", "hi", "wavelengths", "modes")},
            "q": [r["shells"][longest]["mean"] for r in rows], "std": [r["shells"][longest]["std"] for r in rows]},
        "last_interval": {
            "from": grid[-2] if len(grid) > 1 else None, "to": grid[-1],
            "sigma": [b["sigma"] for b in last["branches"]], "sigma_spread": last["sigma_spread"],
            "sigma_change": None if last["sigma_change"] is None else last["sigma_change"],
            "sigma_change_spread": float(np.nanstd(ch, ddof=1)) if np.isfinite(ch).sum() > 1 else math.nan,
            "onset_sigma": onset_last.tolist(),
            "onset_sigma_spread": float(np.nanstd(onset_last, ddof=1)) if np.isfinite(onset_last).sum() > 1
            else math.nan},
        "machine": machine(), "wall": time.perf_counter() - t0}
    return out


def _strip(st: dict) -> dict:
    return {k: v for k, v in st.items() if k != "per_pair"}


def _check_reference(rows: list[dict], path: str) -> None:
    bad = []
    r0 = rows[0]
    if r0["strain"] == 0 and not all(abs(q - 1) <= REFERENCE_TOL for q in r0["q_per_pair"]):
        bad.append(f"q at strain 0 = {r0['q_per_pair']} (one state: must be 1)")
    for r in rows:
        if "twin_q" in r and not abs(r["twin_q"] - 1) <= REFERENCE_TOL:
            bad.append(f"twin q at strain {r['strain']:g} = {r['twin_q']!r} (same index: must be 1)")
    if bad:
        raise RuntimeError(f"{path}: reference failed: " + "; ".join(bad))


# ---------------------------------------------------------------------------------------------- output
def _fmt(x, w=6) -> str:
    return f"{'nan':>{w}}" if x is None or not math.isfinite(x) else f"{x:>{w}.3f}"


def table(res: dict) -> str:
    sh = res["rows"][0]["shells"]
    heads = []
    for x in sh:
        top = "inf" if math.isinf(x["hi"]) else f"{x['hi']:g}"
        heads.append(f"|n|[{x['lo']:g},{top}) L/|n|<={x['wavelengths'][1]:g} ({x['modes']})")
    m = res["machine"]
    lines = [f"{res['path']}: {res['d']}D L={res['L']} {res['protocol']} {res['kernel']}, {res['branches']} branches "
             f"({len(res['rows'][0]['pairs'])} pairs) from equilibration strain {res['branch_strain']:.3g}; "
             f"{res['conserved_modes']} conserved modes hold {res['rows'][0]['conserved_share']:.2g} of the "
             f"variance (q >= that share)",
             f"machine: {m['cpu']}, {m['cores']} cores; wall {res['wall']:.2f} s",
             "columns: q (real space, mean ± std over pairs), q_free (conserved modes out), q per shell "
             "(mean ± std; shell: |n| range, longest wavelength, free modes), Sigma spread over branches"
             + (", twin q (same index: 1)" if res["twin"] else "")]
    hdr = ["strain", "q", "q_free"] + [f"S{k + 1}" for k in range(len(sh))] + ["sd(Sigma)"] + \
          (["twin q"] if res["twin"] else [])
    lines += [f"  S{k + 1}: {h}" for k, h in enumerate(heads)]
    body = []
    for r in res["rows"]:
        cells = [f"{r['strain']:g}", f"{_fmt(r['q']['mean'])} ± {_fmt(r['q']['std'], 5)}",
                 f"{_fmt(r['q_free']['mean'])} ± {_fmt(r['q_free']['std'], 5)}"]
        cells += [f"{_fmt(x['mean'])} ± {_fmt(x['std'], 5)}" for x in r["shells"]]
        cells += [f"{r['sigma_spread']:.2e}"] + ([f"{r['twin_q']:.12f}"] if res["twin"] else [])
        body.append(cells)
    widths = [max(len(c) for c in col) for col in zip(hdr, *body)]
    lines.append("  ".join(h.rjust(w) for h, w in zip(hdr, widths)))
    lines += ["  ".join(c.rjust(w) for c, w in zip(cells, widths)) for cells in body]
    lo = res["longest"]
    if lo is not None:
        lines.append(f"longest wavelengths (|n| in [{lo['lo']:g},{lo['hi']:g}), {lo['modes']} free modes): q = "
                     + ", ".join(f"{q:.3f}" for q in lo["q"]))
    li = res["last_interval"]
    lines.append(f"last interval {li['from']:g} -> {li['to']:g}: Sigma spread {li['sigma_spread']:.3e}, change "
                 f"spread {li['sigma_change_spread']:.3e}, mean onset stress spread {li['onset_sigma_spread']:.3e}")
    return "\n".join(lines)


def _json_safe(x):
    if isinstance(x, float):
        return None if not math.isfinite(x) else x
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.generic):
        return _json_safe(x.item())
    return x


def decorrelated_from(state: dict, q_max: float = 0.05, min_modes: int = 60) -> float | None:
    """The rule of docs/campaigns.md, (c): the smallest grid strain from which on the pair-mean overlap, overall
    and in every shell of at least ``min_modes`` modes, is below ``q_max`` or below 2/sqrt(modes) (what two
    independent fields reach by chance); None if no such strain on the grid."""
    first = None
    for r in state["rows"]:
        if r["strain"] == 0:
            continue
        ok = abs(r["q"]["mean"]) < q_max and all(abs(s["mean"]) < max(q_max, 2 / math.sqrt(s["modes"]))
                                                  for s in r["shells"] if s["modes"] >= min_modes)
        first = (first if first is not None else r["strain"]) if ok else None
    return first


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("states", nargs="+", metavar="STATE.h5", help="state files written by `equilibrate`")
    ap.add_argument("--branches", type=int, default=4, help="K branches, indices 0..K-1 (default 4)")
    ap.add_argument("--strains", default=",".join(f"{s:g}" for s in DEFAULT_STRAINS),
                    help="grid of strains per site after the branch (default %(default)s; 0 is always added)")
    ap.add_argument("--no-twin", dest="twin", action="store_false",
                    help="skip the reference twin of branch 0 (one branch fewer to run)")
    ap.add_argument("--json", metavar="OUT.json", help="write every number to this file")
    ap.add_argument("-v", "--verbose", action="store_true", help="a line per grid strain on stderr")
    a = ap.parse_args(argv)
    try:
        strains = [float(s) for s in a.strains.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--strains: comma-separated numbers, got {a.strains!r}")
    if a.branches < 2:
        ap.error("--branches: at least 2")
    report = (lambda r: print(f"  strain {r['strain']:g}: q {r['q']['mean']:.3f} ({r['wall']:.1f} s)",
                              file=sys.stderr)) if a.verbose else None
    t0 = time.perf_counter()
    results = []
    for path in a.states:
        res = measure(path, a.branches, strains, twin=a.twin, report=report)
        results.append(res)
        print(table(res), flush=True)
        print(f"decorrelated (rule (c) of docs/campaigns.md) from strain {decorrelated_from(res)} on\n")
    out = {"machine": machine(), "branches": a.branches, "strains": strains, "wall": time.perf_counter() - t0,
           "states": results}
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(_json_safe(out), fh, indent=1)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
