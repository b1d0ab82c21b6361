"""The campaign file and its validation: :func:`parse` / :func:`load` expand a TOML campaign (a base
scene and members) into :class:`Run` s, each a full scene validated by :func:`epm_mpi.scene.validate`;
:class:`CampaignError` names the first bad value; :func:`_per_size` reads the per-size values (a number, a
table keyed by L or a rule in L). The file format is in docs/campaigns.md.

A fixed-stress member's ``sigma`` may hold Sigma_c expressions (``"Sigma_c"``, ``"Sigma_c - 0.01"``,
``"Sigma_c + 0.003"``, :data:`SIGMA_EXPR`): with ``campaign.sigma_c`` given they are resolved here; without
it their runs wait in :attr:`Campaign.waiting` (never in :attr:`Campaign.runs`, so nothing runs a placeholder)
until :func:`epm_mpi.campaign.sigma_c.resolve` fits Sigma_c from the campaign's extremal member."""
from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from pathlib import Path

from .. import scene as _scene

TOP_KEYS = ("campaign", "base", "members")
CAMPAIGN_KEYS = ("name", "description", "sigma_c")
MEMBER_KEYS = ("name", "protocol", "sizes", "sigma", "fraction", "realisations", "warmup_strain", "strain",
               "scene", "branch", "equilibration")
#: What a fixed-stress member records unless its scene says: the protocol's default and the flow windows, so
#: that the block check of ``campaign fit`` can test its recorded part for stationarity (issue 22).
FIXED_STRESS_RECORD = tuple(_scene.registry.protocol("fixed_stress").default_record) + ("flow",)
#: Where a branched run's equilibrated state lives, relative to the campaign directory.
EQUILIBRATION_DIR = "equilibration"
#: Scene settings the member keys set; a scene table may not set them too.
OWNED = {("lattice", "L"): "sizes", ("protocol", "kind"): "protocol", ("protocol", "sigma"): "sigma",
         ("protocol", "fraction"): "fraction", ("run", "realisations"): "realisations",
         ("run", "warmup_strain"): "warmup_strain", ("run", "strain"): "strain",
         ("run", "first_realisation"): "campaign jobs (chunks)", ("run", "branch_from"): "branch"}
RULES = ("a*L**b",)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")
#: A Sigma relative to Sigma_c in a member's ``sigma``: "Sigma_c", "Sigma_c - D" or "Sigma_c + D", D a
#: non-negative decimal number (spaces around the sign optional, nothing else).
SIGMA_EXPR = re.compile(r"^Sigma_c(?: ?([+-]) ?((?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?))?$")
SIGMA_FORMS = ('a number, or a string "Sigma_c", "Sigma_c - D" or "Sigma_c + D" with D a non-negative decimal '
               'number (e.g. "Sigma_c - 0.01")')
#: Decimals to which a relative Sigma (Sigma_c + offset) is rounded: float noise off the scene's number.
SIGMA_DECIMALS = 10
#: The model settings an extremal member must share with a fixed-stress member to give it Sigma_c
#: (with lattice.d): Sigma_c is not universal, these move it.
SIGMA_C_MODEL = ("kernel", "discretisation", "eps", "meanfield_std")


class CampaignError(ValueError):
    """A campaign file value that cannot be run: ``field`` names it (e.g. ``members[2].sizes``)."""

    def __init__(self, field_name: str, value, allowed: str):
        self.field = field_name
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field_name} = {value!r} is not allowed: {allowed}")


@dataclasses.dataclass
class Run:
    member: str
    index: int            # member index in the file
    L: int
    param: tuple | None   # ("sigma", value) | ("fraction", value) | None
    scene: _scene.Scene
    output: str           # file name inside the campaign directory
    rule: object = None   # branching.Rule of its equilibration (member key branch = true), else None
    sigma_expr: str | None = None  # a Sigma given relative to Sigma_c: "Sigma_c-0.01" (normalised), else None
    sigma_from: str | None = None  # where its Sigma_c comes from: "campaign.sigma_c" or an extremal member
    offset: float | None = None    # Sigma - Sigma_c of a relative Sigma
    pos: int = 0                   # position in the file's expansion (members, sizes, Sigma)
    eq_engine: tuple = ()          # the equilibration's own engine settings ((key, value), ...): approximate
    #                                dynamics or float32 for the equilibration only (members[i].equilibration)
    tile_from: str | None = None   # the state file (in the campaign directory) of L/2 its equilibration tiles
    state_as: str | None = None    # another name for its state file: a tiling source made again (execute.py)

    @property
    def waiting(self) -> bool:
        """A relative Sigma not resolved yet: its scene's protocol.sigma is nan and it must not run."""
        return self.sigma_expr is not None and not math.isfinite(self.scene.protocol.sigma)

    @property
    def branched(self) -> bool:
        return self.rule is not None

    @property
    def state_file(self) -> str:
        """The equilibrated state a branched run starts from, relative to the campaign directory."""
        return self.state_as or state_file_name(self.stem)

    @property
    def remade_state_file(self) -> str:
        """The name its state is equilibrated again under when it is a tiling source no longer on disk
        (``execute.with_tiling_sources``)."""
        return state_file_name(self.stem, remade_source=True)

    @property
    def equilibration_scene(self) -> _scene.Scene:
        """The scene its equilibration runs: one fresh realisation of the run's lattice, model and protocol."""
        run = dataclasses.replace(self.scene.run, branch_from="", decorrelation_strain=float("nan"),
                                  realisations=1, first_realisation=0)
        return self.scene.replace(run=run, engine=dataclasses.replace(self.scene.engine, **dict(self.eq_engine)))

    def resolved_scene(self, directory: Path) -> _scene.Scene:
        """The scene as it runs: a branched run's state file found inside ``directory``."""
        if not self.branched:
            return self.scene
        return self.scene.replace(run=dataclasses.replace(self.scene.run,
                                                          branch_from=str(Path(directory) / self.state_file)))

    @property
    def label(self) -> str:
        s = self.scene
        extra = f" {self.param[0]}={self.param[1]:g}" if self.param else ""
        if self.sigma_expr is not None:
            extra = f" sigma={self.sigma_expr}" + ("" if self.waiting else f"={s.protocol.sigma:g}")
        return f"{self.member}: {s.lattice.d}D {s.protocol.kind} L={self.L}{extra}"

    @property
    def stem(self) -> str:
        """Its output's name without ``.h5`` (:func:`output_stem`); its state file, scenes and chunks are named
        from it."""
        return self.output[:-len(".h5")]

    @property
    def total_strain(self) -> float:
        """Strain per site of each realisation: warm-up (a branch: its decorrelation) and recording."""
        if self.branched:
            from ..branching import decorrelation_strain
            return decorrelation_strain(self.scene) + self.scene.run.strain
        return self.scene.run.warmup_strain + self.scene.run.strain


@dataclasses.dataclass
class Campaign:
    name: str
    path: Path
    description: str
    runs: list
    waiting: list = dataclasses.field(default_factory=list)  # relative-Sigma runs whose Sigma_c is not fitted yet
    sigma_c: float | None = None                             # campaign.sigma_c (by hand), else None

    def members(self) -> list[str]:
        out = []
        for r in sorted(self.runs + self.waiting, key=lambda r: r.pos):
            if r.member not in out:
                out.append(r.member)
        return out

    def default_dir(self) -> Path:
        return Path.cwd() / self.name


# ---------------------------------------------------------------- names
def _num_name(v: float) -> str:
    return repr(float(v))  # shortest round-trip repr: distinct values give distinct names


def param_label(param: tuple | None, sigma_expr: str | None = None) -> str:
    """What a run's Sigma or fraction adds to its names: ``_sigma0.5``, ``_fraction0.1``, ``_sigmaSigma_c-0.01``
    for a Sigma relative to Sigma_c (named by its expression, so the name is final before Sigma_c is known),
    ``""`` for none."""
    if sigma_expr is not None:
        return f"_sigma{sigma_expr}"
    return f"_{param[0]}{_num_name(param[1])}" if param else ""


def output_stem(member: str, L: int, label: str) -> str:
    """The name of a run's output without ``.h5`` (``label``: :func:`param_label`); every other file of the run
    is named from it."""
    return f"{member}_L{L}{label}"


def state_file_name(stem: str, remade_source: bool = False) -> str:
    """The state file of the run whose output stem is ``stem``, relative to the campaign directory;
    ``remade_source``: the name under which that state is equilibrated again as a tiling source once it is
    no longer on disk (beside it, so that the original name keeps meaning the state its output branched from)."""
    return f"{EQUILIBRATION_DIR}/{stem}{'.source' if remade_source else ''}.state.h5"


# ---------------------------------------------------------------- parsing
def expr_name(offset: float) -> str:
    """The normalised expression of Sigma_c + offset, as in labels and output names: Sigma_c-0.01."""
    if offset == 0:
        return "Sigma_c"
    return "Sigma_c" + ("+" if offset > 0 else "-") + _num_name(abs(offset))


def relative_sigma(sigma_c: float, offset: float) -> float:
    """protocol.sigma of Sigma_c + offset (rounded to SIGMA_DECIMALS decimals: no float noise in the scene)."""
    return round(float(sigma_c) + float(offset), SIGMA_DECIMALS)


def _sigma_entry(where: str, v):
    """A member's sigma entry: (number, None) or (None, offset) for a Sigma_c expression."""
    if isinstance(v, str):
        m = SIGMA_EXPR.match(v)
        if not m:
            raise CampaignError(where, v, SIGMA_FORMS)
        off = float(m.group(2)) if m.group(2) else 0.0
        if not math.isfinite(off):
            raise CampaignError(where, v, SIGMA_FORMS)
        return None, (-off if m.group(1) == "-" else off) + 0.0
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise CampaignError(where, v, SIGMA_FORMS)
    return float(v), None


def _per_size(where: str, value, sizes: list[int], integer: bool) -> dict:
    """{L: value} from a number, a table keyed by L or (strains only) a rule in L."""
    what = "an integer" if integer else "a number"
    forms = (f"{what} (every size), a table keyed by L (e.g. {{16 = ..., 32 = ...}})"
             + ("" if integer else ", or a rule {rule = \"a*L**b\", a = ..., b = ...}"))

    def scalar(v, field_):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not float(v).is_integer()):
            raise CampaignError(field_, v, forms if field_ == where else what)
        return int(v) if integer else float(v)

    if isinstance(value, dict) and "rule" in value:
        if integer:
            raise CampaignError(where, value, f"{what} or a table keyed by L (a rule is for strains only)")
        if value["rule"] not in RULES:
            raise CampaignError(f"{where}.rule", value["rule"], "one of " + ", ".join(f'"{r}"' for r in RULES))
        unknown = set(value) - {"rule", "a", "b"}
        if unknown:
            raise CampaignError(f"{where}.{sorted(unknown)[0]}", value[sorted(unknown)[0]],
                                "a rule has the keys rule, a, b")
        for k in ("a", "b"):
            if k not in value:
                raise CampaignError(f"{where}.{k}", None, "a number (the rule a*L**b needs a and b)")
            scalar(value[k], f"{where}.{k}")
        return {L: float(value["a"]) * L ** float(value["b"]) for L in sizes}
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            try:
                L = int(k)
            except ValueError:
                raise CampaignError(f"{where}.{k}", v, f"keys are sizes from members' sizes {sizes}") from None
            if L not in sizes:
                raise CampaignError(f"{where}.{k}", v, f"keys are the member's sizes {sizes}")
            out[L] = scalar(v, f"{where}.{k}")
        missing = [L for L in sizes if L not in out]
        if missing:
            raise CampaignError(f"{where}.{missing[0]}", None, f"a value for every size {sizes} (missing {missing})")
        return out
    v = scalar(value, where)
    return {L: v for L in sizes}


def _merge(base: dict, over: dict) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for sec, vals in over.items():
        if isinstance(vals, dict) and isinstance(out.get(sec), dict):
            out[sec].update(vals)
        else:
            out[sec] = vals
    return out


def _refuse_owned(where: str, d: dict) -> None:
    for (sec, key), owner in OWNED.items():
        if isinstance(d.get(sec), dict) and key in d[sec]:
            raise CampaignError(f"{where}.{sec}.{key}", d[sec][key],
                                f"not settable here: the member key '{owner}' sets it" if "jobs" not in owner
                                else "not settable in a campaign: `campaign jobs` sets it for chunks")


def parse(d: dict, path: Path) -> Campaign:
    """Expand and validate a campaign dict (TOML layout); :class:`CampaignError` on the first bad value."""
    for k in d:
        if k not in TOP_KEYS:
            raise CampaignError(k, d[k], f"unknown key; a campaign file has {', '.join(TOP_KEYS)}")
    head = d.get("campaign", {})
    if not isinstance(head, dict):
        raise CampaignError("campaign", head, "a table (name, description)")
    for k in head:
        if k not in CAMPAIGN_KEYS:
            raise CampaignError(f"campaign.{k}", head[k], f"unknown key; [campaign] has {', '.join(CAMPAIGN_KEYS)}")
    sigma_c = head.get("sigma_c")
    if sigma_c is not None and (isinstance(sigma_c, bool) or not isinstance(sigma_c, (int, float))
                                or not math.isfinite(sigma_c)):
        raise CampaignError("campaign.sigma_c", sigma_c, "a number: Sigma_c for the members' Sigma_c expressions "
                            "(leave it out to fit it from the campaign's extremal member)")
    name = head.get("name", path.stem)
    if not isinstance(name, str) or not _NAME.match(name):
        raise CampaignError("campaign.name", name, "letters, digits, '_' and '-' (it names the directory)")
    base = d.get("base", {})
    if not isinstance(base, dict):
        raise CampaignError("base", base, "a scene table (lattice, model, protocol, run, observables, engine)")
    _refuse_owned("base", base)
    try:
        _scene.scene_from_dict(base)
    except _scene.SceneError as exc:
        raise CampaignError(f"base.{exc.field}", exc.value, exc.allowed) from None
    members = d.get("members")
    if not isinstance(members, list) or not members or not all(isinstance(m, dict) for m in members):
        raise CampaignError("members", members, "a non-empty array of tables ([[members]])")
    runs, names, outputs = [], set(), set()
    for i, m in enumerate(members):
        w = f"members[{i}]"
        for k in m:
            if k not in MEMBER_KEYS:
                raise CampaignError(f"{w}.{k}", m[k], f"unknown key; a member has {', '.join(MEMBER_KEYS)}")
        mname = m.get("name")
        if not isinstance(mname, str) or not _NAME.match(mname):
            raise CampaignError(f"{w}.name", mname, "letters, digits, '_' and '-' (it names the output files)")
        if mname in names:
            raise CampaignError(f"{w}.name", mname, "a name no other member has")
        names.add(mname)
        kind = m.get("protocol")
        if kind not in _scene.PROTOCOLS:
            raise CampaignError(f"{w}.protocol", kind, "one of " + ", ".join(_scene.PROTOCOLS))
        sizes = m.get("sizes")
        if (not isinstance(sizes, list) or not sizes
                or not all(isinstance(L, int) and not isinstance(L, bool) and L >= 2 for L in sizes)):
            raise CampaignError(f"{w}.sizes", sizes, "a non-empty list of integers L >= 2")
        if len(set(sizes)) != len(sizes):
            raise CampaignError(f"{w}.sizes", sizes, "each size at most once")
        params = [None]
        for pname, allowed_kind in (("sigma", "fixed_stress"), ("fraction", "fixed_rate")):
            if pname not in m:
                if kind == allowed_kind == "fixed_stress":
                    raise CampaignError(f"{w}.sigma", None, "a list of Sigma values (a fixed_stress member needs it)")
                continue
            if kind != allowed_kind:
                raise CampaignError(f"{w}.{pname}", m[pname], f"only for protocol = \"{allowed_kind}\" members")
            vals = m[pname]
            if pname == "sigma":
                if not isinstance(vals, list) or not vals:
                    raise CampaignError(f"{w}.sigma", vals, "a non-empty list, each entry " + SIGMA_FORMS)
                entries = [_sigma_entry(f"{w}.sigma", v) for v in vals]
                nums = [a for a, _ in entries if a is not None]
                offs = [b for _, b in entries if b is not None]
                if len(set(nums)) != len(nums) or len(set(offs)) != len(offs):
                    raise CampaignError(f"{w}.sigma", vals, "each value at most once")
                if offs and sigma_c is not None and len({*nums, *(relative_sigma(sigma_c, o) for o in offs)}) \
                        != len(vals):
                    raise CampaignError(f"{w}.sigma", vals, f"each value at most once (with campaign.sigma_c = "
                                        f"{sigma_c!r} an expression gives another entry's Sigma)")
                params = [("sigma", a) if a is not None else ("sigma_c", b) for a, b in entries]
                continue
            if (not isinstance(vals, list) or not vals
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)):
                raise CampaignError(f"{w}.{pname}", vals, "a non-empty list of numbers")
            if len(set(map(float, vals))) != len(vals):
                raise CampaignError(f"{w}.{pname}", vals, "each value at most once")
            params = [(pname, float(v)) for v in vals]
        per = {}
        for key, integer in (("realisations", True), ("warmup_strain", False), ("strain", False)):
            if key not in m:
                raise CampaignError(f"{w}.{key}", None, "required (a value per size: " +
                                    ("an integer or a table keyed by L)" if integer else
                                     "a number, a table keyed by L or a rule in L)"))
            per[key] = _per_size(f"{w}.{key}", m[key], sizes, integer)
        rule = _rule(w, m)
        eq_engine, eq_start = _equilibration_options(w, m)
        tiled_floor = _tiled_floor(w, m)
        if eq_start == "tiled":  # every size but the smallest starts from the member's L/2; the smallest fresh
            odd = [L for L in sizes if L != min(sizes) and (L % 2 or L // 2 not in sizes)]
            if odd:
                raise CampaignError(f"{w}.equilibration.start", "tiled", f"sizes whose L/2 is a size of the member "
                                    f"too (all but the smallest, which starts fresh); L = {odd[0]} has no "
                                    f"L/2 = {odd[0] / 2:g} among {sorted(sizes)}")
        over = m.get("scene", {})
        if not isinstance(over, dict):
            raise CampaignError(f"{w}.scene", over, "a scene table (lattice, model, protocol, ...)")
        _refuse_owned(f"{w}.scene", over)
        tmpl = _merge(base, over)
        for L in sizes:
            for prm in params:
                sd = _merge(tmpl, {"lattice": {"L": L}, "protocol": {"kind": kind},
                                   "run": {"realisations": per["realisations"][L],
                                           "warmup_strain": per["warmup_strain"][L], "strain": per["strain"][L]}})
                if kind == "fixed_stress" and not (sd.get("observables") or {}).get("record"):
                    sd = _merge(sd, {"observables": {"record": list(FIXED_STRESS_RECORD)}})
                rel = {}
                if prm is not None and prm[0] == "sigma_c":  # Sigma_c + offset: resolved now, or waiting
                    off, expr = prm[1], expr_name(prm[1])
                    rel = {"sigma_expr": expr, "offset": off}
                    if sigma_c is not None:
                        rel["sigma_from"] = "campaign.sigma_c"
                        prm = ("sigma", relative_sigma(sigma_c, off))
                    else:  # validated at a placeholder Sigma, then set to nan until Sigma_c is fitted
                        prm = ("sigma", 0.5)
                    label = param_label(None, expr)
                    at = f"{w} (L={L}, sigma={expr}" + (f"={prm[1]:g}" if sigma_c is not None else "") + ")"
                else:
                    label = param_label(prm)
                    at = f"{w} (L={L}" + (f", {prm[0]}={prm[1]:g}" if prm else "") + ")"
                stem = output_stem(mname, L, label)
                if prm is not None:
                    sd = _merge(sd, {"protocol": {prm[0]: prm[1]}})
                if rule is not None:
                    sd = _merge(sd, {"run": {"branch_from": state_file_name(stem)}})
                try:
                    scene = _scene.scene_from_dict(sd)
                except _scene.SceneError as exc:
                    raise CampaignError(f"{at}: {exc.field}", exc.value, exc.allowed) from None
                if rel and sigma_c is None:
                    scene = scene.replace(protocol=dataclasses.replace(scene.protocol, sigma=math.nan))
                    prm = ("sigma", math.nan)
                out = stem + ".h5"
                if out in outputs:
                    raise CampaignError(f"{w}.name", mname, f"output names must be distinct ({out} twice)")
                outputs.add(out)
                run_rule = rule
                if rule is not None and eq_start == "tiled" and L != min(sizes):
                    run_rule = dataclasses.replace(rule, min_strain_per_L=tiled_floor)
                if run_rule is not None:
                    try:
                        run_rule.validate(L)
                    except _scene.SceneError as exc:
                        raise CampaignError(f"{at}: {w}.{exc.field}", exc.value, exc.allowed) from None
                if eq_engine:
                    try:
                        _scene.validate(scene.replace(engine=dataclasses.replace(scene.engine, **dict(eq_engine))))
                    except _scene.SceneError as exc:
                        raise CampaignError(f"{at}: {w}.equilibration ({exc.field})", exc.value,
                                            exc.allowed) from None
                # a tiled start: the state of this member's run at L/2 with the same Sigma, by its name
                tile_from = (state_file_name(output_stem(mname, L // 2, label))
                             if eq_start == "tiled" and L != min(sizes) else None)
                runs.append(Run(mname, i, L, prm, scene, out, run_rule, pos=len(runs), eq_engine=eq_engine,
                                tile_from=tile_from, **rel))
    for r in runs:
        if r.waiting:
            r.sigma_from = _sigma_source(r, runs, members)
    desc = head.get("description", "")
    return Campaign(name, path, desc if isinstance(desc, str) else str(desc),
                    [r for r in runs if not r.waiting], [r for r in runs if r.waiting],
                    None if sigma_c is None else float(sigma_c))


def sigma_c_model(scene: _scene.Scene) -> tuple:
    """What Sigma_c depends on, of a scene: lattice.d and the model settings SIGMA_C_MODEL."""
    return (scene.lattice.d,) + tuple(getattr(scene.model, k) for k in SIGMA_C_MODEL)


def _sigma_source(run: Run, runs: list, members: list) -> str:
    """The extremal member whose Sigma_c a waiting run takes: the one member of a signal protocol with the
    run's dimension and model (SIGMA_C_MODEL) and at least two sizes; CampaignError naming its sigma if none
    or several."""
    from .. import registry
    w = f"members[{run.index}].sigma"
    ext = {}
    for r in runs:
        if registry.protocol(r.scene.protocol.kind).analysis_role == "signal":
            ext.setdefault(r.member, []).append(r)
    want = sigma_c_model(run.scene)
    same_d = [m for m, rs in ext.items() if rs[0].scene.lattice.d == run.scene.lattice.d]
    match = [m for m in same_d if sigma_c_model(ext[m][0].scene) == want]
    how = ("give campaign.sigma_c (a number), or add an extremal member of the same lattice.d and model ("
           + ", ".join(f"model.{k}" for k in SIGMA_C_MODEL) + ") to fit it from")
    if not match:
        why = (f"the campaign has no extremal member of d = {run.scene.lattice.d}" if not same_d else
               f"the extremal member(s) of d = {run.scene.lattice.d} ({', '.join(same_d)}) have another model")
        raise CampaignError(w, run.sigma_expr, f"a Sigma_c expression needs a Sigma_c: {why}; {how}")
    if len(match) > 1:
        raise CampaignError(w, run.sigma_expr, f"a Sigma_c expression needs one Sigma_c: the extremal members "
                            f"{', '.join(match)} could each give it; give campaign.sigma_c (a number)")
    if len({r.L for r in ext[match[0]]}) < 2:
        raise CampaignError(w, run.sigma_expr, f"a Sigma_c expression needs Sigma_c fitted against L: the "
                            f"extremal member {match[0]} has one size; give it two or more, or campaign.sigma_c")
    return match[0]


def _rule(w: str, m: dict):
    """The member's equilibration rule (branching.Rule) when ``branch = true``, else None."""
    from ..branching import Rule
    branch = m.get("branch", False)
    if not isinstance(branch, bool):
        raise CampaignError(f"{w}.branch", branch, "true or false (true: equilibrate once per size and Sigma, "
                            "then branch every realisation from that state)")
    eq = m.get("equilibration", {})
    if eq and not branch:
        raise CampaignError(f"{w}.equilibration", eq, "only with branch = true")
    if not isinstance(eq, dict):
        raise CampaignError(f"{w}.equilibration", eq, "a table of the equilibration rule's keys")
    fields = {f.name: f for f in dataclasses.fields(Rule)}
    vals = {}
    for k, v in eq.items():
        if k in EQUILIBRATION_OPTIONS or k == "tiled_min_strain_per_L":
            continue
        if k not in fields:
            raise CampaignError(f"{w}.equilibration.{k}", v, f"unknown key; the rule has {', '.join(fields)}, "
                                f"and the start and engine of the equilibration {', '.join(EQUILIBRATION_OPTIONS)}")
        want = type(fields[k].default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (want is int and not float(v).is_integer()):
            raise CampaignError(f"{w}.equilibration.{k}", v, "an integer" if want is int else "a number")
        vals[k] = want(v)
    return Rule(**vals) if branch else None


#: The rule's floor (min_strain_per_L) of an equilibration from a tiled start, unless the member sets
#: ``tiled_min_strain_per_L``: a quarter of the fresh floor, the value measured at 2D L = 128 and 256 at
#: Sigma_c (docs/campaigns.md, "Cheaper equilibrations").
TILED_FLOOR = 0.25

#: Keys of [members.equilibration] beside the rule's: how the equilibration starts and what engine it runs
#: (its branches run the member's scene as it is). docs/campaigns.md, "Cheaper equilibrations", says what each
#: was measured to cost in bias.
EQUILIBRATION_OPTIONS = {
    "start": ("fresh", "tiled"),  # tiled: from the member's stationary state of L/2, tiled 2^d times
    "dynamics": ("exact", "auto", "stepped"),  # engine.dynamics of the equilibration only
    "precision": ("float64", "float32"),  # engine.precision of the equilibration only
}


def _tiled_floor(w: str, m: dict) -> float:
    eq = m.get("equilibration", {}) if isinstance(m.get("equilibration", {}), dict) else {}
    v = eq.get("tiled_min_strain_per_L", TILED_FLOOR)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
        raise CampaignError(f"{w}.equilibration.tiled_min_strain_per_L", v, "a number >= 0 (the floor of a "
                            "tiled start, per unit of L)")
    if "tiled_min_strain_per_L" in eq and eq.get("start") != "tiled":
        raise CampaignError(f"{w}.equilibration.tiled_min_strain_per_L", v, 'only with start = "tiled"')
    return float(v)


def _equilibration_options(w: str, m: dict) -> tuple[tuple, str]:
    """((engine key, value), ...) and the start ("fresh" | "tiled") of the member's equilibration."""
    eq = m.get("equilibration", {}) if isinstance(m.get("equilibration", {}), dict) else {}
    engine, start = [], "fresh"
    for k, allowed in EQUILIBRATION_OPTIONS.items():
        if k not in eq:
            continue
        v = eq[k]
        if not isinstance(v, str) or v not in allowed:
            raise CampaignError(f"{w}.equilibration.{k}", v, "one of " + ", ".join(f'"{a}"' for a in allowed))
        if k == "start":
            start = v
        elif v != allowed[0]:
            engine.append((k, v))
    return tuple(engine), start


def load(path) -> Campaign:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise CampaignError("campaign file", str(p), f"a readable file ({exc.strerror})") from None
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError("campaign file", str(p), f"valid TOML ({exc})") from None
    return parse(d, p)
