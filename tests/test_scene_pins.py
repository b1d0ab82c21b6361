"""Every example scene writes the results file the pinned commit wrote: bitwise, wall times aside.

``tests/data/scene_pins.json`` holds, per scene in ``scenes/``, the sha1 of each group's attributes and
each dataset of the file ``python -m epm_mpi run scenes/NAME.toml`` wrote at the commit it names (see
``tests/h5compare.py``: wall seconds and root provenance are left out). A refactoring must leave them all
unchanged. A deliberate change of physics or of the file layout regenerates them:

    python tests/test_scene_pins.py --write     # then say in the commit why the numbers moved
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from h5compare import digests

ROOT = Path(__file__).resolve().parents[1]
PINS = Path(__file__).with_name("data") / "scene_pins.json"
SCENES = sorted(p.stem for p in (ROOT / "scenes").glob("*.toml"))


def _run(name: str, out: Path) -> Path:
    subprocess.run([sys.executable, "-m", "epm_mpi", "run", str(ROOT / "scenes" / f"{name}.toml"), "-o", str(out),
                    "-q", "--overwrite"], check=True, cwd=ROOT)
    return out


def test_every_scene_is_pinned():
    assert sorted(json.loads(PINS.read_text())["scenes"]) == SCENES


@pytest.mark.slow
@pytest.mark.parametrize("name", SCENES)
def test_scene_writes_the_pinned_file(name, tmp_path):
    pinned = json.loads(PINS.read_text())
    got = digests(_run(name, tmp_path / f"{name}.h5"))
    want = pinned["scenes"][name]
    changed = sorted(k for k in set(got) | set(want) if got.get(k) != want.get(k))
    assert not changed, f"{name}: differs from the file commit {pinned['commit']} wrote in {changed}"


if __name__ == "__main__" and "--write" in sys.argv:
    import tempfile
    sys.path.insert(0, str(Path(__file__).parent))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip()
    with tempfile.TemporaryDirectory() as d:
        pins = {n: digests(_run(n, Path(d) / f"{n}.h5")) for n in SCENES}
    PINS.write_text(json.dumps({"commit": commit, "scenes": pins}, indent=1, sort_keys=True) + "\n")
    print(f"wrote {PINS} ({len(pins)} scenes, commit {commit})")
