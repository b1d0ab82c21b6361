"""bench (epm_mpi/bench.py): what it prints, not how fast (timings are never asserted)."""
from epm_mpi import bench
from epm_mpi.engine import farfield


def test_every_bench_option_says_what_it_does():
    ap = bench.parser()
    bare = [a.option_strings for a in ap._actions if a.option_strings and a.help in (None, "")]
    assert not bare, f"options without help text: {bare}"


def test_no_lattice_asked_for_prints_no_table(capsys):
    assert bench.main(["--engine", "--sizes", "", "--far-sizes", ""]) == 0
    out = capsys.readouterr().out
    assert "machine:" in out and "|" not in out


def test_far_row_prints_the_phase_profile_and_the_table_memory(monkeypatch, capsys):
    """A far-field row (2D L = 64 from its committed state): the profile's phases sum, with the rest, to the
    deferred path's time per event; the tables' memory is below the old path's 48 bytes per site."""
    b = bench.bench_far(2, 64, "extremal", repeats=1, events=1500, settle=0.01)
    assert b is not None and b["same"]
    p = b["profile"]
    assert set(p) == set(farfield.PHASES) | {"FFT", "rest"}
    assert all(v >= 0 for k, v in p.items() if k != "rest")
    total = 1e6 / b["deferred"]
    # one repeat: rest is what the timed phases leave of the wall time, so it is negative only if the cycle
    # counter's rate or a phase's attribution is wrong
    assert -0.05 * total < p["rest"] < total
    assert 0 < b["tables_MB"] < b["old_tables_MB"]
