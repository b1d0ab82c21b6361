"""The vocabulary of :mod:`.figures`: how each quantity is picked from the files or the report's rows, and how
it is drawn on one matplotlib axes. A quantity drawn in two figures (rho(S, L) raw and collapsed, <Sigma>(L)
against deltaSigma(L), deltaSigma(L) against L, the flow-curve collapse, the P(x) fits) is drawn here once.
"""
from __future__ import annotations

import math
import os

import numpy as np

from ...observables import SIGNAL_FIELDS, density
from ..common import geometric_centres
from ..methods import fits


def plt():
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as pyplot
    return pyplot


def status(e) -> str:
    """The table's status of a row (``table._status``): refused rows, the systematic rule's refusals among
    them, are drawn and say so."""
    if e is None:
        return "not measured"
    if e.refused:
        return "refused"
    return f"accepted: {e.extra['status']}" if e.extra.get("status") else "accepted"


def describe(sym: str, e) -> str:
    """The part of a title that states one estimate: ``sym = value [lo, hi], status`` (4 significant digits,
    as the Markdown table's paper rows)."""
    if e is None:
        return f"{sym}: not measured"
    return f"{sym} = {e.value:.4g} [{e.lo:.4g}, {e.hi:.4g}], {status(e)}"


# ---------------------------------------------------------------- picking files and rows
def by_kind(results, kind, recorded=None):
    """Results of one protocol kind by increasing L; with ``recorded``, only those holding that observable."""
    return sorted([r for r in results if r["scene"].protocol.kind == kind
                   and (recorded is None or recorded in r.get("realisations", {}))],
                  key=lambda r: r["scene"].lattice.L)


def nearest(results, sigma):
    """The fixed-stress files at the Sigma nearest ``sigma``, by L."""
    fx = by_kind(results, "fixed_stress")
    if not fx or sigma is None:
        return []
    best = min(abs(r["scene"].protocol.sigma - sigma) for r in fx)
    return [r for r in fx if abs(r["scene"].protocol.sigma - sigma) <= best + 1e-9]


def summed(r, key):
    """A file's histogram ``key`` summed over its realisations, or None."""
    if key in r.get("realisations", {}):
        return np.asarray(r["realisations"][key], float).sum(axis=0)
    return None


def density_curve(r, key, what):
    """(bin centres, density) of the non-empty bins of a file's histogram ``key`` on the edges of ``what``."""
    c = summed(r, key)
    if c is None:
        return None
    e = np.asarray(r["edges"][what])
    rho, x = density(c, e), geometric_centres(e)
    ok = rho > 0
    return x[ok], rho[ok]


def per_L(rep, name):
    return {int(e.extra["L"]): e for e in rep.rows if e.name == name and e.extra.get("L") is not None}


def errors(ests) -> np.ndarray:
    """The asymmetric error bars of a list of estimates, as matplotlib takes them."""
    return np.array([[e.value - e.lo for e in ests], [e.hi - e.value for e in ests]])


def tau_row(rep):
    """(the row drawn, the title): the paper's tau, else the single-size tau at the largest L and the Sigma
    nearest Sigma_c (what the collapse fixes) with the paper's row said missing."""
    e = rep.paper.get("tau")
    if e is not None:
        return e, describe("tau", e)
    taus = [e for e in rep.rows if e.name == "tau" and e.extra.get("from") == "single size"]
    if not taus:
        return None, ""
    sc = rep.paper.get("Sigma_c")
    ref = sc.value if sc is not None else max(e.extra.get("sigma", -math.inf) for e in taus)
    s = min(taus, key=lambda e: (abs(e.extra.get("sigma", math.inf) - ref), -e.extra.get("L", 0),
                                 e.extra.get("A", 1.0) != 1.0))
    a = f", A={s.extra['A']:g}" if "A" in s.extra else ""
    return s, f"tau (the paper's, overlap of sizes): not measured\ntau [single size, L={s.extra.get('L')}{a}] = " \
              f"{s.value:.4g} [{s.lo:.4g}, {s.hi:.4g}], {status(s)}"


def theta_row(rep):
    """(the row drawn, the title): the paper's theta (the line), else, refused at the largest L, the form
    fitted there at the Sigma nearest Sigma_c (the offset form first) with the paper's row said missing."""
    e = rep.paper.get("theta")
    if e is not None:
        return e, describe("theta", e)
    px = [o for o in rep.rows if o.name == "theta" and o.extra.get("from") == "px"]
    if not px:
        return None, ""
    Lmax = max(o.extra["L"] for o in px)
    sc = rep.paper.get("Sigma_c")
    ref = sc.value if sc is not None else max(o.extra.get("sigma", -math.inf) for o in px)
    e = min((o for o in px if o.extra["L"] == Lmax),
            key=lambda o: (abs(o.extra.get("sigma", math.inf) - ref), o.extra.get("form") != "offset"))
    return e, (f"theta (the paper's line through log P(x)): not measured at L={Lmax}\ntheta [{e.extra.get('form')}] = "
               f"{e.value:.4g} [{e.lo:.4g}, {e.hi:.4g}], {status(e)}")


def beta_rows(rep):
    """The paper's beta (the flow collapse), HB near Sigma_c and the flow-curve collapse, each or None."""
    def first(start):
        return next((o for o in rep.rows if o.name == "beta" and str(o.extra.get("from", "")).startswith(start)),
                    None)
    return rep.paper.get("beta"), first("HB near"), first("flow collapse")


def sizes(results, key, what):
    """(L, x, rho) of every extremal file with a non-empty histogram ``key``."""
    curves = [(r["scene"].lattice.L, density_curve(r, key, what)) for r in by_kind(results, "extremal")]
    return [(L, *c) for L, c in curves if c is not None and c[0].size]


def wrap(s, n):
    words, lines, cur = str(s).split(), [], ""
    for w in words:
        if len(cur) + len(w) + 1 > n:
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}".strip()
    lines.append(cur)
    return "\n".join(lines[:6])


# ---------------------------------------------------------------- quantities
def rho(ax_raw, ax_scaled, curves, what, exponent, tau):
    """rho(X, L) of every size, and (``ax_scaled``) rescaled as L^(exponent tau) rho against X / L^exponent.
    ``curves``: (L, x, rho) per size."""
    sym = "d_f" if what == "S" else "z"
    for L, x, y in curves:
        ax_raw.loglog(x, y, "o-", ms=3, lw=0.8, label=f"L={L}")
        if ax_scaled is not None:
            ax_scaled.loglog(x / L ** exponent, y * L ** (exponent * tau), "o-", ms=3, lw=0.8, label=f"L={L}")
    ax_raw.set_xlabel(f"${what}$" + (r" [$\tau_c$]" if what == "T" else r" [$\Delta\gamma\,N$]"))
    ax_raw.set_ylabel(rf"$\rho({what}, L)$ (extremal)")
    ax_raw.legend(fontsize=7)
    if ax_scaled is not None:
        ax_scaled.set_xlabel(rf"${what} / L^{{{sym}}}$")
        ax_scaled.set_ylabel(rf"$L^{{{sym}\,\tau}}\rho({what}, L)$")
        ax_scaled.legend(fontsize=7)


def sigma_c(ax, Ls, means, stds, sc, f):
    """<Sigma>(L) against deltaSigma(L), the line of the fit ``f`` (``fits.fit_nu_sigma_c``) to Sigma_c."""
    s, m = np.array([e.value for e in stds]), np.array([e.value for e in means])
    ax.errorbar(s, m, xerr=errors(stds), yerr=errors(means), fmt="o")
    for x_, y_, k in zip(s, m, Ls):
        ax.annotate(f"L={k}", (x_, y_), fontsize=7, xytext=(4, 4), textcoords="offset points")
    xx = np.linspace(0, s.max() * 1.05, 20)
    ax.plot(xx, f["sigma_c"] + f["k"] * xx, "-")
    if sc is not None:
        ax.errorbar([0], [sc.value], yerr=[[sc.value - sc.lo], [sc.hi - sc.value]], fmt="s", color="k")
    ax.set_xlabel(r"$\delta\Sigma(L)$ [$\sigma_{th}$]")
    ax.set_ylabel(r"$\langle\Sigma\rangle(L)$ [$\sigma_{th}$]")
    ax.set_title(describe("Sigma_c", sc), fontsize=8)


def nu(ax, Ls, stds, e, f):
    """deltaSigma(L) against L with the power law L^(-1/nu) of the fit ``f``."""
    L = np.array(Ls, float)
    ax.errorbar(L, [x.value for x in stds], yerr=errors(stds), fmt="o")
    LL = np.geomspace(L.min(), L.max(), 20)
    ax.loglog(LL, f["amp"] * LL ** (-1 / f["nu"]), "-")
    ax.set_xlabel(r"$L$ [lattice spacings]")
    ax.set_ylabel(r"$\delta\Sigma(L)$ [$\sigma_{th}$]")
    ax.set_title(describe("nu", e), fontsize=8)


def flow_collapse(ax, pts, sc, nu_value, beta_value, title):
    """The flow curves rescaled, gamma_dot L^(beta/nu) against (Sigma - Sigma_c) L^(1/nu), of the points
    ``pts`` (L, Sigma, gamma_dot) above Sigma_c."""
    for L in sorted(set(pts[:, 0])):
        p = pts[(pts[:, 0] == L) & (pts[:, 1] > sc) & (pts[:, 2] > 0)]
        if not len(p):
            continue
        o = np.argsort(p[:, 1])
        ax.loglog((p[o, 1] - sc) * L ** (1 / nu_value), p[o, 2] * L ** (beta_value / nu_value), "o-", ms=4,
                  label=f"L={int(L)}")
    ax.set_xlabel(r"$(\Sigma - \Sigma_c)\,L^{1/\nu}$")
    ax.set_ylabel(r"$\dot\gamma\,L^{\beta/\nu}$")
    ax.set_title(title, fontsize=8)
    if len(ax.get_lines()):
        ax.legend(fontsize=7)


#: How each P(x) form of a theta row is drawn: line style, and its legend.
PX_FORMS = {"loglog": ("k-", r"line log P vs log x (paper): $\theta$ = {v:.4g}"),
            "offset": ("r--", r"$P_0 + c x^\theta$ (this package): $\theta$ = {v:.4g}"),
            "power": ("b:", r"ML $c x^\theta$ on [1/N, 0.1]: $\theta$ = {v:.4g}")}


def px_fit(ax, o, color=None):
    """The P(x) of one theta row ``o`` over its window, as its form (``PX_FORMS``) has it."""
    lo, hi = o.window["x"]
    xx = np.geomspace(lo, hi, 60)
    form = o.extra.get("form")
    if form == "loglog":
        yy = np.exp(o.extra["intercept"]) * xx ** o.value
    else:
        yy = fits.px_density_model({"theta": o.value, "c": o.extra["c"], "P0": o.extra["P0"]}, xx)
    style, text = PX_FORMS[form]
    kw = {"color": color} if color is not None else {}
    ax.loglog(xx, yy, style if color is None else style.lstrip("krb"), lw=1.2,
              label=text.format(v=o.value) + (f" [{o.lo:.3g}, {o.hi:.3g}]" if color is not None else ""), **kw)


def signal(ax, ext, strain):
    """The stress-strain signal of realisation 0 of each extremal file over its first ``strain`` (per
    avalanche when the raw sizes were recorded, else the block means)."""
    for r in ext:
        L, N = r["scene"].lattice.L, r["scene"].N
        rag = r.get("ragged", {})
        if "aval_S" in rag and "aval_sigma0" in rag and len(rag["aval_S"]) and rag["aval_S"][0].size:
            dg = np.asarray(rag["aval_S"][0]) / N
            s0 = np.asarray(rag["aval_sigma0"][0])
            g0 = np.concatenate([[0.0], np.cumsum(dg)[:-1]])
            keep = g0 <= strain
            dg, s0, g0 = dg[keep], s0[keep], g0[keep]
            ax.plot(np.stack([g0, g0 + dg], axis=1).ravel(), np.stack([s0, s0 - dg], axis=1).ravel(), lw=0.6,
                    label=f"L={L} (realisation 0)")
        else:
            sb = r["realisations"]["signal_blocks"][0]
            i_g, i_s = SIGNAL_FIELDS.index("dgamma"), SIGNAL_FIELDS.index("int_sigma")
            with np.errstate(all="ignore"):
                m = sb[:, i_s] / sb[:, i_g]
            width = r["scene"].run.strain / sb.shape[0]
            ax.step((np.arange(sb.shape[0]) + 0.5) * width, m, where="mid", label=f"L={L} (block means)")
    ax.set_xlabel(r"recorded plastic strain $\gamma$ (per site)")
    ax.set_ylabel(r"mean stress $\Sigma$ [$\sigma_{th}$]")
    ax.set_title(f"extremal dynamics: stress-strain signal (first {strain:g} of recorded strain)")
    ax.legend(fontsize=8)


def block_means(ax, series, nm):
    """The block series ``nm`` of every file (``stationarity.block_series``): mean over realisations with its
    standard error, per strain block."""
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


def cutoff_level(ax, curves, what, sym, exponent, tau, fractions, name, x_min):
    """X^tau rho(X, L) over its peak against X / L^exponent, every size, from ``x_min`` (the lower end the
    levels are read above): the curves meet where ``exponent`` (the level ``name``'s) holds; the level's
    fractions of the peak drawn across."""
    for L, x, y in curves:
        keep = x >= x_min
        x, y = x[keep], y[keep]
        w = x ** tau * y
        peak = np.convolve(w, np.ones(3) / 3, mode="same").max()  # as methods.levels reads it
        ax.loglog(x / L ** exponent, w / peak, "o-", ms=2, lw=0.7, label=f"L={L}")
    for q in fractions:
        ax.axhline(q, color="0.5", lw=0.6, ls="--")
    ax.set_ylim(3e-3, 3)
    ax.set_xlabel(rf"${what} / L^{{{sym}}}$")
    ax.set_ylabel(rf"${what}^\tau\rho({what}, L)$ / peak")
    ax.set_title(f"{name}: ${sym}$ = {exponent:.4g}", fontsize=8)
