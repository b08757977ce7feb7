"""dsd plan: JSON, CSV + meta, the phase-plane PNG, and its errors (exit 2, no output)."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from controllers.planner import plan, plan_move
from controllers.trajectory import CSV_COLUMNS, Trajectory
from dsd_cli.main import main


@pytest.mark.parametrize("regime", [1, 2])
def test_json_describes_the_plan(nominal, regime, capsys):
    assert main(["plan", "--regime", str(regime), "--json"]) == 0
    out = capsys.readouterr().out
    d = json.loads(out)
    ref = plan(nominal, regime=regime).meta
    for k in ("regime", "u_max", "sequence", "t_switch", "t_final", "phi0", "phi_final"):
        assert d[k] == pytest.approx(ref[k], rel=1e-12, abs=1e-12)
    assert out.count("\n") == 1


def test_feedback_report(capsys):
    assert main(["plan", "--regime", "2", "--feedback", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    fb = d["feedback"]
    assert fb["n_switches"] == 1 and 0.0 <= fb["late"] < 3e-3
    assert fb["t_arrival"] == pytest.approx(d["t_final"] + fb["late"])
    assert fb["phi_arrival"] - d["phi_target"] == pytest.approx(fb["miss"])


def test_csv_meta_and_plot(tmp_path, nominal, capsys):
    csv, png = tmp_path / "out" / "traj.csv", tmp_path / "phase.png"
    rc = main(
        ["plan", "--regime", "1", "--u-max", "10", "-o", str(csv), "--plot", str(png), "--quiet"]
    )
    assert rc == 0
    cap = capsys.readouterr()
    assert cap.err == "" and "regime 1" in cap.out
    df = pd.read_csv(csv)
    assert list(df.columns) == CSV_COLUMNS
    tr = Trajectory.load(csv)
    ref = plan(nominal, regime=1, u_max=10.0)
    assert tr.meta["u_max"] == 10.0 and tr.meta["sequence"] == [10.0, -10.0]
    assert tr.meta["t_final"] == pytest.approx(ref.meta["t_final"], abs=1e-12)
    # 12 significant digits in the file
    np.testing.assert_allclose(tr.phi, ref.phi, rtol=1e-11, atol=1e-9)
    np.testing.assert_allclose(tr.domega, ref.domega, rtol=1e-10, atol=1e-6)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.rglob("*")) == [
        "out",
        "phase.png",
        "traj.csv",
        "traj.csv.json",
    ]


def test_csv_to_standard_output(nominal, capsys):
    assert main(["plan", "--regime", "2", "-o", "-"]) == 0
    cap = capsys.readouterr()
    df = pd.read_csv(io.StringIO(cap.out))
    assert list(df.columns) == CSV_COLUMNS
    assert df["time"].iloc[-1] == pytest.approx(plan(nominal, regime=2).meta["t_final"])
    assert "regime 2" in cap.err


def test_move_across_extremes(nominal, capsys):
    assert main(["plan", "--cross", "--from", "100", "--to", "400", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    ref = plan_move(nominal, 100.0, 400.0).meta
    assert d["regimes"] == [1, 2, 1] and d["t_final"] == pytest.approx(ref["t_final"])


def test_headroom_and_its_cost_in_move_time(nominal, capsys):
    """--headroom PCT plans at u_max = (1 - PCT/100) u_supply and prints what it costs against
    the move at the supply voltage: the paper's 10.8 V of 12 V is a headroom of 10 %."""
    from controllers.planner import u_max_of_headroom

    assert main(["plan", "--regime", "1", "--headroom", "10", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    ref, full = plan(nominal, regime=1), plan(nominal, regime=1, u_max=12.0)
    assert d["u_max"] == pytest.approx(10.8, abs=1e-12) and d["u_supply"] == 12.0
    assert d["headroom"] == pytest.approx(0.1, abs=1e-12)
    assert d["t_final"] == pytest.approx(ref.meta["t_final"], abs=1e-9)
    assert d["t_final_no_headroom"] == pytest.approx(full.meta["t_final"], abs=1e-9)
    assert d["headroom_cost"] == pytest.approx(ref.t_final - full.t_final, abs=1e-9)
    # a bang-bang move at a lower bound is slower: the cost grows with the headroom
    costs = [plan(nominal, regime=2, headroom=h).t_final for h in (0.0, 0.1, 0.2, 0.3)]
    assert all(b > a for a, b in zip(costs, costs[1:]))
    assert u_max_of_headroom(nominal, 0.25) == pytest.approx(9.0)
    # the summary line says it
    assert main(["plan", "--regime", "2", "--headroom", "25"]) == 0
    out = capsys.readouterr().out
    assert "headroom 25.0 % (u_max 9 V of the 12 V supply): costs" in out
    assert main(["plan", "--regime", "2"]) == 0
    assert "headroom 10.0 %" in capsys.readouterr().out


def test_headroom_in_the_library(nominal):
    from controllers.planner import PlanningError

    tr = plan(nominal, regime=1, headroom=0.1)
    assert tr.meta["u_max"] == pytest.approx(10.8) and tr.meta["sequence"][0] == tr.meta["u_max"]
    with pytest.raises(PlanningError, match="not both"):
        plan(nominal, regime=1, u_max=10.0, headroom=0.1)
    with pytest.raises(PlanningError, match=r"headroom must be a fraction .* got 1"):
        plan(nominal, regime=1, headroom=1.0)


@pytest.mark.parametrize(
    "argv,msg",
    [
        (["--u-max", "13"], "exceeds the supply voltage"),
        (["--u-max", "10", "--headroom", "10"], "choose one"),
        (["--headroom", "100"], "--headroom must be a percentage in [0, 100)"),
        (["--headroom", "nan"], "--headroom must be a finite number"),
        (["--from", "nan"], "--from must be a finite number"),
        (["--to", "inf"], "--to must be a finite number"),
        (["--to", "300"], "dsd plan --cross"),
        (["--cross"], "--cross needs --to"),
        (["--regime", "2", "--from", "0"], "not next to regime 2"),
        (["--plot", "fig.pdf"], "use a .png name"),
        (["--json", "-o", "-"], "choose one"),
        (["--json", "-o", "-", "--plot", "p.png"], "choose one"),
        (["--params", "missing.toml"], "no such parameter file"),
    ],
)
def test_errors_exit_2_without_output(tmp_path, monkeypatch, capsys, argv, msg):
    monkeypatch.chdir(tmp_path)
    extra = ([] if "-o" in argv else ["-o", "t.csv"]) + (
        [] if "--plot" in argv else ["--plot", "p.png"]
    )
    rc = main(["plan", *argv, *extra])
    assert rc == 2
    cap = capsys.readouterr()
    assert cap.err.startswith("dsd: error: ") and msg in cap.err
    assert cap.out == ""
    assert list(tmp_path.iterdir()) == []


def test_console_script_exit_code(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "dsd_cli", "plan", "--u-max", "13"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert r.returncode == 2 and "u_supply" in r.stderr and r.stdout == ""


def test_a_bad_trajectory_file_names_the_file_row_and_column(tmp_path, nominal):
    from dsd_fmu.errors import UserError

    csv = tmp_path / "traj.csv"
    plan(nominal, regime=2).save(csv)
    with pytest.raises(UserError, match="nope.csv: no such file"):
        Trajectory.load(tmp_path / "nope.csv")
    lines = csv.read_text().splitlines()
    row = lines[4].split(",")
    row[CSV_COLUMNS.index("omega_d")] = "fast"
    lines[4] = ",".join(row)
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(
        UserError,
        match=r"traj.csv: row 5, column 'omega_d': not a finite number "
        r"\('fast'\)",
    ):
        Trajectory.load(csv)
    df = pd.read_csv(csv).drop(columns="u_d")
    df.to_csv(csv, index=False)
    with pytest.raises(UserError, match=r"traj.csv: missing trajectory columns \['u_d'\]"):
        Trajectory.load(csv)
    t = np.array([0.0, 0.2, 0.1])
    with pytest.raises(UserError, match=r"non-decreasing, got t\[2\] = 0.1 s after t\[1\] = 0.2"):
        Trajectory(t, t, t, t, t)
