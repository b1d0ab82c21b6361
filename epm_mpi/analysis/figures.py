"""The figure of every paper measurement, drawn from the rows that fill the table (``Report.paper``).

:func:`paper_figures` writes one PNG per measurement and ``figures.json`` (each file with its title and
the rows it shows). Each title states the estimate it shows as the table does: value, interval, status;
a refused estimate is drawn and its title says refused. The title is also stored in the PNG's metadata
("Title"), so a test can compare it with the table without reading pixels.

* ``tau_sigma_c.png``: rho(S, L) at the Sigma of the paper's tau, every size; the row's window shaded, its
  power law, and the pulls of the fitted file under it;
* ``collapse_S.png``, ``collapse_T.png``: rho(S, L) with tau fixed, rho(T, L): raw and rescaled;
* ``px_sigma_c.png``: P(x) at the Sigma of the paper's theta, every size; the line (the row) and the
  offset form on the largest L, the window shaded;
* ``sigma_c_nu.png``: <Sigma>(L) against deltaSigma(L) with the extrapolation, deltaSigma(L) with nu;
* ``theta_increment.png``: <DeltaSigma>(L) with its theta;
* ``flow_sigma_c.png``: the flow curves near Sigma_c in the paper's form log(Sigma - Sigma_c) against
  log gamma_dot with the HB fit, and the finite-size collapse (the row);
* ``tau_window.png``: tau against the upper end of the S window at the Sigma nearest Sigma_c, per size and
  kick amplitude A (A = 1 and A = 0.1 when both were fitted together).
"""
from __future__ import annotations

import json
import math
import os

import numpy as np

from ..observables import density
from . import fits
from .common import AnalysisError, Window, geometric_centres, label
from .plots import _plt


def status(e) -> str:
    """The table's status of a row (``table._status``): refused rows, the systematic rule's refusals among
    them, are drawn and say so."""
    if e is None:
        return "not measured"
    return "refused" if e.refused else "accepted"


def describe(sym: str, e) -> str:
    """The part of a title that states one estimate: ``sym = value [lo, hi], status`` (4 significant digits,
    as the Markdown table's paper rows)."""
    if e is None:
        return f"{sym}: not measured"
    return f"{sym} = {e.value:.4g} [{e.lo:.4g}, {e.hi:.4g}], {status(e)}"


def _save(fig, outdir, name, title, rows, out):
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    p = os.path.join(outdir, name)
    fig.savefig(p, dpi=110, metadata={"Title": title})
    _plt().close(fig)
    out.append({"file": name, "title": title,
                "rows": [{"name": e.name, "value": e.value, "ci": [e.lo, e.hi], "from": e.extra.get("from", ""),
                          "status": status(e)} for e in rows if e is not None]})


def _nearest(files, sigma):
    fx = [r for r in files if r["scene"].protocol.kind == "fixed_stress"]
    if not fx or sigma is None:
        return []
    best = min(abs(r["scene"].protocol.sigma - sigma) for r in fx)
    return sorted([r for r in fx if abs(r["scene"].protocol.sigma - sigma) <= best + 1e-9],
                  key=lambda r: r["scene"].lattice.L)


def _counts(r, key):
    if key in r.get("realisations", {}):
        return np.asarray(r["realisations"][key], float).sum(axis=0)
    return None


# ---------------------------------------------------------------- tau at Sigma_c
def _single_size_tau(rep):
    """The single-size tau at the largest L and the Sigma nearest Sigma_c (what the collapse fixes when the
    paper's overlap tau is refused)."""
    sc = rep.paper.get("Sigma_c")
    taus = [e for e in rep.rows if e.name == "tau" and e.extra.get("from") == "single size"]
    if not taus:
        return None
    ref = sc.value if sc is not None else max(e.extra.get("sigma", -math.inf) for e in taus)
    return min(taus, key=lambda e: (abs(e.extra.get("sigma", math.inf) - ref), -e.extra.get("L", 0),
                                    e.extra.get("A", 1.0) != 1.0))


def _tau_rows(rep):
    """(the row drawn, the title): the paper's tau, else the single-size tau with the paper's row said
    missing."""
    e = rep.paper.get("tau")
    if e is not None:
        return e, describe("tau", e)
    s = _single_size_tau(rep)
    if s is None:
        return None, ""
    a = f", A={s.extra['A']:g}" if "A" in s.extra else ""
    return s, f"tau (the paper's, overlap of sizes): not measured\ntau [single size, L={s.extra.get('L')}{a}] = " \
              f"{s.value:.4g} [{s.lo:.4g}, {s.hi:.4g}], {status(s)}"


def fig_tau(results, rep, outdir, out):
    e, title = _tau_rows(rep)
    if e is None:
        return
    files = [r for r in _nearest(results, e.extra.get("sigma")) if _counts(r, "S_counts") is not None]
    if not files:
        return
    plt = _plt()
    fig, (ax, axp) = plt.subplots(2, 1, figsize=(6.5, 6), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    lo, hi = e.window["S"]
    fitted = next((r for r in files if label(r) == e.extra.get("path")), files[-1])
    for r in files:
        c, ed = _counts(r, "S_counts"), np.asarray(r["edges"]["S"])
        rho, x = density(c, ed), geometric_centres(ed)
        ok = rho > 0
        ln, = ax.loglog(x[ok], rho[ok], "o", ms=3, label=f"L={r['scene'].lattice.L}, A={r['scene'].protocol.A:g}")
        if r is fitted:
            a, b = ed[:-1], ed[1:]
            m = (a >= lo * (1 - 1e-9)) & (b <= hi * (1 + 1e-9))
            mass = fits._pow_mass(a[m], b[m], 1 - e.value)
            expct = c[1:-1][m].sum() * mass / mass.sum()
            ax.loglog(x[m], expct / (c.sum() * (b - a)[m]), "-", color="k", lw=1.2,
                      label=rf"$S^{{-\tau}}$ on L={r['scene'].lattice.L}")
            pull = (c[1:-1][m] - expct) / np.sqrt(np.maximum(expct, 1e-300))
            axp.semilogx(x[m], pull, "o", ms=3, color=ln.get_color())
    for a_ in (ax, axp):
        a_.axvspan(lo, hi, color="0.85", zorder=0)
    axp.axhline(0, color="k", lw=0.6)
    axp.set_ylabel("pull")
    axp.set_xlabel(r"$S$ [$\Delta\gamma\,N$]")
    ax.set_ylabel(r"$\rho(S, L)$")
    ax.legend(fontsize=7)
    ax.set_title(f"fixed stress, Sigma = {e.extra.get('sigma', math.nan):.4g}; window (shaded) "
                 f"[{lo:.3g}, {hi:.3g}], {e.extra.get('from', '')}", fontsize=8)
    _save(fig, outdir, "tau_sigma_c.png", title, [e], out)


# ---------------------------------------------------------------- collapses
def _extremal(results):
    return sorted([r for r in results if r["scene"].protocol.kind == "extremal"], key=lambda r: r["scene"].lattice.L)


def fig_collapse(results, rep, outdir, out, what):
    sym = "d_f" if what == "S" else "z"
    e = rep.paper.get(sym)
    if e is None or not str(e.extra.get("from", "")).startswith("collapse"):
        return
    key = "S_counts" if what == "S" else ("T_onset_counts" if "T_onset" in e.source else "T_counts")
    if what == "S":
        tau = e.extra.get("tau_fixed")
        if tau is None:
            t = rep.get("tau (collapse)", include_refused=True)
            tau = t.value if t is not None else None
    else:
        t = rep.get("tau_T (collapse)", include_refused=True)
        tau = t.value if t is not None else None
    ext = [r for r in _extremal(results) if _counts(r, key) is not None]
    if tau is None or len(ext) < 2:
        return
    plt = _plt()
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4.4))
    for r in ext:
        L = r["scene"].lattice.L
        c, ed = _counts(r, key), np.asarray(r["edges"][what])
        rho, x = density(c, ed), geometric_centres(ed)
        ok = rho > 0
        a0.loglog(x[ok], rho[ok], "o-", ms=2.5, lw=0.7, label=f"L={L}")
        a1.loglog(x[ok] / L ** e.value, rho[ok] * L ** (e.value * tau), "o-", ms=2.5, lw=0.7, label=f"L={L}")
    w = e.window.get(what)
    if w and w[0]:
        a0.axvspan(w[0], w[1] or a0.get_xlim()[1], color="0.9", zorder=0)
    a0.set_xlabel(f"${what}$")
    a0.set_ylabel(rf"$\rho({what}, L)$ (extremal)")
    a0.legend(fontsize=7)
    a1.set_xlabel(rf"${what} / L^{{{sym}}}$")
    a1.set_ylabel(rf"$L^{{{sym}\,\tau}}\rho({what}, L)$")
    sysm = e.extra.get("systematic") or {}
    chi = e.gof.get("value") if e.gof else None
    a1.set_title(f"tau = {tau:.4g}{' (fixed)' if what == 'S' else ''}; chi2/pt = "
                 f"{chi:.3g}" if chi is not None else f"tau = {tau:.4g}", fontsize=8)
    note = sysm.get("reason", e.extra.get("refused", ""))
    if note:
        a1.text(0.02, 0.02, _wrap(note, 70), transform=a1.transAxes, fontsize=6, va="bottom")
    _save(fig, outdir, f"collapse_{what}.png", describe(sym, e), [e], out)


def _wrap(s, n):
    words, lines, cur = str(s).split(), [], ""
    for w in words:
        if len(cur) + len(w) + 1 > n:
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}".strip()
    lines.append(cur)
    return "\n".join(lines[:6])


# ---------------------------------------------------------------- P(x)
def fig_px(results, rep, outdir, out):
    e = rep.paper.get("theta")
    title = describe("theta", e)
    if e is None:  # the paper's line refused at the largest L: P(x) is drawn with the forms that were fitted
        px = [o for o in rep.rows if o.name == "theta" and o.extra.get("from") == "px"]
        if not px:
            return
        Lmax = max(o.extra["L"] for o in px)
        sc = rep.paper.get("Sigma_c")
        ref = sc.value if sc is not None else max(o.extra.get("sigma", -math.inf) for o in px)
        e = min((o for o in px if o.extra["L"] == Lmax),
                key=lambda o: (abs(o.extra.get("sigma", math.inf) - ref), o.extra.get("form") != "offset"))
        title = (f"theta (the paper's line through log P(x)): not measured at L={Lmax}\ntheta [{e.extra.get('form')}] = "
                 f"{e.value:.4g} [{e.lo:.4g}, {e.hi:.4g}], {status(e)}")
    elif e.extra.get("from") != "px":
        return
    files = [r for r in _nearest(results, e.extra.get("sigma")) if _counts(r, "px_counts") is not None]
    if not files:
        return
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.6))
    for r in files:
        c, ed = _counts(r, "px_counts"), np.asarray(r["edges"]["x"])
        p, x = density(c, ed), geometric_centres(ed)
        ok = p > 0
        ax.loglog(x[ok], p[ok], "o", ms=3, label=f"L={r['scene'].lattice.L}")
    lo, hi = e.window["x"]
    ax.axvspan(lo, hi, color="0.88", zorder=0)
    shown = [e]
    here = [o for o in rep.rows if o.name == "theta" and o.extra.get("path") == e.extra.get("path")]
    for o in here:
        olo, ohi = o.window["x"]
        xx = np.geomspace(olo, ohi, 60)
        form = o.extra.get("form")
        if form == "loglog":
            yy = np.exp(o.extra["intercept"]) * xx ** o.value
            lab = rf"line log P vs log x (paper): $\theta$ = {o.value:.4g}"
            ls = "k-"
        elif form in ("offset", "power"):
            yy = fits.px_density_model({"theta": o.value, "c": o.extra["c"], "P0": o.extra["P0"]}, xx)
            lab = (rf"$P_0 + c x^\theta$ (this package): $\theta$ = {o.value:.4g}" if form == "offset"
                   else rf"ML $c x^\theta$ on [1/N, 0.1]: $\theta$ = {o.value:.4g}")
            ls = "r--" if form == "offset" else "b:"
        else:
            continue
        ax.loglog(xx, yy, ls, lw=1.2, label=lab)
        if o is not e:
            shown.append(o)
    ax.set_xlabel(r"$x = \sigma_{th} - \sigma_i$")
    ax.set_ylabel(r"$P(x)$")
    ax.set_title(f"fixed stress, Sigma = {e.extra.get('sigma', math.nan):.4g}; the row's window shaded "
                 f"[{lo:.3g}, {hi:.3g}]", fontsize=8)
    ax.legend(fontsize=7)
    _save(fig, outdir, "px_sigma_c.png", title, shown, out)


# ---------------------------------------------------------------- extremal fits against L
def _per_L(rep, name):
    return {int(e.extra["L"]): e for e in rep.rows if e.name == name and e.extra.get("L") is not None}


def fig_sigma_c_nu(rep, outdir, out):
    nu, sc = rep.paper.get("nu"), rep.paper.get("Sigma_c")
    means, stds = _per_L(rep, "<Sigma>"), _per_L(rep, "deltaSigma")
    used = rep.data.get("extremal", {}).get("L")
    Ls = sorted(set(means) & set(stds) & ({int(v) for v in used} if used is not None else set(means)))
    if len(Ls) < 2 or (nu is None and sc is None):
        return
    from . import collapse as col
    L = np.array(Ls, float)
    s = np.array([stds[k].value for k in Ls])
    m = np.array([means[k].value for k in Ls])
    se = np.array([[stds[k].value - stds[k].lo for k in Ls], [stds[k].hi - stds[k].value for k in Ls]])
    me = np.array([[means[k].value - means[k].lo for k in Ls], [means[k].hi - means[k].value for k in Ls]])
    f = col.fit_nu_sigma_c(L, m, s)
    plt = _plt()
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4.4))
    a0.errorbar(s, m, xerr=se, yerr=me, fmt="o")
    for x_, y_, k in zip(s, m, Ls):
        a0.annotate(f"L={k}", (x_, y_), fontsize=7, xytext=(4, 4), textcoords="offset points")
    xx = np.linspace(0, s.max() * 1.05, 20)
    a0.plot(xx, f["sigma_c"] + f["k"] * xx, "-")
    if sc is not None:
        a0.errorbar([0], [sc.value], yerr=[[sc.value - sc.lo], [sc.hi - sc.value]], fmt="s", color="k")
    a0.set_xlabel(r"$\delta\Sigma(L)$")
    a0.set_ylabel(r"$\langle\Sigma\rangle(L)$")
    a0.set_title(describe("Sigma_c", sc), fontsize=8)
    a1.errorbar(L, s, yerr=se, fmt="o")
    LL = np.geomspace(L.min(), L.max(), 20)
    a1.loglog(LL, f["amp"] * LL ** (-1 / f["nu"]), "-")
    a1.set_xlabel("L")
    a1.set_ylabel(r"$\delta\Sigma(L)$")
    a1.set_title(describe("nu", nu), fontsize=8)
    _save(fig, outdir, "sigma_c_nu.png", describe("Sigma_c", sc) + "; " + describe("nu", nu), [sc, nu], out)


def fig_theta_increment(rep, outdir, out):
    e = next((o for o in rep.rows if o.name == "theta" and o.extra.get("from") == "increment"), None)
    inc = _per_L(rep, "<DeltaSigma>")
    if e is None or len(inc) < 2:
        return
    d = next((f["d"] for f in rep.files if f.get("kind") == "extremal"), 2)
    Ls = sorted(inc)
    L = np.array(Ls, float)
    y = np.array([inc[k].value for k in Ls])
    ye = np.array([[inc[k].value - inc[k].lo for k in Ls], [inc[k].hi - inc[k].value for k in Ls]])
    slope = -d / (1 + e.value)
    amp = math.exp(float(np.mean(np.log(y) - slope * np.log(L))))
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4.4))
    ax.errorbar(L, y, yerr=ye, fmt="o", label="extremal")
    LL = np.geomspace(L.min(), L.max(), 20)
    ax.loglog(LL, amp * LL ** slope, "-", label=rf"$L^{{-d/(1+\theta)}}$, $\theta$ = {e.value:.4g}")
    ax.set_xlabel("L")
    ax.set_ylabel(r"$\langle\Delta\Sigma\rangle(L)$")
    ax.legend(fontsize=8)
    _save(fig, outdir, "theta_increment.png", describe("theta (increment)", e), [e], out)


# ---------------------------------------------------------------- flow near Sigma_c
def fig_flow(rep, outdir, out):
    pts = rep.data.get("flow")
    row = rep.paper.get("beta")
    hb = next((o for o in rep.rows if o.name == "beta" and str(o.extra.get("from", "")).startswith("HB near")),
              None)
    coll = next((o for o in rep.rows if o.name == "beta" and str(o.extra.get("from", "")).startswith("flow collapse")),
                None)
    nu = rep.paper.get("nu")
    ref = row or hb or coll
    if pts is None or not len(pts) or ref is None or ref.extra.get("sigma_c") is None:
        return
    sc = float(ref.extra["sigma_c"])
    plt = _plt()
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4.6))
    # the points the fits may use: above Sigma_c by at least the lower end of the row's window (nearer,
    # Sigma - Sigma_c is not resolved: the runs at Sigma_c)
    lo = (ref.window.get("Sigma-Sigma_c") or [None])[0] or 0.0
    near = pts[(pts[:, 1] - sc >= lo) & (pts[:, 1] > sc) & (pts[:, 2] > 0)]
    for L in sorted(set(near[:, 0])):
        p = near[near[:, 0] == L]
        o = np.argsort(p[:, 1])
        a0.loglog(p[o, 2], p[o, 1] - sc, "o", ms=4, label=f"L={int(L)}")
        if nu is not None and coll is not None:
            a1.loglog((p[o, 1] - sc) * L ** (1 / nu.value), p[o, 2] * L ** (coll.value / nu.value), "o-", ms=4,
                      label=f"L={int(L)}")
    if hb is not None and "A_sigma" in hb.extra:
        used = hb.extra.get("used") or [near[:, 1].min() - sc, near[:, 1].max() - sc]
        g = np.geomspace(near[:, 2].min(), near[:, 2].max(), 50)
        yy = hb.extra["A_sigma"] * g ** (1 / hb.value)
        m = (yy >= used[0] * 0.8) & (yy <= used[1] * 1.25)
        a0.loglog(g[m], yy[m], "k-", label=rf"HB: $\beta$ = {hb.value:.4g} ({hb.extra.get('from', '')})")
    a0.set_xlabel(r"$\dot\gamma$")
    a0.set_ylabel(r"$\Sigma - \Sigma_c$" + f" (Sigma_c = {sc:.4g})")
    a0.set_title(describe("beta [HB]", hb), fontsize=8)
    a0.legend(fontsize=7)
    a1.set_xlabel(r"$(\Sigma - \Sigma_c)\,L^{1/\nu}$")
    a1.set_ylabel(r"$\dot\gamma\,L^{\beta/\nu}$")
    a1.set_title(describe("beta [collapse]", coll), fontsize=8)
    if coll is not None:
        a1.legend(fontsize=7)
    _save(fig, outdir, "flow_sigma_c.png", describe("beta", row), [row, hb, coll], out)


# ---------------------------------------------------------------- tau against the window, by A
def fig_tau_window(results, rep, outdir, out):
    e, title = _tau_rows(rep)
    sigma = e.extra.get("sigma") if e is not None else None
    if sigma is None:
        return
    files = [r for r in results if r["scene"].protocol.kind == "fixed_stress"
             and abs(r["scene"].protocol.sigma - sigma) <= 1e-6 * max(1.0, abs(sigma))
             and _counts(r, "S_counts") is not None]
    if not files:
        return
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.4))
    lo = e.window["S"][0]
    drew = False
    for r in sorted(files, key=lambda r: (r["scene"].protocol.A, r["scene"].lattice.L)):
        L, A = r["scene"].lattice.L, r["scene"].protocol.A
        c, ed = _counts(r, "S_counts"), np.asarray(r["edges"]["S"])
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
        drew = True
    if not drew:
        _plt().close(fig)
        return
    ax.axhline(e.value, color="k", lw=0.8)
    ax.axhspan(e.lo, e.hi, color="0.88", zorder=0)
    ax.set_xlabel(f"upper end S_max of the window [{lo:g}, S_max]")
    ax.set_ylabel(r"$\tau$ (binned ML)")
    ax.set_title(f"Sigma = {sigma:.4g}; the row (line, band): {e.extra.get('from', '')}", fontsize=8)
    ax.legend(fontsize=7)
    _save(fig, outdir, "tau_window.png", title, [e], out)


def paper_figures(results: list[dict], report, outdir: str) -> list[str]:
    """Every paper-measurement figure the data allow, in ``outdir`` (created), and ``figures.json``; returns
    the PNG paths."""
    os.makedirs(outdir, exist_ok=True)
    out: list[dict] = []
    fig_tau(results, report, outdir, out)
    fig_collapse(results, report, outdir, out, "S")
    fig_collapse(results, report, outdir, out, "T")
    fig_px(results, report, outdir, out)
    fig_sigma_c_nu(report, outdir, out)
    fig_theta_increment(report, outdir, out)
    fig_flow(report, outdir, out)
    fig_tau_window(results, report, outdir, out)
    with open(os.path.join(outdir, "figures.json"), "w") as fh:
        json.dump(out, fh, indent=1, default=float)
    return [os.path.join(outdir, o["file"]) for o in out]
