"""Every registered protocol is tested the day it is registered; a half-registered one fails loudly.

The tests below are parametrised over ``registry.PROTOCOLS``: each protocol needs a tiny case in
``PROTOCOL_CASES`` (and a rule in ``tests/reference.py``), and then gets the comparison with the
reference automaton, the bitwise restart through a state round trip, and a run through the CLI.
"""
from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest

from epm_mpi import cli, protocols, registry
from epm_mpi.protocols import Realisation, run_realisation
from epm_mpi.scene import SceneError, scene_from_dict

from reference import KNOWN_PROTOCOLS, reference_run

#: One tiny scene per registered protocol: what the parametrised tests run.
PROTOCOL_CASES = {
    "extremal": ("lattice.L=4", "run.warmup_strain=2", "run.strain=25",
                 "observables.record=S,T,signal,avalanches"),
    "fixed_stress": ("lattice.L=4", "protocol.kind=fixed_stress", "protocol.sigma=0.45", "run.warmup_strain=2",
                     "run.strain=25", "observables.record=S,T,avalanches"),
    "fixed_rate": ("lattice.L=4", "protocol.kind=fixed_rate", "protocol.fraction=0.13", "run.warmup_strain=2",
                   "run.strain=20", "observables.record=S,T,flow,avalanches", "observables.flow_windows=4"),
}
NAMES = list(registry.PROTOCOLS)


def _scene(name, *more):
    return scene_from_dict({}, list(PROTOCOL_CASES[name]) + list(more))


def test_every_registered_protocol_has_a_case_and_a_reference_rule():
    assert sorted(PROTOCOL_CASES) == sorted(registry.PROTOCOLS), "add the new protocol's tiny case here"
    missing = sorted(set(registry.PROTOCOLS) - set(KNOWN_PROTOCOLS))
    assert not missing, f"tests/reference.py has no rule for {missing}"


@pytest.mark.parametrize("name", NAMES)
def test_engine_equals_the_reference(name):
    sc = _scene(name)
    assert sc.protocol.kind == name
    out, ref = run_realisation(sc, 1), reference_run(sc, 1)
    c = ref["counts"]
    np.testing.assert_array_equal(out["counts"], [c["events"], c["avalanches"], c["kicks"], c["loads"]])
    assert out["counts"][0] > 100, "case too short for the comparison"
    np.testing.assert_allclose(out["totals"][:2], [ref["strain"], ref["time"]], rtol=1e-10)
    av = ref["aval"]
    assert out["aval_S"].size == av["S"].size
    np.testing.assert_allclose(out["aval_S"], av["S"], rtol=1e-10)
    np.testing.assert_allclose(out["aval_sigma0"], av["sigma0"], rtol=0, atol=1e-11)
    if "flow" in sc.record:
        np.testing.assert_allclose(out["flow_windows"], ref["flow_windows"], rtol=1e-10)


@pytest.mark.parametrize("name", NAMES)
def test_restart_through_a_state_round_trip_is_bitwise(name):
    # small chunks: a checkpoint is taken between chunks, and the drift of Sigma is sampled at their ends
    sc = _scene(name, "engine.chunk_events=41")
    straight = run_realisation(sc, 3)
    r = Realisation(sc, 3)
    for _ in range(5):  # part way, then on from a copy of the state
        r.advance()
    assert not r.done
    r = Realisation.from_state(sc, 3, r.get_state())
    resumed = r.run().to_dict()
    assert sorted(straight) == sorted(resumed)
    for k in straight:
        a, b = np.asarray(straight[k]), np.asarray(resumed[k])
        if k == "totals":  # the last column is wall seconds
            a, b = a[:2], b[:2]
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), k


@pytest.mark.parametrize("name", NAMES)
def test_cli_run_writes_the_protocols_observables(name, tmp_path):
    out = tmp_path / f"{name}.h5"
    sets = [a for s in PROTOCOL_CASES[name] for a in ("--set", s)]
    assert cli.main(["run", *sets, "--set", "run.realisations=2", "-o", str(out), "-q"]) == 0
    with h5py.File(out, "r") as f:
        assert f["scene/protocol"].attrs["kind"] == name
        have = set(f["realisations"])
    # one dataset that each observable writes (observables.py)
    written = {"S": "S_counts", "T": "T_counts", "px": "px_counts", "signal": "signal_blocks", "flow": "flow_windows",
               "avalanches": "aval_S"}
    missing = [o for o in _scene(name).record if written[o] not in have]
    assert not missing, f"{name}: recorded {missing} but the file has only {sorted(have)}"


# --- half-registered or unregistered protocols fail loudly ---

def test_an_unregistered_protocol_is_refused_naming_the_field():
    with pytest.raises(SceneError) as e:
        scene_from_dict({}, ["protocol.kind=oscillatory"])
    assert e.value.field == "protocol.kind" and "extremal" in str(e.value)


@pytest.mark.parametrize("change, words", [
    (dict(boundary="periodic"), "boundary"),
    (dict(analysis_role="oscillation"), "analysis_role"),
    (dict(default_record=("S", "strain_rate")), "default_record"),
    (dict(default_record=("signal",), allowed_record=("S",)), "within allowed_record"),
    (dict(engine_code="not a name"), "engine_code"),
])
def test_a_half_declared_protocol_is_an_error_naming_what_is_missing(change, words):
    base = dataclasses.asdict(registry.protocol("extremal")) | {"name": "oscillatory"}
    with pytest.raises(registry.RegistryError, match=words):
        registry.ProtocolSpec(**(base | change))


def test_a_protocol_without_an_engine_branch_fails_at_import(monkeypatch):
    spec = dataclasses.replace(registry.protocol("extremal"), name="oscillatory", engine_code="OSCILLATORY")
    monkeypatch.setitem(registry.PROTOCOLS, "oscillatory", spec)
    with pytest.raises(registry.RegistryError, match="oscillatory.*no engine branch"):
        protocols._engine_codes()


def test_registering_a_name_twice_is_an_error():
    with pytest.raises(registry.RegistryError, match="twice"):
        registry.register(registry.protocol("extremal"))


def test_the_reference_refuses_a_protocol_it_has_no_rule_for():
    sc = _scene("extremal")
    sc = dataclasses.replace(sc, protocol=dataclasses.replace(sc.protocol, kind="oscillatory"))
    with pytest.raises(NotImplementedError, match="oscillatory"):
        reference_run(sc, 0)
