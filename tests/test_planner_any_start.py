"""Moves from any start (issue 20): the paper's move of each regime from the nearest extreme
position when the rig rests inside a regime, a regime out of reach named and the others
validated, plans passed as a list, and the warning when the plan leaves no headroom."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from controllers.planner import (
    SNAP,
    THIN_HEADROOM,
    default_move,
    headroom_warning,
    move_start,
    plan,
    plan_moves,
)
from controllers.validation import as_trajectories, validate
from dsd_cli.main import main
from dsd_fmu import kinematics as kin
from dsd_fmu.errors import UserError


def _is_extreme(p, phi):
    return abs(math.cos(phi / p.geometry.K_G) + 1.0 / p.geometry.lam) < 1e-12


@pytest.mark.parametrize("phi0", [0.0, 37.0, -80.0, 200.0, -400.0, 145.0])
def test_each_regime_starts_at_the_nearest_extreme(nominal, phi0):
    """From a rest inside a regime, both regimes plan the paper's move (extreme to extreme)
    from the extreme position nearest the rest, found here from the list of all of them."""
    p = nominal.with_values({"experiment.phi0": phi0})
    xs = kin.extreme_positions(p.geometry.lam, p.geometry.K_G, phi0 - 600.0, phi0 + 600.0)
    nearest = xs[np.argmin(np.abs(xs - phi0))]
    for regime in (1, 2):
        assert move_start(p, regime) == pytest.approx(nearest, abs=1e-9)
        tr = default_move(p, regime)
        m = tr.meta
        assert m["regime"] == regime and m["phi_rest"] == phi0
        assert m["phi0"] == pytest.approx(nearest, abs=1e-9)
        assert _is_extreme(p, m["phi0"]) and _is_extreme(p, m["phi_target"])
        # the move covers the whole arc of the regime: one crank angle apart by the arc's size
        arc = 2 * p.alpha_extreme if regime == 1 else 2 * (math.pi - p.alpha_extreme)
        assert abs(m["phi_target"] - m["phi0"]) == pytest.approx(arc * p.geometry.K_G, rel=1e-9)
        assert tr.omega[0] == 0.0 and abs(tr.phi[-1] - m["phi_target"]) < 1e-6


def test_a_start_on_an_extreme_is_the_paper_move_unchanged(nominal):
    for regime in (1, 2):
        a, b = default_move(nominal, regime), plan(nominal, regime)
        assert "phi_rest" not in a.meta and np.array_equal(a.phi, b.phi)
    near = nominal.with_values({"experiment.phi0": nominal.phi0 + 0.5 * SNAP})
    assert move_start(near, 2) == near.phi0


def test_a_regime_out_of_reach_is_named_and_the_other_planned(nominal):
    p = nominal.with_values({"link.regime2.M_FR": 100.0})  # regime 2 stalls on its way
    plans, unplanned = plan_moves(p, (1, 2))
    assert list(plans) == [1] and list(unplanned) == [2]
    assert "out of reach" in unplanned[2]


def test_validate_goes_on_without_the_regime_out_of_reach(nominal, tmp_path):
    p = nominal.with_values({"link.regime2.M_FR": 100.0})
    v = validate(p, backend="python", monte_carlo=0, robustness=False)
    assert [rr.regime for rr in v.regimes] == [1] and list(v.unplanned) == [2]
    assert any("regime 2 is not validated" in w for w in v.warnings)
    assert abs(v.regime(1).metrics["backstepping"].final_counts) < 1.0
    d = v.to_json()
    assert "2" in d["unplanned"] and d["regimes"].keys() == {"1"}


def test_validate_from_a_rest_inside_regime_1(nominal):
    """phi0 = 0 (crank angle 0): each regime's run starts on its plan's first sample."""
    p = nominal.with_values({"experiment.phi0": 0.0})
    v = validate(p, backend="python", monte_carlo=0, robustness=False)
    assert [rr.regime for rr in v.regimes] == [1, 2] and not v.unplanned
    for rr in v.regimes:
        r = rr.results["backstepping"]
        assert r.phi[0] == rr.trajectory.meta["phi0"] != 0.0
        assert abs(rr.metrics["backstepping"].final_counts) < 1.0


def test_trajectories_as_a_list_a_dict_or_one(nominal):
    t1, t2 = plan(nominal, 1), plan(nominal, 2)
    assert as_trajectories([t2, t1]) == {1: t1, 2: t2}
    assert as_trajectories({1: t1}) == {1: t1} and as_trajectories(t2) == {2: t2}
    assert as_trajectories(None) is None
    v = validate(nominal, backend="python", trajectories=[t2], monte_carlo=0, robustness=False)
    assert [rr.regime for rr in v.regimes] == [2]


@pytest.mark.parametrize(
    "bad,match",
    [
        ("plan.csv", "trajectories must be a dict"),
        ([1.0], "expected a Trajectory, got float"),
        ("twice", "two plans for regime 1"),
    ],
)
def test_trajectories_of_a_wrong_type(nominal, bad, match):
    if bad == "twice":
        bad = [plan(nominal, 1), plan(nominal, 1)]
    with pytest.raises(UserError, match=match):
        validate(nominal, backend="python", trajectories=bad, monte_carlo=0, robustness=False)


def test_headroom_warning_within_two_percent_of_the_supply(nominal):
    u_s = nominal.experiment.u_supply
    thin = plan(nominal, 2, u_max=(1 - 0.5 * THIN_HEADROOM) * u_s)
    w = headroom_warning(nominal, thin)
    assert "no voltage is left for feedback" in w and "--headroom 10" in w
    # the cost it names is the one of planning again at 10 % headroom
    slower = plan(nominal, 2, u_max=0.9 * u_s)
    assert f"{slower.t_final - thin.t_final:.3g} s longer" in w
    assert headroom_warning(nominal, plan(nominal, 2, u_max=(1 - 2 * THIN_HEADROOM) * u_s)) is None


def test_validate_and_plan_warn_of_no_headroom(nominal, tmp_path, capsys):
    p = nominal.with_values({"experiment.u_max": nominal.experiment.u_supply})
    v = validate(p, backend="python", regimes=(2,), monte_carlo=0, robustness=False)
    assert len(v.warnings) == 1 and "no voltage is left" in v.warnings[0]
    assert main(["plan", "--regime", "2", "--u-max", "12", "--json", "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert "warning: regime 2" in err and "no voltage is left" in json.loads(out)["warning"]
    assert main(["plan", "--regime", "2", "--json", "--quiet"]) == 0
    out, err = capsys.readouterr()
    assert "warning" not in err and "warning" not in json.loads(out)
