"""Cheaper equilibrations (issue 28): a start from the stationary state of L/2 tiled 2^d times, and approximate
dynamics or float32 for the equilibration only; recorded in the state file and in every branch's results file,
reported by `campaign fit`, and refused with exit 2 where a value makes no sense."""
from __future__ import annotations

import numpy as np
import pytest

from epm_mpi import branching, cli, observables, store
from epm_mpi import campaign as cp
from epm_mpi.ensemble import SerialComm
from epm_mpi.scene import SceneError, scene_from_dict

FS = {"protocol": {"kind": "fixed_stress", "sigma": 0.5}}


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    d = tmp_path_factory.mktemp("tile")
    out = {}
    for dim, L in ((2, 16), (3, 6)):
        sc = scene_from_dict({"lattice": {"d": dim, "L": L}, **FS})
        real, rec = branching.equilibrate(sc)
        p = d / f"s{dim}.h5"
        branching.write_state(p, sc, real, rec)
        out[dim] = (p, sc, real)
    return out


@pytest.mark.parametrize("dim", [2, 3])
def test_a_tiled_start_has_the_per_site_statistics_of_its_source_at_once(source, dim):
    p, small, real = source[dim]
    L = small.lattice.L
    big = scene_from_dict({"lattice": {"d": dim, "L": 2 * L}, **FS})
    t = branching._tiled_realisation(big, branching.tiled_start(p, big))
    n = 2 ** dim
    # every tile is the source, site by site (stress, plastic strain, flags)
    for got, want in ((t.state.stress, real.state.stress), (t.state.plastic_strain, real.state.plastic_strain),
                      (t.state.unstable, real.state.unstable)):
        g = got.reshape((2 * L,) * dim)
        for corner in np.ndindex(*(2,) * dim):
            tile = g[tuple(slice(c * L, (c + 1) * L) for c in corner)]
            assert np.array_equal(tile.reshape(-1), want), corner
    # the mean stress and the strain per site are the source's, and so is every value of x, n times over
    assert t.sigma() == real.sigma() and t.strain == real.strain
    assert np.array_equal(np.sort(t.x()), np.repeat(np.sort(real.x()), n))
    edges = observables.scene_edges(small)["x"]
    assert np.array_equal(np.histogram(t.x(), edges)[0], n * np.histogram(real.x(), edges)[0])  # P(x) bins
    # the conserved modes (SPEC §1): the source's on the even modes of 2L, times 2^d, and none on the odd
    Fs = real._modes()
    Fb = t._modes()
    small_mask = real.cmask
    big_even = Fb[tuple(slice(None, None, 2) for _ in range(dim))][..., : L // 2 + 1]
    assert np.allclose(big_even[small_mask], n * Fs[small_mask], rtol=0, atol=1e-9 * n * L ** dim)
    odd = t.cmask.copy()
    odd[tuple(slice(None, None, 2) for _ in range(dim))] = False
    assert np.abs(Fb[odd]).max() < 1e-9 * L ** dim
    # the default field carries nothing beyond the mean, and the tiled one neither
    assert np.abs(t.cmodes[1:]).max() < 1e-9 * L ** dim
    # the rule's floor counts from the start: a tiled equilibration with floor 1 L runs at least L more
    rb, rec = branching.equilibrate(big, branching.Rule(min_strain_per_L=1.0), start=branching.tiled_start(p, big))
    assert rec["start"]["kind"] == "tiled" and rec["start"]["source_L"] == L
    assert rec["strain"] - real.strain >= 2 * L


def test_a_tiled_start_is_refused_from_a_state_of_another_size_or_scene(source):
    p, small, _ = source[2]
    with pytest.raises(SceneError, match="L = 12"):
        branching.tiled_start(p, scene_from_dict({"lattice": {"L": 24}, **FS}))
    with pytest.raises(SceneError, match="protocol.sigma"):
        branching.tiled_start(p, scene_from_dict({"lattice": {"L": 32}, "protocol": {"kind": "fixed_stress",
                                                                                     "sigma": 0.51}}))


def test_a_tiled_start_is_an_equilibration_start_not_a_branch(source):
    """A tiled start goes to a Realisation as ``start=``: ``branch=`` takes only an equilibrated Branch (a
    tiled field is not stationary at L, and nothing may record from it), and the start discards nothing."""
    from epm_mpi.protocols import Realisation
    p, small, _ = source[2]
    big = scene_from_dict({"lattice": {"L": 2 * small.lattice.L}, **FS})
    tiled = branching.tiled_start(p, big)
    assert not hasattr(tiled, "discard_strain")
    with pytest.raises(TypeError, match="Branch"):
        Realisation(big, 0, branch=tiled)
    real = Realisation(big, 0, start=tiled)
    assert real.warmup_span == 0.0 and real.gamma_origin == float(tiled.arrays["sc"][branching.core.GAMMA])


CAMP = """
[base.lattice]
d = 2
[base.run]
seed = 3
[[members]]
name = "fs"
protocol = "fixed_stress"
sizes = [8, 16]
sigma = [0.5]
realisations = 2
warmup_strain = 1.0
strain = 2.0
branch = true
[members.equilibration]
start = "tiled"
dynamics = "auto"
"""


def test_a_campaign_equilibrates_tiled_with_approximate_dynamics_and_fit_reports_it(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text(CAMP)
    camp = cp.load(f)
    small, big = camp.runs
    assert small.tile_from is None and big.tile_from == small.state_file
    assert big.equilibration_scene.engine.dynamics == "auto" and big.scene.engine.dynamics == "exact"
    d = tmp_path / "dir"
    cp.run_campaign(camp, d, SerialComm(), log=None)
    rec = store.read_state_file(d / big.state_file)["record"]
    assert rec["start"]["kind"] == "tiled" and rec["start"]["source"].endswith(small.state_file)
    assert rec["dynamics"] == "auto"
    res = store.read_results(d / big.output)
    assert branching.shortcuts(__import__("json").loads(res["attrs"]["branch_equilibration"])) == [
        "equilibrated with engine.dynamics = auto", "equilibration started from the L = 8 state tiled"]
    (md,) = [tmp_path / "fit.md"]
    assert cli.main(["campaign", "fit", str(f), "--dir", str(d), "--markdown", str(md)]) in (0, 1)
    text = md.read_text()
    assert "equilibrated with engine.dynamics = auto (L = 8, 16)" in text
    assert "equilibration started from the L = 8 state tiled (L = 16)" in text


def test_a_tiled_run_names_the_state_of_its_own_sigma_at_half_its_size(tmp_path):
    """tile_from is the state file of the member's run at L/2 with the same Sigma (a number, or a Sigma_c
    expression), named by the function that names every state file; a remade source is named beside it."""
    f = tmp_path / "c.toml"
    f.write_text(CAMP.replace("sigma = [0.5]", 'sigma = [0.5, 0.51, "Sigma_c - 0.01"]')
                 .replace("[base.run]", "[campaign]\nsigma_c = 0.53\n[base.run]"))
    runs = cp.load(f).runs
    key = lambda r: (r.sigma_expr, r.param)  # noqa: E731 - the expression run's Sigma is resolved alike at every L
    assert len({key(r) for r in runs}) == 3 and len(runs) == 6
    for r in runs:
        if r.L == 8:
            assert r.tile_from is None
            continue
        (src,) = [s for s in runs if s.L == r.L // 2 and key(s) == key(r)]
        assert r.tile_from == src.state_file == src.scene.run.branch_from
        assert src.remade_state_file != src.state_file
        assert cp.spec.state_file_name(src.stem, remade_source=True) == src.remade_state_file


@pytest.mark.parametrize("edit, field", [
    ('start = "tiled"', "members[0].equilibration.start"),  # with sizes [8, 12]: 12 has no L/2
    ('dynamics = "fast"', "members[0].equilibration.dynamics"),
    ('precision = "float16"', "members[0].equilibration.precision"),
    ('start = 2', "members[0].equilibration.start"),
])
def test_bad_equilibration_settings_are_refused_with_exit_2(tmp_path, capsys, edit, field):
    text = CAMP.replace('start = "tiled"\ndynamics = "auto"', edit)
    if "tiled" in edit:
        text = text.replace("sizes = [8, 16]", "sizes = [8, 12]")
    f = tmp_path / "c.toml"
    f.write_text(text)
    rc = cli.main(["campaign", "plan", str(f), "--dir", str(tmp_path / "d")])
    err = capsys.readouterr().err
    assert rc == 2 and field in err, err
    assert not (tmp_path / "d").exists()


def test_a_tiled_size_added_after_the_state_files_were_dropped_remakes_its_sources(tmp_path):
    """A clone keeps the outputs, not the state files: a new size that tiles from L/2 has the L/2 state (and,
    recursively, its own source) equilibrated again under another name, and the done outputs stay done."""
    import shutil
    f = tmp_path / "c.toml"
    f.write_text(CAMP.replace('dynamics = "auto"\n', ''))
    d = tmp_path / "dir"
    cp.run_campaign(cp.load(f), d, SerialComm(), log=None)
    shutil.rmtree(d / "equilibration")  # as in a fresh clone
    f.write_text(CAMP.replace('dynamics = "auto"\n', '').replace("sizes = [8, 16]", "sizes = [8, 16, 32]")
                 .replace("strain = 2.0", "strain = {8 = 2.0, 16 = 2.0, 32 = 0.5}"))
    camp = cp.load(f)
    lines = []
    cp.run_campaign(camp, d, SerialComm(), log=lines.append)
    assert sum("done, skipped" in m for m in lines) == 2
    made = sorted(p.name for p in (d / "equilibration").glob("*.h5"))
    assert made == ["fs_L16_sigma0.5.source.state.h5", "fs_L32_sigma0.5.state.h5", "fs_L8_sigma0.5.source.state.h5"]
    rec = store.read_state_file(d / "equilibration" / "fs_L32_sigma0.5.state.h5")["record"]
    assert rec["start"]["kind"] == "tiled" and rec["start"]["source"].endswith("fs_L16_sigma0.5.source.state.h5")
    src = store.read_state_file(d / "equilibration" / "fs_L16_sigma0.5.source.state.h5")["record"]
    assert src["start"]["source"].endswith("fs_L8_sigma0.5.source.state.h5")
    assert (d / camp.runs[2].output).exists()
    assert all(cp.status(r, d) == "done" for r in camp.runs)
    # the remade sources have no output of their own: the tiled run they were made for pays for them
    log = cp.read_log(d)["runs"]
    srcs = [f"equilibration/fs_L{L}_sigma0.5.source.state.h5" for L in (16, 8)]
    spent = [cp.actual_core_hours(log[s]) for s in srcs]
    assert all(c > 0 for c in spent)
    assert cp.equilibration_core_hours(camp.runs[2], d) == pytest.approx(
        cp.actual_core_hours(log[camp.runs[2].state_file]) + sum(spent), rel=1e-12)
    for r in camp.runs[:2]:  # the sizes done before keep what their own equilibrations cost
        assert cp.equilibration_core_hours(r, d) == cp.actual_core_hours(log[r.state_file]) > 0


def test_a_tiled_start_has_its_own_floor_and_a_bad_one_is_refused(tmp_path, capsys):
    f = tmp_path / "c.toml"
    f.write_text(CAMP)
    small, big = cp.load(f).runs
    assert small.rule.min_strain_per_L == 1.0 and big.rule.min_strain_per_L == cp.spec.TILED_FLOOR == 0.25
    f.write_text(CAMP.replace('dynamics = "auto"', "tiled_min_strain_per_L = 0.5"))
    assert cp.load(f).runs[1].rule.min_strain_per_L == 0.5
    for text in (CAMP.replace('dynamics = "auto"', "tiled_min_strain_per_L = -1.0"),
                 CAMP.replace('start = "tiled"\ndynamics = "auto"', "tiled_min_strain_per_L = 0.5")):
        f.write_text(text)
        rc = cli.main(["campaign", "plan", str(f), "--dir", str(tmp_path / "d")])
        err = capsys.readouterr().err
        assert rc == 2 and "members[0].equilibration.tiled_min_strain_per_L" in err, err
