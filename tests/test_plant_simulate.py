"""The two integrators agree; dry friction stops the drive without chattering."""

from __future__ import annotations

import numpy as np
import pytest

from dsd_fmu.params import DriveParams
from dsd_fmu.errors import UserError
from dsd_fmu.simulate import encoder_counts, paper_bang_bang, simulate, step_profile


def fixed_ratio(nominal, **over) -> DriveParams:
    d = nominal.to_dict()
    d["geometry"] = {"K_G": 66.0, "K_D": 4.0}
    del d["link"]["regime2"]
    d["experiment"]["phi0"] = 0.0
    p = DriveParams.from_dict(d)
    return p.with_values(over) if over else p


@pytest.mark.parametrize("regime,t_switch,t_end", [(1, 1165, 1183), (2, 500, 518)])
def test_rk4_matches_reference_on_the_paper_bang_bang(nominal, regime, t_switch, t_end):
    dt = 1e-3
    t = dt * np.arange(t_end + 1)
    s = 1.0 if regime == 1 else -1.0
    u = np.where(np.arange(t.size) < t_switch, s * 10.8, -s * 10.8)
    fast = simulate(nominal, t, u)
    ref = simulate(
        nominal, t, step_profile([(0.0, s * 10.8), (t[t_switch], -s * 10.8)]), method="reference"
    )
    assert np.max(np.abs(fast.phi - ref.phi)) < 1e-6
    assert np.max(np.abs(fast.omega - ref.omega)) < 1e-4
    # the move really goes through its regime, from one extreme towards the other
    assert set(np.unique(fast.regime[1:-30])) == {regime}


def test_free_deceleration_with_dry_friction_only(nominal):
    """Fixed ratio, no viscous terms, back-EMF negligible: M domega/dt = -F, closed form."""
    p = fixed_ratio(nominal, **{"motor.b_M": 0.0, "motor.k_E": 1e-12, "link.regime1.b": 0.0})
    K_G, K_D, J = 66.0, 4.0, p.regime1.J
    M = p.motor.J_M + J / K_G**2 / K_D**2
    F = p.regime1.M_FR / K_G / K_D
    omega0 = 80.0
    t_stop, phi_stop = M * omega0 / F, M * omega0**2 / (2 * F)
    t = np.linspace(0, 3 * t_stop, 3001)
    for method in ("rk4", "reference"):
        r = simulate(p, t, 0.0, phi0=0.0, omega0=omega0, method=method)
        stopped = t > t_stop + 2 * (t[1] - t[0])
        assert np.all(r.omega[stopped] == 0.0), method  # exactly at rest: no chattering
        assert np.all(r.omega[t < t_stop - 1e-3] > 0.0), method
        assert r.phi[-1] == pytest.approx(phi_stop, rel=1e-6), method
        assert np.ptp(r.phi[stopped]) == 0.0, method


def test_crank_drive_stops_and_stays_stopped(nominal):
    p = nominal.with_values({"motor.b_M": 0.0, "link.regime1.b": 0.0, "link.regime2.b": 0.0})
    t = np.arange(0, 1.0, 1e-3)
    r = simulate(p, t, 0.0, phi0=0.4 * p.geometry.K_G, omega0=60.0)
    k = np.flatnonzero(r.omega == 0.0)
    assert k.size > 100 and np.all(np.diff(k) == 1)  # one stop, then rest to the end
    assert np.all(r.omega[: k[0]] > 0)


def _breakaway(p, alpha):
    """Rotor angle at crank angle ``alpha`` (regime 1) and the voltage whose torque equals the
    dry friction there, with g = 1/K_D written out here (independent of dsd_fmu.kinematics)."""
    K_G, lam = p.geometry.K_G, p.geometry.lam
    g = (1 + lam * np.cos(alpha)) / (1 + lam**2 + 2 * lam * np.cos(alpha))
    return alpha * K_G, (p.regime1.M_FR / K_G * g) / (p.motor.k_m / p.motor.R_M)


def test_sticks_below_breakaway_and_slips_above(nominal):
    phi, u_break = _breakaway(nominal, 0.2)
    t = np.arange(0, 0.2, 1e-3)
    for method in ("rk4", "reference"):
        still = simulate(nominal, t, 0.98 * u_break, phi0=phi, method=method)
        assert np.all(still.omega == 0.0) and np.all(still.phi == phi)
        moving = simulate(nominal, t, 1.05 * u_break, phi0=phi, method=method)
        assert moving.omega[-1] > 0.0 and moving.phi[-1] > phi


def test_breakaway_when_a_ramp_exceeds_friction(nominal):
    """A slowly rising voltage: the reference integrator locates the breakaway time."""
    phi, u_break = _breakaway(nominal, 0.2)
    t = np.linspace(0, 0.1, 101)
    r = simulate(nominal, t, lambda tt: u_break * tt / 0.05, phi0=phi, method="reference")
    assert np.all(r.omega[t <= 0.05] == 0.0)
    assert np.all(r.omega[t >= 0.052] > 0.0)


def test_outputs_and_encoder(nominal):
    t = np.arange(0, 0.5, 1e-3)
    r = simulate(nominal, t, 10.8)
    df = r.to_pandas()
    for c in ("time", "phi", "omega", "beta", "beta_dot", "regime", "current"):
        assert c in df
    m, n = nominal.motor, nominal.encoder.counts_per_rev
    np.testing.assert_allclose(df["current"], (10.8 - m.k_E * r.omega) / m.R_M)
    counts = encoder_counts(r.phi, n)
    assert np.all(np.abs(counts * 2 * np.pi / n + np.pi / n - r.phi) <= np.pi / n + 1e-12)
    # beta_dot is the derivative of beta
    np.testing.assert_allclose(np.gradient(r.beta, t)[5:-5], r.beta_dot[5:-5], atol=2e-3)


def test_bad_inputs_are_rejected(nominal):
    t = np.arange(0, 0.1, 1e-3)
    with pytest.raises(UserError, match=r"t must be strictly increasing, got t\[1\] = 0\.098"):
        simulate(nominal, t[::-1], 1.0)
    with pytest.raises(UserError, match=r"t must be a 1-D array of >= 2 times \(s\), got shape"):
        simulate(nominal, t[:1], 1.0)
    with pytest.raises(UserError, match=r"u must be finite, got u\[0\] = nan at t = 0 s"):
        simulate(nominal, t, np.full(t.shape, np.nan))
    with pytest.raises(
        UserError,
        match=r"m_ext must be a number, a function of time or an "
        r"array of the shape of t \(100,\), got",
    ):
        simulate(nominal, t, 1.0, np.zeros(7))
    with pytest.raises(UserError, match="the initial state must be finite, got omega0 = inf"):
        simulate(nominal, t, 1.0, omega0=np.inf)
    with pytest.raises(UserError, match="phi0 must be a number, got 'left'"):
        simulate(nominal, t, 1.0, phi0="left")
    with pytest.raises(UserError, match="uniform time grid, got steps from 0.001 to 0.101 s"):
        simulate(nominal, np.r_[t, 0.2], 1.0)
    with pytest.raises(UserError, match="substeps must be a whole number >= 1, got 0"):
        simulate(nominal, t, 1.0, substeps=0)
    with pytest.raises(UserError, match="method must be 'rk4' or 'reference', got 'euler'"):
        simulate(nominal, t, 1.0, method="euler")


def test_bad_step_profiles_are_rejected():
    with pytest.raises(UserError, match="step 3 starts at 0.5 s, not after step 2 at 1 s"):
        step_profile([(0.0, 1.0), (1.0, 2.0), (0.5, 3.0)])
    with pytest.raises(UserError, match="at least one step"):
        step_profile([])
    with pytest.raises(UserError, match=r"step 2 \(1 s, nan\): times and values must be finite"):
        step_profile([(0.0, 1.0), (1.0, np.nan)])
    with pytest.raises(UserError, match="regime must be 1 or 2, got 3"):
        paper_bang_bang(3)


def test_a_constant_input_is_a_full_array(nominal):
    t = np.arange(0, 0.01, 1e-3)
    r = simulate(nominal, t, 10.8, np.zeros(1))  # broadcast to the shape of t
    assert r.u.shape == r.m_ext.shape == r.phi.shape == t.shape and r.u.flags.writeable


def test_rk4_converges_at_fourth_order(nominal):
    """Halving the substep divides the error by about 16, through a stop and reversal."""
    t = 1e-3 * np.arange(1184)
    u = np.where(np.arange(t.size) < 1165, 10.8, -10.8)
    ref = simulate(nominal, t, u, substeps=64).phi
    e = [np.max(np.abs(simulate(nominal, t, u, substeps=n).phi - ref)) for n in (1, 2, 4)]
    assert 10 < e[0] / e[1] < 24 and 10 < e[1] / e[2] < 24
