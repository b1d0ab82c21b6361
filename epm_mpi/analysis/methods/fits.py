"""Power-law exponents: theta from P(x), tau from rho(S), theta from <DeltaSigma>(L).

Plain-array point estimators (``fit_*``) and their bootstrapped versions
(``*_estimate``), which take per-realisation arrays, a :class:`Resampler` and
a file key. All fits are maximum likelihood on the data inside an explicit
window; see docs/analysis.md for the estimators and their biases.

Choices:

* tau from raw samples (``aval_S`` recorded): continuous power law truncated
  to [S_min, S_max], maximum likelihood with the ``powerlaw`` package
  (``powerlaw.Power_Law(xmin, xmax, force_numerical_fit=True)``). We do *not*
  use ``powerlaw.Fit(..., xmax=...)``: in powerlaw 2.0 it falls back to the
  untruncated analytic estimator whenever its first guess lies in (1.5, 3],
  which ignores S_max and is biased (we measured tau = 1.54 for a true 1.25
  truncated at S_max = 100).
* tau from histograms only (``S_counts``): the same truncated power law, with
  the multinomial likelihood of the bin counts (bin masses integrated
  exactly), so the log binning introduces no bias.
* theta from P(x): multinomial likelihood of the x-histogram bins inside the
  window, either P(x) ∝ x^theta or P(x) ∝ P0/c + x^theta (a finite lattice
  levels P(x) off below x ~ N^(-1/(1+theta))).
"""
from __future__ import annotations

import math
import warnings

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from ...observables import SIGNAL_FIELDS
from ..common import AnalysisError, Window, bins_in_window
from .bootstrap import Estimate, Resampler

#: non-empty bins the line through log P(x) needs
LINE_MIN_BINS = 4
MIN_SAMPLES = 20      # samples (or counts) inside a window below which no exponent is fitted
_I_N = SIGNAL_FIELDS.index("n")
_I_INC = SIGNAL_FIELDS.index("increment")


# --- helpers ----------------------------------------------------------------------------------

def _pow_mass(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    """Integral of x^(u-1) over [a, b] (u = exponent + 1)."""
    if abs(u) < 1e-9:
        return np.log(b / a)
    return (b ** u - a ** u) / u


def _window_counts(counts: np.ndarray, edges: np.ndarray, window: Window, what: str):
    counts = np.asarray(counts, dtype=float)
    if counts.shape[-1] != edges.size + 1:
        raise AnalysisError(f"{what}: histogram has {counts.shape[-1]} entries, expected {edges.size + 1} "
                            f"(bins of the edges plus underflow and overflow)")
    total = counts.sum()
    if total <= 0:
        raise AnalysisError(f"{what}: the histogram is empty")
    k0, k1 = bins_in_window(edges, window)
    c = counts[1 + k0:1 + k1]
    if c.sum() < MIN_SAMPLES:
        raise AnalysisError(f"{what}: only {int(c.sum())} counts inside the fit window "
                            f"[{edges[k0]:.3g}, {edges[k1]:.3g}] (need {MIN_SAMPLES}); "
                            f"the window is outside the data or the statistics are too poor")
    if np.count_nonzero(c) < 2:
        raise AnalysisError(f"{what}: fewer than 2 non-empty bins inside the fit window "
                            f"[{edges[k0]:.3g}, {edges[k1]:.3g}]")
    return c, edges[k0:k1 + 1], total


def _nll(c: np.ndarray, m: np.ndarray) -> float:
    m = np.maximum(m, 1e-300)
    return float(-np.sum(c * np.log(m / m.sum())))


# --- theta from P(x) -------------------------------------------------------------------------

def fit_px_power(counts: np.ndarray, edges: np.ndarray, window: Window) -> dict:
    """theta of P(x) ∝ x^theta from binned counts (ML over the bins wholly inside ``window``).

    ``counts`` is one histogram with underflow and overflow entries (len(edges)+1)."""
    c, e, total = _window_counts(counts, edges, window, "theta from P(x)")
    a, b = e[:-1], e[1:]
    res = minimize_scalar(lambda t: _nll(c, _pow_mass(a, b, t + 1)), bounds=(-0.95, 6.0), method="bounded",
                          options={"xatol": 1e-7})
    theta = float(res.x)
    m = _pow_mass(a, b, theta + 1)
    return {"theta": theta, "window": [float(e[0]), float(e[-1])], "n": float(c.sum()),
            "c": float(c.sum() / total / m.sum()), "P0": 0.0, "nll": float(res.fun)}


def fit_px_offset(counts: np.ndarray, edges: np.ndarray, window: Window, start: tuple | None = None) -> dict:
    """theta of P(x) ∝ P0 + c x^theta from binned counts (ML, P0 >= 0).

    ``start`` = (theta, log(P0/(c x_max^theta))) starts one local search there
    (bootstrap replicates); otherwise three starting points are tried."""
    c, e, total = _window_counts(counts, edges, window, "theta from P(x)")
    if c.size < 4:
        raise AnalysisError(f"theta from P(x) with a plateau: {c.size} bins in the window "
                            f"[{e[0]:.3g}, {e[-1]:.3g}], need at least 4 for 3 parameters")
    a, b = e[:-1], e[1:]
    B = e[-1]

    def masses(p):
        t, s = p
        return math.exp(s) * B ** t * (b - a) + _pow_mass(a, b, t + 1)

    def f(p):
        return _nll(c, masses(p))

    if start is None:
        t0 = fit_px_power(np.concatenate([[0], c, [0]]), e, Window())["theta"]
        starts = ((t0, -6.0), (t0 + 0.5, -1.0), (1.0, 0.0))
    else:
        starts = (start,)
    best = None
    for st in starts:
        r = minimize(f, np.array(st, float), method="Nelder-Mead", bounds=[(-0.95, 6.0), (-30.0, 10.0)],
                     options={"xatol": 1e-6, "fatol": 1e-9, "maxiter": 4000})
        if best is None or r.fun < best.fun:
            best = r
    theta, s = map(float, best.x)
    m = masses(best.x)
    scale = c.sum() / total / m.sum()
    return {"theta": theta, "window": [float(e[0]), float(e[-1])], "n": float(c.sum()),
            "c": float(scale), "P0": float(scale * math.exp(s) * B ** theta), "nll": float(best.fun),
            "start": (theta, s)}


def px_density_model(fit: dict, x: np.ndarray) -> np.ndarray:
    """The fitted P(x) (normalised over all x) from a ``fit_px_*`` result."""
    return fit["P0"] + fit["c"] * np.asarray(x, float) ** fit["theta"]


def theta_px_estimate(counts: np.ndarray, edges: np.ndarray, window: Window, resampler: Resampler,
                      key: str, form: str = "power", source: str = "") -> Estimate:
    """theta from per-realisation P(x) histograms ``counts`` (n_real, len(edges)+1), bootstrapped."""
    counts = np.asarray(counts, dtype=float)
    if counts.ndim != 2:
        raise AnalysisError(f"theta from P(x): expected per-realisation histograms (n_real, bins), "
                            f"got shape {counts.shape}")
    fitter = {"power": fit_px_power, "offset": fit_px_offset}.get(form)
    if fitter is None:
        raise AnalysisError(f"theta from P(x): form {form!r} is not one of power, offset")
    point = fitter(counts.sum(axis=0), edges, window)
    use = Window(*point["window"])
    kw = {"start": point["start"]} if form == "offset" else {}
    est = resampler.run("theta", lambda idx: fitter(counts[idx[0]].sum(axis=0), edges, use, **kw)["theta"],
                        [(key, counts.shape[0])],
                        method=("ML on P(x) bins, P ∝ x^theta" if form == "power"
                                else "ML on P(x) bins, P = P0 + c x^theta"),
                        window={"x": point["window"]}, source=source)
    est.extra.update({k: point[k] for k in ("c", "P0", "n")})
    est.extra["form"] = form
    return est


# --- tau from rho(S) -------------------------------------------------------------------------

def _check_sample_window(x: np.ndarray, s_min: float, s_max: float, what: str) -> np.ndarray:
    if not (math.isfinite(s_min) and math.isfinite(s_max) and 0 < s_min < s_max):
        raise AnalysisError(f"{what}: window [S_min, S_max] = [{s_min:g}, {s_max:g}] must have 0 < S_min < S_max")
    if x.size == 0:
        raise AnalysisError(f"{what}: no samples")
    inside = x[(x >= s_min) & (x <= s_max)]
    if inside.size < MIN_SAMPLES:
        raise AnalysisError(f"{what}: {inside.size} samples inside [S_min, S_max] = [{s_min:g}, {s_max:g}] "
                            f"(need {MIN_SAMPLES}); the data span [{x.min():.3g}, {x.max():.3g}]")
    return inside


def fit_tau_samples(samples: np.ndarray, s_min: float, s_max: float) -> float:
    """tau of rho(S) ∝ S^-tau on [s_min, s_max] by ML on raw samples (``powerlaw`` package)."""
    import powerlaw

    x = _check_sample_window(np.asarray(samples, dtype=float), s_min, s_max, "tau from samples")
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        p = powerlaw.Power_Law(xmin=float(s_min), xmax=float(s_max), data=x, discrete=False,
                               force_numerical_fit=True, verbose=False)
    tau = float(p.alpha)
    if not math.isfinite(tau):
        raise AnalysisError("tau from samples: the likelihood maximisation did not converge")
    return tau


def fit_tau_binned(counts: np.ndarray, edges: np.ndarray, window: Window) -> dict:
    """tau of rho(S) ∝ S^-tau by multinomial ML on the histogram bins wholly inside ``window``."""
    c, e, _ = _window_counts(counts, edges, window, "tau from the S histogram")
    a, b = e[:-1], e[1:]
    res = minimize_scalar(lambda t: _nll(c, _pow_mass(a, b, 1 - t)), bounds=(0.0, 5.0), method="bounded",
                          options={"xatol": 1e-7})
    return {"tau": float(res.x), "window": [float(e[0]), float(e[-1])], "n": float(c.sum())}


def tau_mle_from_stats(n: float, sum_log: float, s_min: float, s_max: float) -> float:
    """The same truncated-power-law MLE from its sufficient statistics (count, sum of log S in the window)."""
    if n < MIN_SAMPLES:
        raise AnalysisError(f"tau: {int(n)} samples inside [{s_min:g}, {s_max:g}] (need {MIN_SAMPLES})")
    la, lb = math.log(s_min), math.log(s_max)
    mean_log = sum_log / n

    def nll(t):
        u = 1.0 - t
        if abs(u) < 1e-9:
            norm = lb - la
        else:  # log of (s_max^u - s_min^u) / u, computed stably
            hi, lo = max(u * lb, u * la), min(u * lb, u * la)
            norm = hi + math.log1p(-math.exp(lo - hi)) - math.log(abs(u))
        return norm + t * mean_log

    return float(minimize_scalar(nll, bounds=(0.0, 5.0), method="bounded", options={"xatol": 1e-9}).x)


def tau_samples_estimate(samples: list[np.ndarray], window: Window, resampler: Resampler, key: str,
                         source: str = "", name: str = "tau") -> Estimate:
    """tau from raw per-realisation samples (list of arrays), bootstrapped over realisations.

    The point estimate is the ``powerlaw`` fit of all samples. Replicates use the
    identical likelihood through its sufficient statistics (per realisation: number
    of samples and sum of log S in the window), so a replicate costs microseconds
    however many avalanches were recorded; the two are checked to agree on the full
    sample."""
    if window.lo is None or window.hi is None:
        raise AnalysisError(f"{name}: the ML window needs explicit S_min and S_max, got {window}")
    a, b = window.lo, window.hi
    arrs = [np.asarray(s, dtype=float) for s in samples]
    tau = fit_tau_samples(np.concatenate(arrs) if arrs else np.zeros(0), a, b)
    stats = np.array([[np.count_nonzero(m := (x >= a) & (x <= b)), np.log(x[m]).sum()] for x in arrs]).reshape(-1, 2)
    own = tau_mle_from_stats(*stats.sum(axis=0), a, b)
    if abs(own - tau) > 1e-3 * max(1.0, abs(tau)):
        raise AnalysisError(f"{name}: the powerlaw fit ({tau:.6g}) and the sufficient-statistic likelihood "
                            f"({own:.6g}) disagree; the likelihood maximisation did not converge")

    def stat(idx):
        if idx[0] is None or len(idx[0]) == len(arrs) and np.array_equal(idx[0], np.arange(len(arrs))):
            return tau
        return tau_mle_from_stats(*stats[idx[0]].sum(axis=0), a, b)
    return resampler.run(name, stat, [(key, len(arrs))],
                         method="ML, truncated continuous power law (powerlaw package)",
                         window={"S": [a, b]}, source=source)


def tau_binned_estimate(counts: np.ndarray, edges: np.ndarray, window: Window, resampler: Resampler,
                        key: str, source: str = "", name: str = "tau") -> Estimate:
    """tau from per-realisation histograms (n_real, len(edges)+1), bootstrapped over realisations."""
    counts = np.asarray(counts, dtype=float)
    point = fit_tau_binned(counts.sum(axis=0), edges, window)
    use = Window(*point["window"])
    return resampler.run(name, lambda idx: fit_tau_binned(counts[idx[0]].sum(axis=0), edges, use)["tau"],
                         [(key, counts.shape[0])], method="ML, truncated power law on histogram bins",
                         window={"S": point["window"]}, source=source)


# --- theta from <DeltaSigma>(L) --------------------------------------------------------------

def fit_loglog(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope and intercept of log y against log x."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if np.unique(x).size < 2:
        raise AnalysisError(f"a fit against L needs at least 2 distinct sizes, got L = {sorted(set(x.tolist()))}")
    if np.any(x <= 0) or np.any(~np.isfinite(y)) or np.any(y <= 0):
        raise AnalysisError(f"log-log fit: values must be finite and positive, got {y.tolist()}")
    slope, icpt = np.polyfit(np.log(x), np.log(y), 1)
    return float(slope), float(icpt)


def line_chi2_dof(x, y, sy) -> float:
    """chi^2 per degree of freedom of the unweighted least-squares line y(x), with errors ``sy`` on y.

    nan when there is no degree of freedom (fewer than 3 points) or an error is not positive."""
    x, y, sy = (np.asarray(v, float) for v in (x, y, sy))
    if x.size < 3 or np.any(~np.isfinite(sy)) or np.any(sy <= 0):
        return math.nan
    coef = np.polyfit(x, y, 1)
    return float(np.sum(((y - np.polyval(coef, x)) / sy) ** 2) / (x.size - 2))


def fit_theta_increment(Ls: np.ndarray, mean_increment: np.ndarray, d: int) -> float:
    """theta from <DeltaSigma>(L) ~ L^(-d/(1+theta))."""
    slope, _ = fit_loglog(Ls, mean_increment)
    if slope >= 0:
        raise AnalysisError(f"theta from <DeltaSigma>(L): <DeltaSigma> does not decrease with L (slope {slope:.3g})")
    return -d / slope - 1.0


def increment_sums(signal_blocks: np.ndarray) -> np.ndarray:
    """(n_real, 2): [sum of stress increments, number of avalanches] per realisation."""
    sb = np.asarray(signal_blocks, float)
    return np.stack([sb[:, :, _I_INC].sum(axis=1), sb[:, :, _I_N].sum(axis=1)], axis=1)


def theta_increment_estimate(Ls: list[int], sums: list[np.ndarray], d: int, resampler: Resampler,
                             keys: list[str]) -> Estimate:
    """theta from the mean stress increments of extremal files (``sums`` from :func:`increment_sums`)."""
    Ls = np.asarray(Ls, float)

    def means(idx):
        out = []
        for s, i in zip(sums, idx):
            tot = s[i].sum(axis=0)
            if tot[1] <= 0:
                raise AnalysisError("no avalanches in a resample")
            out.append(tot[0] / tot[1])
        return np.array(out)

    m = means([np.arange(len(s)) for s in sums])
    est = resampler.run("theta", lambda idx: fit_theta_increment(Ls, means(idx), d),
                        list(zip(keys, [len(s) for s in sums])),
                        method="<DeltaSigma>(L) ~ L^(-d/(1+theta)), log-log least squares",
                        window={"L": [float(Ls.min()), float(Ls.max())]},
                        source="extremal, L = " + ",".join(str(int(v)) for v in Ls))
    est.extra.update({"L": Ls, "mean_increment": m})
    return est


def fit_nu_sigma_c(Ls, sigma_mean, sigma_std) -> dict:
    """nu and Sigma_c from the extremal stress signal: nu from deltaSigma(L) ~ L^(-1/nu); Sigma_c as the
    intercept of <Sigma>(L) against deltaSigma(L)."""
    Ls, m, s = (np.asarray(v, float) for v in (Ls, sigma_mean, sigma_std))
    slope, icpt = fit_loglog(Ls, s)
    if slope >= 0:
        raise AnalysisError(f"nu: deltaSigma(L) does not decrease with L (log-log slope {slope:.3g})")
    b, a = np.polyfit(s, m, 1)
    return {"nu": -1.0 / slope, "sigma_c": float(a), "k": float(b), "amp": math.exp(icpt)}


def fit_px_loglog(counts: np.ndarray, edges: np.ndarray, window: Window) -> dict:
    """Weighted LSQ of log P(x) on log x over the non-empty bins wholly inside ``window``.

    ``counts``: one histogram with underflow and overflow (len(edges)+1). Returns theta, its standard
    error, the intercept (log of the prefactor), chi2/dof, the bins used and the window."""
    c, e, total = _window_counts(counts, edges, window, "theta from log P(x) against log x")
    a, b = e[:-1], e[1:]
    keep = c > 0
    if keep.sum() < LINE_MIN_BINS:
        raise AnalysisError(f"theta from log P(x) against log x: {int(keep.sum())} non-empty bins in "
                            f"[{e[0]:.3g}, {e[-1]:.3g}], need {LINE_MIN_BINS}")
    x = np.log(np.sqrt(a * b))[keep]
    y = np.log(c[keep] / (total * (b - a)[keep]))
    w = c[keep]                               # 1 / var(log density) = count (Poisson)
    W, Wx, Wy = w.sum(), (w * x).sum(), (w * y).sum()
    Wxx, Wxy = (w * x * x).sum(), (w * x * y).sum()
    det = W * Wxx - Wx * Wx
    slope = (W * Wxy - Wx * Wy) / det
    icpt = (Wxx * Wy - Wx * Wxy) / det
    se = math.sqrt(W / det)
    dof = int(keep.sum()) - 2
    chi2 = float((w * (y - icpt - slope * x) ** 2).sum())
    return {"theta": float(slope), "se": se, "intercept": float(icpt), "chi2_dof": chi2 / dof if dof > 0 else math.nan,
            "bins": int(keep.sum()), "window": [float(e[0]), float(e[-1])], "n": float(c.sum())}
