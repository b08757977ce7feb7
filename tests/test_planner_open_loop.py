"""The planned voltage, applied open loop to the plant's reference simulator, ends at the
target at rest and follows the planned states all the way."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.planner import plan, plan_move
from dsd_fmu.simulate import simulate, step_profile


def run_open_loop(p, tr, dt=1e-3):
    m = tr.meta
    s0, s1 = m["sequence"]
    u = step_profile([(0.0, s0), (m["t_switch"], s1), (m["t_final"], 0.0)])
    t = np.append(np.arange(0.0, m["t_final"], dt), m["t_final"])
    return t, simulate(p, t, u, phi0=m["phi0"], method="reference")


@pytest.mark.parametrize("regime", [1, 2])
def test_paper_move_open_loop_ends_at_target_at_rest(nominal, regime):
    tr = plan(nominal, regime=regime)
    t, r = run_open_loop(nominal, tr)
    # end-time error of the shooting ~1e-11 s; deceleration ~1.6e4 rad/s^2
    assert abs(r.phi[-1] - tr.meta["phi_target"]) < 1e-7
    assert abs(r.omega[-1]) < 1e-4
    ph, om, _ = tr.at(t)
    assert np.max(np.abs(r.phi - ph)) < 1e-7
    assert np.max(np.abs(r.omega - om)) < 1e-5 * np.max(np.abs(om))


def test_move_across_extreme_positions_open_loop(nominal):
    """From inside regime 1, across two extreme positions (through regime 2) into regime 1."""
    p = nominal
    tr = plan_move(p, 100.0, 400.0)
    assert tr.meta["regimes"] == [1, 2, 1]
    assert tr.meta["regime"] == [1, 2, 1]
    t, r = run_open_loop(p, tr)
    assert abs(r.phi[-1] - 400.0) < 1e-6
    assert abs(r.omega[-1]) < 1e-4
    assert set(np.unique(r.regime)) == {1, 2}


def test_short_backward_move_with_friction(nominal):
    """Starting off an extreme position: dry friction acts from the first instant."""
    p = nominal.with_values({"link.regime1.M_FR": 2.0})
    tr = plan_move(p, 20.0, 5.0)
    assert tr.meta["sequence"] == [-10.8, 10.8]
    t, r = run_open_loop(p, tr, dt=1e-4)
    assert abs(r.phi[-1] - 5.0) < 1e-8
    assert abs(r.omega[-1]) < 1e-4


@pytest.mark.parametrize(
    "seed,regime", [(0, 2), (1, 2), (2, 2), pytest.param(3, 1, marks=pytest.mark.slow)]
)
def test_perturbed_drives(nominal, seed, regime):
    """Identified parameters differ from the nominal ones: the plan stays exact for them."""
    rng = np.random.default_rng(seed)
    keys = [
        "motor.J_M",
        "motor.k_m",
        "motor.k_E",
        "motor.R_M",
        "motor.b_M",
        "link.regime1.J",
        "link.regime1.b",
        "link.regime1.M_FR",
        "link.regime2.J",
        "link.regime2.b",
        "link.regime2.M_FR",
        "geometry.lam",
    ]
    vals = {k: nominal.get(k) * float(rng.uniform(0.5, 1.5)) for k in keys}
    vals["geometry.lam"] = 1.0 + (nominal.geometry.lam - 1.0) * float(rng.uniform(0.5, 1.5))
    p = nominal.with_values(vals)
    tr = plan(p, regime=regime, u_max=float(rng.uniform(3.0, 12.0)))
    t, r = run_open_loop(p, tr)
    assert abs(r.phi[-1] - tr.meta["phi_target"]) < 1e-6
    assert abs(r.omega[-1]) < 1e-3
