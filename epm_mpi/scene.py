"""A scene: one protocol on one lattice, declared in one place.

Every setting is a dataclass field carrying its default, its type and a
one-line description (``metadata["doc"]``); TOML files, ``--set
section.key=value`` overrides and ``--help`` are all generated from these
declarations, so a new setting is added here and nowhere else.

Validation happens in :func:`validate`, before any work starts; a bad value
raises :class:`SceneError` naming the field, the value and what is allowed.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from . import registry
from .errors import SceneError  # noqa: F401 - re-exported: scene.SceneError

KERNELS = ("eshelby", "laplacian", "meanfield")
DISCRETISATIONS = ("continuum", "lattice")
#: protocol.kind: the registered protocols (registry.py declares each one, with everything it needs)
PROTOCOLS = tuple(registry.PROTOCOLS)
KICKS = ("propagator", "weakest", "propagator_same_centre")
DYNAMICS = ("exact", "stepped", "auto")
PRECISIONS = ("float64", "float32")
FFT_PLANNING = ("estimate", "measure", "patient")
FAR_FIELD = ("auto", "direct", "deferred")
INITS = ("uniform",)
BOUNDARIES = ("auto",) + registry.BOUNDARIES
OBSERVABLES = registry.OBSERVABLES


def kick_rule_of_old_files(scene: "Scene") -> "Scene":
    """The scene a checkpoint or results file of format version 1 actually ran.

    Before format version 2, ``kick = propagator`` kicked one random centre
    again and again: the rule now named ``propagator_same_centre``. A version-1
    file read back is named by the rule it ran, so that it is never mixed with
    (or resumed as) a run of the paper's rule. (The meanfield kernel drew a new
    centre per kick already, and the other protocols never kick.)
    """
    p = scene.protocol
    if p.kind == "fixed_stress" and p.kick == "propagator" and scene.model.kernel != "meanfield":
        return dataclasses.replace(scene, protocol=dataclasses.replace(p, kick="propagator_same_centre"))
    return scene


def _f(default, doc, **extra):
    if isinstance(default, (list, tuple)):
        return field(default_factory=lambda: tuple(default), metadata={"doc": doc, **extra})
    return field(default=default, metadata={"doc": doc, **extra})


@dataclass
class Lattice:
    d: int = _f(2, "space dimension (2: square lattice, 3: cubic lattice)", choices=(2, 3))
    L: int = _f(32, "linear size; N = L^d sites, periodic")


@dataclass
class Model:
    kernel: str = _f("eshelby", "propagator: eshelby | laplacian (depinning) | meanfield (random, no space)",
                     choices=KERNELS)
    discretisation: str = _f("continuum", "k on the FFT grid: continuum (k^2 = kx^2+..) | lattice (k^2 -> 2-2cos k)",
                             choices=DISCRETISATIONS)
    boundary: str = _f("auto", "kernel boundary: auto (the protocol's) | fixed_strain (G - 1/N) | fixed_stress (G); "
                       "only the protocol's own is accepted", choices=BOUNDARIES)
    eps: float = _f(0.1, "half-width of the uniform noise added to dgamma = sigma_i + eps per yield")
    init: str = _f("uniform", "initial stress field: uniform (sigma_i uniform around the mean, "
                   "conserved modes other than the mean projected out)", choices=INITS)
    init_width: float = _f(0.5, "half-width of the initial uniform stress distribution")
    init_sigma: float = _f(math.nan, "initial mean stress; nan = protocol.sigma at fixed stress, 0 otherwise")
    meanfield_std: float = _f(0.5, "meanfield kernel: std of the random kicks in units of 1/sqrt(N) "
                              "(Hebraud-Lequeux alpha = std^2/2; no yield stress for std >= 1)")


@dataclass
class Protocol:
    kind: str = _f("extremal", " | ".join(f"{p.name} ({p.doc})" for p in registry.PROTOCOLS.values()),
                   choices=PROTOCOLS)
    sigma: float = _f(0.5, "fixed_stress: the imposed mean stress Sigma")
    kick: str = _f("propagator", "fixed_stress restart: propagator (kicks of amplitude A, each at a new random "
                   "centre, until a site is unstable: SPEC §2(a)) | weakest (forced yield) | "
                   "propagator_same_centre (one random centre kicked repeatedly: a variant, not the paper's rule)",
                   choices=KICKS)
    A: float = _f(1.0, "fixed_stress, kick=propagator*: kick amplitude")
    fraction: float = _f(0.01, "fixed_rate: fraction of sites held unstable")


@dataclass
class Run:
    realisations: int = _f(4, "number of independent realisations")
    first_realisation: int = _f(0, "index of the first realisation: a run computes indices first_realisation .. "
                                "first_realisation + realisations - 1, so one ensemble can be split over jobs "
                                "and put together again with `merge`")
    seed: int = _f(0, "root seed; realisation i uses SeedSequence(seed, spawn_key=(i,))")
    warmup_strain: float = _f(10.0, "plastic strain per site discarded before recording (grows with L)")
    strain: float = _f(20.0, "plastic strain per site recorded after the warm-up")
    blocks: int = _f(10, "strain blocks of the recorded part, for stationarity checks")
    # Branching (docs/campaigns.md): written into files only when set, so runs without it write what they did.
    branch_from: str = _f("", "state file of an equilibration run (`python -m epm_mpi equilibrate`): every "
                          "realisation starts from that stationary state instead of a fresh field, runs "
                          "run.decorrelation_strain with its own random stream (replacing run.warmup_strain), "
                          "then records; empty = a fresh field", omit_unset=True)
    decorrelation_strain: float = _f(math.nan, "with run.branch_from: plastic strain per site run after the branch "
                                     "and discarded; nan = the measured default of the protocol and dimension "
                                     "(branching.DECORRELATION_STRAIN)", omit_unset=True)


@dataclass
class Observables:
    record: tuple = _f((), "what to record, from S, T, px, signal, flow, avalanches; empty = protocol default "
                       "(extremal: S,T,signal; fixed_stress: S,T,px; fixed_rate: flow)")
    bins_per_decade: int = _f(10, "log bins per decade for S, T and x histograms")
    px_interval: float = _f(0.05, "plastic strain per site between two P(x) snapshots")
    px_xmin: float = _f(1e-7, "smallest x bin edge of P(x) (x below goes to the underflow bin)")
    flow_windows: int = _f(10, "number of strain windows in which flow-curve samples are taken")


@dataclass
class Engine:
    dynamics: str = _f("exact", "exact: event-driven Gillespie over the unstable set | stepped: every unstable "
                       "site yields with probability dt per step, each step one FFT batch | auto: stepped, "
                       "choosing per step between direct updates and the FFT batch", choices=DYNAMICS)
    dt: float = _f(0.1, "time step of stepped and auto dynamics (unused by exact)")
    fft_threshold: int = _f(0, "auto: yields per step from which the FFT batch is used; 0 = measured once per "
                            "lattice (then results are reproducible only to rounding across machines)")
    threads: int = _f(1, "threads of one realisation: each event's row updates on the direct path (lattices of "
                         "at least 100000 sites; bitwise the one-thread run), the FFTW transforms of the FFT batch "
                         "update and of the deferred far field's flushes; at most the cores numba sees")
    fft_planning: str = _f("measure", "FFTW planner effort of the FFT batch: estimate | measure | patient "
                           "(patient plans for seconds per shape, once per machine with the wisdom cache; here its "
                           "steps were not measurably faster, see docs/performance.md)", choices=FFT_PLANNING)
    precision: str = _f("float64", "float64 | float32 stress field", choices=PRECISIONS)
    resync_events: int = _f(100_000, "float32: events between re-synchronisations of the conserved modes "
                            "(mean stress included) from their exact values, one FFT each; 0 = never")
    max_kicks: int = _f(1_000_000, "fixed_stress: kicks allowed to restart one avalanche before giving up "
                        "(propagator_same_centre: passes, each applying every repeat needed on its centre)")
    chunk_events: int = _f(2_000_000, "events per engine call between returns to Python (checkpoints, progress)")
    far_field: str = _f("auto", "exact dynamics: direct (every event updates every site) | deferred (the far field "
                        "of each event waits, under rigorous bounds, for one FFT per batch: the same process, "
                        "stresses equal to rounding; engine/farfield.py) | auto: deferred where it was measured "
                        "faster (engine.farfield.deferred_pays), else direct", choices=FAR_FIELD, omit_unset=True)


SECTIONS = {"lattice": Lattice, "model": Model, "protocol": Protocol, "run": Run,
            "observables": Observables, "engine": Engine}


@dataclass
class Scene:
    lattice: Lattice = field(default_factory=Lattice)
    model: Model = field(default_factory=Model)
    protocol: Protocol = field(default_factory=Protocol)
    run: Run = field(default_factory=Run)
    observables: Observables = field(default_factory=Observables)
    engine: Engine = field(default_factory=Engine)

    # --- derived quantities (one place) ---
    @property
    def N(self) -> int:
        return self.lattice.L ** self.lattice.d

    @property
    def realisation_indices(self) -> range:
        """The realisation indices this scene's run computes (each one its own random stream)."""
        return range(self.run.first_realisation, self.run.first_realisation + self.run.realisations)

    @property
    def record(self) -> tuple:
        return tuple(self.observables.record) or registry.protocol(self.protocol.kind).default_record

    @property
    def init_sigma(self) -> float:
        if math.isnan(self.model.init_sigma):
            return self.protocol.sigma if self.protocol.kind == "fixed_stress" else 0.0
        return self.model.init_sigma

    def to_dict(self, every: bool = False) -> dict:
        """Every setting by section; a setting declared ``omit_unset`` is left out while it has its default
        (unless ``every``), so that files of runs that do not use it stay as they were."""
        out = {}
        for name in SECTIONS:
            sec = getattr(self, name)
            out[name] = {f.name: (list(v) if isinstance(v := getattr(sec, f.name), tuple) else v)
                         for f in fields(sec) if every or not _unset(f, getattr(sec, f.name))}
        return out

    def to_toml(self) -> str:
        """Every setting, defaults included: a stored scene must say exactly what ran, and a later change of
        a default must not change what an old file is read as."""
        import tomli_w
        d = self.to_dict(every=True)
        # TOML has no nan: write the "unset" marker as a string the loader understands.
        for sec in d.values():
            for k, v in sec.items():
                if isinstance(v, float) and math.isnan(v):
                    sec[k] = "nan"
        return tomli_w.dumps(d)

    def replace(self, **sections) -> "Scene":
        return dataclasses.replace(self, **sections)


def _unset(f, value) -> bool:
    if not f.metadata.get("omit_unset"):
        return False
    default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
    return value == default or (isinstance(value, float) and math.isnan(value) and math.isnan(default))


def settings():
    """Yield (section, key, default, type, doc, choices) for every setting."""
    for sname, cls in SECTIONS.items():
        for f in fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            yield sname, f.name, default, f.type, f.metadata["doc"], f.metadata.get("choices")


def _coerce(fname: str, default: Any, value: Any) -> Any:
    """Convert ``value`` (from TOML or a --set string) to the type of ``default``."""
    try:
        if isinstance(default, bool):
            if isinstance(value, str):
                low = value.strip().lower()
                if low in ("true", "1", "yes", "on"):
                    return True
                if low in ("false", "0", "no", "off"):
                    return False
                raise ValueError
            if isinstance(value, bool):
                return value
            raise ValueError
        if isinstance(default, int):
            if isinstance(value, bool):
                raise ValueError
            if isinstance(value, float):
                if not value.is_integer():
                    raise ValueError
                return int(value)
            if isinstance(value, str):
                try:  # exactly, before the float route (which rounds integers beyond 2^53: seeds, indices)
                    return int(value.strip().replace("_", ""))
                except ValueError:
                    pass
                v = float(value.replace("_", ""))
                if not v.is_integer():
                    raise ValueError
                return int(v)
            return int(value)
        if isinstance(default, float):
            if isinstance(value, bool):
                raise ValueError
            return float(value)
        if isinstance(default, str):
            if not isinstance(value, str):
                raise ValueError
            return value.strip()
        if isinstance(default, tuple):
            if isinstance(value, str):
                return tuple(s.strip() for s in value.split(",") if s.strip())
            if isinstance(value, (list, tuple)):
                return tuple(str(s) for s in value)
            raise ValueError
    except (ValueError, TypeError, OverflowError):
        pass
    kind = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
            tuple: "a list of names"}[type(default)]
    raise SceneError(fname, value, f"must be {kind}")


class _SetValue:
    """A ``--set`` value: read as a TOML value first, as in a scene file (``record=["S", "T"]``,
    ``kernel="laplacian"``, ``L=64``); where that is not TOML, or not of the setting's type, the text
    itself (``record=S,T``, ``kernel=laplacian``) is coerced, and its error is the one reported."""

    def __init__(self, text: str):
        self.text = text
        try:
            doc = tomllib.loads(f"v = {text}")
        except tomllib.TOMLDecodeError:
            doc = {}
        # one value, not a line break smuggling in more keys
        self.is_toml = list(doc) == ["v"]
        self.toml = doc.get("v")

    def __repr__(self) -> str:  # in error messages: the value as the user typed it
        return repr(self.text)

    def coerce(self, fname: str, default: Any) -> Any:
        if self.is_toml:
            try:
                return _coerce(fname, default, self.toml)
            except SceneError:
                pass
        return _coerce(fname, default, self.text)


def scene_from_dict(d: dict, overrides: list[str] | tuple = ()) -> Scene:
    """Build and validate a scene from nested dicts (TOML layout) and ``section.key=value`` strings."""
    d = {k: dict(v) if isinstance(v, dict) else v for k, v in d.items()}
    for item in overrides:
        if "=" not in item:
            raise SceneError("--set", item, "expected section.key=value")
        key, value = item.split("=", 1)
        if "." not in key:
            raise SceneError("--set", item, "expected section.key=value")
        sname, k = key.strip().split(".", 1)
        d.setdefault(sname, {})
        if not isinstance(d[sname], dict):
            raise SceneError(sname, d[sname], "must be a table of settings")
        d[sname][k] = _SetValue(value)
    kwargs = {}
    for sname, sec in d.items():
        if sname not in SECTIONS:
            raise SceneError(sname, sec, f"unknown section; sections are {', '.join(SECTIONS)}")
        if not isinstance(sec, dict):
            raise SceneError(sname, sec, "must be a table of settings")
        cls = SECTIONS[sname]
        known = {f.name: f for f in fields(cls)}
        vals = {}
        for k, v in sec.items():
            if k not in known:
                raise SceneError(f"{sname}.{k}", v, f"unknown setting; {sname} has {', '.join(known)}")
            f = known[k]
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            if isinstance(v, _SetValue):
                vals[k] = v.coerce(f"{sname}.{k}", default)
            else:
                vals[k] = _coerce(f"{sname}.{k}", default, v)
        kwargs[sname] = cls(**vals)
    scene = Scene(**kwargs)
    validate(scene)
    return scene


def load_scene(path: str | Path | None = None, overrides: list[str] | tuple = ()) -> Scene:
    """Read a TOML scene (None: the embedded default scene) and apply overrides."""
    if path is None:
        return scene_from_dict({}, overrides)
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise SceneError("scene file", str(p), f"cannot be read ({exc.strerror})") from None
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError("scene file", str(p), f"is not valid TOML ({exc})") from None
    return scene_from_dict(d, overrides)


def scene_from_toml(text: str) -> Scene:
    return scene_from_dict(tomllib.loads(text))


#: The largest finite value of each engine.precision.
FLOAT_MAX = {"float64": 1.7976931348623157e308, "float32": 3.4028234663852886e38}


def stress_scale_limit(N: int, precision: str) -> float:
    """The largest stress scale a run of N sites holds without overflow.

    A stress of size X enters sums over the N sites (the initial field's FFT, the mean, a propagator kick
    summed over sources) and, in the recorded signal, products of three stresses (dgamma sigma^2): every
    such value stays finite while (N X)^3 is a float64 and N X is a number of the stored precision."""
    return min(FLOAT_MAX["float64"] ** (1.0 / 3.0), FLOAT_MAX[precision]) / N


def stress_scales(s: "Scene") -> list[tuple[str, float]]:
    """The settings of this scene that set the size of its stresses, with their values."""
    out = [("model.init_width", s.model.init_width), ("model.init_sigma", s.init_sigma)]
    if s.protocol.kind == "fixed_stress":
        out.append(("protocol.sigma", s.protocol.sigma))
        if s.protocol.kick == "propagator":
            out.append(("protocol.A", s.protocol.A))
    if s.model.kernel == "meanfield":
        out.append(("model.meanfield_std", s.model.meanfield_std))
    return out


def _choice(name, value, choices):
    if value not in choices:
        raise SceneError(name, value, "one of " + ", ".join(map(str, choices)))


MAX_SITE_STRAIN = 2.0 ** 50


def _finite(name, value, lo=-math.inf, hi=math.inf, lo_open=False, what=None):
    bad = not math.isfinite(value) or value < lo or value > hi or (lo_open and value <= lo)
    if bad:
        if what is None:
            if lo_open and hi < math.inf:
                what = f"a finite number in ({lo:g}, {hi:g}]"
            elif lo_open:
                what = f"a finite number > {lo:g}"
            elif lo > -math.inf and hi < math.inf:
                what = f"a finite number in [{lo:g}, {hi:g}]"
            elif lo > -math.inf:
                what = f"a finite number >= {lo:g}"
            else:
                what = "a finite number"
        raise SceneError(name, value, what)


def far_field_unsupported(scene) -> str:
    """Why the deferred far field (engine.far_field = deferred, engine/farfield.py) cannot run this scene ("" if
    it can). Here, with the settings, so that validation need not import the engine."""
    if scene.engine.dynamics != "exact":
        return f"runs exact dynamics only (engine.dynamics = {scene.engine.dynamics})"
    if scene.model.kernel == "meanfield":
        return "is not built for the meanfield kernel (its noise field moves its centre at every event)"
    if scene.lattice.L % 2:
        return f"needs an even lattice.L (got {scene.lattice.L}): its folded propagator rests on G(r) = G(L - r)"
    if scene.protocol.kind == "fixed_stress" and scene.protocol.kick == "propagator_same_centre":
        return "is not built for protocol.kick = propagator_same_centre (its repeat count reads the whole field)"
    return ""


def validate(s: Scene) -> None:
    """Refuse impossible or meaningless scenes before any work starts."""
    for sname, key, _, _, _, choices in settings():
        if choices is not None:
            _choice(f"{sname}.{key}", getattr(getattr(s, sname), key), choices)
    L = s.lattice.L
    if L < 2:
        raise SceneError("lattice.L", L, "an integer >= 2")
    if s.N > 2 ** 27:
        raise SceneError("lattice.L", L, f"L^d <= 2^27 sites (got {s.N})")
    m = s.model
    _finite("model.eps", m.eps, lo=0.0, hi=1.0, what="a half-width in [0, 1] (eps uniform in [-eps, eps]; "
            "a negative half-width is an inverted range)")
    _finite("model.init_width", m.init_width, lo=0.0)
    if not math.isnan(m.init_sigma):
        _finite("model.init_sigma", m.init_sigma, lo=-10, hi=10)
    _finite("model.meanfield_std", m.meanfield_std, lo=0.0, lo_open=True)
    p = s.protocol
    limit = stress_scale_limit(s.N, s.engine.precision)
    # an initial stress reaches |init_sigma| + init_width, and |init_sigma| <= 10
    for name, value, cap in (("model.init_width", m.init_width, limit - 10.0), ("protocol.A", p.A, limit),
                             ("model.meanfield_std", m.meanfield_std, limit)):
        if value > cap:
            raise SceneError(name, value, f"at most {cap:.3g} here: beyond min(cbrt(float64 max), "
                             f"{s.engine.precision} max) / N (N = {s.N} sites) the sums and moments of the "
                             "stresses overflow")
    spec = registry.protocol(p.kind)
    if m.boundary not in ("auto", spec.boundary):
        raise SceneError("model.boundary", m.boundary,
                         f"protocol.kind = {p.kind} needs the {spec.boundary} kernel (or auto): with {m.boundary} "
                         + ("the imposed Sigma would not stay fixed" if spec.boundary == "fixed_stress"
                            else "Sigma could only rise"))
    _finite("protocol.sigma", p.sigma, lo=-10.0, hi=10.0)
    _finite("protocol.A", p.A, lo=0.0, lo_open=True)
    _finite("protocol.fraction", p.fraction, lo=0.0, hi=1.0, lo_open=True)
    if spec.validate is not None:
        spec.validate(s)
    r = s.run
    if r.realisations < 1:
        raise SceneError("run.realisations", r.realisations, "an integer >= 1")
    if not 0 <= r.first_realisation <= 2 ** 62:
        raise SceneError("run.first_realisation", r.first_realisation,
                         "an integer >= 0 (at most 2^62: indices are stored as int64)")
    if not 0 <= r.seed < 2 ** 63:
        raise SceneError("run.seed", r.seed, "an integer in [0, 2^63)")
    _finite("run.warmup_strain", r.warmup_strain, lo=0.0)
    _finite("run.strain", r.strain, lo=0.0, lo_open=True, what="a finite strain budget > 0")
    if r.blocks < 1:
        raise SceneError("run.blocks", r.blocks, "an integer >= 1")
    if not math.isnan(r.decorrelation_strain):
        if not r.branch_from:
            raise SceneError("run.decorrelation_strain", r.decorrelation_strain,
                             "only with run.branch_from (a fresh field warms up for run.warmup_strain)")
        _finite("run.decorrelation_strain", r.decorrelation_strain, lo=0.0)
    # A site's yield adds O(1/N) to the strain per site, which a float64 total of N * strain beyond ~2^50 no
    # longer registers: such a run could never reach its budget (and would take longer than any queue allows).
    for name, v in (("run.strain", r.strain), ("run.warmup_strain", r.warmup_strain),
                    ("run.decorrelation_strain", 0.0 if math.isnan(r.decorrelation_strain) else r.decorrelation_strain)):
        if v * s.N > MAX_SITE_STRAIN:
            raise SceneError(name, v, f"at most {MAX_SITE_STRAIN / s.N:.3g} at L = {s.lattice.L} ({s.lattice.d}D): "
                             f"2^50 / N site-strains, beyond which a float64 strain total stops counting single "
                             "yields (and the run would not end in any wall time)")
    o = s.observables
    for name in o.record:
        _choice("observables.record", name, OBSERVABLES)
    if len(set(o.record)) != len(o.record):
        raise SceneError("observables.record", list(o.record), "each observable at most once")
    for name in s.record:
        if name not in spec.allowed_record:
            can = [q.name for q in registry.PROTOCOLS.values() if name in q.allowed_record]
            raise SceneError("observables.record", name,
                             f"'{name}' is measured only with protocol.kind in {', '.join(can)} (got {p.kind})")
    if not 1 <= o.bins_per_decade <= 100:
        raise SceneError("observables.bins_per_decade", o.bins_per_decade, "an integer in [1, 100]")
    _finite("observables.px_interval", o.px_interval, lo=0.0, lo_open=True)
    _finite("observables.px_xmin", o.px_xmin, lo=0.0, hi=1e-2, lo_open=True, what="a number in (0, 1e-2]")
    if o.flow_windows < 1:
        raise SceneError("observables.flow_windows", o.flow_windows, "an integer >= 1")
    e = s.engine
    _finite("engine.dt", e.dt, lo=0.0, hi=1.0, lo_open=True, what="a time step in (0, 1]")
    if e.fft_threshold < 0:
        raise SceneError("engine.fft_threshold", e.fft_threshold, "an integer >= 0 (0 = measured)")
    if not 1 <= e.threads <= 256:
        raise SceneError("engine.threads", e.threads, "an integer in [1, 256]")
    if e.resync_events < 0:
        raise SceneError("engine.resync_events", e.resync_events, "an integer >= 0 (0 = never)")
    if e.max_kicks < 1:
        raise SceneError("engine.max_kicks", e.max_kicks, "an integer >= 1")
    if e.chunk_events < 1:
        raise SceneError("engine.chunk_events", e.chunk_events, "an integer >= 1")
    if e.far_field == "deferred":
        why = far_field_unsupported(s)
        if why:
            raise SceneError("engine.far_field", e.far_field, f"direct or auto here: deferred {why}")
