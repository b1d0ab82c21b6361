"""Scene parsing and validation: bad values are refused before any work, naming field, value and rule."""
import math

import pytest

from epm_mpi.scene import SceneError, Scene, load_scene, scene_from_dict, scene_from_toml, settings

BAD = [
    ("lattice.L=1", "lattice.L", "2"),
    ("lattice.L=0", "lattice.L", "2"),
    ("lattice.L=-4", "lattice.L", "2"),
    ("lattice.L=3.5", "lattice.L", "integer"),
    ("lattice.d=1", "lattice.d", "one of 2, 3"),
    ("lattice.d=4", "lattice.d", "one of 2, 3"),
    ("model.kernel=gaussian", "model.kernel", "eshelby"),
    ("model.discretisation=spectral", "model.discretisation", "continuum"),
    ("model.eps=-0.1", "model.eps", "inverted"),
    ("model.eps=nan", "model.eps", "[0, 1]"),
    ("model.init_width=-1", "model.init_width", ">= 0"),
    ("protocol.kind=oscillatory", "protocol.kind", "extremal"),
    ("protocol.kick=random", "protocol.kick", "propagator"),
    ("protocol.A=0", "protocol.A", "> 0"),
    ("protocol.A=-1", "protocol.A", "> 0"),
    ("protocol.sigma=inf", "protocol.sigma", "finite"),
    ("protocol.fraction=0", "protocol.fraction", "(0, 1]"),
    ("run.strain=-1", "run.strain", "> 0"),
    ("run.strain=0", "run.strain", "> 0"),
    ("run.warmup_strain=-5", "run.warmup_strain", ">= 0"),
    ("run.realisations=0", "run.realisations", ">= 1"),
    ("run.seed=-1", "run.seed", "2^63"),
    ("run.blocks=0", "run.blocks", ">= 1"),
    ("observables.record=S,Q", "observables.record", "one of"),
    ("observables.bins_per_decade=0", "observables.bins_per_decade", "[1, 100]"),
    ("engine.dynamics=magic", "engine.dynamics", "exact"),
    ("engine.precision=float16", "engine.precision", "float64"),
    ("engine.dt=0", "engine.dt", "(0, 1]"),
    ("lattice.size=4", "lattice.size", "unknown setting"),
    ("physics.L=4", "physics", "unknown section"),
    ("lattice.L=abc", "lattice.L", "integer"),
    ("run.realisations=true", "run.realisations", "integer"),
    ("run.first_realisation=-1", "run.first_realisation", ">= 0"),
    ("run.first_realisation=2.5", "run.first_realisation", "integer"),
    ("run.first_realisation=abc", "run.first_realisation", "integer"),
    ("run.first_realisation=4611686018427387905", "run.first_realisation", "2^62"),
]


def test_first_realisation_sets_the_index_range():
    assert scene_from_dict({}).realisation_indices == range(0, 4)
    sc = scene_from_dict({"run": {"first_realisation": 16, "realisations": 16}})
    assert sc.realisation_indices == range(16, 32)
    assert scene_from_toml(sc.to_toml()).run.first_realisation == 16
    # a scene written before the setting existed reads as the range from 0
    old = scene_from_toml("[run]\nrealisations = 3\n")
    assert old.realisation_indices == range(0, 3)


@pytest.mark.parametrize("item,field,allowed", BAD)
def test_bad_values_are_refused_with_field_value_and_rule(item, field, allowed):
    with pytest.raises(SceneError) as ei:
        scene_from_dict({}, [item])
    msg = str(ei.value)
    assert ei.value.field == field
    assert field in msg and allowed in msg
    value = item.split("=", 1)[1]
    assert value.split(",")[-1] in msg


@pytest.mark.parametrize("over,field", [
    (["observables.record=signal", "protocol.kind=fixed_stress"], "observables.record"),
    (["observables.record=px", "protocol.kind=fixed_rate"], "observables.record"),
    (["observables.record=flow"], "observables.record"),
    (["protocol.kind=fixed_rate", "protocol.fraction=0.001", "lattice.L=8"], "protocol.fraction"),
    (["observables.record=S,S"], "observables.record"),
    (["protocol.kind=fixed_stress", "model.boundary=fixed_strain"], "model.boundary"),
    (["model.boundary=fixed_stress"], "model.boundary"),
    (["protocol.kind=fixed_rate", "model.boundary=fixed_stress"], "model.boundary"),
])
def test_meaningless_combinations_are_refused(over, field):
    with pytest.raises(SceneError) as ei:
        scene_from_dict({}, over)
    assert ei.value.field == field


def test_defaults_reproduce_spec():
    s = scene_from_dict({})
    assert (s.lattice.d, s.model.kernel, s.model.discretisation, s.model.eps) == (2, "eshelby", "continuum", 0.1)
    assert s.protocol.kind == "extremal" and s.protocol.A == 1.0 and s.protocol.kick == "propagator"
    assert s.engine.dynamics == "exact" and s.engine.precision == "float64"
    assert s.record == ("S", "T", "signal")
    assert scene_from_dict({}, ["protocol.kind=fixed_stress"]).record == ("S", "T", "px")


def test_toml_round_trip_and_overrides(tmp_path):
    s = scene_from_dict({}, ["lattice.L=24", "observables.record=S,px", "protocol.sigma=0.4", "model.eps=0"])
    text = s.to_toml()
    assert scene_from_toml(text).to_toml() == text  # (nan, the 'unset' marker, is not == itself)
    assert scene_from_toml(text).lattice == s.lattice and scene_from_toml(text).observables == s.observables
    p = tmp_path / "s.toml"
    p.write_text(text)
    s2 = load_scene(p, ["lattice.d=3"])
    assert s2.lattice.d == 3 and s2.lattice.L == 24 and s2.record == ("S", "px")
    assert math.isnan(s2.model.init_sigma)


def test_bad_files(tmp_path):
    with pytest.raises(SceneError, match="cannot be read"):
        load_scene(tmp_path / "missing.toml")
    p = tmp_path / "bad.toml"
    p.write_text("[lattice\nL = 3")
    with pytest.raises(SceneError, match="not valid TOML"):
        load_scene(p)
    p.write_text("[lattice]\nL = 'big'\n")
    with pytest.raises(SceneError, match="lattice.L"):
        load_scene(p)


def test_every_setting_is_documented():
    seen = set()
    for sec, key, default, typ, doc, choices in settings():
        assert doc and len(doc) > 10, (sec, key)
        seen.add(f"{sec}.{key}")
    for required in ["lattice.d", "lattice.L", "model.kernel", "model.discretisation", "model.eps", "protocol.kind",
                     "protocol.sigma", "protocol.kick", "protocol.A", "run.realisations", "run.first_realisation", "run.seed",
                     "run.warmup_strain", "run.strain", "observables.record", "engine.dynamics", "engine.dt",
                     "engine.precision"]:
        assert required in seen
    assert isinstance(Scene().N, int)


def test_large_integers_from_set_are_exact():
    """--set strings reach integers beyond 2^53 exactly (a rounded seed would be another ensemble)."""
    sc = scene_from_dict({}, ["run.seed=9007199254740993", "run.first_realisation=9007199254740995"])
    assert sc.run.seed == 2 ** 53 + 1 and sc.run.first_realisation == 2 ** 53 + 3


@pytest.mark.parametrize("item,key,want", [
    ('observables.record=["flow"]', ("observables", "record"), ("flow",)),
    ("observables.record=['S', 'px']", ("observables", "record"), ("S", "px")),
    ("observables.record=S,px", ("observables", "record"), ("S", "px")),   # the comma list still works
    ("observables.record=[]", ("observables", "record"), ()),
    ("observables.record=", ("observables", "record"), ()),
    ('model.kernel="laplacian"', ("model", "kernel"), "laplacian"),
    ("model.kernel=laplacian", ("model", "kernel"), "laplacian"),
    ("lattice.L=1_6", ("lattice", "L"), 16),
    ("lattice.L=0x10", ("lattice", "L"), 16),
    ("lattice.L=16.0", ("lattice", "L"), 16),
    ("model.eps=1e-1", ("model", "eps"), 0.1),
    ("model.eps = 0.2", ("model", "eps"), 0.2),
    ('model.init_sigma="nan"', ("model", "init_sigma"), "nan"),
    ("model.init_sigma=nan", ("model", "init_sigma"), "nan"),
    ("protocol.sigma=+0.25", ("protocol", "sigma"), 0.25),
])
def test_set_takes_toml_values(item, key, want):
    """--set reads its value as TOML first (as a scene file would hold it), else as today's plain text."""
    s = scene_from_dict({"protocol": {"kind": "fixed_stress"}}, [item])
    got = getattr(getattr(s, key[0]), key[1])
    if want == "nan":
        assert math.isnan(got)
    else:
        assert got == want and type(got) is type(want)


@pytest.mark.parametrize("item,field,words", [
    ("run.realisations=true", "run.realisations", ["'true'", "integer"]),
    ("lattice.L=[8]", "lattice.L", ["'[8]'", "integer"]),
    ('observables.record=["S", "Q"]', "observables.record", ["Q", "one of"]),
    ("model.kernel=3", "model.kernel", ["'3'", "one of eshelby"]),
    ("lattice.L=8\nd = 3", "lattice.L", ["integer"]),  # one value, not a second key smuggled in
])
def test_set_values_that_fit_neither_way_are_refused(item, field, words):
    with pytest.raises(SceneError) as ei:
        scene_from_dict({}, [item])
    assert ei.value.field == field
    for w in words:
        assert w in str(ei.value), (w, str(ei.value))
