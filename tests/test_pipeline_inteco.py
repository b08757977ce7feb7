"""The main job on a real fixed-ratio drive (issue 12): ``dsd pipeline data/inteco`` with the
shipped Inteco servo logs and rig file, no truth file, three logs held out.  The checks are what
a real rig allows: the chain runs, the drive is treated as fixed-ratio everywhere (one
regime, K_D in the parameter file, the link inertia only in the motor's sum), the held-out
logs are predicted, and the closed loop on the identified model reaches the target."""

import json
from pathlib import Path

import pandas as pd
import pytest

from dsd_cli.main import main
from dsd_fmu.params import POSITIVE_FLOOR, load_params

INTECO = Path(__file__).resolve().parents[1] / "data" / "inteco"

HELD_OUT = ["friction_ident_neg.csv", "experiment3_closedloop.csv", "experiment4_closedloop.csv"]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    out = tmp_path_factory.mktemp("inteco") / "out"
    argv = ["pipeline", str(INTECO), "-o", str(out)]
    for f in HELD_OUT:  # as the README's Inteco section (and tests/test_sysid_inteco.py)
        argv += ["--validate", str(INTECO / "logs" / f)]
    assert main(argv + ["--monte-carlo", "3", "--serial", "--quiet"]) == 0
    return out


def test_fixed_ratio_end_to_end(out):
    p = load_params(out / "identified.toml")
    assert p.fixed_ratio and p.get("geometry.K_D") == 1.0
    assert p.get("link.regime1.J") == POSITIVE_FLOOR  # only in J_M + J_1/(K_G K_D)^2
    met = json.loads((out / "validation" / "metrics.json").read_text())
    assert list(met["regimes"]) == ["1"]  # one regime: no crank
    assert "identified model itself" in met["plant"]
    bs = met["regimes"]["1"]["controllers"]["backstepping"]
    assert abs(bs["final_counts"]) <= 1.0, bs["final_counts"]
    assert bs["u_peak"] <= 12.0 + 1e-9
    assert met["monte_carlo"]["source"] == "monte_carlo_identified_covariance"
    plants = pd.read_csv(out / "monte_carlo_plants.csv")
    assert len(plants) == 3 and (plants["motor.R_M"] == 2.71).all()  # fixed in the rig file
    for stage in ("identified.fmu", "plans/regime1.csv", "index.html"):
        assert (out / stage).is_file()


def test_held_out_log_predicted(out):
    s = json.loads((out / "identification" / "summary.json").read_text())
    v = {x["name"]: x for x in s["held_out"]}
    assert sorted(v) == sorted(HELD_OUT)
    # the open-loop coast simulated whole; the closed-loop records segment-wise
    assert v["friction_ident_neg.csv"]["fit_percent_position"] >= 95.0
    seg = load_params(out / "identified.toml").identification["validation"]
    assert seg["experiment4_closedloop_csv"]["fit_percent_segments"] >= 85.0
    index = (out / "index.html").read_text()
    assert "friction_ident_neg.csv" in index and "no truth file" in index
