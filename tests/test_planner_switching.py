"""The switching curve and the eq. (10) state feedback built on it."""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.optimize import brentq

from controllers.planner import PlanningError, integrate_arc, plan
from controllers.switching import BangBangLaw, simulate_feedback, switching_curve
from dsd_fmu.simulate import simulate


@pytest.fixture(scope="module", params=[1, 2])
def setup(request):
    from dsd_fmu.params import nominal

    p = nominal()
    tr = plan(p, regime=request.param)
    m = tr.meta
    lo, hi = sorted([m["phi0"], m["phi_target"]])
    curve = switching_curve(p, m["phi_target"], phi_range=(lo - 20.0, hi + 20.0))
    return p, tr, curve


def test_curve_points_reach_the_target_under_constant_voltage(setup):
    """Start on gamma- (gamma+) and apply -u_max (+u_max): the reference simulator (a
    different integrator) comes to rest at the target."""
    p, tr, curve = setup
    phi1, u = curve.phi1, curve.u_max
    for branch, volt in ((curve.minus, -u), (curve.plus, +u)):
        phis, oms = branch
        for k in np.linspace(0, phis.size - 1, 6).astype(int)[1:-1]:
            phi_s, om_s = phis[k], oms[k]
            # time to rest: integrate until omega = 0 (event), then check the position
            arc = integrate_arc(p, phi_s, om_s, volt, np.sign(om_s), stop_at_zero=True)
            assert arc.reason == "zero"
            t = np.linspace(0.0, arc.t1, 50)
            r = simulate(p, t, volt, phi0=phi_s, omega0=om_s, method="reference")
            assert abs(r.phi[-1] - phi1) < 1e-6 * max(1.0, abs(phi_s - phi1))
            assert abs(r.omega[-1]) < 1e-3


def test_curve_shape(setup):
    p, tr, curve = setup
    pm, om = curve.minus
    pp, op = curve.plus
    assert pm[-1] == pytest.approx(curve.phi1) and pp[0] == pytest.approx(curve.phi1)
    assert np.all(om[:-1] > 0) and np.all(op[1:] < 0)
    # W = omega|omega| decreases strictly through the target: one crossing per vertical line
    x = np.linspace(*curve.phi_range, 20001)
    assert np.all(np.diff(curve.W(x)) < 0)
    # the spline reproduces the curve's own samples between knots (dense output of DOP853)
    am = integrate_arc(
        p,
        curve.phi1,
        0.0,
        -curve.u_max,
        +1,
        stop_phi=curve.phi_range[0],
        stop_at_zero=False,
        backward=True,
    )
    tt = np.linspace(am.t1, 0.0, 20001)[1:-1]
    y = am(tt)
    assert np.max(np.abs(curve.omega(y[0]) - y[1])) < 1e-5
    lo, hi = curve.phi_range
    with pytest.raises(
        PlanningError,
        match=re.escape(
            f"rotor angle {hi + 1.0:.6g} rad outside "
            f"the switching curve's range [{lo:.6g}, "
            f"{hi:.6g}] rad"
        ),
    ):
        curve.omega(hi + 1.0)


def test_curve_crosses_the_plan_at_the_shooting_switch_time(setup):
    """Independent of the brentq shooting: where the full-voltage arc meets gamma."""
    p, tr, curve = setup
    m = tr.meta
    d = m["direction"]
    arc = integrate_arc(p, m["phi0"], 0.0, d * m["u_max"], d, stop_phi=m["phi_target"])
    ts = brentq(lambda t: float(curve.sigma(*arc(t)[:, 0])), 1e-3, arc.t1, xtol=1e-14)
    assert ts == pytest.approx(m["t_switch"], abs=1e-9)


def test_law_regions(setup):
    p, tr, curve = setup
    law = BangBangLaw(curve)
    u, phi1 = curve.u_max, curve.phi1
    lo, hi = curve.phi_range
    left, right = 0.5 * (lo + phi1), 0.5 * (phi1 + hi)
    w_left = float(curve.omega(left))
    w_right = float(curve.omega(right))
    assert law(left, 0.0) == u and law(right, 0.0) == -u  # from rest: toward phi1
    assert law(left, 1.01 * w_left) == -u and law(left, 0.99 * w_left) == u
    assert law(right, 1.01 * w_right) == u and law(right, 0.99 * w_right) == -u
    assert abs(float(curve.sigma(left, w_left))) < 1e-12 * w_left**2  # on the curve
    assert law(phi1, 0.0) == 0.0
    assert law(phi1 + 1e-3, 0.0) == -u and law(phi1 - 1e-3, 0.0) == u
    np.testing.assert_array_equal(law(np.array([left, right]), np.zeros(2)), [u, -u])


def test_sampled_feedback_arrives_in_the_planned_time(setup):
    """eq. (10) at 1 kHz from the same start: same arrival within a few samples; the late
    switch (at most one sample) costs an overshoot of about peak speed * dt."""
    p, tr, curve = setup
    m = tr.meta
    r = simulate_feedback(p, BangBangLaw(curve), phi0=m["phi0"])
    dt = 1.0 / p.experiment.sample_rate
    assert abs(r.t_arrival - m["t_final"]) < 3 * dt
    assert r.n_switches == 1
    assert abs(r.miss) < np.max(np.abs(tr.omega)) * dt
    # it follows the plan until the switch: the first arc is the same motion
    k = r.t < m["t_switch"] - dt
    ph, om, _ = tr.at(r.t[k])
    assert np.max(np.abs(r.phi[k] - ph)) < 1e-5


@pytest.mark.parametrize("dt", [3e-3, 1e-3, 1e-4])
def test_sampled_feedback_cost_is_the_late_switch(setup, dt):
    """The sampled law switches at the first sample after the curve is crossed, late by
    delta = ceil(t_s/dt) dt - t_s; the rest of the move is the optimal deceleration, so it
    arrives delta late and omega_s * delta too far (-> the plan as dt -> 0)."""
    p, tr, curve = setup
    m = tr.meta
    r = simulate_feedback(
        p, BangBangLaw(curve), phi0=m["phi0"], dt=dt, nsub=max(2, int(round(dt / 5e-5)))
    )
    delta = np.ceil(m["t_switch"] / dt) * dt - m["t_switch"]
    om_s = m["switch_state"][1]
    assert r.t_arrival - m["t_final"] == pytest.approx(delta, abs=0.01 * delta + 1e-6)
    assert r.miss == pytest.approx(om_s * delta, abs=0.02 * abs(om_s) * delta + 1e-4)


def test_bad_feedback_settings_are_planning_errors(setup):
    p, tr, curve = setup
    law = BangBangLaw(curve)
    for kw, match in (
        ({"dt": 0.0}, "dt must be > 0 s, got 0"),
        ({"nsub": 0}, "nsub must be a whole number >= 1, got 0"),
        ({"nsub": 2.5}, "nsub must be a whole number >= 1, got 2.5"),
        ({"t_max": float("nan")}, "t_max must be finite"),
        ({"omega0": "fast"}, "omega0 must be a number, got 'fast'"),
    ):
        with pytest.raises(PlanningError, match=match):
            simulate_feedback(p, law, **kw)
