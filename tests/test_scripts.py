"""Every script in scripts/ has a stated place (issue 29): a tool listed in the README's "Scripts" section, or a
study record ``study_<doc>_<topic>.py`` whose header names the section of ``docs/<doc>.md`` it measured and
when, and which that document cites back."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((ROOT / "scripts").glob("*.py"))


def _readme_scripts() -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^## Scripts\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert m, "README.md has no '## Scripts' section"
    return m.group(1)


def test_there_are_scripts_to_check():
    assert len(SCRIPTS) >= 4


@pytest.mark.parametrize("path", SCRIPTS, ids=[p.name for p in SCRIPTS])
def test_each_script_is_a_listed_tool_or_a_cited_study(path):
    assert re.search(rf"`{re.escape(path.name)}[` ]", _readme_scripts()), \
        f"{path.name} is not listed in README.md, section Scripts"
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    assert doc, f"{path.name} has no docstring saying what it is for"
    m = re.fullmatch(r"study_([a-z]+)_\w+\.py", path.name)
    if m is None:
        return
    docs = ROOT / "docs" / f"{m.group(1)}.md"
    assert docs.exists(), f"{path.name}: no docs/{m.group(1)}.md for this study"
    head = doc.split("\n\n")[0]
    assert head.startswith(f"Study record: docs/{m.group(1)}.md"), f"{path.name}: header {head[:80]!r}"
    assert re.search(r"measured\s+\d{4}-\d{2}-\d{2}", head), f"{path.name}: the header says when it measured"
    assert f"scripts/{path.name}" in docs.read_text(), f"docs/{m.group(1)}.md does not cite scripts/{path.name}"
