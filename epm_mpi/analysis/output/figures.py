"""Every figure (PNG, matplotlib Agg) of ``plot`` and ``campaign fit --figures``, drawn from the results files
and the report of one analysis; how each quantity is drawn is :mod:`.panels`.

:func:`paper_figures` (both commands) draws the figure of every paper measurement from the rows that fill
the table (``Report.paper``) and writes ``figures.json`` (each file with its title and the rows it shows).
Each title states the estimate it shows as the table does: value, interval, status; a refused estimate is
drawn and its title says refused. The title is also stored in the PNG's metadata ("Title"), so a test can
compare it with the table without reading pixels.

* ``tau_sigma_c.png``: rho(S, L) at the Sigma of the paper's tau, every size; the row's window shaded, its
  power law, and the pulls of the fitted file under it;
* ``collapse_S.png``, ``collapse_T.png``: rho(S, L) with tau fixed, rho(T, L): raw and rescaled;
* ``cutoff_levels_S.png``, ``cutoff_levels_T.png``: X^tau rho(X, L) against X / L^exponent at the exponent of
  each level of the cut-off (methods/levels.py), the shape test in the title;
* ``px_sigma_c.png``: P(x) at the Sigma of the paper's theta, every size; the line (the row) and the
  offset form on the largest L, the window shaded;
* ``sigma_c_nu.png``: <Sigma>(L) against deltaSigma(L) with the extrapolation, deltaSigma(L) with nu;
* ``theta_increment.png``: <DeltaSigma>(L) with its theta;
* ``flow_sigma_c.png``: the flow curves near Sigma_c in the paper's form log(Sigma - Sigma_c) against
  log gamma_dot with the HB fit, and the finite-size collapse (the row);
* ``tau_window.png``: tau against the upper end of the S window at the Sigma nearest Sigma_c, per size and
  kick amplitude A (A = 1 and A = 0.1 when both were fitted together).

:func:`plot_all` (``plot``) adds every file and estimator: ``signal.png``, ``rho_S.png`` / ``rho_T.png``
(every size, the collapse with tau free), ``tau_fit.png``, ``px.png`` (every fixed-stress file with its ML
fits), ``flow.png`` (the flow curves with HB, their collapse), ``stationarity.png``, and ``sigma_L.png``: the
figure ``sigma_c_nu.png`` under the name ``plot`` has always written it.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np

from ..common import AnalysisError, Window, label
from ..methods import fits
from ..methods.stationarity import block_series
from . import panels as pn

SIGNAL_STRAIN = 5.0  # recorded strain shown by signal.png (the first units of the recorded part)


def _save(fig, outdir, names, paths, title=None, rows=(), out=None):
    """Write ``fig`` under each of ``names``; a titled figure (a paper measurement) carries its title in its
    metadata and is listed in ``out`` with its rows."""
    if title is not None:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    for name in names:
        p = os.path.join(outdir, name)
        fig.savefig(p, dpi=110 if title is not None else 120, metadata={"Title": title} if title else None)
        paths.append(p)
        if out is not None:
            out.append({"file": name, "title": title,
                        "rows": [{"name": e.name, "value": e.value, "ci": [e.lo, e.hi],
                                  "from": e.extra.get("from", ""), "status": pn.status(e)}
                                 for e in rows if e is not None]})
    pn.plt().close(fig)


# ---------------------------------------------------------------- tau
def fig_tau(results, rep, outdir, paths, out):
    e, title = pn.tau_row(rep)
    files = [r for r in pn.nearest(results, e.extra.get("sigma")) if pn.summed(r, "S_counts") is not None] \
        if e is not None else []
    if not files:
        return
    fig, (ax, axp) = pn.plt().subplots(2, 1, figsize=(6.5, 6), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    lo, hi = e.window["S"]
    fitted = next((r for r in files if label(r) == e.extra.get("path")), files[-1])
    for r in files:
        x, y = pn.density_curve(r, "S_counts", "S")
        ln, = ax.loglog(x, y, "o", ms=3, label=f"L={r['scene'].lattice.L}, A={r['scene'].protocol.A:g}")
        if r is fitted:
            c, ed = pn.summed(r, "S_counts"), np.asarray(r["edges"]["S"])
            a, b = ed[:-1], ed[1:]
            m = (a >= lo * (1 - 1e-9)) & (b <= hi * (1 + 1e-9))
            mass = fits._pow_mass(a[m], b[m], 1 - e.value)
            expct = c[1:-1][m].sum() * mass / mass.sum()
            xm = np.sqrt(a * b)[m]
            ax.loglog(xm, expct / (c.sum() * (b - a)[m]), "-", color="k", lw=1.2,
                      label=rf"$S^{{-\tau}}$ on L={r['scene'].lattice.L}")
            axp.semilogx(xm, (c[1:-1][m] - expct) / np.sqrt(np.maximum(expct, 1e-300)), "o", ms=3,
                         color=ln.get_color())
    for a_ in (ax, axp):
        a_.axvspan(lo, hi, color="0.85", zorder=0)
    axp.axhline(0, color="k", lw=0.6)
    axp.set_ylabel("pull")
    axp.set_xlabel(r"$S$ [$\Delta\gamma\,N$]")
    ax.set_ylabel(r"$\rho(S, L)$")
    ax.legend(fontsize=7)
    ax.set_title(f"fixed stress, Sigma = {e.extra.get('sigma', math.nan):.4g}; window (shaded) "
                 f"[{lo:.3g}, {hi:.3g}], {e.extra.get('from', '')}", fontsize=8)
    _save(fig, outdir, ["tau_sigma_c.png"], paths, title, [e], out)


def fig_tau_window(results, rep, outdir, paths, out):
    e, title = pn.tau_row(rep)
    sigma = e.extra.get("sigma") if e is not None else None
    files = [r for r in results if r["scene"].protocol.kind == "fixed_stress"
             and abs(r["scene"].protocol.sigma - sigma) <= 1e-6 * max(1.0, abs(sigma))
             and pn.summed(r, "S_counts") is not None] if sigma is not None else []
    if not files:
        return
    fig, ax = pn.plt().subplots(figsize=(6.5, 4.4))
    lo = e.window["S"][0]
    for r in sorted(files, key=lambda r: (r["scene"].protocol.A, r["scene"].lattice.L)):
        L, A = r["scene"].lattice.L, r["scene"].protocol.A
        c, ed = pn.summed(r, "S_counts"), np.asarray(r["edges"]["S"])
        # up to where the file's avalanches end (the S below which 99.9% of them lie)
        cdf = np.cumsum(c) / c.sum()
        top = float(ed[min(np.searchsorted(cdf[1:], 1 - 1e-3), ed.size - 1)])
        his = np.geomspace(4 * lo, max(8 * lo, top), 10)
        vals = []
        for h in his:
            try:
                vals.append(fits.fit_tau_binned(c, ed, Window(lo, h))["tau"])
            except AnalysisError:
                vals.append(np.nan)
        ax.semilogx(his, vals, "o-" if A == 1 else "s--", ms=4, label=f"L={L}, A={A:g}")
    ax.axhline(e.value, color="k", lw=0.8)
    ax.axhspan(e.lo, e.hi, color="0.88", zorder=0)
    ax.set_xlabel(f"upper end S_max of the window [{lo:g}, S_max]")
    ax.set_ylabel(r"$\tau$ (binned ML)")
    ax.set_title(f"Sigma = {sigma:.4g}; the row (line, band): {e.extra.get('from', '')}", fontsize=8)
    ax.legend(fontsize=7)
    _save(fig, outdir, ["tau_window.png"], paths, title, [e], out)


def fig_tau_fit(results, rep, outdir, paths):
    """rho(S) of every fixed-stress file with its single-size tau (and, dashed, the overlap tau of the
    larger size of a pair)."""
    fx = [r for r in pn.by_kind(results, "fixed_stress", "S_counts") if len(pn.density_curve(r, "S_counts", "S")[0])]
    if not fx:
        return
    fig, ax = pn.plt().subplots(figsize=(6.5, 4.2))
    for r in fx:
        scene = r["scene"]
        x, y = pn.density_curve(r, "S_counts", "S")
        line, = ax.loglog(x, y, "o", ms=3, label=f"L={scene.lattice.L}, $\\Sigma$={scene.protocol.sigma:g}")
        here = f"L={scene.lattice.L} Sigma={scene.protocol.sigma:g}"
        fitted = [e for e in rep.rows if e.name == "tau" and e.source.startswith("fixed_stress")
                  and here in e.source and e.extra.get("from") in ("single size", None)][:1]
        fitted += [e for e in rep.rows if e.name == "tau" and e.extra.get("from") == "overlap"
                   and e.extra.get("path") == r.get("path")]
        for e in fitted:
            lo, hi = e.window["S"]
            m = (x >= lo) & (x <= hi)
            if m.any():
                amp = np.exp(np.mean(np.log(y[m]) + e.value * np.log(x[m])))
                xx = np.geomspace(lo, hi, 50)
                how = "" if e.extra.get("from") != "overlap" else f" (overlap with L={e.extra['L_pair'][0]})"
                ax.loglog(xx, amp * xx ** -e.value, "-" if not how else "--", color=line.get_color(),
                          label=rf"$\tau$ = {e.value:.3g} [{e.lo:.3g}, {e.hi:.3g}], S in [{lo:.3g}, {hi:.3g}]{how}")
    ax.set_xlabel(r"$S$ [$\Delta\gamma\,N$]")
    ax.set_ylabel(r"$\rho(S)$")
    ax.set_title("fixed stress: avalanche sizes with the ML power law")
    ax.legend(fontsize=7)
    _save(fig, outdir, ["tau_fit.png"], paths)


# ---------------------------------------------------------------- the cut-off: rho(S, L), rho(T, L)
def fig_collapse(results, rep, outdir, paths, out, what):
    """The paper's collapse (d_f with tau fixed, z): raw and rescaled, the window shaded."""
    sym = "d_f" if what == "S" else "z"
    e = rep.paper.get(sym)
    if e is None or not str(e.extra.get("from", "")).startswith("collapse"):
        return
    key = "S_counts" if what == "S" else ("T_onset_counts" if "T_onset" in e.source else "T_counts")
    tau = e.extra.get("tau_fixed") if what == "S" else None
    if tau is None:
        t = rep.get("tau (collapse)" if what == "S" else "tau_T (collapse)", include_refused=True)
        tau = t.value if t is not None else None
    curves = pn.sizes(results, key, what)
    if tau is None or len(curves) < 2:
        return
    fig, (a0, a1) = pn.plt().subplots(1, 2, figsize=(11, 4.4))
    pn.rho(a0, a1, curves, what, e.value, tau)
    w = e.window.get(what)
    if w and w[0]:
        a0.axvspan(w[0], w[1] or a0.get_xlim()[1], color="0.9", zorder=0)
    chi = e.gof.get("value") if e.gof else None
    a1.set_title(f"tau = {tau:.4g}{' (fixed)' if what == 'S' else ''}; chi2/pt = "
                 f"{chi:.3g}" if chi is not None else f"tau = {tau:.4g}", fontsize=8)
    note = (e.extra.get("systematic") or {}).get("reason", e.extra.get("refused", ""))
    if note:
        a1.text(0.02, 0.02, pn.wrap(note, 70), transform=a1.transAxes, fontsize=6, va="bottom")
    _save(fig, outdir, [f"collapse_{what}.png"], paths, pn.describe(sym, e), [e], out)


def fig_cutoff_levels(results, rep, outdir, paths, out, what):
    """X^tau rho(X, L) against X / L^exponent at the exponent of each level of the cut-off: which part of
    the curve collapses at which exponent; the shape test in the title."""
    sym = "d_f" if what == "S" else "z"
    got = (rep.data.get("cutoff_levels") or {}).get(sym)
    rows = [e for e in rep.rows if e.name == sym and e.extra.get("level") and "by_pair" in e.extra
            and not str(e.extra["level"]).startswith("moments")]
    if not got or not rows:
        return
    key = "S_counts" if what == "S" else ("T_onset_counts" if "T_onset" in rows[0].source else "T_counts")
    curves = pn.sizes(results, key, what)
    if len(curves) < 2:
        return
    from ..methods.levels import BANDS, LEVELS, band_levels
    n = len(rows)
    fig, axes = pn.plt().subplots(2, (n + 1) // 2, figsize=(4.2 * ((n + 1) // 2), 7.6), squeeze=False)
    for ax, e in zip(axes.ravel(), rows):
        lvl = e.extra["level"]
        qs = [LEVELS[lvl]] if lvl in LEVELS else list(band_levels(lvl)) if lvl in BANDS else []
        pn.cutoff_level(ax, curves, what, sym, e.value, got["tau"], qs, f"level {lvl}", e.window[what][0])
    axes.ravel()[0].legend(fontsize=6)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    sh = got["shape"]
    paper = rep.paper.get(sym)
    title = f"{pn.describe(sym, paper)}; tau = {got['tau']:.4g}"
    if not sh["drifts"]:  # a drift is in the row's status already
        title += (f"; shape test: {sh['width']} ~ L^{sh['slope']:.3g} [{sh['slope_ci'][0]:.3g}, "
                  f"{sh['slope_ci'][1]:.3g}], fixed within errors")
    _save(fig, outdir, [f"cutoff_levels_{what}.png"], paths, pn.wrap(title, 150), [paper] + rows, out)


def fig_rho(results, rep, outdir, paths, what):
    """Every size, and the collapse with tau free when it was accepted."""
    curves = pn.sizes(results, f"{what}_counts", what)
    if not curves:
        return
    sym = "d_f" if what == "S" else "z"
    ex = next((e for e in rep.rows if e.name == sym and e.extra.get("from") == "collapse"), None)
    tt = rep.get("tau (collapse)" if what == "S" else "tau_T (collapse)")
    ex = ex if tt is not None else None
    fig, axes = pn.plt().subplots(1, 2 if ex is not None else 1, figsize=(11 if ex is not None else 6, 4.2),
                                  squeeze=False)
    pn.rho(axes[0, 0], axes[0, 1] if ex is not None else None, curves, what, ex.value if ex else 0.0,
           tt.value if ex else 0.0)
    axes[0, 0].set_title(f"extremal: distribution of avalanche {'sizes' if what == 'S' else 'durations'}")
    if ex is not None:
        axes[0, 1].set_title(rf"collapse: ${sym}$ = {ex.value:.3g} [{ex.lo:.3g}, {ex.hi:.3g}], $\tau$ = "
                             rf"{tt.value:.3g}", fontsize=9)
    _save(fig, outdir, [f"rho_{what}.png"], paths)


# ---------------------------------------------------------------- theta: P(x)
def fig_px_sigma_c(results, rep, outdir, paths, out):
    e, title = pn.theta_row(rep)
    if e is None or e.extra.get("from") != "px":
        return
    files = [r for r in pn.nearest(results, e.extra.get("sigma")) if pn.summed(r, "px_counts") is not None]
    if not files:
        return
    fig, ax = pn.plt().subplots(figsize=(6.5, 4.6))
    for r in files:
        ax.loglog(*pn.density_curve(r, "px_counts", "x"), "o", ms=3, label=f"L={r['scene'].lattice.L}")
    lo, hi = e.window["x"]
    ax.axvspan(lo, hi, color="0.88", zorder=0)
    here = [o for o in rep.rows if o.name == "theta" and o.extra.get("path") == e.extra.get("path")
            and o.extra.get("form") in pn.PX_FORMS]
    for o in here:
        pn.px_fit(ax, o)
    ax.set_xlabel(r"$x = \sigma_{th} - \sigma_i$")
    ax.set_ylabel(r"$P(x)$")
    ax.set_title(f"fixed stress, Sigma = {e.extra.get('sigma', math.nan):.4g}; the row's window shaded "
                 f"[{lo:.3g}, {hi:.3g}]", fontsize=8)
    ax.legend(fontsize=7)
    _save(fig, outdir, ["px_sigma_c.png"], paths, title, [e] + [o for o in here if o is not e], out)


def fig_px(results, rep, outdir, paths):
    """P(x) of every fixed-stress file with its ML forms (the paper's line is px_sigma_c.png)."""
    fx = pn.by_kind(results, "fixed_stress", "px_counts")
    if not fx:
        return
    fig, ax = pn.plt().subplots(figsize=(6.5, 4.5))
    for r in fx:
        scene = r["scene"]
        line, = ax.loglog(*pn.density_curve(r, "px_counts", "x"), "o", ms=3,
                          label=f"L={scene.lattice.L}, $\\Sigma$={scene.protocol.sigma:g}")
        for o in rep.rows:
            if o.name == "theta" and o.extra.get("path") == label(r) and o.extra.get("form") in ("offset", "power"):
                pn.px_fit(ax, o, color=line.get_color())
    ax.set_xlabel(r"$x = \sigma_{th} - \sigma_i$ [$\sigma_{th}$]")
    ax.set_ylabel(r"$P(x)$")
    ax.set_title("distance to threshold at rest (fixed stress)")
    ax.legend(fontsize=7)
    _save(fig, outdir, ["px.png"], paths)


def fig_theta_increment(rep, outdir, paths, out):
    e = next((o for o in rep.rows if o.name == "theta" and o.extra.get("from") == "increment"), None)
    inc = pn.per_L(rep, "<DeltaSigma>")
    if e is None or len(inc) < 2:
        return
    d = next((f["d"] for f in rep.files if f.get("kind") == "extremal"), 2)
    Ls = sorted(inc)
    L = np.array(Ls, float)
    y = np.array([inc[k].value for k in Ls])
    slope = -d / (1 + e.value)
    amp = math.exp(float(np.mean(np.log(y) - slope * np.log(L))))
    fig, ax = pn.plt().subplots(figsize=(6, 4.4))
    ax.errorbar(L, y, yerr=pn.errors([inc[k] for k in Ls]), fmt="o", label="extremal")
    LL = np.geomspace(L.min(), L.max(), 20)
    ax.loglog(LL, amp * LL ** slope, "-", label=rf"$L^{{-d/(1+\theta)}}$, $\theta$ = {e.value:.4g}")
    ax.set_xlabel("L")
    ax.set_ylabel(r"$\langle\Delta\Sigma\rangle(L)$")
    ax.legend(fontsize=8)
    _save(fig, outdir, ["theta_increment.png"], paths, pn.describe("theta (increment)", e), [e], out)


# ---------------------------------------------------------------- nu and Sigma_c
def fig_sigma_c_nu(rep, outdir, paths, out, names):
    nu, sc = rep.paper.get("nu"), rep.paper.get("Sigma_c")
    means, stds = pn.per_L(rep, "<Sigma>"), pn.per_L(rep, "deltaSigma")
    used = rep.data.get("extremal", {}).get("L")
    Ls = sorted(set(means) & set(stds) & ({int(v) for v in used} if used is not None else set(means)))
    if len(Ls) < 2 or (nu is None and sc is None):
        return
    m, s = [means[k] for k in Ls], [stds[k] for k in Ls]
    f = fits.fit_nu_sigma_c(np.array(Ls, float), [e.value for e in m], [e.value for e in s])
    fig, (a0, a1) = pn.plt().subplots(1, 2, figsize=(11, 4.4))
    pn.sigma_c(a0, Ls, m, s, sc, f)
    pn.nu(a1, Ls, s, nu, f)
    _save(fig, outdir, names, paths, pn.describe("Sigma_c", sc) + "; " + pn.describe("nu", nu), [sc, nu], out)


# ---------------------------------------------------------------- beta: the flow curves
def fig_flow_sigma_c(rep, outdir, paths, out):
    pts = rep.data.get("flow")
    row, hb, coll = pn.beta_rows(rep)
    nu = rep.paper.get("nu")
    ref = row or hb or coll
    if pts is None or not len(pts) or ref is None or ref.extra.get("sigma_c") is None:
        return
    sc = float(ref.extra["sigma_c"])
    fig, (a0, a1) = pn.plt().subplots(1, 2, figsize=(11, 4.6))
    # the points the fits may use: above Sigma_c by at least the lower end of the row's window (nearer,
    # Sigma - Sigma_c is not resolved: the runs at Sigma_c)
    lo = (ref.window.get("Sigma-Sigma_c") or [None])[0] or 0.0
    near = pts[(pts[:, 1] - sc >= lo) & (pts[:, 1] > sc) & (pts[:, 2] > 0)]
    for L in sorted(set(near[:, 0])):
        p = near[near[:, 0] == L]
        a0.loglog(p[:, 2], p[:, 1] - sc, "o", ms=4, label=f"L={int(L)}")
    if hb is not None and "A_sigma" in hb.extra:
        used = hb.extra.get("used") or [near[:, 1].min() - sc, near[:, 1].max() - sc]
        g = np.geomspace(near[:, 2].min(), near[:, 2].max(), 50)
        yy = hb.extra["A_sigma"] * g ** (1 / hb.value)
        m = (yy >= used[0] * 0.8) & (yy <= used[1] * 1.25)
        a0.loglog(g[m], yy[m], "k-", label=rf"HB: $\beta$ = {hb.value:.4g} ({hb.extra.get('from', '')})")
    a0.set_xlabel(r"$\dot\gamma$")
    a0.set_ylabel(r"$\Sigma - \Sigma_c$" + f" (Sigma_c = {sc:.4g})")
    a0.set_title(pn.describe("beta [HB]", hb), fontsize=8)
    a0.legend(fontsize=7)
    if nu is not None and coll is not None:
        pn.flow_collapse(a1, near, sc, nu.value, coll.value, pn.describe("beta [collapse]", coll))
    else:
        a1.set_title(pn.describe("beta [collapse]", coll), fontsize=8)
    _save(fig, outdir, ["flow_sigma_c.png"], paths, pn.describe("beta", row), [row, hb, coll], out)


def fig_flow(rep, outdir, paths):
    """The flow curves of every size with HB (the paper's beta when measured, else the largest L's), and
    their collapse with the flow-curve collapse's beta when it was fitted."""
    pts = rep.data.get("flow")
    if pts is None or not len(pts):
        return
    paper = getattr(rep, "paper", {}) or {}
    beta, nu = paper.get("beta") or rep.get("beta"), rep.get("nu")
    beta = None if beta is not None and beta.refused else beta
    sigma_c = beta.extra.get("sigma_c") if beta is not None else None
    two = beta is not None and nu is not None and sigma_c is not None
    collapsed = next((e for e in rep.rows if e.name == "beta" and e.extra.get("from") == "flow collapse"), None)
    fig, axes = pn.plt().subplots(1, 2 if two else 1, figsize=(11 if two else 6, 4.2), squeeze=False)
    ax = axes[0, 0]
    for L in sorted(set(pts[:, 0])):
        p = pts[pts[:, 0] == L]
        o = np.argsort(p[:, 1])
        ax.plot(p[o, 1], p[o, 2], "o-", ms=4, label=f"L={int(L)}")
    if beta is not None and sigma_c is not None:
        xx = np.linspace(sigma_c, pts[:, 1].max(), 100)[1:]
        ax.plot(xx, beta.extra["A"] * (xx - sigma_c) ** beta.value, "k--",
                label=rf"HB: $\beta$ = {beta.value:.3g} [{beta.lo:.3g}, {beta.hi:.3g}], $\Sigma_c$ = {sigma_c:.4g}")
    ax.set_xlabel(r"$\Sigma$ [$\sigma_{th}$]")
    ax.set_ylabel(r"$\dot\gamma$ [$1/\tau_c$]")
    ax.set_title("flow curves")
    ax.legend(fontsize=7)
    if two:
        b = collapsed if collapsed is not None else beta
        what = "fitted" if collapsed is not None else "not fitted"
        pn.flow_collapse(axes[0, 1], pts, sigma_c, nu.value, b.value,
                         rf"collapse ({what}: $\beta$ = {b.value:.3g}, $\nu$ = {nu.value:.3g})")
    _save(fig, outdir, ["flow.png"], paths)


# ---------------------------------------------------------------- the files themselves
def fig_signal(results, outdir, paths, strain=SIGNAL_STRAIN):
    ext = pn.by_kind(results, "extremal", "signal_blocks")[::-1]
    if not ext:
        return
    fig, ax = pn.plt().subplots(figsize=(7, 4))
    pn.signal(ax, ext, strain)
    _save(fig, outdir, ["signal.png"], paths)


def fig_stationarity(results, outdir, paths):
    series = [(label(r), r["scene"], block_series(r)) for r in results]
    series = [s for s in series if s[2]]
    if not series:
        return
    names = sorted({k for _, _, d in series for k in d})
    fig, axes = pn.plt().subplots(1, len(names), figsize=(4.5 * len(names), 3.8), squeeze=False)
    for ax, nm in zip(axes[0], names):
        pn.block_means(ax, series, nm)
    fig.suptitle("stationarity: block means over realisations (± standard error)", fontsize=10)
    _save(fig, outdir, ["stationarity.png"], paths)


# ---------------------------------------------------------------- what each command draws
def paper_figures(results: list[dict], report, outdir: str, also_sigma_L: bool = False) -> list[str]:
    """Every paper-measurement figure the data allow, in ``outdir`` (created), and ``figures.json``; returns
    the PNG paths. ``also_sigma_L``: the nu and Sigma_c figure is written as ``sigma_L.png`` too (``plot``)."""
    os.makedirs(outdir, exist_ok=True)
    out: list[dict] = []
    paths: list[str] = []
    fig_tau(results, report, outdir, paths, out)
    fig_collapse(results, report, outdir, paths, out, "S")
    fig_collapse(results, report, outdir, paths, out, "T")
    fig_cutoff_levels(results, report, outdir, paths, out, "S")
    fig_cutoff_levels(results, report, outdir, paths, out, "T")
    fig_px_sigma_c(results, report, outdir, paths, out)
    fig_sigma_c_nu(report, outdir, paths, out, ["sigma_c_nu.png"] + (["sigma_L.png"] if also_sigma_L else []))
    fig_theta_increment(report, outdir, paths, out)
    fig_flow_sigma_c(report, outdir, paths, out)
    fig_tau_window(results, report, outdir, paths, out)
    with open(os.path.join(outdir, "figures.json"), "w") as fh:
        json.dump(out, fh, indent=1, default=float)
    return paths


def plot_all(results: list[dict], report, outdir: str) -> list[str]:
    """``plot``: every figure of every file and estimator, then the paper figures; returns the paths."""
    os.makedirs(outdir, exist_ok=True)
    paths: list[str] = []
    fig_signal(results, outdir, paths)
    fig_rho(results, report, outdir, paths, "S")
    fig_rho(results, report, outdir, paths, "T")
    fig_tau_fit(results, report, outdir, paths)
    fig_px(results, report, outdir, paths)
    fig_flow(report, outdir, paths)
    fig_stationarity(results, outdir, paths)
    return paths + paper_figures(results, report, outdir, also_sigma_L=True)
