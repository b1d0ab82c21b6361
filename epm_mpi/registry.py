"""The protocols, declared once (SPEC §2).

One :class:`ProtocolSpec` per protocol holds everything the rest of the package asks of it: the engine
branch that runs it, the kernel boundary its rules need, which observables it records by default and
which it can record at all, how far a run may overshoot a strain target inside one avalanche, its own
validation, and the role its files play in the analysis. ``scene.py`` (choices, defaults, validation),
``protocols.py`` (the engine call and the recording loop), ``analysis/pipeline.py`` (which estimates a
file feeds) and the tests (parametrised over :data:`PROTOCOLS`) all read this table. (Settings that belong
to one protocol -- the kick rule and A of fixed stress, read by ``scene.stress_scales`` and the version-1
file rename, and the cost model's calibration scenes -- still name it where they use the setting.)

Add a protocol (checklist; ``docs/architecture.md`` says more):
  1. a ``ProtocolSpec`` below, registered with :func:`register`;
  2. its engine branch: a code constant in ``engine/core.py`` (named by ``engine_code``) and the branch of
     ``_at_rest`` that drives it;
  3. its reference rule in ``tests/reference.py`` (``tests/test_registry.py`` refuses a protocol without one).

This module imports nothing heavy (no numba, no h5py): ``scene.py`` reads it to validate a scene before any
work starts.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from .errors import SceneError

#: What ``ProtocolSpec.validate`` takes: a ``scene.Scene``. ``scene.py`` imports this module, so the type is
#: named here, not imported (not even for a type checker): the declarations import nothing above them.
SceneType = Any

#: Every observable a scene can record (``observables.record``); what each holds is in observables.py.
OBSERVABLES = ("S", "T", "px", "signal", "flow", "avalanches")
#: Kernel boundaries (SPEC §1): G - 1/N (fixed strain) or G (fixed stress).
BOUNDARIES = ("fixed_strain", "fixed_stress")
#: The estimates a file can feed (analysis/pipeline.py): ``signal`` = <Sigma>, deltaSigma, <DeltaSigma> and
#: the rho(S, L), rho(T, L) collapses of extremal runs; ``avalanches_at_sigma`` = tau and P(x) at a fixed
#: Sigma below Sigma_c. Flow-curve points come from the ``flow`` observable, whatever the protocol.
ANALYSIS_ROLES = ("signal", "avalanches_at_sigma", "flow_only")


def slack_per_avalanche(N: int, span: float) -> float:
    """How far (in summed plastic strain) past a rest target a run may go inside one avalanche before it
    counts as flowing: at least 2 strain units or a tenth of the span, per site."""
    return N * max(2.0, 0.1 * span)


def no_slack(N: int, span: float) -> float:
    """A protocol that never comes to rest: its strain targets are exact."""
    return 0.0


@dataclass(frozen=True)
class ProtocolSpec:
    name: str  # protocol.kind in a scene
    doc: str  # one line, shown in --help and the scene TOML
    engine_code: str  # name of the protocol's code constant in engine/core.py (its branch in _at_rest)
    boundary: str  # the kernel boundary its rules need: fixed_strain | fixed_stress
    default_record: tuple[str, ...]  # what it records when observables.record is empty
    allowed_record: tuple[str, ...]  # what it can record at all
    rests: bool  # True: the dynamics stops between avalanches (extremal, fixed stress); False: never stops
    analysis_role: str  # which estimates its files feed (ANALYSIS_ROLES)
    slack: Callable[[int, float], float] = slack_per_avalanche  # overshoot allowed past a strain target
    validate: Callable[[SceneType], None] | None = None  # its own checks (SceneError), after the generic ones

    def __post_init__(self):
        problems = []
        if self.boundary not in BOUNDARIES:
            problems.append(f"boundary = {self.boundary!r} (allowed: {', '.join(BOUNDARIES)})")
        if self.analysis_role not in ANALYSIS_ROLES:
            problems.append(f"analysis_role = {self.analysis_role!r} (allowed: {', '.join(ANALYSIS_ROLES)})")
        for what, names in (("default_record", self.default_record), ("allowed_record", self.allowed_record)):
            bad = [n for n in names if n not in OBSERVABLES]
            if bad:
                problems.append(f"{what} names unknown observables {bad} (allowed: {', '.join(OBSERVABLES)})")
        if not set(self.default_record) <= set(self.allowed_record):
            problems.append(f"default_record {self.default_record} is not within allowed_record "
                            f"{self.allowed_record}")
        if not self.engine_code.isidentifier():
            problems.append(f"engine_code = {self.engine_code!r} is not the name of a constant")
        if problems:
            raise RegistryError(f"protocol {self.name!r} is half-declared: " + "; ".join(problems))


class RegistryError(RuntimeError):
    """A protocol declaration that the package cannot run: raised at import, naming what is missing."""


#: name -> declaration, in registration order (the order of --help and of the tests).
PROTOCOLS: dict[str, ProtocolSpec] = {}


def register(spec: ProtocolSpec) -> ProtocolSpec:
    if spec.name in PROTOCOLS:
        raise RegistryError(f"protocol {spec.name!r} is registered twice")
    PROTOCOLS[spec.name] = spec
    return spec


def protocol(name: str) -> ProtocolSpec:
    """The declaration of ``name``; a KeyError that lists the registered protocols otherwise."""
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise KeyError(f"protocol {name!r} is not registered (registered: {', '.join(PROTOCOLS)})") from None


# --- the protocols of SPEC §2 ---

def _validate_fixed_rate(s: SceneType) -> None:
    p = s.protocol
    if round(p.fraction * s.N) < 1:
        raise SceneError("protocol.fraction", p.fraction, f"at least one unstable site: fraction >= 1/N = "
                         f"{1 / s.N:.3g}")


register(ProtocolSpec(
    name="extremal", doc="quasi-static strain: load the weakest site to threshold at rest (SPEC §2.1)",
    engine_code="EXTREMAL", boundary="fixed_strain",
    default_record=("S", "T", "signal"), allowed_record=("S", "T", "px", "signal", "avalanches"),
    rests=True, analysis_role="signal"))
register(ProtocolSpec(
    name="fixed_stress", doc="fixed mean stress protocol.sigma, restarted by kicks at rest (SPEC §2.2)",
    engine_code="FIXED_STRESS", boundary="fixed_stress",
    default_record=("S", "T", "px"), allowed_record=("S", "T", "px", "flow", "avalanches"),
    rests=True, analysis_role="avalanches_at_sigma"))
register(ProtocolSpec(
    name="fixed_rate", doc="fixed strain rate: protocol.fraction of the sites held unstable (SPEC §2.3)",
    engine_code="FIXED_RATE", boundary="fixed_strain",
    # px is taken when the dynamics stops, and fixed_rate never stops
    default_record=("flow",), allowed_record=("S", "T", "flow", "avalanches"),
    rests=False, analysis_role="flow_only", slack=no_slack, validate=_validate_fixed_rate))
