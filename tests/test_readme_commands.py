"""Every ``dsd`` command of the README's ``sh`` blocks runs as written on the sample data.

The README keeps synopses (``[--option]`` forms) in ``text`` blocks and runnable examples in
``sh`` blocks; here every ``sh`` block outside "Set-up" (whose two commands ``test_readme.py``
and ``.ci/run`` cover) is split into commands (``\\`` continues a line, ``#`` starts a comment),
and each command runs in README order, in a fresh directory holding a copy of ``data/``.  Each
must exit 0 without a traceback.  The quick ones (``params``, ``simulate``, ``plan``, ``fmu``,
``--help``) always run, in this process through :func:`dsd_cli.main.main` (the same argument
vector the shell would pass: 16 interpreter start-ups saved); the long ones (identify,
pipeline, validate, sweep) under the slow mark, through bash with this interpreter's ``dsd``
first on PATH (the installed entry point, as a person runs it).
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import PIPELINE_DRAWS

ROOT = Path(__file__).resolve().parents[1]
SLOW = ("identify", "pipeline", "validate", "sweep")


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    setup = text.split("## Set-up", 1)[1].split("\n## ", 1)[0]
    text = text.replace(setup, "")
    cmds = []
    for block in re.findall(r"```sh\n(.*?)\n```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = re.sub(r"\s+#\s.*$", "", line).strip()
            if line:
                cmds.append(line)
    return cmds


def _slow(cmd: str) -> bool:
    return cmd.split()[1] in SLOW


def _run_all(cmds, tmp_path):
    shutil.copytree(ROOT / "data", tmp_path / "data")
    env = dict(
        os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    )
    for cmd in cmds:
        r = subprocess.run(
            ["bash", "-c", cmd], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900
        )
        assert r.returncode == 0, (cmd, r.returncode, r.stderr[-2000:])
        assert "Traceback" not in r.stderr, (cmd, r.stderr[-2000:])


def test_readme_sh_blocks_hold_only_dsd_commands():
    cmds = readme_commands()
    assert len(cmds) >= 15, cmds
    assert all(c.startswith("dsd ") for c in cmds), [c for c in cmds if not c.startswith("dsd ")]
    # synopses live in text blocks: nothing to fill in is left in a runnable command
    for c in cmds:
        assert not re.search(r"\[--|\bFILE\b|\bLOG\.csv\b|\bDIR\b|\bMODEL\b|tcp://", c), c
    assert any("sweep identify" in c for c in cmds)


def test_readme_quick_commands(tmp_path, monkeypatch, capsys):
    from dsd_cli.main import main

    shutil.copytree(ROOT / "data", tmp_path / "data")
    monkeypatch.chdir(tmp_path)
    for cmd in [c for c in readme_commands() if not _slow(c)]:
        argv = shlex.split(cmd)
        assert argv[0] == "dsd" and not set(argv) & {"|", ">", "<", "&&", ";"}, cmd
        try:
            rc = main(argv[1:])
        except SystemExit as e:  # argparse's --help exits 0
            rc = e.code
        err = capsys.readouterr().err
        assert rc == 0, (cmd, rc, err[-2000:])
        assert "Traceback" not in err, (cmd, err[-2000:])
    assert (tmp_path / "sim2.csv").is_file() and (tmp_path / "DualSmartDrive.fmu").is_file()


@pytest.mark.slow
def test_readme_long_commands(tmp_path, pipeline_out):
    # the quick ones ran above; none of the long ones reads their output.  The README's
    # pipeline command is the one the shared pipeline run makes (the same data, the same
    # draws, the installed command): it is read from there, not run twice
    shared = f"dsd pipeline -o out --monte-carlo {PIPELINE_DRAWS}"
    cmds = [c for c in readme_commands() if _slow(c)]
    assert shared in cmds, cmds
    _run_all([c for c in cmds if c != shared], tmp_path)
    assert (pipeline_out / "index.html").is_file()
    for f in (
        "out/val/report.html",
        "out/sweep/index.html",
        "identified.toml",
        "sysid_report/index.html",
    ):
        assert (tmp_path / f).is_file(), f
