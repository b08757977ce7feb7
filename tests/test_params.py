"""Parameter files: round trip, and one clear error per kind of fault."""

from __future__ import annotations

import math

import pytest

from dsd_fmu.params import NOMINAL_PATH, ParamError, load_params, save_params

NOMINAL_TEXT = NOMINAL_PATH.read_text()


def write(tmp_path, text, name="p.toml"):
    f = tmp_path / name
    f.write_text(text)
    return f


def edit(old, new):
    assert old in NOMINAL_TEXT, old
    return NOMINAL_TEXT.replace(old, new, 1)


def test_nominal_values_match_the_shared_set(nominal):
    assert nominal.geometry.K_G == 66.0 and nominal.geometry.lam == 1.6922
    assert nominal.encoder.counts_per_rev == 8000
    # the paper's start: rest at the extreme position, phi = -145.4 rad
    assert nominal.phi0 == pytest.approx(-145.4, abs=1e-3)
    assert math.cos(nominal.phi0 / 66.0) == pytest.approx(-1 / 1.6922, rel=1e-12)


def test_round_trip(tmp_path, nominal):
    f = tmp_path / "out.toml"
    save_params(nominal.with_values({"motor.J_M": 1.5e-5, "experiment.phi0": 0.25}), f)
    back = load_params(f)
    assert back.motor.J_M == 1.5e-5 and back.phi0 == 0.25
    assert back.with_values({"motor.J_M": 1.42e-5, "experiment.phi0": "extreme"}) == nominal


def test_identification_table_round_trips(tmp_path, nominal):
    p = nominal.from_dict(
        {
            **nominal.to_dict(),
            "identification": {"J_M": {"estimate": 1.4e-5, "status": "identified"}},
        }
    )
    f = tmp_path / "id.toml"
    save_params(p, f)
    assert load_params(f).identification["J_M"]["status"] == "identified"


@pytest.mark.parametrize(
    "old,new,words",
    [
        ("lam = 1.6922", "lam = 1.0", ["geometry.lam", "> 1"]),
        ("lam = 1.6922", "lam = 0.5", ["geometry.lam", "> 1"]),
        ("J_M = 1.42e-5", "J_M = -1.42e-5", ["motor.J_M", "> 0"]),
        ("J = 0.02", "J = -0.02", ["link.regime2.J", "> 0"]),
        ("M_FR = 0.50", "M_FR = -0.5", ["link.regime1.M_FR", ">= 0"]),
        ("R_M = 2.0", "R_M = nan", ["motor.R_M", "finite"]),
        ("k_m = 0.0424", "k_m = inf", ["motor.k_m", "finite"]),
        ("k_E = 0.0424", 'k_E = "0.0424"', ["motor.k_E", "number"]),
        ("b_M = 1.0e-6", "b_M = true", ["motor.b_M", "number"]),
        ("decoding = 4", "decoding = 3", ["encoder.decoding", "1, 2 or 4"]),
        ("ppr = 2000", "ppr = 2000.5", ["encoder.ppr", "whole"]),
        ('phi0 = "extreme"', 'phi0 = "start"', ["experiment.phi0", "extreme"]),
        ("u_max = 10.8", "u_max = 13.0", ["u_max", "u_supply"]),
    ],
    ids=lambda x: x if isinstance(x, str) and len(x) < 30 else None,
)
def test_invalid_value_names_key_and_file(tmp_path, old, new, words):
    f = write(tmp_path, edit(old, new))
    with pytest.raises(ParamError) as e:
        load_params(f)
    msg = str(e.value)
    assert str(f) in msg
    for w in words:
        assert w in msg


def test_unknown_key(tmp_path):
    f = write(tmp_path, edit("R_M = 2.0", "R_M = 2.0\nL_M = 1e-3"))
    with pytest.raises(ParamError, match=r"unknown key 'motor.L_M'"):
        load_params(f)


def test_unknown_section(tmp_path):
    f = write(tmp_path, NOMINAL_TEXT + "\n[gearbox]\nbacklash = 0.01\n")
    with pytest.raises(ParamError, match=r"unknown section \[gearbox\]"):
        load_params(f)


def test_unknown_regime(tmp_path):
    f = write(tmp_path, NOMINAL_TEXT + "\n[link.regime3]\nJ = 1.0\n")
    with pytest.raises(ParamError, match=r"link.regime3"):
        load_params(f)


def test_missing_key(tmp_path):
    f = write(tmp_path, edit("k_E = 0.0424", ""))
    with pytest.raises(ParamError, match=r"missing key 'motor.k_E'") as e:
        load_params(f)
    assert str(f) in str(e.value)


def test_missing_section(tmp_path):
    start = NOMINAL_TEXT.index("[backstepping]")
    f = write(tmp_path, NOMINAL_TEXT[:start])
    with pytest.raises(ParamError, match=r"missing key 'backstepping.k1'"):
        load_params(f)


def test_not_toml(tmp_path):
    f = write(tmp_path, "[geometry\nK_G = 66")
    with pytest.raises(ParamError, match="not valid TOML"):
        load_params(f)


def test_missing_file(tmp_path):
    with pytest.raises(ParamError, match="no such parameter file"):
        load_params(tmp_path / "nope.toml")


def test_crank_and_fixed_ratio_exclusive(tmp_path):
    f = write(tmp_path, edit("lam = 1.6922", "lam = 1.6922\nK_D = 5.0"))
    with pytest.raises(ParamError, match="not both"):
        load_params(f)


def test_fixed_ratio_drive_has_one_regime(tmp_path):
    text = edit("lam = 1.6922", "K_D = 5.0")
    with pytest.raises(ParamError, match="one regime"):
        load_params(write(tmp_path, text))
    start, end = text.index("[link.regime2]"), text.index("[experiment]")
    p = load_params(write(tmp_path, text[:start] + text[end:], "fixed.toml"))
    assert p.fixed_ratio and p.regime2 is None
    with pytest.raises(ParamError, match="no extreme position"):
        _ = p.phi0  # "extreme" means nothing without a crank


def test_with_values_rejects_unknown_and_invalid(nominal):
    with pytest.raises(ParamError, match="unknown parameter 'motor.L'"):
        nominal.with_values({"motor.L": 1.0})
    with pytest.raises(ParamError, match="geometry.lam"):
        nominal.with_values({"geometry.lam": 0.9})


def test_saved_file_has_the_usual_permissions(tmp_path, nominal):
    import os

    f = tmp_path / "p.toml"
    save_params(nominal, f)
    mask = os.umask(0)
    os.umask(mask)
    assert (f.stat().st_mode & 0o777) == (0o666 & ~mask)
