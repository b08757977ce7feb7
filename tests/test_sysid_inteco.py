"""Real measured logs (issue 11, part 5): the Inteco servo of ``data/inteco/`` (third-party,
MIT), read as they are by ``data/inteco/rig.toml``, identified with only R and k fixed and
checked on logs the fit did not see.

The truth is unknown; the checks are what the data can say: the held-out position fit, the
encoder's speed against the independent tachometer, the structure (rotor, disc and output
disc are one inertia; no current, so R and k are held), and the authors' own values as a
plausibility band (they are one team's fit, not ground truth)."""

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dsd_cli.main import main
from dsd_fmu.params import load_params
from sysid.identification import identify
from sysid.rig import load_rig

INTECO = Path(__file__).resolve().parents[1] / "data" / "inteco"
LOGS = INTECO / "logs"
FIT = [
    "identification_tacho.csv",
    "friction_ident.csv",
    "experiment1_closedloop.csv",
    "experiment2_closedloop.csv",
]
HELD_OUT = ["friction_ident_neg.csv", "experiment3_closedloop.csv", "experiment4_closedloop.csv"]
#: The authors' fit (data/README.md): J, beta, f0 at the motor shaft.
AUTHORS = {"J": 1.118e-3, "beta": 3.6e-4, "f0": 0.018}


@pytest.fixture(scope="module")
def res():
    return identify(
        [LOGS / f for f in FIT],
        load_rig(INTECO / "rig.toml"),
        starts=3,
        validate_paths=[LOGS / f for f in HELD_OUT],
    )


def test_data_ships_with_its_licence_and_credit():
    assert "MIT License" in (INTECO / "LICENSE").read_text()
    credit = (INTECO.parent / "README.md").read_text()
    assert "rolkas13/capstone-project" in credit and "1df4b538" in credit
    assert sorted(p.name for p in LOGS.glob("*.csv")) == sorted(FIT + HELD_OUT)
    assert not list(INTECO.rglob("*.mat"))


def test_identified_from_the_files_as_they_are(res):
    """Only R and k fixed: one inertia (rotor, disc, output), one viscous term, the dry
    friction; the held-out step in the other direction is predicted to >= 95 %."""
    t = res.to_pandas().set_index("name")
    assert t.loc["motor.R_M", "status"] == t.loc["motor.k_m", "status"] == "fixed"
    assert t.loc["motor.J_M", "status"] == "combination"
    assert t.loc["link.regime1.M_FR", "status"] == "identified"
    assert any(c["expression"] == "J_M + J_1/(K_G K_D)^2" for c in res.combos)
    v = {x.name: x for x in res.validation}
    assert v["friction_ident_neg.csv"].fit_percent_position >= 95.0
    assert v["friction_ident_neg.csv"].fit_percent_segments >= 95.0
    assert v["experiment4_closedloop.csv"].fit_percent_segments >= 85.0
    # the coast-downs were cut where the power was; the first closed-loop sample dropped
    n = {lg.name: len(lg) for lg in res.logs}
    assert n["friction_ident.csv"] == 1391 and n["experiment1_closedloop.csv"] == 1624
    # the authors' values as a plausibility band (motor side)
    J = t.loc["motor.J_M", "estimate"]
    f0 = t.loc["link.regime1.M_FR", "estimate"] / 25.0
    assert J == pytest.approx(AUTHORS["J"], rel=0.1)
    assert 0.4 * AUTHORS["f0"] < f0 < 1.2 * AUTHORS["f0"]
    assert 0.3 * AUTHORS["beta"] < t.loc["motor.b_M", "estimate"] < 1.5 * AUTHORS["beta"]


def test_encoder_speed_agrees_with_the_tachometer(res):
    """The 4096-count encoder at 100 Hz, smoothed, against the tachometer (about 5 %
    accurate, 0.1-0.25 rad/s at rest): no bias beyond the tach's offset and 1 % of the speed
    scale, the scatter the tach's own."""
    for lg, st in zip(res.logs, res.states):
        df = pd.read_csv(LOGS / lg.name)
        tach = df.tach_rad_s.to_numpy()[lg.first_row - 2 : lg.first_row - 2 + len(lg)]
        scale = np.sqrt(np.mean(tach**2))
        assert abs(np.mean(st.omega - tach)) < 0.3 + 0.01 * scale, lg.name
        assert np.sqrt(np.mean((st.omega - tach) ** 2)) < 0.07 * scale, lg.name


def test_cli_on_the_shipped_files(tmp_path, capsys):
    """The README's command: the files and rig as they are."""
    d = tmp_path / "inteco"
    shutil.copytree(INTECO, d)
    out = tmp_path / "inteco.toml"
    rc = main(
        [
            "identify",
            *[str(d / "logs" / f) for f in FIT],
            "--rig",
            str(d / "rig.toml"),
            "-o",
            str(out),
            "--validate",
            str(d / "logs" / HELD_OUT[0]),
            "--starts",
            "1",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 0, err
    p = load_params(out)
    assert p.fixed_ratio and p.experiment.sample_rate == 100.0
    assert p.identification["validation"]["friction_ident_neg_csv"]["fit_percent_position"] >= 95.0


def test_clipped_commands_left_out_of_the_fit():
    """Experiment 3's controller asked for up to 1.44 x the supply (the drive clipped it):
    what it applied there is not measured, so those samples and their output-error segments
    are left out. Fitted with it, the inertia stays where the four logs put it (before: +66 %
    when the clipped command was taken as 12 V) and the authors' value is within 5 %."""
    rig = load_rig(INTECO / "rig.toml")
    base = identify([LOGS / f for f in FIT], rig, starts=1)
    more = identify([LOGS / f for f in FIT + ["experiment3_closedloop.csv"]], rig, starts=1)
    j = {r["name"]: r["estimate"] for r in more.table}["motor.J_M"]
    j0 = {r["name"]: r["estimate"] for r in base.table}["motor.J_M"]
    assert abs(j / j0 - 1) < 0.03, (j, j0)
    assert abs(j / AUTHORS["J"] - 1) < 0.05
    assert any("experiment3_closedloop.csv" in n and "left out of the fit" in n for n in more.notes)


def test_segment_weights_zero_only_where_the_voltage_is_unknown():
    from sysid.output_error import _segment_weights

    starts = [np.arange(0, 10, 4)]  # segments [0, 4), [4, 8), [8, 10)
    m = np.zeros(10, bool)
    m[5] = True
    (w,) = _segment_weights(starts, [np.zeros(10)], [m])
    assert w.tolist() == [1, 1, 1, 1, 0, 0, 0, 0, 1, 1]
    assert _segment_weights(starts, [np.zeros(10)], [None]) == [None]
    assert _segment_weights(starts, [np.zeros(10)], None) == [None]
