"""`campaign fit --figures DIR` on the smoke campaign: one readable PNG per paper measurement the data allow,
each titled with the estimate the table holds (value, interval, status)."""
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "campaigns" / "smoke_2d.toml"


def _run(args, cwd):
    return subprocess.run([sys.executable, "-m", "epm_mpi", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=900)


@pytest.fixture(scope="module")
def smoke_fit(tmp_path_factory):
    d = tmp_path_factory.mktemp("smoke_fig")
    p = _run(["campaign", "run", SMOKE, "--dir", d / "c", "-q"], d)
    assert p.returncode == 0, p.stderr
    p = _run(["campaign", "fit", SMOKE, "--dir", d / "c", "--json", d / "t.json", "--figures", d / "fig",
              "--window", "S=1:", "--n-resamples", "40"], d)
    assert p.returncode == 0, p.stderr
    return json.loads((d / "t.json").read_text()), d / "fig"


def _numbers(text):
    return [float(x) for x in re.findall(r"[-+]?\d+\.?\d*(?:e[-+]?\d+)?", text)]


def test_every_figure_is_a_readable_png_titled_with_the_table_row(smoke_fit):
    from PIL import Image
    table, figdir = smoke_fit
    listed = json.loads((figdir / "figures.json").read_text())
    assert listed, "no figure drawn"
    pngs = sorted(p.name for p in figdir.glob("*.png"))
    assert pngs == sorted(f["file"] for f in listed)
    (part,) = table["tables"]
    paper = {p["exponent"]: p for p in part["paper"]}
    for f in listed:
        path = figdir / f["file"]
        assert path.stat().st_size > 10_000, f["file"]
        with Image.open(path) as im:
            im.verify()
        with Image.open(path) as im:
            assert im.size[0] > 400 and im.size[1] > 300
            assert im.text.get("Title") == f["title"]
        # every "sym = v [lo, hi], status" in the title is the table's paper row of that exponent
        for sym, v, lo, hi, st in re.findall(r"(\w+) = ([-\d.e+]+) \[([-\d.e+]+), ([-\d.e+]+)\], (\w+)", f["title"]):
            row = paper.get(sym)
            if row is None or row["estimate"] is None:     # e.g. theta (increment): one of the others
                continue
            e = row["estimate"]
            assert f"{e['value']:.4g}" == v and f"{e['ci'][0]:.4g}" == lo and f"{e['ci'][1]:.4g}" == hi, f["title"]
            assert row["status"].split(":")[0] == st, f["title"]  # "accepted: <what its rule found>"
    drawn = {f["file"] for f in listed}
    # the smoke campaign has extremal (2 sizes) and fixed-stress P(x) files: at least these
    assert {"sigma_c_nu.png", "px_sigma_c.png"} <= drawn
