"""dsd pipeline: bad input (fast) and the whole chain on the shipped logs (slow)."""

import json
import re
import shutil
from pathlib import Path

import pandas as pd
import pytest

from controllers.trajectory import Trajectory
from dsd_cli.main import main
from dsd_fmu import kinematics as kin
from dsd_fmu.params import load_params

DATA = Path(__file__).resolve().parents[1] / "data"


def test_pipeline_missing_data_dir(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["pipeline", str(tmp_path / "nope"), "-o", str(out), "--quiet"]) == 2
    assert "no such data directory" in capsys.readouterr().err
    assert not out.exists()


def test_pipeline_missing_rig_file(tmp_path, capsys):
    d = tmp_path / "data"
    (d / "logs").mkdir(parents=True)
    (d / "logs" / "run.csv").write_text("time,voltage,encoder\n0,0,0\n")
    out = tmp_path / "out"
    assert main(["pipeline", str(d), "-o", str(out), "--quiet"]) == 2
    assert "rig.toml: missing" in capsys.readouterr().err
    assert not out.exists()


def test_pipeline_bad_validate_log_and_monte_carlo(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["pipeline", str(DATA), "-o", str(out), "--validate", "nope.csv", "--quiet"])
    assert rc == 2 and "--validate nope.csv: no such log file" in capsys.readouterr().err
    rc = main(["pipeline", str(DATA), "-o", str(out), "--monte-carlo", "-1", "--quiet"])
    assert rc == 2 and "--monte-carlo" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_pipeline_on_a_real_rig_folder_without_truth(tmp_path):
    """rig.toml and logs alone (what a real rig has): the closed loop runs on the identified
    model's FMU, the index says there is no truth file, nothing names rig_true.toml.  The rig
    rests inside regime 1 (``phi0 = 0.0``, crank angle 0) and plans at the supply (issue 20):
    both regimes are planned from the nearest extreme position and validated, and the index
    warns that the plans leave no voltage to the feedback."""
    d = tmp_path / "rig"
    (d / "logs").mkdir(parents=True)
    text = (DATA / "rig.toml").read_text()
    assert 'phi0 = "extreme"' in text and "u_max = 10.8" in text
    text = text.replace('phi0 = "extreme"', "phi0 = 0.0").replace("u_max = 10.8", "u_max = 12.0")
    (d / "rig.toml").write_text(text)
    shutil.copy(DATA / "logs" / "run1_current.csv", d / "logs")
    held = tmp_path / "held.csv"
    shutil.copy(DATA / "logs" / "run3_validate.csv", held)
    out = tmp_path / "out"
    argv = [
        "pipeline",
        str(d),
        "-o",
        str(out),
        "--validate",
        str(held),
        "--monte-carlo",
        "0",
        "--serial",
        "--quiet",
    ]
    assert main(argv) == 0
    index = (out / "index.html").read_text()
    assert "no truth file" in index and "Identified against true parameters" not in index
    assert "no Monte-Carlo plants (--monte-carlo 0)" in index  # skipped, and it says so
    assert not (out / "monte_carlo_plants.csv").exists()
    met = json.loads((out / "validation" / "metrics.json").read_text())
    assert "identified model itself" in met["plant"]
    for r in ("1", "2"):
        assert abs(met["regimes"][r]["controllers"]["backstepping"]["final_counts"]) < 1.0
    summary = json.loads((out / "identification" / "summary.json").read_text())
    assert "held.csv" in json.dumps(summary)
    # any start: each plan from an extreme position (g = 0), each run from its plan's start
    model = load_params(out / "identified.toml")
    assert model.phi0 == 0.0 and met["unplanned"] == {}
    for r in ("1", "2"):
        tr = Trajectory.load(out / "plans" / f"regime{r}.csv")
        start = tr.meta["phi0"]
        assert abs(kin.g(start / model.geometry.K_G, model.geometry.lam)) < 1e-9
        log = pd.read_csv(out / "validation" / "logs" / f"regime{r}_backstepping.csv")
        assert log.phi.iloc[0] == pytest.approx(start, abs=1e-6)  # the CSV: 10 digits
    # no headroom: warned, in metrics.json and on the index
    assert len(met["warnings"]) == 2 and all("no voltage is left" in w for w in met["warnings"])
    answer = index[index.index('id="verdict"') : index.index("</section>")]
    assert answer.count("Plan: regime") == 2 and "--headroom 10" in answer


def test_pipeline_failing_stage_leaves_nothing(tmp_path, capsys):
    """A log the identification rejects: exit 2, the stage named, no OUT."""
    d = tmp_path / "data"
    (d / "logs").mkdir(parents=True)
    for f in ("rig.toml", "rig_true.toml"):
        shutil.copy(DATA / f, d / f)
    (d / "logs" / "run.csv").write_text("time,voltage,encoder\n0,0,0\n0.001,x,1\n")
    out = tmp_path / "out"
    assert main(["pipeline", str(d), "-o", str(out), "--quiet"]) == 2
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["data"]


@pytest.mark.slow
def test_pipeline_end_to_end(pipeline_out):
    """Identified model from the shipped logs, FMU with the true rig's parameters: the
    backstepping loop meets the nominal final error (within one count) in both regimes."""
    out = pipeline_out
    index = (out / "index.html").read_text()
    for href in re.findall(r'href="([^"#]+)"', index):
        assert (out / href).exists(), href
    assert "identification/index.html" in index and "validation/report.html" in index
    met = json.loads((out / "validation" / "metrics.json").read_text())
    assert "rig_true.toml" in met["plant"]
    assert "identified.toml" in met["model"]
    # recorded paths are relative to OUT: nothing names the temporary directory it was
    # written in (and nothing had to be rewritten after the rename)
    assert met["model"] == "identified.toml" and (out / met["model"]).is_file()
    for f in out.rglob("*"):
        if f.suffix in (".html", ".json", ".toml", ".txt"):
            assert f".{out.name}." not in f.read_text(), f
    for r in ("1", "2"):
        c = met["regimes"][r]["controllers"]
        assert abs(c["backstepping"]["final_counts"]) < 1.0
        assert c["backstepping"]["rms_beta_deg"] < 0.5
        # the identified model is a few percent off: the open loop misses by many counts
        assert abs(c["open_loop"]["final_counts"]) > 5.0
    for stage in ("plans/regime1.csv", "plans/regime2.csv", "identified.fmu", "identified.toml"):
        assert (out / stage).is_file()


def test_pipeline_data_folder_without_logs(tmp_path, capsys):
    d = tmp_path / "data"
    (d / "logs").mkdir(parents=True)
    shutil.copy(DATA / "rig.toml", d / "rig.toml")
    out = tmp_path / "out"
    assert main(["pipeline", str(d), "-o", str(out), "--quiet"]) == 2
    assert "logs: no identification logs (*.csv)" in capsys.readouterr().err
    assert not out.exists()


def test_pipeline_held_out_log_failing_its_checks(tmp_path, capsys):
    """A held-out log with a bad value: the message names the file and the row; exit 2,
    no OUT, nothing left beside it."""
    d = tmp_path / "data"
    (d / "logs").mkdir(parents=True)
    shutil.copy(DATA / "rig.toml", d / "rig.toml")
    shutil.copy(DATA / "logs" / "run1_current.csv", d / "logs")
    lines = (DATA / "logs" / "run3_validate.csv").read_text().splitlines()
    lines[5] = ",".join(["nan"] + lines[5].split(",")[1:])
    (d / "logs" / "run3_validate.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    assert main(["pipeline", str(d), "-o", str(out), "--monte-carlo", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "run3_validate.csv" in err and "Traceback" not in err
    assert re.search(r"row \d+|line \d+", err), err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["data"]
