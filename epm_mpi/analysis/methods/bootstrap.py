"""Bootstrap over independent realisations.

Every file (one L, one protocol) holds ``n`` independent realisations. A
bootstrap replicate draws, for every file an estimator uses, ``n`` of its
realisations with replacement (a stratified bootstrap: each file keeps its
size), and recomputes the whole estimate, fit and all, from the resampled
sums. The interval is the percentile interval of the replicates at the
requested confidence level.

A single :class:`Resampler` holds the resample indices of every file, keyed
by the file's label: replicate ``r`` is one resample of the *whole data set*,
shared by all estimators. Derived quantities (scaling-relation predictions
from theta, d_f and z) are therefore computed replicate by replicate and keep
the correlations between estimates that use the same files.
"""
from __future__ import annotations

import hashlib
import math
import warnings
import zlib
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from ..common import MIN_REALISATIONS, AnalysisError, check_realisations

#: Exceptions that make one replicate fail (the replicate is dropped and counted) rather than the estimate.
_REPLICATE_ERRORS = (AnalysisError, ValueError, ArithmeticError, RuntimeError, np.linalg.LinAlgError)


@dataclass
class Estimate:
    """One number of the table: value, bootstrap interval, and how it was obtained."""

    name: str                 # e.g. "tau", "theta", "d_f"
    value: float
    lo: float
    hi: float
    confidence: float
    n_resamples: int
    n_failed: int = 0
    method: str = ""
    window: dict = field(default_factory=dict)   # {"S": [lo, hi]} etc.: the window actually used
    source: str = ""          # which files / sizes
    n_real: str = ""          # realisations used, e.g. "8" or "4,4,4"
    extra: dict = field(default_factory=dict)    # auxiliary fitted parameters (for plots / JSON)
    replicates: np.ndarray | None = field(default=None, repr=False)
    gof: dict = field(default_factory=dict)      # goodness of fit and the scale factor applied (see below)

    def apply_scale_factor(self, statistic: str, chi2: float | None) -> None:
        """Record the goodness of fit ``chi2`` (per degree of freedom, or per point: ``statistic`` says which)
        and, when it exceeds 1, widen the interval about the value by S = sqrt(chi2), as the PDG scale
        factor does: the bootstrap only sees the statistical scatter of the points, a fit that misses them by
        more than that scatter is uncertain by more. The replicates are widened alike, so the predictions
        derived from them inherit the widening. ``chi2`` None or nan: the fit has no degree of freedom left
        to test (e.g. a line through 2 sizes); recorded as untested, nothing widened."""
        c = None if chi2 is None or not math.isfinite(chi2) else float(chi2)
        s = math.sqrt(c) if c is not None and c > 1 else 1.0
        self.gof = {"statistic": statistic, "value": c, "scale": s, "ci_unscaled": [self.lo, self.hi]}
        if s > 1:
            v = self.value
            self.lo, self.hi = v - s * (v - self.lo), v + s * (self.hi - v)
            if self.replicates is not None:
                self.replicates = v + s * (self.replicates - v)

    def mark_refused(self, reason: str) -> None:
        """Keep the estimate in the table but flag it: its ``from`` gains "(refused)" (so every table that
        prints the row says so) and ``extra['refused']`` says why. A refused estimate is never an input of
        another estimate (``Report.get`` skips it)."""
        self.extra["refused"] = reason
        base = self.extra.get("from")
        self.extra["from"] = f"{base} (refused)" if base else "refused"

    @property
    def refused(self) -> bool:
        return bool(self.extra.get("refused"))

    @property
    def err(self) -> float:
        """Half-width of the interval (a symmetric summary for the text table)."""
        return 0.5 * (self.hi - self.lo)

    def to_dict(self) -> dict:
        return {"name": self.name, "value": _num(self.value), "ci": [_num(self.lo), _num(self.hi)],
                "confidence": self.confidence, "n_resamples": self.n_resamples, "n_failed": self.n_failed,
                "method": self.method, "window": self.window, "source": self.source, "n_real": self.n_real,
                "gof": _jsonable(self.gof), "extra": {k: _jsonable(v) for k, v in self.extra.items()}}


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return [_jsonable(x) for x in v.tolist()]
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (float, np.floating)):
        return _num(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    return v


class Resampler:
    """Resample indices of realisations, per file, shared by all estimators.

    ``n_resamples`` replicates at ``confidence`` (e.g. 0.95); ``seed`` makes them
    reproducible. Indices for a file depend only on (seed, file identity, n): the identity is what
    :meth:`identify` registered for the file's key (its scene and realisation indices, so the same
    ensemble gets the same resamples wherever the file lies and whether it was run whole or merged
    from chunks), else the key itself (results built in memory)."""

    def __init__(self, n_resamples: int = 500, confidence: float = 0.95, seed: int = 0,
                 min_realisations: int = MIN_REALISATIONS, max_failed: float = 0.2,
                 small_sample: bool = False):
        if int(n_resamples) < 10:
            raise AnalysisError(f"n_resamples = {n_resamples}: need at least 10 bootstrap replicates")
        if not 0 < confidence < 1:
            raise AnalysisError(f"confidence = {confidence}: a confidence level must lie in (0, 1)")
        self.n_resamples = int(n_resamples)
        self.confidence = float(confidence)
        self.seed = int(seed)
        self.min_realisations = int(min_realisations)
        self.max_failed = float(max_failed)
        self.small_sample = bool(small_sample)
        self._cache: dict = {}
        self._identity: dict[str, str] = {}

    def identify(self, key: str, scene_toml: str | None, indices) -> None:
        """Resample the file known as ``key`` (its path) by its content: scene and realisation indices."""
        if scene_toml is None or indices is None:
            return
        h = hashlib.sha1(scene_toml.encode())
        h.update(np.asarray(indices, np.int64).tobytes())
        self._identity[str(key)] = "ensemble:" + h.hexdigest()

    def widening(self, n: int) -> float:
        """Factor applied to both arms of the interval when ``small_sample`` is set.

        sqrt(n/(n-1)) (the bootstrap variance is biased low by (n-1)/n) times the
        ratio of the Student-t quantile with n-1 degrees of freedom to the normal
        one, n being the smallest number of realisations of the files used. The
        percentile interval of a bootstrap over n realisations undercovers
        (measured for tau: 95% intervals cover 78% at n = 4, 91% at n = 8, 97%
        at n = 32); widened, 90% and 94% at n = 4 and 8."""
        if not self.small_sample or n < 2:
            return 1.0
        from scipy.stats import norm, t
        q = 1 - (1 - self.confidence) / 2
        return math.sqrt(n / (n - 1)) * float(t.ppf(q, n - 1) / norm.ppf(q))

    def indices(self, key: str, n: int) -> np.ndarray:
        """(n_resamples, n) realisation indices for file ``key`` with ``n`` realisations."""
        ck = (key, n)
        if ck not in self._cache:
            ident = self._identity.get(str(key), str(key))
            rng = np.random.default_rng([self.seed, zlib.crc32(ident.encode()), n])
            self._cache[ck] = rng.integers(0, n, size=(self.n_resamples, n))
        return self._cache[ck]

    def interval(self, reps: np.ndarray) -> tuple[float, float]:
        a = (1 - self.confidence) / 2
        return float(np.quantile(reps, a)), float(np.quantile(reps, 1 - a))

    def run(self, name: str, stat: Callable[..., float | Sequence[float]],
            groups: Sequence[tuple[str, int]], paired: Sequence[Estimate] = (), **info) -> Estimate | list[Estimate]:
        """Bootstrap ``stat(list_of_index_arrays)`` over ``groups`` = [(file key, n_real), ...].

        ``stat`` returns one number, or a tuple of numbers when ``name`` is a
        tuple of names (several estimates from one fit, sharing replicates).
        ``paired``: estimates this one takes as inputs (e.g. tau fixed in a collapse, nu and Sigma_c in
        the flow-curve collapse); ``stat`` is then called as ``stat(idx, *values)`` with their values for
        the point estimate and their replicate r in replicate r. Replicate r of every estimate is one
        resample of the whole data set, so this carries the inputs' uncertainty (and their widening, see
        ``apply_scale_factor``) into the output, with the correlations of shared files kept.
        Replicates whose fit fails (or whose paired input failed) are dropped and counted; more than
        ``max_failed`` of them failing raises AnalysisError."""
        if not groups:
            raise AnalysisError(f"{name}: no data")
        for key, n in groups:
            check_realisations(n, f"{name} from {key}", self.min_realisations)
        for p in paired:
            if p.replicates is None or len(p.replicates) != self.n_resamples:
                raise AnalysisError(f"{name}: the input {p.name} has no replicates of this resampler")
        names = (name,) if isinstance(name, str) else tuple(name)
        full = [np.arange(n) for _, n in groups]
        value = np.atleast_1d(np.asarray(stat(full, *[p.value for p in paired]), dtype=float))
        if value.size != len(names):
            raise AnalysisError(f"internal: statistic returned {value.size} values for {names}")
        idx = [self.indices(k, n) for k, n in groups]
        reps = np.full((self.n_resamples, len(names)), np.nan)
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            for r in range(self.n_resamples):
                vals = [float(p.replicates[r]) for p in paired]
                if not all(math.isfinite(v) for v in vals):
                    continue
                try:
                    reps[r] = stat([i[r] for i in idx], *vals)
                except _REPLICATE_ERRORS:
                    pass
        out = []
        for j, nm in enumerate(names):
            rj = reps[:, j]
            ok = np.isfinite(rj)
            n_failed = int((~ok).sum())
            if n_failed > self.max_failed * self.n_resamples:
                raise AnalysisError(f"{nm}: the fit failed on {n_failed} of {self.n_resamples} bootstrap "
                                    f"replicates (too few data in the window for a stable estimate)")
            lo, hi = self.interval(rj[ok])
            f = self.widening(min(n for _, n in groups))
            if f != 1.0:
                v = float(value[j])
                lo, hi = v - f * (v - lo), v + f * (hi - v)
            out.append(Estimate(name=nm, value=float(value[j]), lo=lo, hi=hi, confidence=self.confidence,
                                n_resamples=self.n_resamples, n_failed=n_failed,
                                n_real=",".join(str(n) for _, n in groups), replicates=rj, **info))
        return out[0] if isinstance(name, str) else out

    def derived(self, name: str, func: Callable[..., float], inputs: Sequence[Estimate], **info) -> Estimate:
        """An estimate computed from others, replicate by replicate (keeps their correlations)."""
        value = float(func(*[e.value for e in inputs]))
        with np.errstate(all="ignore"):
            reps = np.asarray(func(*[e.replicates for e in inputs]), dtype=float)
        ok = np.isfinite(reps)
        if ok.sum() < 0.5 * reps.size:
            raise AnalysisError(f"{name}: undefined on most bootstrap replicates of its inputs")
        lo, hi = self.interval(reps[ok])
        return Estimate(name=name, value=value, lo=lo, hi=hi, confidence=self.confidence,
                        n_resamples=self.n_resamples, n_failed=int((~ok).sum()), replicates=reps,
                        source=", ".join(e.name for e in inputs), **info)
