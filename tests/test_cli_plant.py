"""The dsd console script: help, params show/check, simulate, and its errors."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from dsd_cli.main import main
from dsd_fmu.params import NOMINAL_PATH


def test_console_script_lists_subcommands():
    out = subprocess.run(
        [sys.executable, "-m", "dsd_cli", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for cmd in ("params", "simulate"):
        assert cmd in out


def test_params_show_and_check(capsys):
    assert main(["params", "show"]) == 0
    out = capsys.readouterr().out
    assert "motor.J_M" in out and "kg m^2" in out and "8000" in out
    assert main(["params", "check", str(NOMINAL_PATH)]) == 0


def test_params_check_bad_file(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text(NOMINAL_PATH.read_text().replace("lam = 1.6922", "lam = 0.8"))
    assert main(["params", "check", str(f)]) == 2
    err = capsys.readouterr().err
    assert "geometry.lam" in err and str(f) in err


def test_simulate_paper_profile(tmp_path):
    out = tmp_path / "sim.csv"
    assert main(["simulate", "--paper-regime", "2", "-o", str(out)]) == 0
    df = pd.read_csv(out)
    assert list(df.columns[:7]) == ["time", "phi", "omega", "alpha", "beta", "beta_dot", "regime"]
    assert "current" in df and "encoder" in df
    assert df["time"].iloc[-1] == pytest.approx(0.518)
    assert set(df["regime"].iloc[1:-30]) == {2}  # the start is the boundary (regime 1)
    assert df["omega"].iloc[100] < 0  # regime 2 turns the crank backwards


def test_simulate_from_input_csv(tmp_path):
    prof = tmp_path / "u.csv"
    pd.DataFrame({"time": [0.0, 0.1, 0.2], "voltage": [6.0, -6.0, 0.0]}).to_csv(prof, index=False)
    out = tmp_path / "sim.csv"
    assert main(["simulate", "--input", str(prof), "--t-end", "0.3", "-o", str(out)]) == 0
    df = pd.read_csv(out)
    np.testing.assert_allclose(df["voltage"].iloc[[0, 150, 250]], [6.0, -6.0, 0.0])


@pytest.mark.parametrize(
    "content,words",
    [
        ("time,volts\n0,1\n", ["missing column 'voltage'"]),
        ("time,voltage\n0,1\n0.1,abc\n", ["row 3", "'voltage'", "abc"]),
        ("time,voltage\n0,1\n0.1,nan\n", ["row 3", "'voltage'"]),
        ("time,voltage\n0,1\n0.2,1\n0.1,2\n", ["row 4", "'time'", "increasing"]),
    ],
)
def test_simulate_bad_input_leaves_nothing(tmp_path, capsys, content, words):
    prof = tmp_path / "u.csv"
    prof.write_text(content)
    out = tmp_path / "sim.csv"
    assert main(["simulate", "--input", str(prof), "--t-end", "1", "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(prof) in err
    for w in words:
        assert w in err
    assert not out.exists() and list(tmp_path.iterdir()) == [prof]


def test_every_command_is_registered_by_its_module():
    """The lazy command table and the modules agree: each module registers its commands."""
    import argparse

    from dsd_cli.main import COMMANDS, build_parser

    full = build_parser()
    sub = next(a for a in full._actions if isinstance(a, argparse._SubParsersAction))
    assert list(sub.choices) == list(COMMANDS)
    for cmd in COMMANDS:
        one = build_parser(cmd)
        sub1 = next(a for a in one._actions if isinstance(a, argparse._SubParsersAction))
        assert cmd in sub1.choices


def test_a_command_imports_only_its_module():
    code = (
        "import sys; from dsd_cli.main import main; main(['params', 'check', sys.argv[1]]);"
        "print('controllers.validation' in sys.modules, 'distributed' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(NOMINAL_PATH)], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip().endswith("False False")
