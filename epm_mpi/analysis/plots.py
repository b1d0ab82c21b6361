"""PNG figures (matplotlib, Agg backend) from results dicts and an analysis :class:`Report`.

:func:`plot_all` writes every figure the data allow and returns their paths:
``signal.png`` (extremal stress-strain signal), ``rho_S.png`` / ``rho_T.png``
(distributions and their finite-size collapses), ``tau_fit.png`` (rho(S) at
fixed stress with the ML power law), ``px.png`` (P(x), log-log, with the fits),
``sigma_L.png`` (deltaSigma(L) and <Sigma>(L) vs deltaSigma(L)),
``flow.png`` (flow curves and their collapse), ``stationarity.png`` (block
series of every file).
"""
from __future__ import annotations

import os

import numpy as np

from ..observables import density
from . import collapse as col
from .common import geometric_centres, label
from .fits import px_density_model
from .stationarity import block_series


def _plt():
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    return plt


def _save(fig, outdir, name, paths):
    p = os.path.join(outdir, name)
    fig.tight_layout()
    fig.savefig(p, dpi=120)
    _plt().close(fig)
    paths.append(p)


def _by_kind(results, kind, recorded=None):
    """Results of one protocol kind by increasing L; with ``recorded``, only those holding that observable."""
    return sorted([r for r in results if r["scene"].protocol.kind == kind
                   and (recorded is None or recorded in r["realisations"])], key=lambda r: r["scene"].lattice.L)


SIGNAL_STRAIN = 5.0  # recorded strain shown by signal.png (the first units of the recorded part)


def plot_signal(results, outdir, paths, strain=SIGNAL_STRAIN):
    ext = _by_kind(results, "extremal", "signal_blocks")[::-1]
    if not ext:
        return
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    for r in ext:
        L, N = r["scene"].lattice.L, r["scene"].N
        rag = r.get("ragged", {})
        if "aval_S" in rag and "aval_sigma0" in rag and len(rag["aval_S"]) and rag["aval_S"][0].size:
            dg = np.asarray(rag["aval_S"][0]) / N
            s0 = np.asarray(rag["aval_sigma0"][0])
            g0 = np.concatenate([[0.0], np.cumsum(dg)[:-1]])
            keep = g0 <= strain
            dg, s0, g0 = dg[keep], s0[keep], g0[keep]
            g = np.stack([g0, g0 + dg], axis=1).ravel()
            s = np.stack([s0, s0 - dg], axis=1).ravel()
            ax.plot(g, s, lw=0.6, label=f"L={L} (realisation 0)")
        else:
            sb = r["realisations"]["signal_blocks"][0]
            from ..observables import SIGNAL_FIELDS
            i_g, i_s = SIGNAL_FIELDS.index("dgamma"), SIGNAL_FIELDS.index("int_sigma")
            with np.errstate(all="ignore"):
                m = sb[:, i_s] / sb[:, i_g]
            width = r["scene"].run.strain / sb.shape[0]
            ax.step((np.arange(sb.shape[0]) + 0.5) * width, m, where="mid", label=f"L={L} (block means)")
    ax.set_xlabel(r"recorded plastic strain $\gamma$ (per site)")
    ax.set_ylabel(r"mean stress $\Sigma$ [$\sigma_{th}$]")
    ax.set_title(f"extremal dynamics: stress-strain signal (first {strain:g} of recorded strain)")
    ax.legend(fontsize=8)
    _save(fig, outdir, "signal.png", paths)


def _rho(r, what):
    key = f"{what}_counts"
    if key not in r["realisations"]:
        return None
    c = np.asarray(r["realisations"][key]).sum(axis=0)
    e = np.asarray(r["edges"][what])
    rho = density(c, e)
    ok = rho > 0
    return geometric_centres(e)[ok], rho[ok]


def plot_rho(results, report, outdir, paths, what):
    ext = _by_kind(results, "extremal")
    curves = [(r["scene"].lattice.L, _rho(r, what)) for r in ext]
    curves = [(L, c) for L, c in curves if c is not None and c[0].size]
    if not curves:
        return
    sym = "d_f" if what == "S" else "z"
    ex = next((e for e in report.rows if e.name == sym and e.extra.get("from") == "collapse"), None)
    tt = report.get("tau (collapse)" if what == "S" else "tau_T (collapse)")
    if tt is None:
        ex = None
    plt = _plt()
    fig, axes = plt.subplots(1, 2 if ex is not None else 1, figsize=(11 if ex is not None else 6, 4.2),
                             squeeze=False)
    ax = axes[0, 0]
    for L, (x, y) in curves:
        ax.loglog(x, y, "o-", ms=3, lw=0.8, label=f"L={L}")
    ax.set_xlabel(f"${what}$" + (r" [$\tau_c$]" if what == "T" else r" [$\Delta\gamma\,N$]"))
    ax.set_ylabel(rf"$\rho({what}, L)$")
    ax.set_title(f"extremal: distribution of avalanche {'sizes' if what == 'S' else 'durations'}")
    ax.legend(fontsize=8)
    if ex is not None:
        ax = axes[0, 1]
        a, t = ex.value, tt.value
        for L, (x, y) in curves:
            ax.loglog(x / L ** a, y * L ** (a * t), "o-", ms=3, lw=0.8, label=f"L={L}")
        s = "d_f" if what == "S" else "z"
        ax.set_xlabel(rf"${what} / L^{{{s}}}$")
        ax.set_ylabel(rf"$L^{{{s}\,\tau}}\rho({what}, L)$")
        ax.set_title(rf"collapse: ${s}$ = {a:.3g} [{ex.lo:.3g}, {ex.hi:.3g}], $\tau$ = {t:.3g}", fontsize=9)
        ax.legend(fontsize=8)
    _save(fig, outdir, f"rho_{what}.png", paths)


def plot_tau(results, report, outdir, paths):
    fx = _by_kind(results, "fixed_stress", "S_counts")
    if not fx:
        return
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    drew = False
    for r in fx:
        c = _rho(r, "S")
        if c is None or not c[0].size:
            continue
        scene = r["scene"]
        x, y = c
        line, = ax.loglog(x, y, "o", ms=3, label=f"L={scene.lattice.L}, $\\Sigma$={scene.protocol.sigma:g}")
        drew = True
        here = f"L={scene.lattice.L} Sigma={scene.protocol.sigma:g}"
        fitted = [e for e in report.rows if e.name == "tau" and e.source.startswith("fixed_stress")
                  and here in e.source and e.extra.get("from") in ("single size", None)][:1]
        # tau from the overlap of sizes is fitted on the larger size of its pair: drawn dashed on that file
        fitted += [e for e in report.rows if e.name == "tau" and e.extra.get("from") == "overlap"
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
    if not drew:
        _plt().close(fig)
        return
    ax.set_xlabel(r"$S$ [$\Delta\gamma\,N$]")
    ax.set_ylabel(r"$\rho(S)$")
    ax.set_title("fixed stress: avalanche sizes with the ML power law")
    ax.legend(fontsize=7)
    _save(fig, outdir, "tau_fit.png", paths)


def plot_px(results, report, outdir, paths):
    fx = _by_kind(results, "fixed_stress", "px_counts")
    if not fx:
        return
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for r in fx:
        scene = r["scene"]
        c = np.asarray(r["realisations"]["px_counts"]).sum(axis=0)
        e = np.asarray(r["edges"]["x"])
        p = density(c, e)
        ok = p > 0
        x = geometric_centres(e)
        line, = ax.loglog(x[ok], p[ok], "o", ms=3, label=f"L={scene.lattice.L}, $\\Sigma$={scene.protocol.sigma:g}")
        for est in report.rows:
            # the ML forms only: the paper's line (form loglog) is drawn in px_sigma_c.png (figures.py)
            if est.name == "theta" and est.extra.get("path") == label(r) and est.extra.get("form") in ("offset",
                                                                                                     "power"):
                lo, hi = est.window["x"]
                xx = np.geomspace(lo, hi, 60)
                fit = {"theta": est.value, "c": est.extra["c"], "P0": est.extra["P0"]}
                ls = "-" if est.extra.get("form") == "offset" else "--"
                form = "$P_0 + c x^\\theta$" if est.extra.get("form") == "offset" else "$c x^\\theta$"
                ax.loglog(xx, px_density_model(fit, xx), ls, color=line.get_color(),
                          label=rf"{form}: $\theta$ = {est.value:.3g} [{est.lo:.3g}, {est.hi:.3g}]")
    ax.set_xlabel(r"$x = \sigma_{th} - \sigma_i$ [$\sigma_{th}$]")
    ax.set_ylabel(r"$P(x)$")
    ax.set_title("distance to threshold at rest (fixed stress)")
    ax.legend(fontsize=7)
    _save(fig, outdir, "px.png", paths)


def plot_sigma_L(report, outdir, paths):
    rows = [(e.extra.get("L"), e) for e in report.rows if e.name in ("<Sigma>", "deltaSigma")]
    means = {L: e for L, e in rows if e.name == "<Sigma>"}
    stds = {L: e for L, e in rows if e.name == "deltaSigma"}
    Ls = sorted(set(means) & set(stds))
    if not Ls:
        return
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    L = np.array(Ls, float)
    s = np.array([stds[k].value for k in Ls])
    serr = np.array([[stds[k].value - stds[k].lo for k in Ls], [stds[k].hi - stds[k].value for k in Ls]])
    m = np.array([means[k].value for k in Ls])
    merr = np.array([[means[k].value - means[k].lo for k in Ls], [means[k].hi - means[k].value for k in Ls]])
    ax = axes[0]
    ax.errorbar(L, s, yerr=serr, fmt="o", label="extremal, L = " + ",".join(str(int(v)) for v in L))
    nu, scr = report.get("nu"), report.get("Sigma_c")
    if nu is not None and L.size >= 2:
        f = col.fit_nu_sigma_c(L, m, s)
        LL = np.geomspace(L.min(), L.max(), 20)
        ax.loglog(LL, f["amp"] * LL ** (-1 / f["nu"]), "-",
                  label=rf"$L^{{-1/\nu}}$, $\nu$ = {nu.value:.3g} [{nu.lo:.3g}, {nu.hi:.3g}]")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(r"$L$ [lattice spacings]")
    ax.set_ylabel(r"$\delta\Sigma(L)$ [$\sigma_{th}$]")
    ax.legend(fontsize=8)
    ax = axes[1]
    ax.errorbar(s, m, xerr=serr, yerr=merr, fmt="o")
    for x_, y_, k in zip(s, m, Ls):
        ax.annotate(f"L={k}", (x_, y_), fontsize=8, xytext=(4, 4), textcoords="offset points")
    if scr is not None and L.size >= 2:
        f = col.fit_nu_sigma_c(L, m, s)
        xx = np.linspace(0, s.max() * 1.05, 20)
        ax.plot(xx, f["sigma_c"] + f["k"] * xx, "-",
                label=rf"$\Sigma_c$ = {scr.value:.4g} [{scr.lo:.4g}, {scr.hi:.4g}]")
        ax.plot([0], [scr.value], "s")
        ax.legend(fontsize=8)
    ax.set_xlabel(r"$\delta\Sigma(L)$ [$\sigma_{th}$]")
    ax.set_ylabel(r"$\langle\Sigma\rangle(L)$ [$\sigma_{th}$]")
    ax.set_title(r"extrapolation $\delta\Sigma \to 0$")
    _save(fig, outdir, "sigma_L.png", paths)


def plot_flow(report, outdir, paths):
    pts = report.data.get("flow")
    if pts is None or not len(pts):
        return
    plt = _plt()
    # the paper's beta (near Sigma_c, every size) when measured, else the fit at the largest L; the collapse
    # panel rescales with the flow-curve collapse's beta when it was fitted
    paper = getattr(report, "paper", {}) or {}
    beta, nu = paper.get("beta") or report.get("beta"), report.get("nu")
    if beta is not None and beta.refused:
        beta = None
    sigma_c = beta.extra.get("sigma_c") if beta is not None else None
    two = beta is not None and nu is not None and sigma_c is not None
    collapsed = next((e for e in report.rows if e.name == "beta" and e.extra.get("from") == "flow collapse"), None)
    beta_c = collapsed if collapsed is not None else beta
    fig, axes = plt.subplots(1, 2 if two else 1, figsize=(11 if two else 6, 4.2), squeeze=False)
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
        ax = axes[0, 1]
        for L in sorted(set(pts[:, 0])):
            p = pts[(pts[:, 0] == L) & (pts[:, 1] > sigma_c) & (pts[:, 2] > 0)]
            if not len(p):
                continue
            o = np.argsort(p[:, 1])
            ax.loglog((p[o, 1] - sigma_c) * L ** (1 / nu.value), p[o, 2] * L ** (beta_c.value / nu.value), "o-",
                      ms=4, label=f"L={int(L)}")
        ax.set_xlabel(r"$(\Sigma - \Sigma_c)\,L^{1/\nu}$")
        ax.set_ylabel(r"$\dot\gamma\,L^{\beta/\nu}$")
        what = "fitted" if collapsed is not None else "not fitted"
        ax.set_title(rf"collapse ({what}: $\beta$ = {beta_c.value:.3g}, $\nu$ = {nu.value:.3g})", fontsize=9)
        ax.legend(fontsize=8)
    _save(fig, outdir, "flow.png", paths)


def plot_stationarity(results, outdir, paths):
    series = [(label(r), r["scene"], block_series(r)) for r in results]
    series = [s for s in series if s[2]]
    if not series:
        return
    plt = _plt()
    names = sorted({k for _, _, d in series for k in d})
    fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 3.8), squeeze=False)
    for ax, nm in zip(axes[0], names):
        for path, scene, d in series:
            if nm not in d:
                continue
            v = d[nm]
            with np.errstate(all="ignore"):
                m = np.nanmean(v, axis=0)
                e = np.nanstd(v, axis=0, ddof=1) / np.sqrt(v.shape[0]) if v.shape[0] > 1 else None
            ax.errorbar(np.arange(m.size), m, yerr=e, fmt="o-", ms=3,
                        label=f"L={scene.lattice.L} {scene.protocol.kind} ({os.path.basename(path)})")
        ax.set_xlabel("strain block of the recorded part")
        ax.set_ylabel(nm)
        ax.legend(fontsize=6)
    fig.suptitle("stationarity: block means over realisations (± standard error)", fontsize=10)
    _save(fig, outdir, "stationarity.png", paths)


def plot_all(results: list[dict], report, outdir: str) -> list[str]:
    """Write every figure the data allow into ``outdir`` (created); return the paths."""
    os.makedirs(outdir, exist_ok=True)
    paths: list[str] = []
    plot_signal(results, outdir, paths)
    plot_rho(results, report, outdir, paths, "S")
    plot_rho(results, report, outdir, paths, "T")
    plot_tau(results, report, outdir, paths)
    plot_px(results, report, outdir, paths)
    plot_sigma_L(report, outdir, paths)
    plot_flow(report, outdir, paths)
    plot_stationarity(results, outdir, paths)
    return paths
