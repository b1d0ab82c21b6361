"""The sums of S^j and T^j (j = 1..5) in the signal blocks (issue 36): exact, merged exactly, within binning of
the histograms' moments, and older files without them still read (the histogram stands in, and says so)."""
from __future__ import annotations

import numpy as np
import pytest

from epm_mpi import cli, merge, observables as obs, store
from epm_mpi.analysis.exponents import cutoff
from epm_mpi.analysis.methods import moments

TINY = """
[lattice]
d = 2
L = 8
[run]
realisations = 4
seed = 11
warmup_strain = 1.0
strain = 6.0
blocks = 3
[observables]
record = ["S", "T", "signal", "avalanches"]
"""


def _run(scene_path, out, first, n):
    assert cli.main(["run", str(scene_path), "--set", f"run.first_realisation={first}",
                     "--set", f"run.realisations={n}", "-o", str(out), "-q"]) == 0
    return out


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("moments")
    sc = d / "tiny.toml"
    sc.write_text(TINY)
    return {name: _run(sc, d / f"{name}.h5", first, n) for name, first, n in
            (("A", 0, 2), ("B", 2, 2), ("ALL", 0, 4))}


@pytest.mark.parametrize("what, raw", [("S", "aval_S"), ("T", "aval_T_onset")])
def test_the_sums_are_the_raw_avalanches_powers(files, what, raw):
    res = store.read_results(files["ALL"])
    got = obs.signal_moment_sums(res["realisations"]["signal_blocks"], what)
    want = moments.moment_sums_from_samples(res["ragged"][raw])
    assert got.shape == (4, obs.SIGNAL_POWERS + 1) and got[:, 1].min() > 0
    np.testing.assert_allclose(got, want, rtol=1e-12)


@pytest.mark.parametrize("what, counts", [("S", "S_counts"), ("T", "T_onset_counts")])
def test_the_sums_agree_with_the_histogram_within_its_binning(files, what, counts):
    """Every value lies within a factor r^(1/2) of its bin's geometric centre (r: the bins' ratio), so the
    sum of X^j within r^(j/2); the histogram drops the underflow (T below 1e-3), so T is compared from j=1."""
    res = store.read_results(files["ALL"])
    exact = obs.signal_moment_sums(res["realisations"]["signal_blocks"], what).sum(axis=0)
    binned = moments.moment_sums_from_counts(res["realisations"][counts], res["edges"][what]).sum(axis=0)
    r = 10 ** (1 / res["scene"].observables.bins_per_decade)
    for j in range(1, obs.SIGNAL_POWERS + 1):
        assert r ** (-j / 2) <= binned[j] / exact[j] <= r ** (j / 2), (j, binned[j], exact[j])
    # and not trivially: the binned sums differ from the exact ones
    assert not np.allclose(binned[1:], exact[1:], rtol=1e-9)


def test_merged_parts_hold_the_one_run_sums_exactly(files, tmp_path):
    out, _ = merge.merge_files([files["A"], files["B"]], tmp_path / "AB.h5")
    m, one = store.read_results(out), store.read_results(files["ALL"])
    np.testing.assert_array_equal(m["realisations"]["signal_blocks"], one["realisations"]["signal_blocks"])
    assert np.array_equal(m["merged"]["signal_blocks"], one["merged"]["signal_blocks"])
    rows = m["realisations"]["signal_blocks"]
    assert np.array_equal(m["merged"]["signal_blocks"], sum(rows[i] for i in range(rows.shape[0])))


def _older(res: dict) -> dict:
    """The same file as written before the sums of S^j and T^j: the ten first columns of signal_blocks."""
    r = {**res, "realisations": dict(res["realisations"]), "ragged": {}}
    r["realisations"]["signal_blocks"] = res["realisations"]["signal_blocks"][..., :len(obs.SIGNAL_FIELDS_V1)]
    return r


def test_an_older_file_reads_its_moments_from_the_histogram_and_says_so(files):
    res = store.read_results(files["ALL"])
    new = {**res, "ragged": {}}
    got, src = cutoff.moment_sums(new, cutoff.SIZE_AXIS, "S_counts")
    assert src == "signal_blocks"
    old = _older(res)
    assert obs.signal_moment_sums(old["realisations"]["signal_blocks"], "S") is None
    got_old, src_old = cutoff.moment_sums(old, cutoff.SIZE_AXIS, "S_counts")
    assert "binned" in src_old and "older file" in src_old
    r = 10 ** (1 / res["scene"].observables.bins_per_decade)
    ratio = got_old.sum(axis=0)[1:] / got.sum(axis=0)[1:]
    assert np.all(ratio >= r ** (-np.arange(1, 6) / 2)) and np.all(ratio <= r ** (np.arange(1, 6) / 2))
    # the stress statistics of the ten first columns are those of the new layout
    assert obs.signal_stats(old["realisations"]["signal_blocks"].sum(axis=0)) == \
        obs.signal_stats(res["realisations"]["signal_blocks"].sum(axis=0))


def test_an_older_and_a_newer_part_are_not_merged(files, tmp_path):
    import h5py
    old = tmp_path / "B_old.h5"
    res = store.read_results(files["B"])
    with h5py.File(files["B"], "r") as f, h5py.File(old, "w") as g:
        for k in f.attrs:
            g.attrs[k] = f.attrs[k]
        for k in f:
            f.copy(f[k], g, name=k)
        sb = g["realisations/signal_blocks"][()]
        del g["realisations/signal_blocks"]
        g["realisations/signal_blocks"] = sb[..., :len(obs.SIGNAL_FIELDS_V1)]
    assert res["realisations"]["signal_blocks"].shape[-1] == len(obs.SIGNAL_FIELDS)
    with pytest.raises(merge.MergeError, match="signal_blocks rows of different shapes"):
        merge.merge_files([files["A"], old], tmp_path / "mixed.h5")
    assert not (tmp_path / "mixed.h5").exists()


def test_sizes_with_and_without_the_exact_sums_all_take_the_histogram(files):
    """A slope through exact sums at one L and bin-centre sums at another would carry the binning error at
    one end only: every size falls back to the histogram together."""
    import dataclasses
    res = store.read_results(files["ALL"])
    new = {**res, "ragged": {}, "path": "new"}
    big = {**_older(res), "path": "old"}
    big["scene"] = res["scene"].replace(lattice=dataclasses.replace(res["scene"].lattice, L=16))
    from epm_mpi.analysis.methods.bootstrap import Resampler
    rows = cutoff.moment_ratios([new, big], cutoff.SIZE_AXIS, Resampler(20))
    assert len(rows) == 4 and all("binned at every size" in e.source for e in rows)
    rows = cutoff.moment_ratios([new, {**new, "path": "new2", "scene": big["scene"]}], cutoff.SIZE_AXIS,
                                Resampler(20))
    assert all("moments from signal_blocks" in e.source for e in rows)
