"""Sigma relative to Sigma_c (issue 22): the waiting runs of a campaign (a member's ``sigma = ["Sigma_c - 0.01"]``
without ``campaign.sigma_c``) resolved from the campaign's own extremal member.

:func:`resolve` gives the campaign with every waiting run whose extremal member is finished resolved: its
Sigma_c is the ``Sigma_c`` row of :func:`epm_mpi.analysis.pipeline.analyse` over that member's outputs (the
point estimate ``campaign fit`` reports, default options), rounded to :data:`DIGITS` decimals, and
``protocol.sigma = round(Sigma_c + offset, 10)``. The first resolution writes ``DIR/sigma_c.json``
(:data:`RECORD_NAME`: per extremal member the value, the unrounded fit, its interval, the files with their
sha256); later calls take the value from there, and refuse (CampaignError) when the files it came from are
no longer the member's outputs. A run whose member is not finished stays in ``Campaign.waiting``."""
from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
from pathlib import Path

from .. import scene as _scene
from .spec import Campaign, CampaignError, Run, relative_sigma
from .status import status

RECORD_NAME = "sigma_c.json"
#: Decimals of a fitted Sigma_c: at most 5e-6 off, below the errors of the production fits (2.5e-5 in 3D,
#: 1.8e-4 in 2D, docs/results.md), and the scenes do not move with the last bits of a refit.
DIGITS = 5


def record_path(directory: Path) -> Path:
    return Path(directory) / RECORD_NAME


def read_record(directory: Path) -> dict:
    p = record_path(directory)
    if not p.exists():
        return {}
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise CampaignError(str(p), None, f"a JSON record of the fitted Sigma_c ({exc}); move it away to fit "
                            "again") from None
    if not isinstance(d, dict):
        raise CampaignError(str(p), d, "a JSON table of extremal members; move it away to fit again")
    return d


def _write_record(directory: Path, data: dict) -> None:
    p = record_path(directory)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, p)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def sources(camp: Campaign) -> dict:
    """extremal member -> the waiting runs that take its Sigma_c."""
    out = {}
    for r in camp.waiting:
        out.setdefault(r.sigma_from, []).append(r)
    return out


def _fields(runs: list) -> str:
    return ", ".join(dict.fromkeys(f"members[{r.index}].sigma" for r in runs))


def fit(camp: Campaign, member: str, directory: Path) -> dict:
    """The record of ``member``'s Sigma_c, fitted from its outputs (every one must be done)."""
    from .. import store
    from ..analysis.common import AnalysisError
    from ..analysis.pipeline import analyse
    runs = [r for r in camp.runs if r.member == member]
    waiting = sources(camp).get(member, [])
    results = [store.read_results(directory / r.output) for r in runs]
    try:
        rep = analyse(results)
    except AnalysisError as exc:
        rep, why = None, str(exc)
    est = rep.get("Sigma_c", "extremal") if rep is not None else None
    if est is None:
        if rep is not None:
            why = "; ".join(e for e in rep.errors + rep.skipped if "Sigma_c" in e) or "no Sigma_c row"
        raise CampaignError(_fields(waiting), waiting[0].sigma_expr if waiting else None,
                            f"a Sigma_c fitted from the extremal member {member}, and the fit over its outputs "
                            f"failed ({why}); give campaign.sigma_c, or more realisations or sizes")
    value = round(est.value, DIGITS)
    return {"value": value, "fitted": est.value, "ci": [est.lo, est.hi], "error": (est.hi - est.lo) / 2,
            "confidence": est.confidence, "n_resamples": est.n_resamples, "method": est.method,
            "source": est.source, "member": member, "d": runs[0].scene.lattice.d, "digits": DIGITS,
            "rule": f"Sigma_c = the Sigma_c of `analyse` over the member's outputs (default options), rounded to "
                    f"{DIGITS} decimals; a run's protocol.sigma = round(Sigma_c + offset, 10)",
            "files": {r.output: _sha256(directory / r.output) for r in runs},
            "written": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}


def values(camp: Campaign, directory: Path, write: bool = True, log=None) -> dict:
    """extremal member -> Sigma_c for each source of a waiting run that is finished (from the record, else
    fitted, and recorded when ``write``); a source not finished is left out."""
    directory = Path(directory)
    src = sources(camp)
    if not src:
        return {}
    record = read_record(directory)
    out = {}
    for member, waiting in src.items():
        runs = [r for r in camp.runs if r.member == member]
        rec = record.get(member)
        if rec is not None:
            have = {r.output: _sha256(directory / r.output) if (directory / r.output).exists() else None
                    for r in runs}
            files = rec.get("files") if isinstance(rec, dict) else None
            if files != have or not isinstance(rec.get("value"), (int, float)):
                bad = sorted(k for k in set(have) | set(files or {}) if have.get(k) != (files or {}).get(k))
                raise CampaignError(f"{record_path(directory)} [{member}]", rec.get("value") if isinstance(rec, dict)
                                    else rec, f"a Sigma_c fitted from the extremal outputs present, but "
                                    f"{', '.join(bad) or 'its entry'} changed since (or is missing); move the "
                                    f"record away to fit again (outputs resolved from the old value will then "
                                    f"be refused as holding another scene)")
            out[member] = float(rec["value"])
            continue
        if not directory.exists() or any(status(r, directory) != "done" for r in runs):
            continue
        rec = fit(camp, member, directory)
        if log:
            log(f"Sigma_c = {rec['value']} (fit {rec['fitted']:.6g}, {rec['confidence']:.0%} interval "
                f"[{rec['ci'][0]:.6g}, {rec['ci'][1]:.6g}]) from the extremal member {member} for "
                f"{_fields(waiting)}")
        if write:
            record = read_record(directory)
            record[member] = rec
            _write_record(directory, record)
        out[member] = rec["value"]
    return out


def resolved_run(run: Run, sigma_c: float) -> Run:
    """A waiting run with its Sigma: protocol.sigma = round(Sigma_c + offset, 10), the scene validated."""
    sigma = relative_sigma(sigma_c, run.offset)
    scene = run.scene.replace(protocol=dataclasses.replace(run.scene.protocol, sigma=sigma))
    try:
        _scene.validate(scene)
    except _scene.SceneError as exc:
        raise CampaignError(f"members[{run.index}] (L={run.L}, sigma={run.sigma_expr}={sigma:g} with Sigma_c = "
                            f"{sigma_c:g} from {run.sigma_from}): {exc.field}", exc.value, exc.allowed) from None
    return dataclasses.replace(run, param=("sigma", sigma), scene=scene)


def apply(camp: Campaign, vals: dict) -> Campaign:
    """The campaign with the waiting runs of the sources in ``vals`` resolved (file order kept)."""
    if not vals:
        return camp
    new = [resolved_run(r, vals[r.sigma_from]) for r in camp.waiting if r.sigma_from in vals]
    runs = sorted(camp.runs + new, key=lambda r: r.pos)
    for r in new:  # a member's entries must stay distinct once resolved
        same = [q for q in runs if q.member == r.member and q.L == r.L and q is not r
                and q.scene.protocol.sigma == r.scene.protocol.sigma]
        if same:
            raise CampaignError(f"members[{r.index}].sigma", r.sigma_expr,
                                f"each value at most once: with Sigma_c = {vals[r.sigma_from]:g} (from "
                                f"{r.sigma_from}) {r.sigma_expr} is {r.scene.protocol.sigma:g}, as {same[0].label}")
    return dataclasses.replace(camp, runs=runs, waiting=[r for r in camp.waiting if r.sigma_from not in vals])


def resolve(camp: Campaign, directory: Path, write: bool = True, log=None) -> Campaign:
    """``camp`` with every waiting run whose extremal member is finished resolved (:func:`values`)."""
    return apply(camp, values(camp, directory, write, log))
