"""What a run costs on this machine, before it runs: events and core-hours.

A run of R realisations of (warm-up + recorded) plastic strain gamma per site
at size L makes

    events = R * gamma * e(L) * N,        core-seconds = events * t(L)

where e(L) is the number of events per unit strain per site and t(L) the
wall seconds per event (kicks, loads and bookkeeping included). Both are
*measured* here, by short runs of the run's own scene (its protocol, Sigma,
kernel, precision, dynamics) at a few small sizes, and cached per lattice.

Extrapolation to sizes that were not measured, the rule:

* e(L): each event yields dgamma = sigma_i + eps = O(1), so e is L-independent
  to leading order; the value at the largest calibrated size is used.
* t(L) on the direct path = a + b N: a fixed overhead per event plus one
  dense update of the N sites (every yield changes every stress, SPEC §1),
  fitted by least squares through the calibrated sizes (a, b >= 0). The
  engine's site-update rate still rises with N beyond the calibrated sizes
  (docs/performance.md: 1.8e9/s at 2D L = 64, 3.3e9/s at L = 256), so the
  extrapolation over-estimates large lattices, by up to about 2x; it never
  flatters them.
* t(L) on the deferred far field (engine/farfield.py; where a realisation of
  the scene takes it, ``farfield.chosen``): measured at the smallest size
  where it runs (``engine.far_field = auto``: farfield.AUTO_MIN_L, 2D L = 256
  or 512, 3D L = 48), then scaled by ``deferred_growth``. At its best batch
  length an event costs about 2 sqrt(T_flush c t / 2) (docs/performance.md,
  issue 34), with T_flush the FFT pair and streamed pass, ~ N log N: so
  t ~ sqrt(N log N). Checked on bench --engine's rows (2026-12-22, float64):
  from 2D L = 256, 27.2 and 57.2 us predicted at 512 and 1024 against 26.7
  and 57.1 measured (extremal); from 3D L = 48, 42.9 and 82.6 at 64 and 96
  against 40.3 and 78.2. Fixed rate grows faster (its weakest-site search
  walks every exact site): N^0.75, which gave 2D L = 1024 +24%, 3D L = 96
  -17% against the bench. Pricing the deferred sizes as the direct path
  (before issue 38) over-estimated the 3D extremal L = 64 by 2.8x.

The cache (JSON) is per machine: ``$EPM_MPI_COST_CACHE`` if set, else
``$XDG_CACHE_HOME/epm_mpi/cost_model.json`` (``~/.cache/epm_mpi/...``), with
entries under the host name, so a cache copied between machines is not
silently reused.
"""
from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import platform
import socket
import time
from pathlib import Path

import numpy as np

from .scene import Scene

CACHE_ENV = "EPM_MPI_COST_CACHE"
FORMAT = "epm_mpi cost model"
#: Largest lattice (sites) calibrated: a calibration must stay a matter of seconds.
CALIBRATION_MAX_SITES = 4096
#: Sizes used when a member has fewer than two sizes of at most CALIBRATION_MAX_SITES (largest first).
DEFAULT_CALIBRATION_SIZES = {2: (64, 32, 16), 3: (16, 12, 8)}
#: Events aimed at in the recorded part of a calibration run (its strain is clipped to [1, 200]).
CALIBRATION_EVENTS = 50_000
CALIBRATION_WARMUP = 2.0


def cache_path() -> Path:
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "epm_mpi" / "cost_model.json"


def host() -> str:
    return socket.gethostname() or "unknown"


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                cpu = ln.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"host": host(), "cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version()}


def deferred(scene: Scene) -> bool:
    """Whether a realisation of ``scene`` runs the deferred far field (the realisation's own rule)."""
    from .engine import farfield
    return farfield.chosen(scene)


def deferred_growth(N: float, kind: str) -> float:
    """How the deferred path's seconds per event grow with N (module docstring): sqrt(N log N), fixed rate
    N^0.75."""
    return N ** 0.75 if kind == "fixed_rate" else math.sqrt(N * math.log(N))


def lattice_key(scene: Scene) -> str:
    """What the cost depends on: the lattice and everything that changes the work per event or per strain."""
    s, p, e = scene, scene.protocol, scene.engine
    k = {"d": s.lattice.d, "L": s.lattice.L, "protocol": p.kind, "kernel": s.model.kernel,
         "discretisation": s.model.discretisation, "precision": e.precision, "dynamics": e.dynamics,
         "eps": s.model.eps, "far_field": "deferred" if deferred(scene) else "direct"}
    if e.dynamics != "exact":
        k["dt"] = e.dt
    if p.kind == "fixed_stress":
        k.update(sigma=p.sigma, kick=p.kick, A=p.A)
    if p.kind == "fixed_rate":
        k["fraction"] = p.fraction
    return json.dumps(k, sort_keys=True)


class Cache:
    def __init__(self, path: Path | None = None):
        self.path = Path(path) if path else cache_path()
        self.data = {"format": FORMAT, "hosts": {}}
        if self.path.exists():
            try:
                d = json.loads(self.path.read_text())
                if isinstance(d, dict) and d.get("format") == FORMAT and isinstance(d.get("hosts"), dict):
                    self.data = d
            except (OSError, ValueError):
                pass  # an unreadable cache is only a cache: recalibrate

    def entries(self) -> dict:
        return self.data["hosts"].setdefault(host(), {"machine": machine(), "entries": {}})["entries"]

    def get(self, key: str):
        return self.entries().get(key)

    def put(self, key: str, entry: dict) -> None:
        self.entries()[key] = entry

    def save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
        tmp.write_text(json.dumps(self.data, indent=1, sort_keys=True))
        os.replace(tmp, self.path)


def measure(scene: Scene) -> dict:
    """One short realisation of ``scene`` (its own L): events per strain per site and seconds per event.

    The warm-up part (which also absorbs numba's first compilation) is not timed."""
    from .protocols import Realisation
    N = scene.N
    strain = min(200.0, max(1.0, CALIBRATION_EVENTS / N))
    warm = min(scene.run.warmup_strain, CALIBRATION_WARMUP)
    sc = dataclasses.replace(scene, run=dataclasses.replace(scene.run, realisations=1, warmup_strain=warm,
                                                           strain=strain, blocks=1))
    real = Realisation(sc, 0)
    while real.stage == "warmup":
        real.advance()
    t0 = time.perf_counter()
    while not real.advance():
        pass
    wall = time.perf_counter() - t0
    events = int(real.obs.arrays["counts"][0])
    rec = float(real.obs.arrays["totals"][0])
    if events < 1 or rec <= 0:
        raise RuntimeError(f"calibration of {lattice_key(scene)} recorded no event")
    return {"events_per_strain_site": events / (N * rec), "seconds_per_event": wall / events, "events": events,
            "strain": rec, "wall": wall, "N": N,
            "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}


def calibration_sizes(d: int, sizes) -> list[int]:
    """The small sizes calibrated for the direct path's a + b N (at most CALIBRATION_MAX_SITES sites)."""
    small = sorted({L for L in sizes if L ** d <= CALIBRATION_MAX_SITES})
    for L in DEFAULT_CALIBRATION_SIZES.get(d, ()):
        if len(small) >= 2:
            break
        if L not in small:
            small.append(L)
    return sorted(small)


def at_size(scene: Scene, L: int) -> Scene:
    return dataclasses.replace(scene, lattice=dataclasses.replace(scene.lattice, L=L))


def deferred_calibration_size(scene: Scene, sizes) -> int | None:
    """Where the deferred path is calibrated when some of ``sizes`` run it, and the small sizes do not: the
    smallest size at which engine.far_field = auto takes it (a few seconds to tens of seconds of running),
    or the smallest such member size if that is smaller. None if no size runs it, or the small ones do."""
    from .engine import farfield
    big = sorted(L for L in sizes if deferred(at_size(scene, L)))
    if not big or any(deferred(at_size(scene, L)) for L in calibration_sizes(scene.lattice.d, sizes)):
        return None
    table = farfield.AUTO_MIN_L[scene.engine.precision].get(scene.protocol.kind, {})
    Lt = table.get(scene.lattice.d, big[0])
    return min(big[0], Lt) if deferred(at_size(scene, Lt)) else big[0]


def calibration_points(scene: Scene, sizes) -> list[int]:
    """Every size calibrated for a family of ``sizes``: the direct path's small ones and, where some size runs
    the deferred far field, one size of that path."""
    pts = calibration_sizes(scene.lattice.d, sizes)
    Ld = deferred_calibration_size(scene, sizes)
    return sorted(set(pts) | ({Ld} if Ld else set()))


@dataclasses.dataclass
class Model:
    """e(L) and t(L) of one run family (one member and one Sigma or fraction), from calibrated sizes."""

    points: dict          # L -> cache entry
    d: int
    scene: Scene | None = None   # the family's scene (its path at each L); None: every size direct

    def _deferred(self, L: int) -> bool:
        return self.scene is not None and deferred(at_size(self.scene, L))

    def per_strain_site(self, L: int) -> float:
        if L in self.points:
            return self.points[L]["events_per_strain_site"]
        return self.points[max(self.points)]["events_per_strain_site"]

    def seconds_per_event(self, L: int) -> float:
        if L in self.points:
            return self.points[L]["seconds_per_event"]
        path = self._deferred(L)
        same = sorted(Lc for Lc in self.points if self._deferred(Lc) == path)
        if path and same:  # scaled from the nearest calibrated deferred size below L (else the smallest)
            Lc = max([c for c in same if c <= L] or same[:1])
            kind = self.scene.protocol.kind
            return self.points[Lc]["seconds_per_event"] * deferred_growth(L ** self.d, kind) / deferred_growth(
                Lc ** self.d, kind)
        pts = same if same and not path else sorted(self.points)  # a deferred size with no deferred point:
        Ns = np.array([Lc ** self.d for Lc in pts], float)      # direct prices (an upper estimate)
        ts = np.array([self.points[Lc]["seconds_per_event"] for Lc in pts], float)
        a, b = fit_overhead_plus_sites(Ns, ts)
        return a + b * L ** self.d

    def estimate(self, L: int, realisations: int, strain: float) -> dict:
        ev = realisations * strain * self.per_strain_site(L) * L ** self.d
        sec = ev * self.seconds_per_event(L)
        return {"events": ev, "core_hours": sec / 3600.0, "measured": L in self.points}


def fit_overhead_plus_sites(N: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    """(a, b) >= 0 of t = a + b N by least squares; b from the largest point alone if the fit gives b <= 0."""
    if N.size >= 2 and np.ptp(N) > 0:
        b, a = np.polyfit(N, t, 1)
        if b > 0 and a >= 0:
            return float(a), float(b)
        if b > 0:  # negative intercept: no overhead, the slope through the points' centroid ratio
            return 0.0, float(np.sum(t * N) / np.sum(N * N))
    i = int(np.argmax(N))
    return 0.0, float(t[i] / N[i])


def model_for(scene: Scene, sizes, cache: Cache, force: bool = False, log=None) -> Model:
    """Calibrate (or read from the cache) ``scene`` at its calibration sizes."""
    d = scene.lattice.d
    pts = {}
    for L in calibration_points(scene, sizes):
        sc = at_size(scene, L)
        key = lattice_key(sc)
        entry = None if force else cache.get(key)
        if entry is None:
            if log is not None:
                log(f"calibrating {d}D L={L} {scene.protocol.kind}"
                    + (f" Sigma={scene.protocol.sigma:g}" if scene.protocol.kind == "fixed_stress" else "")
                    + (" (deferred far field)" if deferred(sc) else ""))
            entry = measure(sc)
            cache.put(key, entry)
        pts[L] = entry
    return Model(pts, d, scene)


def format_hours(h: float) -> str:
    if not math.isfinite(h):
        return "-"
    if h < 0.01:
        return f"{h * 3600:.3g} core-s"
    return f"{h:.3g} core-h"
