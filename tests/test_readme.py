"""The README's two set-up commands stay true: CI runs the README's test command verbatim."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def setup_commands():
    text = (ROOT / "README.md").read_text()
    section = text.split("## Set-up", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```sh\n(.*?)\n```", section, re.S)


def test_exactly_two_setup_commands():
    cmds = setup_commands()
    assert len(cmds) == 2, cmds
    assert all("\n" not in c for c in cmds)
    assert "pip install" in cmds[0] and "dsd " in cmds[0]
    assert "pytest" in cmds[1]


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert setup_commands()[1] in ci


def test_no_machine_paths_in_tracked_text():
    # written in pieces so that this file does not match itself
    bad = re.compile("(" + "|".join(["/" + "work/", "/" + "root/", "/" + r"home/\w+/"]) + ")")
    for f in list(ROOT.glob("*.md")) + list(ROOT.glob("*.toml")) + list(ROOT.glob("data/*.toml")):
        assert not bad.search(f.read_text()), f
