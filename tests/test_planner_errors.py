"""Moves that cannot be planned get a clear PlanningError (a ValueError)."""

from __future__ import annotations

import math

import pytest

from controllers.planner import PlanningError, default_target, plan, plan_move
from dsd_fmu.params import DriveParams


def test_planning_error_is_a_value_error():
    assert issubclass(PlanningError, ValueError)


@pytest.mark.parametrize(
    "u_max,match",
    [
        (12.5, "exceeds the supply voltage experiment.u_supply"),
        (0.0, "must be > 0"),
        (-3.0, "must be > 0"),
        (math.nan, "u_max must be finite"),
        (math.inf, "u_max must be finite"),
        ("ten", "u_max must be a number"),
    ],
)
def test_bad_voltage_bound(nominal, u_max, match):
    with pytest.raises(PlanningError, match=match):
        plan(nominal, regime=1, u_max=u_max)


def test_the_supply_itself_is_allowed(nominal):
    tr = plan(nominal, regime=1, u_max=nominal.experiment.u_supply)
    # more voltage, sooner
    assert tr.meta["t_final"] < plan(nominal, regime=1).meta["t_final"]


@pytest.mark.parametrize("phi0,phi1", [(math.nan, 1.0), (0.0, math.inf), (0.0, -math.inf)])
def test_non_finite_angles(nominal, phi0, phi1):
    with pytest.raises(PlanningError, match="must be finite"):
        plan_move(nominal, phi0, phi1)


def test_zero_length_move(nominal):
    with pytest.raises(PlanningError, match="nothing to move"):
        plan_move(nominal, 3.0, 3.0)


def test_dry_friction_above_the_drive_torque_at_the_start(nominal):
    # K_Mb u_max = 0.229 N m; at alpha = 0 the link friction seen at the motor is
    # M_FR |g| / K_G = 100 * 0.371 / 66 = 0.56 N m: the drive cannot break away
    p = nominal.with_values({"link.regime1.M_FR": 100.0})
    with pytest.raises(PlanningError, match="cannot break the drive away"):
        plan_move(p, 0.0, 10.0)


def test_drive_stalls_on_the_way(nominal):
    # from the extreme position (g = 0, no friction) it starts, then friction grows with |g|
    p = nominal.with_values({"link.regime1.M_FR": 100.0})
    with pytest.raises(PlanningError, match="out of reach.*stalls at phi"):
        plan(p, regime=1)


def test_regime_must_match_the_move(nominal):
    with pytest.raises(PlanningError, match=r"passes through regimes \[1, 2, 1\].*plan_move"):
        plan(nominal, regime=1, phi1=300.0)
    with pytest.raises(PlanningError, match="lies in regime 1, not next to regime 2"):
        plan(nominal, regime=2, phi0=0.0)
    with pytest.raises(PlanningError, match="regime must be 1 or 2"):
        plan(nominal, regime=3)


def test_explicit_move_inside_a_regime(nominal):
    tr = plan(nominal, regime=2, phi0=-200.0, phi1=-250.0)
    assert tr.meta["regime"] == 2 and tr.meta["sequence"] == [-10.8, 10.8]
    # the default target from inside regime 1 is the extreme ahead (forward for regime 1)
    assert default_target(nominal, 1, 0.0) == pytest.approx(
        nominal.geometry.K_G * nominal.alpha_extreme
    )


def test_fixed_ratio_drive(nominal):
    d = nominal.to_dict()
    d["geometry"] = {"K_G": 66.0, "K_D": 4.0}
    del d["link"]["regime2"]
    d["experiment"]["phi0"] = 0.0
    p = DriveParams.from_dict(d)
    with pytest.raises(PlanningError, match="no extreme position: give the target"):
        plan(p, regime=1)
    with pytest.raises(PlanningError, match="only regime 1"):
        plan(p, regime=2, phi1=1.0)


def test_planning_error_is_a_toolkit_error():
    from dsd_fmu.errors import DsdError

    assert issubclass(PlanningError, DsdError)


def test_default_target_needs_a_regime_1_or_2(nominal):
    with pytest.raises(PlanningError, match="regime must be 1 or 2, got 3"):
        default_target(nominal, 3)


def test_an_arc_is_evaluated_inside_its_times_only(nominal):
    from controllers.planner import integrate_arc

    arc = integrate_arc(nominal, nominal.phi0, 0.0, 10.8, +1, stop_phi=0.0)
    with pytest.raises(
        PlanningError,
        match=r"t = -0\.5 s is outside the arc: expected a time in "
        r"\[0, ",
    ):
        arc([0.1, -0.5])
