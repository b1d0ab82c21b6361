"""Equilibrate once, branch many (epm_mpi.branching): the state file, determinism, restart, merge, bad input,
and that branches at the default decorrelation strain are as independent as fresh realisations."""
from __future__ import annotations

import dataclasses
import json

import h5py
import numpy as np
import pytest
from scipy import stats

from epm_mpi import branching, merge, restart, store
from epm_mpi.observables import SIGNAL_FIELDS
from epm_mpi.protocols import Realisation
from epm_mpi.scene import SceneError, scene_from_dict
from h5compare import assert_same_file
from mpi_helpers import command, env, needs_mpirun, run

BASE = {"lattice": {"L": 16}, "run": {"realisations": 4, "warmup_strain": 20.0, "strain": 2.0, "blocks": 4}}


def _scene(over=None, **run):
    d = {k: dict(v) for k, v in BASE.items()}
    for sec, vals in (over or {}).items():
        d.setdefault(sec, {}).update(vals)
    d["run"].update(run)
    return scene_from_dict(d)


@pytest.fixture(scope="module")
def state_file(tmp_path_factory):
    """An equilibrated 2D extremal L = 16 state, written as `equilibrate` writes it."""
    p = tmp_path_factory.mktemp("eq") / "eq.h5"
    q = run(["equilibrate", "--set", "lattice.L=16", "-o", str(p), "-q"])
    assert q.returncode == 0, q.stderr
    return p


def _branch(state_file, **run):
    return _scene(branch_from=str(state_file), **run)


def test_equilibration_stops_by_its_rule_and_records_it(state_file):
    st = store.read_state_file(state_file)
    rec = st["record"]
    assert rec["stationary"] and rec["at_rest"]
    rule = branching.Rule(**rec["rule"])
    assert len(rec["blocks"]) >= rule.min_blocks
    # the last check passed the rule, every earlier one (after min_blocks) did not
    z = [max(c["z"].values()) for c in rec["checks"]]
    assert z[-1] <= rule.z_max and all(v > rule.z_max for v in z[:-1])
    assert rec["strain"] >= rule.min_blocks * rec["block_strain"]
    assert rec["strain"] >= rule.min_strain_per_L * 16  # the floor: L of strain at L = 16
    assert set(st["arrays"]) == set(branching.BRANCH_KEYS)
    assert st["digest"] == store.state_digest(st["arrays"])


def test_equilibration_goes_on_while_the_block_series_trends():
    """A rule too strict to pass runs to max_strain, and the state says it is not stationary (refused)."""
    sc = _scene()
    real, rec = branching.equilibrate(sc, branching.Rule(z_max=1e-9, max_strain=3.0, block=0.1,
                                                         min_strain_per_L=0.0))
    assert not rec["stationary"] and rec["strain"] >= 3.0
    assert len(rec["checks"]) == len(rec["blocks"]) - 20 + 1


def test_a_damaged_state_file_is_refused(state_file, tmp_path):
    p = tmp_path / "edited.h5"
    p.write_bytes(state_file.read_bytes())
    with h5py.File(p, "r+") as f:
        f["state/s"][0] += 1e-9
    with pytest.raises(store.StateFileError, match="digest"):
        store.read_state_file(p)


def test_branches_are_deterministic_and_differ_by_index(state_file):
    sc = _branch(state_file)
    br = branching.load(sc)
    a = Realisation(sc, 1, branch=br).run().to_dict()
    b = Realisation(sc, 1, branch=br).run().to_dict()
    c = Realisation(sc, 2, branch=br).run().to_dict()
    assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a if k != "totals")
    assert not np.array_equal(a["S_counts"], c["S_counts"])
    # the branch starts where the equilibration ended: its strain continues from there
    real = Realisation(sc, 0, branch=br)
    assert real.strain == pytest.approx(br.record["strain"], rel=1e-12)
    assert real.state.int_scalars[0] == 0  # at rest


def test_a_checkpointed_branch_resumes_bitwise(state_file):
    sc = _branch(state_file, strain=3.0)
    sc = sc.replace(engine=dataclasses.replace(sc.engine, chunk_events=100))
    br = branching.load(sc)
    whole = Realisation(sc, 3, branch=br).run().to_dict()
    part = Realisation(sc, 3, branch=br)
    while part.stage == "warmup":  # through its decorrelation, then stopped in its recording
        part.advance()
    part.advance()
    assert part.stage == "record"
    resumed = Realisation.from_state(sc, 3, part.get_state()).run().to_dict()
    for k in whole:
        w, r = np.asarray(whole[k]), np.asarray(resumed[k])
        if k == "totals":
            w, r = w[:2], r[:2]
        assert np.array_equal(w, r, equal_nan=True), k


@needs_mpirun
def test_branched_run_is_the_same_on_one_and_two_ranks(state_file, tmp_path):
    args = ["run", "--set", "lattice.L=16", "--set", f"run.branch_from={state_file}", "--set", "run.strain=2",
            "--set", "run.realisations=3", "-q"]
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    q = run(args + ["-o", str(a)])
    assert q.returncode == 0, q.stderr
    q = run(args + ["-o", str(b)], n=2)
    assert q.returncode == 0, q.stderr
    assert_same_file(a, b)
    with h5py.File(a) as f:
        assert f.attrs["branch_digest"] == store.read_state_file(state_file)["digest"]
        eq = json.loads(f.attrs["branch_equilibration"])
        assert eq["stationary"] and eq["strain"] > 0


def test_a_run_without_branch_stores_its_empty_branch_setting(tmp_path):
    """The stored scene says exactly what ran (issue 37): the unset branch settings too."""
    sc = _scene()
    assert 'branch_from = ""' in sc.to_toml() and 'decorrelation_strain = "nan"' in sc.to_toml()
    assert "branch_from" not in sc.to_dict()["run"]


def test_restart_refuses_a_changed_state_file(state_file, tmp_path):
    sc = _branch(state_file)
    ck = tmp_path / "ck"
    restart.Checkpoint.create(ck, sc, branch_digest="0" * 64)
    with pytest.raises(restart.CheckpointError, match="state file changed"):
        restart.Checkpoint.resume(ck, sc, branch_digest=branching.load(sc).digest)


def test_merge_refuses_parts_from_two_branch_states(state_file, tmp_path):
    other = tmp_path / "eq2.h5"
    q = run(["equilibrate", "--set", "lattice.L=16", "--set", "run.seed=5", "-o", str(other), "-q"])
    assert q.returncode == 0, q.stderr
    parts = []
    for first, st in ((0, state_file), (2, other)):
        out = tmp_path / f"p{first}.h5"
        q = run(["run", "--set", "lattice.L=16", "--set", f"run.branch_from={st}", "--set", "run.strain=1",
                 "--set", "run.realisations=2", "--set", f"run.first_realisation={first}", "-q", "-o", str(out)])
        assert q.returncode == 0, q.stderr
        parts.append(out)
    q = run(["merge", *map(str, parts), "-o", str(tmp_path / "all.h5")])
    assert q.returncode == 2 and "different states" in q.stderr, q.stderr
    assert not (tmp_path / "all.h5").exists()
    # parts of one branch state merge, and keep its digest
    out = tmp_path / "p2same.h5"
    q = run(["run", "--set", "lattice.L=16", "--set", f"run.branch_from={state_file}", "--set", "run.strain=1",
             "--set", "run.realisations=2", "--set", "run.first_realisation=2", "-q", "-o", str(out)])
    assert q.returncode == 0, q.stderr
    merged, _ = merge.merge_files([parts[0], out], tmp_path / "ok.h5")
    with h5py.File(merged) as f:
        assert f.attrs["branch_digest"] == store.read_state_file(state_file)["digest"]


@pytest.mark.parametrize("setting, value, says", [
    ("lattice.L", "8", "lattice.L: 16 (state file) vs 8 (here)"),
    ("lattice.d", "3", "lattice.d: 2 (state file) vs 3 (here)"),
    ("protocol.kind", "fixed_stress", "protocol.kind: 'extremal' (state file)"),
    ("model.eps", "0.05", "model.eps"),
])
def test_a_state_of_another_scene_is_refused_with_exit_2(state_file, tmp_path, setting, value, says):
    out = tmp_path / "o.h5"
    q = run(["run", "--set", "lattice.L=16", "--set", f"run.branch_from={state_file}", "--set", f"{setting}={value}",
             "-q", "-o", str(out)])
    assert q.returncode == 2 and "run.branch_from" in q.stderr and says in q.stderr, q.stderr
    assert not out.exists() and not restart.default_dir(out).exists()


def test_a_state_at_another_sigma_is_refused(tmp_path):
    p = tmp_path / "fs.h5"
    q = run(["equilibrate", "--set", "lattice.L=16", "--set", "protocol.kind=fixed_stress",
             "--set", "protocol.sigma=0.4", "-o", str(p), "-q"])
    assert q.returncode == 0, q.stderr
    with pytest.raises(SceneError, match=r"protocol.sigma: 0.4 \(state file\) vs 0.45 \(here\)"):
        branching.load(scene_from_dict({"lattice": {"L": 16}, "protocol": {"kind": "fixed_stress", "sigma": 0.45},
                                        "run": {"branch_from": str(p)}}))


@pytest.mark.parametrize("what", ["missing", "results file", "text file"])
def test_a_file_that_is_not_a_state_file_is_refused_with_exit_2(tmp_path, what):
    p = tmp_path / "x.h5"
    if what == "results file":
        q = run(["run", "--set", "lattice.L=8", "--set", "run.realisations=1", "--set", "run.strain=1", "-q",
                 "-o", str(p)])
        assert q.returncode == 0
    elif what == "text file":
        p.write_text("not hdf5")
    out = tmp_path / "o.h5"
    before = sorted(tmp_path.iterdir())
    q = run(["run", "--set", "lattice.L=8", "--set", f"run.branch_from={p}", "-q", "-o", str(out)])
    assert q.returncode == 2 and "run.branch_from" in q.stderr, q.stderr
    assert sorted(tmp_path.iterdir()) == before


def test_decorrelation_strain_without_branch_is_refused():
    with pytest.raises(SceneError, match="run.decorrelation_strain"):
        _scene(decorrelation_strain=1.0)
    with pytest.raises(SceneError, match="run.decorrelation_strain"):
        _scene(branch_from="x.h5", decorrelation_strain=-1.0)


def _onset_stress(o: dict) -> float:
    sb = o["signal_blocks"]
    f = {k: i for i, k in enumerate(SIGNAL_FIELDS)}
    return float(sb[:, f["int_sigma"]].sum() / sb[:, f["dgamma"]].sum())


def _variance_ratio(decorrelation: float, n: int = 96):
    """Between-realisation variance of <Sigma> over a short recording, branched over independent, and the
    one-sided F-test probability of a ratio that small if they were alike."""
    base = {"lattice": {"L": 16}, "run": {"warmup_strain": 20.0, "strain": 0.3, "blocks": 1}}
    fresh = scene_from_dict(base)
    real, rec = branching.equilibrate(fresh)
    br = branching.Branch("(memory)", fresh, real.branch_arrays(), "-", rec)
    sb = scene_from_dict({**base, "run": {**base["run"], "branch_from": "(memory)",
                                          "decorrelation_strain": decorrelation}})
    b = [_onset_stress(Realisation(sb, i, branch=br).run().to_dict()) for i in range(n)]
    f = [_onset_stress(Realisation(fresh, 10_000 + i).run().to_dict()) for i in range(n)]
    ratio = np.var(b, ddof=1) / np.var(f, ddof=1)
    return ratio, float(stats.f.cdf(ratio, n - 1, n - 1))


def test_branches_at_the_default_decorrelation_are_no_more_alike_than_independent_ones():
    """The per-realisation mean stress of a short recording: branched realisations at the default
    decorrelation strain vary as much as fresh ones; with no decorrelation they are measurably alike."""
    default = branching.default_decorrelation(scene_from_dict({"lattice": {"L": 16}}))
    ratio, p = _variance_ratio(default)
    assert p > 0.01, f"branches at decorrelation_strain = {default} vary less than fresh realisations " \
                     f"(variance ratio {ratio:.2f}, p = {p:.2g})"
    ratio0, p0 = _variance_ratio(0.0)
    assert p0 < 0.01, f"the test cannot see shared starts (ratio {ratio0:.2f}, p = {p0:.2g} at decorrelation 0)"


def test_a_branch_whose_scene_leaves_the_decorrelation_unset_discards_the_default_strain(state_file):
    """Through the scene and the run (issue 28): `run.decorrelation_strain` left unset, the realisation runs
    the default of its protocol and dimension past the state before it records, not zero."""
    sc = _branch(state_file)
    assert np.isnan(sc.run.decorrelation_strain)  # unset in the scene
    default = branching.DECORRELATION_STRAIN[(sc.protocol.kind, sc.lattice.d)]
    assert default > 0
    g0 = float(store.read_state_file(state_file)["arrays"]["sc"][branching.core.GAMMA])
    r = Realisation(sc, 1, branch=branching.load(sc))
    r.run()
    discarded = (r.gamma_start - g0) / sc.N
    # at least the default (the run stops at the first rest past it: one avalanche of slack at L = 16)
    assert default <= discarded < default + 0.5, discarded
