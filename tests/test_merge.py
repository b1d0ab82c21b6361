"""An ensemble split over jobs (run.first_realisation) and put back together (`merge`).

The contract: merging the files of disjoint index ranges of one scene gives the file that one run of
all those indices writes, dataset for dataset and bit for bit (wall times and provenance aside), and
every refusal exits 2 with nothing written.
"""
from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest

from epm_mpi import cli, ensemble, merge, store
from epm_mpi.protocols import run_realisation
from epm_mpi.restart import Checkpoint, CheckpointError
from epm_mpi.scene import scene_from_toml

from h5compare import assert_same_file
from mpi_helpers import env, needs_mpirun, run

TINY = """
[lattice]
d = 2
L = 8
[run]
realisations = 4
seed = 5
warmup_strain = 1.0
strain = 6.0
blocks = 3
[observables]
record = ["S", "T", "signal", "avalanches"]
"""

def _run(scene_path, out, first, n, *extra):
    code = cli.main(["run", str(scene_path), "--set", f"run.first_realisation={first}",
                     "--set", f"run.realisations={n}", "-o", str(out), "-q", *extra])
    assert code == 0 and out.exists()
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("runs")
    sc = d / "tiny.toml"
    sc.write_text(TINY)
    f = {"scene": sc}
    for name, first, n in (("A", 0, 2), ("B", 2, 2), ("C", 4, 1), ("ALL4", 0, 4), ("ALL5", 0, 5)):
        f[name] = _run(sc, d / f"{name}.h5", first, n)
    return f


@pytest.mark.parametrize("order", ["AB", "BA"])
def test_merge_equals_one_run(runs, tmp_path, order):
    out = tmp_path / "merged.h5"
    assert cli.main(["merge", *(str(runs[k]) for k in order), "-o", str(out)]) == 0
    assert_same_file(out, runs["ALL4"])
    with h5py.File(out, "r") as f:
        assert f.attrs["writer"] == "merge"
        jobs = json.loads(f.attrs["merged_from"])
        assert [(j["first_realisation"], j["realisations"]) for j in jobs] == [(0, 2), (2, 2)]
        assert f["realisations"].attrs["first_realisation"] == 0
        assert list(f["realisations/index"][()]) == [0, 1, 2, 3]


def test_the_comparison_sees_a_difference(runs, tmp_path):
    """The equality above is not vacuous: the file of another seed differs."""
    other = _run(runs["scene"], tmp_path / "seed6.h5", 0, 4, "--set", "run.seed=6")
    with pytest.raises(AssertionError):
        assert_same_file(other, runs["ALL4"])


def test_extending_a_merged_ensemble(runs, tmp_path):
    """Indices 4.. added later to a merged 0..3 is the same operation, and equals one run of 0..4."""
    ab = tmp_path / "AB.h5"
    abc = tmp_path / "ABC.h5"
    assert cli.main(["merge", str(runs["A"]), str(runs["B"]), "-o", str(ab)]) == 0
    assert cli.main(["merge", str(runs["C"]), str(ab), "-o", str(abc)]) == 0
    assert_same_file(abc, runs["ALL5"])
    with h5py.File(abc, "r") as f:  # the provenance lists the three jobs that computed rows
        jobs = json.loads(f.attrs["merged_from"])
    assert [(j["first_realisation"], j["realisations"]) for j in jobs] == [(0, 2), (2, 2), (4, 1)]
    assert all(j["writer"] == "serial" for j in jobs)


def test_split_rows_are_the_rows_of_one_run(runs):
    """Realisation i is the same whichever job computes it (seed fingerprint and observables)."""
    b, full = store.read_results(runs["B"]), store.read_results(runs["ALL4"])
    assert list(b["realisations"]["index"]) == [2, 3]
    assert b["scene"].run.first_realisation == 2 and b["scene"].realisation_indices == range(2, 4)
    for k in ("seed_state", "counts", "S_counts", "signal_blocks"):
        assert np.array_equal(b["realisations"][k], full["realisations"][k][2:4]), k
    direct = run_realisation(b["scene"], 3)
    assert np.array_equal(direct["S_counts"], b["realisations"]["S_counts"][1])
    assert np.array_equal(direct["aval_S"], b["ragged"]["aval_S"][1])
    ss = np.random.SeedSequence(5, spawn_key=(3,)).generate_state(4)
    assert np.array_equal(b["realisations"]["seed_state"][1], ss)


def test_summary_names_the_index_range(runs, capsys):
    assert cli.main(["summary", str(runs["B"]), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert (s["first_realisation"], s["last_realisation"], s["n_realisations"]) == (2, 3, 2)
    assert cli.main(["summary", str(runs["B"])]) == 0
    assert "indices 2..3" in capsys.readouterr().out


# ---------------------------------------------------------------- refusals
def _refused(tmp_path, capsys, inputs, words, out=None):
    out = out or tmp_path / "out.h5"
    before = sorted(p.name for p in tmp_path.iterdir())
    code = cli.main(["merge", *map(str, inputs), "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    for w in words:
        assert w in err, (w, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written, no temporary left
    return err


def test_refuses_different_scenes(runs, tmp_path, capsys):
    other = _run(runs["scene"], tmp_path / "other.h5", 2, 2, "--set", "run.seed=7")
    _refused(tmp_path, capsys, [runs["A"], other], ["run.seed", "differ beyond the index range"])
    longer = _run(runs["scene"], tmp_path / "longer.h5", 2, 2, "--set", "run.strain=7")
    _refused(tmp_path, capsys, [runs["A"], longer], ["run.strain: 6.0"])


def test_refuses_overlapping_indices(runs, tmp_path, capsys):
    _refused(tmp_path, capsys, [runs["A"], runs["ALL4"]], ["overlap in 0..1"])
    _refused(tmp_path, capsys, [runs["B"], runs["B"]], ["overlap in 2..3"])


def test_refuses_a_gap_naming_the_missing_run(runs, tmp_path, capsys):
    _refused(tmp_path, capsys, [runs["C"], runs["A"]],
             ["realisations 2..3 are missing", "run.first_realisation=2", "run.realisations=2"])


def test_refuses_files_that_are_not_results(runs, tmp_path, capsys):
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5")
    _refused(tmp_path, capsys, [runs["A"], text], ["notes.h5", "not a readable HDF5 file"])
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f.attrs["format"] = "something else"
    _refused(tmp_path, capsys, [foreign, runs["B"]], ["not an epm_mpi results file"])
    _refused(tmp_path, capsys, [runs["A"], tmp_path / "missing.h5"], ["no such file"])


def test_refuses_a_file_whose_rows_are_not_its_scene_range(runs, tmp_path, capsys):
    res = store.read_results(runs["ALL4"])
    dicts = store.realisation_dicts(res)
    odd = tmp_path / "odd.h5"
    store.write_results(odd, res["scene"], dicts[:3], [0, 1, 2])  # a scene of 4 realisations, 3 rows
    _refused(tmp_path, capsys, [odd], ["holds 3 rows", "computes indices 0..3"])


def test_refuses_an_existing_output(runs, tmp_path, capsys):
    out = tmp_path / "ALL.h5"
    out.write_bytes(b"precious")
    _refused(tmp_path, capsys, [runs["A"], runs["B"]], ["exists"], out=out)
    assert out.read_bytes() == b"precious"
    _refused(tmp_path, capsys, [runs["A"], runs["B"]], ["does not exist"], out=tmp_path / "no" / "ALL.h5")


def test_refuses_no_output_and_no_inputs(capsys):
    assert cli.main(["merge", "a.h5"]) == 2
    assert cli.main(["merge", "-o", "x.h5"]) == 2
    with pytest.raises(merge.MergeError, match="no results files"):
        merge.plan([])


def test_failed_write_leaves_nothing(runs, tmp_path, monkeypatch, capsys):
    def full(path, *a, **k):
        open(path, "wb").write(b"partial")
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(store, "write_results", full)
    code = cli.main(["merge", str(runs["A"]), str(runs["B"]), "-o", str(tmp_path / "ALL.h5")])
    assert code == 1 and "No space left" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- the run side
def test_assign_partitions_an_offset_range():
    for how in ensemble.DISTRIBUTIONS:
        for size in (1, 2, 3):
            parts = [ensemble.assign(5, size, r, how, first=16) for r in range(size)]
            assert sorted(sum(parts, [])) == list(range(16, 21))


def test_checkpoint_keeps_to_the_scene_range(tmp_path):
    sc = scene_from_toml(TINY.replace("seed = 5", "seed = 5\nfirst_realisation = 2"))
    ck = Checkpoint.create(tmp_path / "ck", sc)
    ck.save_done(3, {"counts": np.zeros(4, np.int64)})
    Checkpoint.resume(tmp_path / "ck", sc)  # 3 is one of 2..5
    ck.save_done(7, {"counts": np.zeros(4, np.int64)})
    with pytest.raises(CheckpointError, match="outside this scene's 2..5"):
        Checkpoint.resume(tmp_path / "ck", sc)
    (tmp_path / "ck" / "done-000007.npz").unlink()
    with pytest.raises(CheckpointError, match="run.first_realisation"):  # resuming another range is refused
        Checkpoint.resume(tmp_path / "ck", sc.replace(run=scene_from_toml(TINY).run))


def test_restart_of_a_range_resumes_its_own_indices(runs, tmp_path, capsys):
    """A checkpoint of indices 2..3 with 2 finished: --restart computes only 3, and the file is B's."""
    sc = store.read_results(runs["B"])["scene"]
    out = tmp_path / "B.h5"
    ck = Checkpoint.create(tmp_path / "B.h5.checkpoint", sc)
    done = store.realisation_dicts(store.read_results(runs["B"]))[0]
    done["S_counts"] = done["S_counts"] + 1  # marked: the restart must take it, not recompute it
    ck.save_done(2, done)
    assert cli.main(["run", str(runs["scene"]), "--set", "run.first_realisation=2", "--set",
                     "run.realisations=2", "-o", str(out), "-q", "--restart"]) == 0
    got, want = store.read_results(out), store.read_results(runs["B"])
    assert np.array_equal(got["realisations"]["S_counts"][0], want["realisations"]["S_counts"][0] + 1)
    assert np.array_equal(got["realisations"]["S_counts"][1], want["realisations"]["S_counts"][1])


@needs_mpirun
def test_two_ranks_run_the_same_range(runs, tmp_path):
    """Under mpirun -n 2 (block distribution) the range 2..3 gives B's file."""
    out = tmp_path / "B2.h5"
    p = run(["run", str(runs["scene"]), "--set", "run.first_realisation=2", "--set", "run.realisations=2",
             "-o", str(out), "-q", "--distribute", "block"], n=2, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert_same_file(out, runs["B"])
    shutil.rmtree(tmp_path / "B2.h5.checkpoint", ignore_errors=True)


def test_fit_warns_about_unmerged_parts(runs):
    from epm_mpi.analysis.pipeline import split_ensemble_warnings
    a, b, full = (store.read_results(runs[k]) for k in ("A", "B", "ALL4"))
    w = split_ensemble_warnings([a, b])
    assert len(w) == 1 and "realisations 0..1" in w[0] and "realisations 2..3" in w[0] and "merge" in w[0]
    other = dict(full, scene=full["scene"].replace(lattice=type(full["scene"].lattice)(d=2, L=16)))
    assert split_ensemble_warnings([a, other]) == []  # another size is not a part


def test_help_documents_merge(capsys):
    assert cli.main(["merge", "--help"]) == 0
    out = capsys.readouterr().out
    assert "bit for bit" in out and "overlapping indices" in out and "-o ALL.h5" in out
    assert cli.main(["--help"]) == 0
    assert "merge A.h5 B.h5" in capsys.readouterr().out


def test_a_fit_depends_on_the_ensemble_not_on_where_its_file_lies(runs, tmp_path):
    """The bootstrap resamples a file by its scene and realisation indices: the merged file, the file of one
    run and a copy of it elsewhere give the same intervals, bit for bit; another ensemble does not."""
    from epm_mpi.analysis.methods.bootstrap import Resampler
    from epm_mpi.analysis.pipeline import analyse
    merged = tmp_path / "AB.h5"
    assert cli.main(["merge", str(runs["A"]), str(runs["B"]), "-o", str(merged)]) == 0
    moved = tmp_path / "elsewhere" / "renamed.h5"
    moved.parent.mkdir()
    shutil.copy(runs["ALL4"], moved)

    def intervals(path):
        rep = analyse([store.read_results(path)], resampler=Resampler(n_resamples=50, min_realisations=2))
        return [(e.name, e.value, e.lo, e.hi) for e in rep.rows]

    ref = intervals(runs["ALL4"])
    assert ref  # <Sigma>, deltaSigma, <DeltaSigma> of the signal at least
    assert intervals(merged) == ref and intervals(moved) == ref
    assert intervals(runs["ALL5"]) != ref
