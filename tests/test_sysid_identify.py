"""``dsd identify`` on logs with known truth: accuracy, output file, report, validation."""

import math

import numpy as np
import pandas as pd
import pytest

from dsd_fmu.plotstyle import eng

from dsd_cli.main import main
from dsd_fmu.params import load_params
from sysid.identification import identify
from sysid.rig import load_rig
from sysid.synth import RIG_TOML, TRUE_VALUES, true_params, write_logs

DATA = __import__("pathlib").Path(__file__).resolve().parents[1] / "data"
INERTIA_MOTOR = (
    "motor.J_M",
    "link.regime1.J",
    "link.regime2.J",
    "motor.k_m",
    "motor.k_E",
    "motor.R_M",
)
DRY = ("link.regime1.M_FR", "link.regime2.M_FR")


def _check_accuracy(p, truth, fixed_ratio=False):
    for k in INERTIA_MOTOR:
        if fixed_ratio and "regime" in k:
            continue
        assert p.get(k) == pytest.approx(truth[k], rel=0.03), k
    for k in DRY[:1] if fixed_ratio else DRY:
        assert p.get(k) == pytest.approx(truth[k], rel=0.05), k


@pytest.mark.slow  # the whole identification of the sample logs through the command
def test_cli_on_shipped_sample_data(tmp_path, capsys):
    out, rep = tmp_path / "identified.toml", tmp_path / "report"
    # 16-bit counter versions of the shipped logs (both start at the same rest position, count
    # 0 there; the rig's encoder_zero gives its angle): unwrapped and said on stderr
    for name in ("run1_current", "run2_nocurrent", "run3_validate"):
        df = pd.read_csv(DATA / "logs" / f"{name}.csv")
        c0 = int(df.encoder.iloc[0])
        df["encoder"] = (df.encoder - c0) % 65536
        df.to_csv(tmp_path / f"{name}_16bit.csv", index=False)
    rig = (
        (DATA / "rig.toml")
        .read_text()
        .replace("input_delay = 1", f"input_delay = 1\nencoder_zero = {c0 * 2 * math.pi / 8000!r}")
    )
    (tmp_path / "rig.toml").write_text(rig)
    rc = main(
        [
            "identify",
            str(tmp_path / "run1_current_16bit.csv"),
            str(tmp_path / "run2_nocurrent_16bit.csv"),
            "--rig",
            str(tmp_path / "rig.toml"),
            "-o",
            str(out),
            "--report",
            str(rep),
            "--validate",
            str(tmp_path / "run3_validate_16bit.csv"),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "16-bit rollover" in err and "unwrapped" in err and "output error" in err
    p = load_params(out)  # the output is a complete parameter file
    truth = load_params(DATA / "rig_true.toml")
    _check_accuracy(p, dict(truth.items()))
    assert p.geometry == truth.geometry and p.encoder == truth.encoder
    assert p.experiment == truth.experiment and p.backstepping == truth.backstepping
    ident = p.identification
    row = ident["link"]["regime1"]["J"]
    assert row["status"] == "identified"
    lo, hi = row["ci95"]
    assert lo < row["estimate"] < hi and hi - lo == pytest.approx(2 * 1.96 * row["std_error"])
    assert ident["regressor_condition_number"] > 1
    v = ident["validation"]["run3_validate_16bit_csv"]
    assert v["fit_percent_position"] > 99.0 and v["fit_percent_speed"] > 95.0
    html = (rep / "index.html").read_text()
    assert html.count("data:image/png;base64,") >= 3 and "link.regime2.M_FR" in html
    assert "autocorrelation" in (rep / "index.html").read_text()
    params_csv = pd.read_csv(rep / "parameters.csv")
    assert params_csv.shape[0] == len(ident["motor"]) + 6
    # the page gives every method's estimate beside the reported one, and says why
    assert "Estimates by method" in html and "inverse LS" in html and "(reported)" in html
    inv = params_csv.set_index("name").loc["link.regime1.J", "inverse_estimate"]
    assert eng(inv, 5) in html


def _rig(tmp_path, text):
    (tmp_path / "rig.toml").write_text(text)
    return load_rig(tmp_path / "rig.toml")


def test_fixed_ratio_drive_with_offset(tmp_path):
    """Constant K_D: J_M and J_1 only appear as J_M + J_1/(K_G K_D)^2, the viscous terms as
    one sum; with J_1 fixed and the offset on, the rest is identified as well as the crank."""
    p = true_params(fixed_ratio_KD=3.0)
    rig = _rig(
        tmp_path,
        RIG_TOML.replace("lam = 1.6922", "K_D = 3.0")
        .replace('phi0 = "extreme"', "phi0 = 0.0")
        .replace(
            "[fixed]           # nothing fixed: the logs with current give R_M and k_E",
            "[fixed]\nlink.regime1.J = 0.12",
        )
        .replace("offset = false", "offset = true"),
    )
    M0 = 0.004
    paths = write_logs(tmp_path, p, seeds=(11, 12), duration=12.0, offset_torque=M0)
    res = identify(paths, rig, starts=1)
    _check_accuracy(res.params, dict(p.items()), fixed_ratio=True)
    t = res.to_pandas().set_index("name")
    assert t.loc["link.regime1.J", "status"] == "fixed"
    assert t.loc["link.regime1.b", "status"] == "combination"
    assert t.loc["offset.M_0", "estimate"] == pytest.approx(M0, rel=0.05)
    # the viscous sum b_M + b_1/(K_G K_D)^2 is reported as a combination, and is right
    combo = [c for c in res.combos if c["expression"] == "b_M + b_1/(K_G K_D)^2"][0]
    true_sum = p.motor.b_M + p.regime1.b / (66.0 * 3.0) ** 2
    assert abs(combo["estimate"] - true_sum) < 3 * combo["std_error"] + 0.05 * true_sum
    assert res.params.regime2 is None and res.params.geometry.K_D == 3.0


def test_weak_link_viscous_friction_is_said_and_covered(tmp_path):
    """A link viscous friction 8x below the sample rig's: its effect on the angle is below the
    noise; the tool says 'weak' and the 95 % interval still covers the truth."""
    p = true_params().with_values({"link.regime1.b": 0.01})
    rig = _rig(tmp_path, RIG_TOML)
    res = identify(write_logs(tmp_path, p, seeds=(21, 22), duration=10.0), rig, starts=1)
    r = res.to_pandas().set_index("name").loc["link.regime1.b"]
    assert r["status"] == "weak" and "below the noise" in r["note"]
    assert r["ci95_low"] <= 0.01 <= r["ci95_high"]
    assert r["effect_to_noise"] < 2


def test_scale_needs_current_or_fixed_R(tmp_path, capsys):
    """Voltage and position alone fix only per-volt values: say so, or use a fixed R_M."""
    p = true_params()
    paths = write_logs(tmp_path, p, seeds=(31,), duration=6.0, currents=(False,))
    rig = _rig(tmp_path, RIG_TOML)
    rc = main(
        [
            "identify",
            str(paths[0]),
            "--rig",
            str(tmp_path / "rig.toml"),
            "-o",
            str(tmp_path / "o.toml"),
            "--quiet",
        ]
    )
    assert rc == 2 and "motor.R_M" in capsys.readouterr().err
    rig = _rig(
        tmp_path,
        RIG_TOML.replace(
            "[fixed]           # nothing fixed: the logs with current give R_M and k_E",
            "[fixed]\nmotor.R_M = 2.3\nmotor.b_M = 2e-6",
        ),
    )
    res = identify(paths, rig, starts=1)
    t = res.to_pandas().set_index("name")
    assert t.loc["motor.R_M", "status"] == "fixed"
    assert res.params.motor.k_E == pytest.approx(TRUE_VALUES["motor.k_E"], rel=0.01)
    assert res.params.motor.J_M == pytest.approx(TRUE_VALUES["motor.J_M"], rel=0.03)


def test_fixed_rotor_inertia_is_held(tmp_path):
    """motor.J_M fixed in the rig (a datasheet value): held as given, the rest identified."""
    p = true_params()
    rig = _rig(
        tmp_path,
        RIG_TOML.replace(
            "[fixed]           # nothing fixed: the logs with current give R_M and k_E",
            f"[fixed]\nmotor.J_M = {TRUE_VALUES['motor.J_M']!r}",
        ),
    )
    res = identify(
        write_logs(tmp_path, p, seeds=(41,), duration=8.0, currents=(True,)), rig, starts=1
    )
    t = res.to_pandas().set_index("name")
    assert t.loc["motor.J_M", "status"] == "fixed" and "a_M" not in res.oe.names
    assert res.params.motor.J_M == TRUE_VALUES["motor.J_M"]
    for k in ("link.regime1.J", "link.regime2.J", "motor.R_M", "motor.k_E"):
        assert res.params.get(k) == pytest.approx(TRUE_VALUES[k], rel=0.03), k


def test_stage_errors_are_identification_errors(tmp_path):
    """A log that never reaches regime 2 while moving: the inverse stage names the parameter
    and the log; the error is the identification's (a UserError: exit code 2)."""
    from dsd_fmu.errors import UserError
    from sysid.errors import IdentificationError
    from sysid.synth import synth_log

    t = np.arange(3000) * 1e-3
    df, _ = synth_log(true_params(), seed=1, duration=3.0, u_cmd=2.0 + 0.5 * np.sin(9 * t))
    df.to_csv(tmp_path / "slow.csv", index=False)
    with pytest.raises(
        IdentificationError,
        match=r"^slow.csv: not exciting enough: "
        r"link.regime2",
    ) as e:
        identify([tmp_path / "slow.csv"], _rig(tmp_path, RIG_TOML), starts=1)
    assert isinstance(e.value, UserError) and e.value.code == 2


def test_stages_compose_to_identify(tmp_path):
    """The stage functions run one by one give what identify gives (a script can stop at any
    stage and inspect its typed result)."""
    from sysid import identification as ident

    rig = _rig(tmp_path, RIG_TOML)
    paths = write_logs(tmp_path, true_params(), seeds=(51,), duration=6.0, currents=(True,))
    logset = ident.read_logs(paths)
    smoothed = ident.smooth_logs(logset, rig)
    scale = ident.electrical_scale(logset, smoothed, rig)
    inv = ident.inverse_stage(logset, smoothed, rig, scale, offset=False)
    oe = ident.output_error_stage(logset, smoothed, rig, inv, starts=1)
    choice = ident.choice_stage(logset, inv, oe)
    by_method = {
        "inverse": ident.to_physical(inv.result, scale, inv, rig, offset=False),
        "output_error": ident.to_physical(oe, scale, inv, rig, offset=False),
    }
    phys = ident.reported_physical(choice, by_method)
    p = ident.parameter_file(logset, rig, inv, oe, phys, offset=False, choice=choice)
    assert isinstance(scale, ident.Scale) and scale.electrical is not None
    assert inv.free == inv.names and inv.lumped == {}
    assert choice.method == "output_error" and set(choice.scores) == {"inverse", "output_error"}
    res = identify(paths, rig, starts=1)
    assert p == res.params and p.identification == res.params.identification
    pd.testing.assert_frame_equal(pd.DataFrame(phys.table), res.to_pandas())
    assert list(res.timing) == ["read", "smooth", "electrical", "inverse", "output_error", "choice"]
