"""The scaling relations between exponents (:func:`scaling_relations`) and their predictions, each beside the
estimate it predicts (:func:`add_predictions`).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Callable

from ..common import AnalysisError
from ..exponents.tau import tau_for_collapse
from ..exponents.theta import pick_theta
from ..methods.bootstrap import Estimate, Resampler
from ..report import Exponents, Options, Report


@dataclass(frozen=True)
class ScalingRelation:
    """One relation between exponents: what it predicts, from which inputs, and what it is compared with."""

    relation: str
    predicted: str           # the row name of the prediction
    inputs: tuple            # (name, Estimate | None) of each input, in the order ``func`` takes them
    func: Callable
    measured: Estimate | None


def _level(e: Estimate | None) -> str:
    """Which d_f (or z) a relation uses, said in the relation: its estimator, and the level of the cut-off."""
    if e is None:
        return "none"
    lvl = e.extra.get("level")
    return f"level {lvl}" if lvl and not str(lvl).startswith("moments") else (lvl or e.extra.get("from") or e.method)


def scaling_relations(exps: Exponents, d: int, opt: Options) -> list[ScalingRelation]:
    """The relations with the d_f (and z) of the table, then nu and tau again with d_f at every level of the
    cut-off (``exps.cutoff_levels``): where the cut-off changes shape with L, d_f depends on the level read,
    and so do they."""
    theta = pick_theta(exps, opt)
    taus = exps.tau_per_file
    tau_measured = exps.tau or (tau_for_collapse(exps, opt) if taus else exps.d_f_tau)
    beta_measured = exps.beta_near or exps.beta
    on = f"d_f: {_level(exps.d_f)}"
    out = [
        ScalingRelation(f"tau = 2 - theta/(theta+1) d/d_f ({on})", "tau (predicted)",
                        (("theta", theta), ("d_f", exps.d_f)), partial(tau_prediction, d=d), tau_measured),
        ScalingRelation(f"beta = 1 + z/(d-d_f) ({on}, z: {_level(exps.z)})", "beta (predicted)",
                        (("z", exps.z), ("d_f", exps.d_f)), partial(beta_prediction, d=d), beta_measured),
        ScalingRelation(f"nu = 1/(d-d_f) ({on})", "nu (predicted)", (("d_f", exps.d_f),),
                        partial(nu_prediction, d=d), exps.nu),
    ]
    for e in exps.cutoff_levels.get("d_f", []):
        at = f"d_f at {_level(e)}"
        out += [ScalingRelation(f"nu = 1/(d-d_f) ({at})", "nu (predicted)", (("d_f", e),),
                                partial(nu_prediction, d=d), exps.nu),
                ScalingRelation(f"tau = 2 - theta/(theta+1) d/d_f ({at})", "tau (predicted)",
                                (("theta", theta), ("d_f", e)), partial(tau_prediction, d=d), tau_measured)]
    return out


def tau_prediction(theta, d_f, d):
    """tau = 2 - theta/(theta+1) d/d_f."""
    return 2.0 - theta / (theta + 1.0) * d / d_f


def beta_prediction(z, d_f, d):
    """beta = 1 + z/(d - d_f)."""
    return 1.0 + z / (d - d_f)


def nu_prediction(d_f, d):
    """nu = 1/(d - d_f)."""
    return 1.0 / (d - d_f)


def add_predictions(rep: Report, resampler: Resampler, exps: Exponents, d, opt: Options) -> None:
    if d is None:
        d_all = sorted({f["d"] for f in rep.files})
        d = d_all[0] if d_all else None
    if d is None:
        return
    for rel in scaling_relations(exps, d, opt):
        missing = [name for name, e in rel.inputs if e is None]
        if missing:
            rep.skipped.append(f"prediction {rel.relation}: no estimate of {', '.join(missing)}")
            continue
        inputs = [e for _, e in rel.inputs]
        try:
            p = resampler.derived(rel.predicted, rel.func, inputs, method=rel.relation)
        except AnalysisError as exc:
            rep.errors.append(f"prediction {rel.relation}: {exc}")
            continue
        p.source = ", ".join(f"{i.name}" + (f" ({i.extra['from']})" if i.extra.get("from") else "")
                             + f" [{i.source}]" for i in inputs)
        rep.predictions.append((rel.relation, p, rel.measured))
