"""Link loads (issue 19, controllers/loads.py): the torque the plant receives, the holding
voltage against a simulation that holds still, the specs, and the load rows of dsd validate."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from controllers.backstepping import Backstepping
from controllers.closed_loop import FmuPlant, OpenLoop, PythonPlant, run_closed_loop
from controllers.loads import (
    ConstantLoad,
    LegLoad,
    LoadSpec,
    StepLoad,
    holding_voltage,
    parse,
    peak_holding_voltage,
)
from controllers.planner import default_move, plan
from dsd_cli.main import main
from dsd_fmu.errors import UserError
from dsd_fmu.params import DriveParams

FRICTION = (
    "motor.b_M",
    "link.regime1.b",
    "link.regime1.M_FR",
    "link.regime2.b",
    "link.regime2.M_FR",
)


@pytest.fixture(scope="module")
def refs(nominal):
    return {r: plan(nominal, r) for r in (1, 2)}


@pytest.fixture(scope="module")
def servo(nominal):
    """A fixed-ratio drive (66:1 gear, K_D = 4) at 100 Hz and 4096 counts per revolution."""
    d = nominal.to_dict()
    d["geometry"] = {"K_G": 66.0, "K_D": 4.0}
    del d["link"]["regime2"]
    d["experiment"].update(phi0=0.0, sample_rate=100.0)
    d["encoder"] = {"ppr": 1024, "decoding": 4}
    return DriveParams.from_dict(d, source="servo.toml")


def hold_still(p, phi, u, m, t=0.5):
    """Rotor angle after ``t`` s from rest at ``phi`` under voltage ``u`` and link torque ``m``
    (the plant's own integrator, ZOH at the control rate)."""
    pl = PythonPlant(p, phi0=phi)
    dt = 1.0 / p.experiment.sample_rate
    for _ in range(int(round(t / dt))):
        pl.step(u, m, dt)
    return pl.phi, pl.omega


@pytest.mark.parametrize("drive", ["crank", "fixed"])
def test_holding_voltage_holds_the_drive_still(nominal, servo, drive):
    """The holding voltage from the equation balances the load: a frictionless drive at rest
    under it and the load stays put (to 1e-9 rad over 0.5 s); 2 % more or less voltage and it
    moves off, one way or the other.  At the crank's mid position it is -g M / (K_G K_Mb)."""
    p = frictionless(nominal if drive == "crank" else servo)
    phi, m = (0.3, 1.5) if drive == "crank" else (2.0, -0.9)
    u = holding_voltage(p, phi, m)
    assert 0.05 < abs(u) < p.experiment.u_supply
    x, w = hold_still(p, phi, u, m)
    assert abs(x - phi) < 1e-9 and abs(w) < 1e-9
    q = 2 * math.pi / p.encoder.counts_per_rev
    up, _ = hold_still(p, phi, 1.02 * u, m)
    down, _ = hold_still(p, phi, 0.98 * u, m)
    assert (up - phi) * (down - phi) < 0 and min(abs(up - phi), abs(down - phi)) > q
    if drive == "crank":
        g = (1 + p.geometry.lam * math.cos(phi / p.geometry.K_G)) / (
            1 + p.geometry.lam**2 + 2 * p.geometry.lam * math.cos(phi / p.geometry.K_G)
        )
        assert u == pytest.approx(-g * m / p.geometry.K_G / (p.motor.k_m / p.motor.R_M), rel=1e-12)


def frictionless(p):
    """``p`` with every friction term it defines zero."""
    return p.with_values({k: 0.0 for k in FRICTION if k.split(".")[1] != "regime2" or p.regime2})


@pytest.mark.parametrize("drive", ["crank", "fixed"])
def test_a_volt_spec_means_the_same_on_any_drive(nominal, servo, refs, drive):
    """``constant:0.8V`` on the 1 kHz crank rig and on the 100 Hz fixed-ratio servo: a load
    whose largest holding voltage along the move is 0.8 V, and 0.8 V holds the drive there."""
    p = nominal if drive == "crank" else servo
    tr = refs[1] if drive == "crank" else default_move(servo, 1)
    load = parse("constant:0.8V").bind(p, tr)
    assert isinstance(load, ConstantLoad)
    assert peak_holding_voltage(p, tr, load) == pytest.approx(0.8, rel=1e-12)
    # the position of the peak: where the friction-free drive holds still under 0.8 V
    phi = np.asarray(tr.at(np.linspace(0, tr.t_final, 1001))[0])
    hv = [holding_voltage(p, x, load.torque_nm) for x in phi]
    at = float(phi[int(np.argmax(np.abs(hv)))])
    x, _ = hold_still(frictionless(p), at, 0.8, load.torque_nm, t=0.2)
    assert abs(x - at) < 1e-9
    leg = parse("leg:0.8V").bind(p, tr)
    assert isinstance(leg, LegLoad) and leg.weight > 0
    assert abs(peak_holding_voltage(p, tr, leg)) == pytest.approx(0.8, rel=1e-12)
    assert parse("leg:-0.8V").bind(p, tr).weight == pytest.approx(-leg.weight)


def test_the_plant_receives_the_legs_weight_at_its_own_angle(nominal, refs):
    """The leg load is evaluated on the plant's link angle each sample: the run record's
    M_ext equals -m g l sin(beta) of the record's own beta, sample by sample; a number and a
    function of time still work as m_ext."""
    tr = refs[2]
    leg = LegLoad(weight=2.5)
    r = run_closed_loop(Backstepping(nominal, tr), PythonPlant(nominal), tr, nominal, m_ext=leg)
    assert np.array_equal(r.m_ext, -2.5 * np.sin(r.beta))
    assert np.ptp(r.beta) > 0.5  # the link swept a range: not a constant in disguise

    def ol():
        return OpenLoop(tr, 1.0 / nominal.experiment.sample_rate)

    r2 = run_closed_loop(ol(), PythonPlant(nominal), tr, nominal, m_ext=lambda t, y: 0.1 * y.beta)
    assert np.array_equal(r2.m_ext, 0.1 * r2.beta)
    r3 = run_closed_loop(ol(), PythonPlant(nominal), tr, nominal, m_ext=StepLoad(0.7, 0.25))
    assert np.array_equal(r3.m_ext, np.where(r3.t >= 0.25, 0.7, 0.0))
    r4 = run_closed_loop(ol(), PythonPlant(nominal), tr, nominal, m_ext=lambda t, s=0.3: s * t)
    assert np.allclose(r4.m_ext, 0.3 * r4.t, rtol=0, atol=1e-15)
    r5 = run_closed_loop(ol(), PythonPlant(nominal), tr, nominal, m_ext=-0.4)
    assert (r5.m_ext == -0.4).all()


@pytest.mark.slow
def test_the_fmu_receives_the_legs_weight_at_its_own_angle(nominal, refs, tmp_path):
    """The same through the plant FMU: M_ext from the FMU's own beta output."""
    from dsd_fmu.fmu import build_fmu

    fmu = build_fmu(nominal, tmp_path / "plant.fmu", fmi_version=2)
    tr = refs[2]
    pl = FmuPlant(fmu, nominal)
    try:
        r = run_closed_loop(Backstepping(nominal, tr), pl, tr, nominal, m_ext=LegLoad(2.5))
    finally:
        pl.close()
    assert np.array_equal(r.m_ext, -2.5 * np.sin(r.beta))
    assert np.ptp(r.beta) > 0.5 and abs(r.phi[-1] - r.phi_target) < 0.01


def test_load_rows_are_judged_later(nominal, servo, refs):
    """One robustness row per load, each run to the plan's end + max(0.6 s, 60 samples):
    0.6 s on the 1 kHz rig and the 100 Hz servo alike, 1.2 s at 50 Hz."""
    from controllers.validation import _one_run, _Plants, robustness_cases

    cases = robustness_cases(nominal)
    loads = [c for c in cases if "load" in c[2]]
    assert [c[0] for c in loads] == [
        "constant load 0.8 V",
        "load step 0.8 V mid-move",
        "leg weight 0.8 V",
    ]
    assert all(c[2]["settle"] == 0.6 for c in loads)
    assert robustness_cases(servo, ["step"])[-1][2]["settle"] == 0.6
    slow = servo.with_values({"experiment.sample_rate": 50.0})
    assert robustness_cases(slow, ["step"])[-1][2]["settle"] == pytest.approx(1.2)
    _, pv, kw = loads[1]
    r = _one_run(_Plants("python"), "open_loop", nominal, pv, refs[2], None, **kw)
    assert r.t[-1] == pytest.approx(refs[2].t_final + 0.6, abs=1e-3)
    on = r.t >= 0.5 * refs[2].t_final
    assert (r.m_ext[~on] == 0.0).all() and np.ptp(r.m_ext[on]) == 0.0 and r.m_ext[-1] != 0.0


@pytest.mark.parametrize(
    "spec,expect",
    [
        ("constant:0.8V", LoadSpec("constant", 0.8, "V")),
        ("step:-1.2Nm", LoadSpec("step", -1.2, "Nm")),
        ("leg: 0.5 N m", LoadSpec("leg", 0.5, "Nm")),
        ("Leg:2e-1v", LoadSpec("leg", 0.2, "V")),
        ("step", LoadSpec("step", 0.8, "V")),
    ],
)
def test_specs_parse(spec, expect):
    assert parse(spec) == expect


@pytest.mark.parametrize(
    "spec,why",
    [
        ("constant:0.8", "no unit"),
        ("constant:", "no value"),
        ("weight:1V", "unknown kind 'weight'"),
        ("step:fastV", "is not a number"),
        ("leg:1kg", "unknown unit 'kg'"),
        ("constant:1e999V", "not a finite number"),
    ],
)
def test_bad_specs_say_the_value_and_the_syntax(spec, why):
    with pytest.raises(UserError) as e:
        parse(spec)
    assert f"load {spec!r}" in str(e.value) and why in str(e.value)
    assert "KIND[:VALUE UNIT]" in str(e.value)


def test_cli_rejects_a_bad_load(tmp_path, capsys):
    out = tmp_path / "val"
    assert main(["validate", "--load", "constant:0.8", "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "load 'constant:0.8': no unit" in err and "KIND[:VALUE UNIT]" in err
    assert main(["validate", "--load", "leg", "--no-robustness", "-o", str(out)]) == 2
    assert "--load" in capsys.readouterr().err
    assert not out.exists()


def test_cli_help_gives_the_load_syntax(capsys):
    with pytest.raises(SystemExit):
        main(["validate", "--help"])
    h = " ".join(capsys.readouterr().out.split())
    assert "--load SPEC" in h and "KIND[:VALUE UNIT]" in h and "holding voltage" in h
    assert "Nm" in h and "m g l sin(beta)" in h


@pytest.mark.slow
def test_validate_shows_the_load_rows(tmp_path):
    """dsd validate --load: the rows in robustness.csv, metrics.json (with their bands) and
    the report, judged 0.6 s after the end of the reference."""
    out = tmp_path / "val"
    argv = ["validate", "--backend", "python", "--regime", "2", "--monte-carlo", "0"]
    argv += [
        "--load",
        "constant:0.8V",
        "--load",
        "leg:0.5Nm",
        "--quiet",
        "--serial",
        "-o",
        str(out),
    ]
    assert main(argv) == 0
    rob = pd.read_csv(out / "logs" / "robustness.csv")
    cases = list(dict.fromkeys(rob.case))
    assert cases[-2:] == ["constant load 0.8 V", "leg weight 0.5 N m"] and len(cases) == 9
    met = json.loads((out / "metrics.json").read_text())
    rows = {(r["case"], r["controller"]): r for r in met["comparison"]["rows"]}
    bs = rows[("constant load 0.8 V", "backstepping")]
    assert 0.0 <= bs["within_bands"] <= 1.0 and math.isfinite(bs["final_counts"])
    html = (out / "report.html").read_text()
    assert "constant load 0.8 V" in html and "leg weight 0.5 N m" in html
    log = pd.read_csv(out / "logs" / "regime2_backstepping.csv")
    t_final = met["regimes"]["2"]["trajectory"]["t_final"]
    assert log.time.iloc[-1] == pytest.approx(t_final + 0.3, abs=2e-3)  # nominal: as before
