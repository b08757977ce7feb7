"""dsd validate end to end (in-process) and its bad-input behaviour."""

import json
import math
import re

import pandas as pd
import pytest

from dsd_cli.main import main
from dsd_fmu.params import nominal


@pytest.mark.slow  # both regimes of every controller through the FMU, and the report
def test_validate_fast_path(tmp_path):
    """Both regimes through the FMU, no robustness, one Monte-Carlo plant."""
    out = tmp_path / "val"
    rc = main(["validate", "--monte-carlo", "1", "--no-robustness", "--quiet", "-o", str(out)])
    assert rc == 0
    met = json.loads((out / "metrics.json").read_text())
    for r in ("1", "2"):
        assert met["regimes"][r]["checks"] == {
            "final_within_one_count": True,
            "beta_rms_below_0.5_deg": True,
        }
    html = (out / "report.html").read_text()
    assert "Monte-Carlo" in html
    assert not (out / "logs" / "robustness.csv").exists()
    # the comparison (issue 13): every controller, nominal and the Monte-Carlo, in metrics.json
    # and in the report under human headers; nominally the governor is idle
    comp = pd.DataFrame(met["comparison"]["rows"])
    assert set(comp.controller) == {
        "backstepping",
        "backstepping_clip",
        "pd_ff",
        "pd_ff_gov",
        "open_loop",
    }
    assert set(comp.case) == {"nominal", "Monte-Carlo U(0.8, 1.2)"}
    assert met["comparison"]["mc_source"] == "monte_carlo_uniform_20pct"
    adv = pd.DataFrame(met["comparison"]["advantages"])
    assert (adv[adv.case == "nominal"].governor == "idle").all()
    nom = comp[comp.case == "nominal"].set_index(["regime", "controller"])
    for r in (1, 2):
        assert (
            nom.loc[(r, "backstepping"), "final_counts"]
            == nom.loc[(r, "backstepping_clip"), "final_counts"]
        )
    i = html.index("id='comparison'")
    heads = re.findall(r"<th[^>]*>(.*?)</th>", html[i : html.index("id='files'")])
    assert "backstepping (governor)" in heads and "PD + FF (governor)" in heads
    assert not [h for h in heads if re.search(r"\b[a-z0-9]+_[a-z0-9_]+\b", h)]
    assert "Planned headroom, regime 1: u_max = 10.8 V of the 12 V supply (10.0 %)" in html


@pytest.mark.slow
def test_validate_regime1_fmu(tmp_path, capsys):
    out = tmp_path / "val"
    rc = main(["validate", "--regime", "1", "--monte-carlo", "2", "--seed", "3", "-o", str(out)])
    assert rc == 0
    assert {p.name for p in out.iterdir()} == {"report.html", "metrics.json", "logs", "timing.json"}
    met = json.loads((out / "metrics.json").read_text())
    assert "FMU" in met["backend"]
    r1 = met["regimes"]["1"]
    bs = r1["controllers"]["backstepping"]
    assert abs(bs["final_counts"]) < 1.0 and bs["rms_beta_deg"] < 0.5
    assert r1["checks"] == {"final_within_one_count": True, "beta_rms_below_0.5_deg": True}
    assert r1["pd_tuning"]["phase_margin_deg"] > 45
    assert met["monte_carlo"]["n"] == 2 and met["monte_carlo"]["seed"] == 3
    rob = pd.read_csv(out / "logs" / "robustness.csv")
    assert len(rob) == 10 * 5 and set(rob.controller) == {
        "backstepping",
        "backstepping_clip",
        "pd_ff",
        "pd_ff_gov",
        "open_loop",
    }
    # governed backstepping ends within half a count in every case, the weaker motor too,
    # within the supply; without the governor that one is clipped for over a second and
    # falls far behind its reference (the adapted model still brings it home at the end)
    bsr = rob[rob.controller == "backstepping"].set_index("case")
    assert (bsr.final_counts.abs() <= 0.5).all() and (bsr.u_peak <= 12.0).all()
    assert bsr.loc["motor constant +20%", "overshoot_counts"] <= 1.0
    assert bsr.loc["motor constant +20%", "governor_lag"] > 0.05
    clip = rob[rob.controller == "backstepping_clip"].set_index("case")
    weak, gov = clip.loc["motor constant +20%"], bsr.loc["motor constant +20%"]
    assert weak.t_saturated > 1.0 and gov.t_saturated == 0.0
    assert weak.rms_phi_tracked > 100 * gov.rms_phi_tracked
    # the nominal governor is idle: the same numbers as the law without it
    nom = met["comparison"]["rows"]
    f = {r["controller"]: r["final_counts"] for r in nom if r["case"] == "nominal"}
    assert f["backstepping"] == f["backstepping_clip"]
    err = capsys.readouterr().err
    assert "regime 1: the governor gave up" in err and "(motor constant +20%)" in err
    log = pd.read_csv(out / "logs" / "regime1_backstepping.csv")
    assert {"time", "phi", "encoder", "voltage", "phi_d", "V2", "omega_hat"} <= set(log.columns)
    assert log.voltage.abs().max() <= 12.0
    html = (out / "report.html").read_text()
    for fig in ("Fig. 8", "Fig. 9", "Fig. 10", "Fig. 11", "Robustness", "Monte-Carlo"):
        assert fig in html
    imgs = re.findall(r'<img[^>]*src="([^"]+)"', html)
    assert len(imgs) >= 8 and all(s.startswith("data:image/png;base64,") for s in imgs)
    assert "regime 1: backstepping final error" in err


def test_validate_headroom_option(tmp_path):
    """--headroom 20: the moves planned at 9.6 V of 12 V, longer than at the supply voltage by
    what the report and metrics.json say."""
    out = tmp_path / "val"
    rc = main(
        [
            "validate",
            "--regime",
            "2",
            "--monte-carlo",
            "0",
            "--no-robustness",
            "--backend",
            "python",
            "--headroom",
            "20",
            "--quiet",
            "-o",
            str(out),
        ]
    )
    assert rc == 0
    tr = json.loads((out / "metrics.json").read_text())["regimes"]["2"]["trajectory"]
    assert tr["u_max"] == pytest.approx(9.6) and tr["headroom"] == pytest.approx(0.2)
    assert tr["t_final_no_headroom"] < tr["t_final"]
    cost = 1e3 * (tr["t_final"] - tr["t_final_no_headroom"])
    html = (out / "report.html").read_text()
    assert "u_max = 9.6 V of the 12 V supply (20.0 %)" in html
    from dsd_fmu.plotstyle import eng

    assert f"the headroom costs {eng(cost, 3)} ms" in html
    assert main(["validate", "--headroom", "100", "-o", str(tmp_path / "x")]) == 2


def test_validate_model_error_degrades_open_loop(tmp_path):
    p = nominal()
    plant = tmp_path / "plant.toml"
    p.with_values(
        {
            "motor.J_M": 1.2 * p.motor.J_M,
            "link.regime2.J": 1.2 * p.regime2.J,
            "link.regime1.J": 1.2 * p.regime1.J,
        }
    ).save(plant)
    out = tmp_path / "val"
    rc = main(
        [
            "validate",
            "--plant",
            str(plant),
            "--regime",
            "2",
            "--monte-carlo",
            "0",
            "--no-robustness",
            "--quiet",
            "-o",
            str(out),
        ]
    )
    assert rc == 0
    c = json.loads((out / "metrics.json").read_text())["regimes"]["2"]["controllers"]
    assert abs(c["backstepping"]["final_counts"]) < 1.0
    assert abs(c["open_loop"]["final_counts"]) > 10
    assert c["open_loop"]["rms_phi"] > 5 * c["backstepping"]["rms_phi"]


@pytest.mark.parametrize(
    "argv,msg",
    [
        (["--fmu", "missing.fmu"], "missing.fmu: no such file"),
        (["--params", "nope.toml"], "nope.toml: no such parameter file"),
        (["--monte-carlo", "-1"], "--monte-carlo must be >= 0"),
    ],
)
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


def test_validate_fixed_ratio_drive_plans_its_default_move(nominal):
    """A fixed-ratio drive has no extreme position: validate plans one radian of the output
    (``controllers.planner.default_move``), regime 1 only, and every controller runs."""
    from controllers.planner import FIXED_RATIO_MOVE
    from controllers.validation import validate
    from dsd_fmu.params import DriveParams

    d = nominal.to_dict()
    d["geometry"] = {"K_G": 66.0, "K_D": 4.0}
    del d["link"]["regime2"]
    d["experiment"]["phi0"] = 0.0
    p = DriveParams.from_dict(d, source="fixed.toml")
    v = validate(p, backend="python", monte_carlo=0, robustness=False)
    assert [rr.regime for rr in v.regimes] == [1]
    meta = v.regimes[0].trajectory.meta
    assert meta["phi_target"] == pytest.approx(FIXED_RATIO_MOVE * 66.0 * 4.0)
    for name, m in v.regimes[0].metrics.items():
        assert math.isfinite(m.final_counts) and m.u_peak <= p.experiment.u_supply, name
