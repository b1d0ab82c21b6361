"""`fit` and `campaign fit` output (issue 37): the text lists the outputs the campaign lacks and every refused
or failed estimate with its reason, once; one exit rule for both, stated in both --help texts; tables fit
the terminal unless --wide."""
from __future__ import annotations

import pytest

from epm_mpi import cli

from mpi_helpers import run

# The repro: one extremal member of three sizes; with 2 realisations nothing can be bootstrapped,
# with 3 a table is made. Strains are tiny: the numbers mean nothing.
CAMP = """
[campaign]
name = "tiny"
[base.lattice]
d = 2
[[members]]
name = "ext"
protocol = "extremal"
sizes = [16, 32, 64]
realisations = {n}
warmup_strain = 2.0
strain = 4.0
"""


@pytest.fixture(scope="module")
def campaigns(tmp_path_factory):
    out = {}
    for n in (2, 3):
        d = tmp_path_factory.mktemp(f"tiny{n}")
        f = d / "tiny.toml"
        f.write_text(CAMP.format(n=n))
        q = run(["campaign", "run", str(f), "--dir", str(d / "tiny"), "-q"], cwd=d)
        assert q.returncode == 0, q.stderr
        (d / "tiny" / "ext_L16.h5").unlink()  # as in the issue: one output deleted
        out[n] = (f, d / "tiny")
    return out


def _fit(capsys, *argv):
    rc = cli.main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_campaign_fit_names_the_missing_output_and_why_nothing_was_measured(campaigns, capsys):
    f, d = campaigns[2]
    rc, out, err = _fit(capsys, "campaign", "fit", str(f), "--dir", str(d), "--wide", "--n-resamples", "50")
    assert rc == 1, err  # not one estimate: no table
    assert "missing outputs (1;" in out and f"ext: 2D extremal L=16 -> {d / 'ext_L16.h5'}: not run yet" in out
    assert "no estimates: every one failed" in out
    assert "refused or failed, with the reason:" in out
    assert "2 realisation(s); a bootstrap error over realisations needs at least 3" in out
    assert "1 outputs missing" in err and "exit 1 (no table)" in err


def test_campaign_fit_exits_0_with_a_table_despite_a_missing_output_and_1_with_strict(campaigns, capsys):
    f, d = campaigns[3]
    base = ["campaign", "fit", str(f), "--dir", str(d), "--n-resamples", "50"]
    rc, out, err = _fit(capsys, *base)
    assert rc == 0, out + err
    assert "missing outputs (1;" in out and "L=16" in out and "Sigma_c" in out
    rc, out2, err = _fit(capsys, *base, "--strict")
    assert rc == 1 and "--strict" in err
    assert out2 == out  # the same table: --strict changes only the exit status


def test_fit_and_campaign_fit_follow_one_exit_rule(campaigns, capsys):
    f, d = campaigns[3]
    files = sorted(str(p) for p in d.glob("*.h5"))
    rc, out, err = _fit(capsys, "fit", *files, "--n-resamples", "50")
    failed = "refused or" in out or "errors:" in out
    assert rc == 0, err  # a table was made; failed rows, if any, are in it
    rc, _, _ = _fit(capsys, "fit", *files, "--n-resamples", "50", "--strict")
    assert rc == (1 if failed else 0)
    f2, d2 = campaigns[2]
    rc, _, _ = _fit(capsys, "fit", *sorted(str(p) for p in d2.glob("*.h5")), "--n-resamples", "50")
    assert rc == 1  # no table


def test_both_help_texts_state_the_exit_rule(capsys):
    for argv in (["fit", "--help"], ["campaign", "fit", "--help"]):
        assert cli.main(argv) == 0
        text = " ".join(capsys.readouterr().out.split())
        assert "exit status: 0 when a table was made, even if some of its rows failed or were refused" in text, argv
        assert "1 when no table could be made" in text and "with --strict, also 1" in text, argv
        assert "--wide" in text and "--strict" in text


def test_fit_prints_each_message_once(campaigns, capsys, monkeypatch):
    f, d = campaigns[2]
    monkeypatch.chdir(d)
    monkeypatch.setenv("COLUMNS", "10000")  # each message on one line
    rc, out, err = _fit(capsys, "fit", "ext_L32.h5", "ext_L64.h5", "--n-resamples", "50")
    both = out + err
    msgs = [ln.strip()[2:] for ln in out.splitlines() if ln.strip().startswith("- ")]
    assert msgs
    for m in msgs:
        assert both.count(m) == 1, m


@pytest.mark.parametrize("cmd", ["fit", "campaign"])
def test_text_tables_fit_the_terminal_unless_wide(campaigns, capsys, monkeypatch, cmd):
    f, d = campaigns[3]
    monkeypatch.chdir(d)  # short paths: a file name longer than the width cannot be wrapped
    argv = (["fit", "ext_L32.h5", "ext_L64.h5"] if cmd == "fit" else ["campaign", "fit", str(f), "--dir", "."]) + [
        "--n-resamples", "50"]
    monkeypatch.setenv("COLUMNS", "80")
    _, out, _ = _fit(capsys, *argv)
    assert max(len(ln) for ln in out.splitlines()) <= 80, out
    _, wide, _ = _fit(capsys, *argv, "--wide")
    assert max(len(ln) for ln in wide.splitlines()) > 80
