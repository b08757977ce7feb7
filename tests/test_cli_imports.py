"""The light commands import nothing heavy (issue 22): ``dsd --help``, ``dsd params check`` and
``dsd fmu info`` run in a fresh interpreter and the modules it holds afterwards are checked
(``sys.modules``), not the wall time.  Every other command loads its own modules in its
handler, when it runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dsd_fmu.fmu import build_cached

DATA = Path(__file__).resolve().parents[1] / "data"

#: Top-level packages none of the light commands may load.
HEAVY = {"scipy", "filterpy", "numba", "matplotlib", "pandas", "dask", "distributed", "tqdm"}

_PROBE = """
import json, sys
from dsd_cli.main import main
try:
    code = main(sys.argv[1:])
except SystemExit as e:
    code = e.code
print(json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""


def _modules_after(*argv) -> tuple[int, set[str]]:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, *argv], capture_output=True, text=True, check=True
    ).stdout
    res = json.loads(out.strip().splitlines()[-1])
    return res["code"], {m.split(".")[0] for m in res["modules"]}


@pytest.mark.parametrize(
    "argv",
    [
        ["--help"],
        ["validate", "--help"],
        ["pipeline", "--help"],
        ["sweep", "identify", "--help"],
        ["params", "check", str(DATA / "rig_true.toml")],
        ["params", "check", str(DATA / "rig.toml")],
    ],
    ids=" ".join,
)
def test_light_commands_import_nothing_heavy(argv):
    code, top = _modules_after(*argv)
    assert code == 0
    assert not top & HEAVY, f"dsd {' '.join(argv)} imported {sorted(top & HEAVY)}"
    if argv == ["--help"]:  # the library layers stay unloaded too
        assert "sysid" not in top and "fmpy" not in top


def test_fmu_info_imports_nothing_heavy(nominal):
    code, top = _modules_after("fmu", "info", str(build_cached(nominal, 2)))
    assert code == 0
    assert not top & HEAVY, f"dsd fmu info imported {sorted(top & HEAVY)}"


def test_a_running_command_still_loads_its_modules():
    # the second path: the probe does see a heavy import when a command needs one
    code, top = _modules_after("plan", "--regime", "1", "--json")
    assert code == 0
    assert "scipy" in top or "numba" in top
