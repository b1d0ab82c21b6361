"""beta, from the flow-curve points (:mod:`.flow_points`).

* :func:`beta_of_flow`: the Herschel-Bulkley fit gamma_dot = A (Sigma - Sigma_c)^beta at the largest L
  (:class:`FlowCurve`), Sigma_c given, from the extremal fit (replicate by replicate) or free;
* :func:`beta_near_sigma_c`: Sigma = Sigma_c + A gamma_dot^(1/beta) near Sigma_c over every size (the model
  paper's beta; :class:`FlowPoints`);
* :func:`flow_collapse`: the collapse gamma_dot L^(beta/nu) vs (Sigma - Sigma_c) L^(1/nu) with nu and Sigma_c
  from the extremal fit.

The HB windows start at the width of Sigma_c's interval (:func:`unresolved_width`). :func:`add_flow` runs them
and returns the flow-point rows. The rules that accept them are here (:func:`flow_collapse_verdict`,
:func:`hb_unrounded`: the systematic interval of :mod:`..methods.flow_systematics`), as is the paper's row
(``PAPER``: the flow-curve collapse). The fits themselves are :mod:`..methods.flow`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import numpy as np

from ..common import AnalysisError, NotApplicable, Refused, Window, label, need
from ..methods import flow as fl
from ..methods import flow_systematics as fsys
from ..methods.bootstrap import Estimate, Resampler
from ..methods.systematics import noise, widen_to_systematic
from ..report import Exponents, Options, Report, attempt
from .critical_stress import ExtremalSizes
from .flow_points import FlowPoints, flow_files, flow_point, sigma_and_rate, stops_and_kicks

#: beta as the model paper measures it; the row is set by the flow-curve collapse (refused ones shown).
PAPER = {"beta": "flow-curve collapse gamma_dot L^(beta/nu) vs (Sigma - Sigma_c) L^(1/nu) near Sigma_c, several "
                 "sizes (Herschel-Bulkley on the unrounded points beside)"}

#: (Sigma - Sigma_c) L^(1/nu) below which beta near Sigma_c warns of finite-size rounding: the scaling
#: variable of order one is where the size of the system, not the distance to Sigma_c, sets the rate.
ROUNDING_X = 1.0


@dataclass
class FlowCurve:
    """The flow-curve points at the largest L, and the extremal fit Sigma_c may come from."""

    windows: list           # flow_windows (n_real, windows, fields) of each point at the largest L
    keys: list              # their file labels
    L: int
    sigma_c_mode: str       # given | extremal | free
    sigma_c_given: float | None
    extremal: ExtremalSizes | None  # with sigma_c_mode = extremal
    window: Window                  # the window in Sigma - Sigma_c (reported; the point estimate's)
    fit_window: Window | None = None  # the replicates' (the points already chosen by ``window``), if other

    def points(self, idx) -> np.ndarray:
        return np.array([sigma_and_rate(fw, i) for fw, i in zip(self.windows, idx)])

    def groups(self) -> list[tuple[str, int]]:
        ext = self.extremal.groups if self.sigma_c_mode == "extremal" else []
        return ext + [(k, fw.shape[0]) for k, fw in zip(self.keys, self.windows)]

    def beta(self, idx) -> float:
        """beta from resampled realisations: the extremal files' first (Sigma_c refitted), then the points."""
        if self.sigma_c_mode == "extremal":
            n_e = len(self.extremal.groups)
            _, sigma_c = self.extremal.nu_sigma_c(idx[:n_e])
            p = self.points(idx[n_e:])
        else:
            sigma_c = self.sigma_c_given if self.sigma_c_mode == "given" else None
            p = self.points(idx)
        return fl.fit_herschel_bulkley(p[:, 0], p[:, 1], sigma_c, self.fit_window or self.window)["beta"]


def beta_of_flow(curve: FlowCurve, sigma_c: Estimate | None, resampler: Resampler) -> Estimate:
    """beta from the Herschel-Bulkley fit gamma_dot = A (Sigma - Sigma_c)^beta at the largest L."""
    wf = curve.window
    e = resampler.run("beta", curve.beta, curve.groups(),
                      method=f"Herschel-Bulkley gamma_dot = A (Sigma - Sigma_c)^beta, log-log LSQ, Sigma_c "
                             f"{curve.sigma_c_mode}",
                      window={"Sigma-Sigma_c": [wf.lo, wf.hi]},
                      source=f"flow curve L={curve.L}, {len(curve.windows)} points")
    p = curve.points([np.arange(fw.shape[0]) for fw in curve.windows])
    if curve.sigma_c_mode == "given":
        sigma_c_point = curve.sigma_c_given
    else:
        sigma_c_point = sigma_c.value if curve.sigma_c_mode == "extremal" else None
    e.extra.update(fl.fit_herschel_bulkley(p[:, 0], p[:, 1], sigma_c_point, wf))
    e.extra["from"] = "HB, largest L"  # the first beta of the package; the paper's is beta_near_sigma_c
    e.window = {"Sigma-Sigma_c": [wf.lo, wf.hi], "points used": e.extra["used"]}
    return e


def _sigma_c_input(sigma_c) -> tuple[list, float, str]:
    """(paired estimates, point value, how) of a Sigma_c given by hand (a number) or fitted (an Estimate)."""
    if isinstance(sigma_c, Estimate):
        return [sigma_c], sigma_c.value, "from the extremal extrapolation (replicate by replicate)"
    return [], float(sigma_c), "given (--sigma-c)"


def unresolved_width(sigma_c) -> float | None:
    """Closer to Sigma_c than the width of its interval, Sigma - Sigma_c is not resolved (not even its sign):
    such a point (a fixed-stress run "at Sigma_c", one of the tau runs) is no Herschel-Bulkley point, whose
    log(Sigma - Sigma_c) it would dominate. The lower end of the HB windows by default; None for a Sigma_c
    given by hand (taken as exact)."""
    if isinstance(sigma_c, Estimate) and sigma_c.lo is not None and sigma_c.hi is not None \
            and math.isfinite(sigma_c.hi - sigma_c.lo):
        return float(sigma_c.hi - sigma_c.lo)
    return None


def _hb_window(given: Window, sigma_c, hi: float | None) -> tuple[Window, str]:
    """An HB window with its default ends (lower: :func:`unresolved_width`), and the rule in words."""
    lo = unresolved_width(sigma_c) if given.lo is None else None
    w = given.resolve(lo, hi)
    words = [f"Sigma - Sigma_c >= {lo:.3g} (the width of Sigma_c's interval: nearer, Sigma - Sigma_c is not "
             "resolved)" if lo is not None else None,
             None if given.hi is not None or hi is None else f"Sigma - Sigma_c <= {hi:g}"]
    words = [x for x in words if x]
    return w, ("given, " if given.lo is not None or given.hi is not None else "") + \
        ("default: " + "; ".join(words) if words else "as given")


def beta_near_sigma_c(points: FlowPoints, sigma_c, opt: Options, resampler: Resampler,
                      nu: Estimate | None = None) -> Estimate:
    """beta from Sigma = Sigma_c + A gamma_dot^(1/beta) on the points of every size with Sigma - Sigma_c in
    --window flownear (default (0, 0.05]); ``sigma_c`` an Estimate (its replicates are used) or a number.
    With the scan of the upper end, beta per size, and (given ``nu``) the smallest (Sigma - Sigma_c) L^(1/nu)
    used: finite-size rounding bends the curve where it is of order 1."""
    given = opt.window("flownear")
    w, rule = _hb_window(given, sigma_c, fl.NEAR_HI)
    paired, sc0, how = _sigma_c_input(sigma_c)
    err = points.log_rate_errors(resampler)
    p = points.points([np.arange(fw.shape[0]) for fw in points.windows])
    try:
        point = fl.fit_hb_near(p[:, 0], p[:, 1], sc0, w, err)
    except AnalysisError as exc:
        if given.hi is None:
            raise Refused(f"{exc}; run flow points closer to Sigma_c, or widen the window with --window "
                          f"flownear=:HI (far from Sigma_c the curve bends: see the scan)") from None
        raise

    used = point["mask"]

    def stat(idx, *sc):
        # the points of the estimate in every replicate: with Sigma_c resampled, a window end would let a
        # point next to Sigma_c in and out, and its log(Sigma - Sigma_c) would swing the fit
        q = points.points(idx)[used]
        return fl.fit_hb_near(q[:, 0], q[:, 1], sc[0] if sc else sc0, Window())["beta"]

    Ls = sorted({int(v) for v in points.Ls})
    e = resampler.run("beta", stat, points.groups, paired=paired,
                      method=f"Herschel-Bulkley Sigma = Sigma_c + A gamma_dot^(1/beta) near Sigma_c, LSQ of "
                             f"log(Sigma - Sigma_c) on log gamma_dot over every size; Sigma_c {how}",
                      window={"Sigma-Sigma_c": [w.lo, w.hi]},
                      source=f"flow L={','.join(map(str, Ls))}, {point['n']} of {len(points.keys)} points")
    e.apply_scale_factor("chi2/dof", point["chi2_dof"])
    scan, moved = fl.hb_window_scan(p[:, 0], p[:, 1], sc0, w)
    per_L = {}
    for L in Ls:
        m = points.Ls == L
        try:
            per_L[str(L)] = fl.fit_hb_near(p[m, 0], p[m, 1], sc0, w)["beta"]
        except AnalysisError as exc:
            per_L[str(L)] = f"no fit ({exc})"
    e.window = {"Sigma-Sigma_c": [w.lo, w.hi], "points used": point["used"]}
    e.extra.update({"from": "HB near Sigma_c", "A": point["A"], "A_sigma": point["A_sigma"], "sigma_c": sc0,
                    "n": point["n"], "used": point["used"], "window_rule": rule, "window_scan": scan,
                    "window_moved": moved, "beta_per_L": per_L, "sigma_c_from": how,
                    "stopped_points": points.stopped(point["mask"], p[:, 0])})
    if nu is not None:
        used = point["mask"]
        e.extra["x_min"] = float(np.min((p[used, 0] - sc0) * points.Ls[used] ** (1 / nu.value)))
    return e


def flow_collapse(points: FlowPoints, nu: Estimate, sigma_c, opt: Options, resampler: Resampler) -> Estimate:
    """beta from the collapse gamma_dot L^(beta/nu) vs (Sigma - Sigma_c) L^(1/nu) of every size, nu (and
    Sigma_c, an Estimate or a number) from the extremal fit, replicate by replicate: the interval carries
    theirs. With beta refitted at the ends of the intervals of nu and Sigma_c (``extra``). Refused above
    --max-collapse-chi2, and then shown marked refused."""
    if np.unique(points.Ls).size < 2:
        raise NotApplicable(f"the flow-curve collapse needs flow points at 2 or more sizes, got L = "
                            f"{sorted({int(v) for v in points.Ls})}")
    given = opt.window("flowcollapse")
    w, rule = _hb_window(given, sigma_c, fl.NEAR_HI)
    paired_sc, sc0, how = _sigma_c_input(sigma_c)
    var = points.log_rate_errors(resampler) ** 2
    p = points.points([np.arange(fw.shape[0]) for fw in points.windows])
    # a point without an error cannot be weighed: left out (its rate set to nan)
    rate = np.where(np.isfinite(var) & (var > 0), p[:, 1], np.nan)
    point = fl.fit_flow_collapse(points.Ls, p[:, 0], rate, var, sc0, nu.value, w)
    # the points of the estimate in every replicate (as beta near Sigma_c): the rest get no rate
    rate = np.where(fl.flow_curve_mask(points.Ls, p[:, 0], np.nan_to_num(rate), sc0, w), rate, np.nan)

    def stat(idx, nu_r, *sc):
        q = points.points(idx)
        return fl.fit_flow_collapse(points.Ls, q[:, 0], np.where(np.isfinite(rate), q[:, 1], np.nan), var,
                                    sc[0] if sc else sc0, nu_r, Window(), start=(point["beta"],))["beta"]

    Ls = sorted({int(v) for v in points.Ls})
    e = resampler.run("beta", stat, points.groups, paired=[nu] + paired_sc,
                      method=f"collapse gamma_dot L^(beta/nu) vs (Sigma - Sigma_c) L^(1/nu), nu = {nu.value:.4g} "
                             f"[{nu.lo:.4g}, {nu.hi:.4g}] from the extremal fit and Sigma_c {how}, "
                             f"min chi2/pt = {point['quality']:.3g}",
                      window={"Sigma-Sigma_c": [w.lo, w.hi]},
                      source=f"flow L={','.join(map(str, Ls))}, {point['n_points']} points")
    q = point["quality"]
    e.apply_scale_factor("chi2/pt", q)
    moved = {}
    ends = [(f"nu lo = {nu.lo:.4g}", nu.lo, sc0), (f"nu hi = {nu.hi:.4g}", nu.hi, sc0)]
    if paired_sc:
        ends += [(f"Sigma_c lo = {sigma_c.lo:.5g}", nu.value, sigma_c.lo),
                 (f"Sigma_c hi = {sigma_c.hi:.5g}", nu.value, sigma_c.hi)]
    for k, nu_v, sc_v in ends:
        try:
            moved[k] = fl.fit_flow_collapse(points.Ls, p[:, 0], rate, var, sc_v, nu_v, w)["beta"]
        except AnalysisError as exc:
            moved[k] = f"no fit ({exc})"
    e.extra.update({"from": "flow collapse", "quality": q, "window_rule": rule, "nu": nu.value, "sigma_c": sc0, "sigma_c_from": how,
                    "n_points": point["n_points"], "window_moved": moved,
                    "stopped_points": points.stopped(fl.flow_curve_mask(points.Ls, p[:, 0], rate, sc0, w), p[:, 0])})
    why = flow_collapse_verdict(e, points.Ls, p[:, 0], rate, var, sc0, nu.value, w)
    if why:
        raise Refused(f"the flow-curve collapse gives beta = {e.value:.4g}: {why}", shown=[e])
    if q > opt.max_collapse_chi2:
        raise Refused(f"the flow-curve collapse gives beta = {e.value:.4g} at chi2 per overlapping point {q:.3g} > "
                      f"{opt.max_collapse_chi2:g} (--max-collapse-chi2): the curves do not collapse with nu = "
                      f"{nu.value:.4g} and Sigma_c = {sc0:.4g}; narrow --window flowcollapse=:HI (the curve bends "
                      f"far from Sigma_c) or drop the smallest L", shown=[e])
    return e


def flow_collapse_verdict(e: Estimate, Ls, sigma, rate, var_log_rate, sigma_c: float, nu: float,
                          window: Window) -> str | None:
    """The systematic-interval rule for the flow-curve collapse row ``e``: the interval stated in ``e``; the
    refusal reason, or None when the rule accepts."""
    sysm = fsys.collapse_systematic(Ls, sigma, rate, var_log_rate, sigma_c, nu, window, e.value, noise(e))
    widen_to_systematic(e, sysm)
    return None if sysm.accepted else f"systematic-interval rule: {sysm.reason}"


def hb_unrounded(points: FlowPoints, sigma_c, sc0: float, paired: list, nu: Estimate, window: Window,
                 resampler: Resampler, how: str) -> Estimate:
    """beta from HB near Sigma_c on the points with (Sigma - Sigma_c) L^(1/nu) >= ``X_BOUND``
    (``flow_systematics.unrounded_fit``), bootstrapped over every flow file (Sigma_c replicate by replicate
    when fitted), with the systematic interval."""
    err = points.log_rate_errors(resampler)
    p = points.points([np.arange(fw.shape[0]) for fw in points.windows])
    Ls = np.asarray(points.Ls, float)
    point = fsys.unrounded_fit(Ls, p[:, 0], p[:, 1], sc0, nu.value, window, err)
    used = point["mask"]

    def stat(idx, *sc):
        q = points.points(idx)[used]
        return fl.fit_hb_near(q[:, 0], q[:, 1], sc[0] if sc else sc0, Window())["beta"]

    e = resampler.run("beta", stat, points.groups, paired=paired,
                      method=f"Herschel-Bulkley Sigma = Sigma_c + A gamma_dot^(1/beta) on the points with "
                             f"(Sigma - Sigma_c) L^(1/nu) >= {point['x_bound']:g} ({point['mode']}); Sigma_c {how}",
                      window={"Sigma-Sigma_c": [window.lo, window.hi], "points used": point["used"]},
                      source=f"flow L={','.join(str(L) for L in point['sizes'])}, {point['n']} of "
                             f"{len(points.keys)} points")
    sysm = fsys.hb_systematic(Ls, p[:, 0], p[:, 1], sc0, nu.value, window, point, noise(e), err)
    widen_to_systematic(e, sysm)
    e.extra.update({"from": "HB near Sigma_c, unrounded", "A": point["A"], "A_sigma": point["A_sigma"],
                    "sigma_c": sc0, "n": point["n"], "used": point["used"], "x_bound": point["x_bound"],
                    "x_min": point["x_min"], "mode": point["mode"], "why": point["why"],
                    "beta_per_L": point["per_L"], "sigma_c_from": how})
    if not sysm.accepted:
        e.mark_refused(f"systematic-interval rule: {sysm.reason}")
    return e


def add_flow(rep: Report, files: list[dict], sizes: ExtremalSizes | None, opt: Options, resampler: Resampler,
          exps: Exponents) -> list[Estimate]:
    """beta at the largest L; the flow-curve points of every file (returned: they close the table)."""
    files = flow_files(rep, files, opt, exps)
    if not files:
        return []
    stops = {label(r): stops_and_kicks(r) for r in files}
    pts = [(label(r), r["scene"].lattice.L, need(r, "flow_windows", "the flow curve")) for r in files]
    # the largest L with a curve (2 points or more): a lone point at a larger L (a run at Sigma_c, above the
    # extrapolated Sigma_c by less than its error) makes no curve
    per_L = {L: sum(1 for p in pts if p[1] == L) for L in {p[1] for p in pts}}
    Lmax = max((L for L, n in per_L.items() if n >= 2), default=max(per_L))
    use = [p for p in pts if p[1] == Lmax]
    if opt.sigma_c is not None:
        mode = "given"
    elif exps.sigma_c is not None:
        mode = "extremal"
    else:
        mode = "free"
    window = _hb_window(opt.window("flow"), exps.sigma_c if opt.sigma_c is None else None, None)[0]
    fit_window = None
    if mode != "free":
        # the points inside the window at the point estimate of Sigma_c, in every replicate (as beta near
        # Sigma_c: a replicate's Sigma_c must not move points next to it in and out)
        sc = opt.sigma_c if mode == "given" else exps.sigma_c.value
        inside = fl.flow_curve_mask(np.zeros(len(use)), np.array([sigma_and_rate(fw, np.arange(fw.shape[0]))[0]
                                                                  for _, _, fw in use]), np.ones(len(use)), sc,
                                    window)
        use = [p for p, keep in zip(use, inside) if keep] or use
        fit_window = Window()
    curve = FlowCurve(windows=[fw for _, _, fw in use], keys=[k for k, _, _ in use], L=Lmax, sigma_c_mode=mode,
                      sigma_c_given=opt.sigma_c, extremal=sizes, window=window, fit_window=fit_window)
    beta = attempt(rep, "beta", partial(beta_of_flow, curve, exps.sigma_c, resampler))
    if beta:
        exps.beta = beta
        rep.rows.append(beta)
    _beta_near(rep, pts, stops, opt, resampler, exps)
    allp, flow_rows = [], []
    for k, L, fw in sorted(pts, key=lambda p: (p[1], p[0])):
        try:
            s_, g_ = sigma_and_rate(fw, np.arange(fw.shape[0]))
            allp.append((L, s_, g_))
            flow_rows.extend(flow_point(k, L, fw, resampler, stops[k]))
        except AnalysisError as exc:
            rep.errors.append(f"flow point of {k}: {exc}")
    rep.data["flow"] = np.array(allp, float).reshape(-1, 3)
    rep.data["flow_rows"] = flow_rows
    return flow_rows


def _beta_near(rep: Report, pts: list, stops: dict, opt: Options, resampler: Resampler, exps: Exponents) -> None:
    """beta near Sigma_c (the paper's row) and from the flow-curve collapse, over every size."""
    points = FlowPoints(windows=[fw for _, _, fw in pts], keys=[k for k, _, _ in pts],
                        Ls=np.array([L for _, L, _ in pts], float), stops=[stops[k] for k, _, _ in pts])
    sigma_c = opt.sigma_c if opt.sigma_c is not None else exps.sigma_c
    if sigma_c is None:
        rep.skipped.append("beta near Sigma_c and the flow-curve collapse: no Sigma_c (give extremal files or "
                           "--sigma-c)")
        return
    near = attempt(rep, "beta near Sigma_c", partial(beta_near_sigma_c, points, sigma_c, opt, resampler, exps.nu))
    if near:
        rep.rows.append(near)
        exps.beta_near = near
        x = near.extra.get("x_min")
        if x is not None and x < ROUNDING_X:
            rep.warnings.append(f"beta near Sigma_c: its window reaches (Sigma - Sigma_c) L^(1/nu) = {x:.3g} (< "
                                f"{ROUNDING_X:g}), where a finite system's flow curve is rounded off and "
                                f"Herschel-Bulkley does not hold: raise the lower end (--window flownear=LO:) or "
                                f"compare with the flow-curve collapse, which describes the rounding")
    _warn_stopped(rep, near, "beta near Sigma_c", near.extra.get("n") if near else 0,
                  "Herschel-Bulkley assumes steady flow: where a point is intermittent because of the system's "
                  "size ((Sigma - Sigma_c) L^(1/nu) of order 1, the rounding warning), the flow-curve collapse "
                  "describes it")
    if exps.nu is not None:  # HB on the points the size does not round off (beside the collapse, the row)
        w_near, _ = _hb_window(opt.window("flownear"), sigma_c, fl.NEAR_HI)
        paired, sc0, how = _sigma_c_input(sigma_c)
        hb = attempt(rep, "beta near Sigma_c on unrounded points",
                     partial(hb_unrounded, points, sigma_c, sc0, paired, exps.nu, w_near, resampler, how))
        if hb:
            rep.rows.append(hb)
    if exps.nu is None:
        rep.skipped.append("flow-curve collapse: no nu (it takes nu from the extremal files)")
        return
    shown: list = []
    c = attempt(rep, "flow-curve collapse", partial(flow_collapse, points, exps.nu, sigma_c, opt, resampler), shown)
    ce = c or (shown[0] if shown else None)
    _warn_stopped(rep, ce, "beta [flow collapse]", ce.extra.get("n_points") if ce else 0,
                  "kept: where a finite system stops, its kicked flow is carried by system-spanning avalanches "
                  "and gamma_dot L^(beta/nu) stays finite, as the collapse assumes (docs/analysis.md, Flow "
                  "points near Sigma_c)")
    if c:
        rep.rows.append(c)
        exps.beta_collapse = c
    # the row of beta is the flow collapse (docs/analysis.md, "The row of beta"), refused ones shown
    rep.paper["beta"] = ce


def _warn_stopped(rep: Report, e: Estimate | None, what: str, n_used, consequence: str) -> None:
    """A warning naming the points a flow fit used whose realisations stopped (``extra["stopped_points"]``):
    the first three with their stops and kicks, the others by file."""
    names = e.extra.get("stopped_points") if e is not None else None
    if names:
        shown = "; ".join(names[:3]) + ("; also " + ", ".join(n.split(" (L=")[0] for n in names[3:])
                                        if len(names) > 3 else "")
        rep.warnings.append(f"{what}: {len(names)} of its {n_used} points stopped in their recorded part and were "
                            f"kicked on (no time passes at rest: gamma_dot is the rate of the intermittent flow): "
                            f"{shown}; {consequence}")
