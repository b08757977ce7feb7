"""dsd validate end to end (in-process) and its bad-input behaviour."""
import json
import re

import pandas as pd
import pytest

from dsd_cli.main import main
from dsd_fmu.params import nominal


def test_validate_fast_path(tmp_path):
    """Both regimes through the FMU, no robustness, one Monte-Carlo plant."""
    out = tmp_path / "val"
    rc = main(["validate", "--monte-carlo", "1", "--no-robustness", "--quiet", "-o", str(out)])
    assert rc == 0
    met = json.loads((out / "metrics.json").read_text())
    for r in ("1", "2"):
        assert met["regimes"][r]["checks"] == {"final_within_one_count": True,
                                               "beta_rms_below_0.5_deg": True}
    assert "Monte-Carlo" in (out / "report.html").read_text()
    assert not (out / "logs" / "robustness.csv").exists()


@pytest.mark.slow
def test_validate_regime1_fmu(tmp_path, capsys):
    out = tmp_path / "val"
    rc = main(["validate", "--regime", "1", "--monte-carlo", "2", "--seed", "3", "-o", str(out)])
    assert rc == 0
    assert {p.name for p in out.iterdir()} == {"report.html", "metrics.json", "logs"}
    met = json.loads((out / "metrics.json").read_text())
    assert "FMU" in met["backend"]
    r1 = met["regimes"]["1"]
    bs = r1["controllers"]["backstepping"]
    assert abs(bs["final_counts"]) < 1.0 and bs["rms_beta_deg"] < 0.5
    assert r1["checks"] == {"final_within_one_count": True, "beta_rms_below_0.5_deg": True}
    assert r1["pd_tuning"]["phase_margin_deg"] > 45
    assert met["monte_carlo"]["n"] == 2 and met["monte_carlo"]["seed"] == 3
    rob = pd.read_csv(out / "logs" / "robustness.csv")
    assert len(rob) == 8 * 3 and set(rob.controller) == {"backstepping", "pd_ff", "open_loop"}
    # backstepping holds the target in every +-20% case but the infeasible motor +20%
    bsr = rob[(rob.controller == "backstepping") & ~rob.case.str.contains("motor constant \\+")
              & ~rob.case.str.contains("noise")]
    assert (bsr.final_counts.abs() < 1.0).all()
    log = pd.read_csv(out / "logs" / "regime1_backstepping.csv")
    assert {"time", "phi", "encoder", "voltage", "phi_d", "V2", "omega_hat"} <= set(log.columns)
    assert log.voltage.abs().max() <= 12.0
    html = (out / "report.html").read_text()
    for fig in ("Fig. 8", "Fig. 9", "Fig. 10", "Fig. 11", "Robustness", "Monte-Carlo"):
        assert fig in html
    imgs = re.findall(r'<img[^>]*src="([^"]+)"', html)
    assert len(imgs) >= 8 and all(s.startswith("data:image/png;base64,") for s in imgs)
    assert "regime 1: backstepping final error" in capsys.readouterr().err


def test_validate_model_error_degrades_open_loop(tmp_path):
    p = nominal()
    plant = tmp_path / "plant.toml"
    p.with_values({"motor.J_M": 1.2 * p.motor.J_M, "link.regime2.J": 1.2 * p.regime2.J,
                   "link.regime1.J": 1.2 * p.regime1.J}).save(plant)
    out = tmp_path / "val"
    rc = main(["validate", "--plant", str(plant), "--regime", "2", "--monte-carlo", "0",
               "--no-robustness", "--quiet", "-o", str(out)])
    assert rc == 0
    c = json.loads((out / "metrics.json").read_text())["regimes"]["2"]["controllers"]
    assert abs(c["backstepping"]["final_counts"]) < 1.0
    assert abs(c["open_loop"]["final_counts"]) > 10
    assert c["open_loop"]["rms_phi"] > 5 * c["backstepping"]["rms_phi"]


@pytest.mark.parametrize("argv,msg", [
    (["--fmu", "missing.fmu"], "missing.fmu: no such file"),
    (["--params", "nope.toml"], "nope.toml: no such parameter file"),
    (["--monte-carlo", "-1"], "--monte-carlo must be >= 0"),
])
def test_validate_bad_input(tmp_path, capsys, argv, msg):
    out = tmp_path / "val"
    rc = main(["validate", *argv, "-o", str(out)])
    assert rc == 2
    assert msg in capsys.readouterr().err
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_validate_bad_fmu_file(tmp_path, capsys):
    bad = tmp_path / "bad.fmu"
    bad.write_text("not a zip")
    out = tmp_path / "val"
    assert main(["validate", "--fmu", str(bad), "--quiet", "-o", str(out)]) == 2
    assert "bad.fmu" in capsys.readouterr().err
    assert not out.exists()
