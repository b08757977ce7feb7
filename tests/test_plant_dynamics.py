"""The finite-form dynamics against the paper's eq. (6), an energy balance and stick/slip."""

from __future__ import annotations

import numpy as np
import pytest

from dsd_fmu import dynamics as dyn
from dsd_fmu import kinematics as kin
from dsd_fmu.simulate import simulate


def eq6_omega_dot(phi, omega, u, p):
    """domega/dt from the paper's eq. (6) as printed: K_D form, K_D-dot by finite difference."""
    K_G, lam, m = p.geometry.K_G, p.geometry.lam, p.motor
    a = phi / K_G
    KD = kin.K_D(a, lam)
    h = 1e-7
    KD_dot = (kin.K_D(a + h, lam) - kin.K_D(a - h, lam)) / (2 * h) * omega / K_G
    reg = kin.regime(a, lam)
    link = np.where(reg == 1, 0, 1)
    J = np.array([p.regime1.J, p.regime2.J])[link]
    b = np.array([p.regime1.b, p.regime2.b])[link]
    MFR = np.array([p.regime1.M_FR, p.regime2.M_FR])[link]
    JG, bG, MFRG = J / K_G**2, b / K_G**2, MFR / K_G
    K_Mb, K_Ma = m.k_m / m.R_M, m.b_M + m.k_E * m.k_m / m.R_M
    JD = KD**2 / (m.J_M * KD**2 + JG)
    f = JD * (
        (JG * KD_dot / KD**3 - K_Ma - bG / KD**2) * omega - MFRG / KD * np.sign(omega / (KD * K_G))
    )
    return f + K_Mb * JD * u


def test_equivalent_to_eq6_away_from_extremes(nominal):
    rng = np.random.default_rng(1)
    K_G, lam = nominal.geometry.K_G, nominal.geometry.lam
    a_star = kin.alpha_extreme(lam)
    alpha = rng.uniform(-np.pi, np.pi, 2000)
    alpha = alpha[np.abs(np.abs(alpha) - a_star) > 0.05]
    phi = alpha * K_G
    omega = rng.choice([-1, 1], alpha.size) * rng.uniform(1, 300, alpha.size)
    u = rng.uniform(-12, 12, alpha.size)
    ours = dyn.omega_dot(phi, omega, u, nominal)
    np.testing.assert_allclose(ours, eq6_omega_dot(phi, omega, u, nominal), rtol=1e-6, atol=1e-6)
    assert set(kin.regime(alpha, lam)) == {1, 2}


def test_finite_at_extreme_positions(nominal):
    phi = nominal.phi0
    a = dyn.omega_dot(phi, 50.0, 10.0, nominal)
    m = nominal.motor
    # g = 0: the link decouples and the rotor sees J_M alone
    expected = (m.k_m / m.R_M * 10.0 - (m.b_M + m.k_E * m.k_m / m.R_M) * 50.0) / m.J_M
    assert np.isfinite(a) and a == pytest.approx(expected, rel=1e-9)


def _terms_regime1(p, alpha, omega):
    """``dyn.terms`` at crank angle ``alpha`` in regime 1, with the values of ``p``."""
    lam, m, r1 = p.geometry.lam, p.motor, p.regime1
    return dyn.terms(
        kin.g(alpha, lam),
        kin.dg_dalpha(alpha, lam),
        omega,
        0.0,
        0.0,
        p.geometry.K_G,
        m.J_M,
        m.k_m,
        m.k_E,
        m.R_M,
        m.b_M,
        r1.J,
        r1.b,
        r1.M_FR,
    )


def test_external_torque_enters_through_g(nominal):
    K_G, lam = nominal.geometry.K_G, nominal.geometry.lam
    phi = 0.3 * K_G
    M, _, _ = _terms_regime1(nominal, 0.3, 10.0)
    d = dyn.omega_dot(phi, 10.0, 0.0, nominal, m_ext=1.0) - dyn.omega_dot(phi, 10.0, 0.0, nominal)
    assert d == pytest.approx(kin.g(0.3, lam) / K_G / M, rel=1e-12)


def test_energy_balance_without_losses(frictionless):
    """With every friction off, kinetic energy changes only by the motor's mechanical power
    k_m i omega plus the link torque's power M_ext beta_dot (i^2 R is not mechanical)."""
    p = frictionless
    t = np.linspace(0.0, 3.0, 30001)
    u = lambda tt: 10.0 * np.sin(2 * np.pi * 0.7 * tt) + 4.0  # turns through both regimes
    m_ext = lambda tt: 0.3 * np.cos(2 * np.pi * 1.3 * tt)
    r = simulate(p, t, u, m_ext, method="reference", rtol=1e-12, atol=1e-12)
    assert set(np.unique(r.regime)) == {1, 2}
    E = dyn.mechanical_energy(r.phi, r.omega, p)
    power = dyn.motor_power(r.omega, r.u, p) + r.m_ext * r.beta_dot
    from scipy.integrate import cumulative_simpson

    work = cumulative_simpson(power, x=t, initial=0.0)
    scale = np.max(np.abs(E))
    assert np.max(np.abs(E - E[0] - work)) < 1e-6 * scale
    # the omega^2 term matters: without it the same run violates the balance grossly
    K_G, lam = p.geometry.K_G, p.geometry.lam
    g = kin.g(r.alpha, lam)
    J = np.where(r.regime == 1, p.regime1.J, p.regime2.J) / K_G**2
    missing = -J * g * kin.dg_dalpha(r.alpha, lam) * r.omega**2 / K_G * r.omega
    assert np.max(np.abs(cumulative_simpson(missing, x=t, initial=0.0))) > 1e-3 * scale


def test_stick_slip_rule_at_zero_speed(nominal):
    phi = 0.2 * nominal.geometry.K_G  # regime 1, g > 0: friction acts
    _, _, F = _terms_regime1(nominal, 0.2, 0.0)
    u_break = F / (nominal.motor.k_m / nominal.motor.R_M)  # K_Mb u = F
    assert dyn.omega_dot(phi, 0.0, 0.99 * u_break, nominal) == 0.0
    assert dyn.omega_dot(phi, 0.0, -0.99 * u_break, nominal) == 0.0
    assert dyn.omega_dot(phi, 0.0, 1.01 * u_break, nominal) > 0.0
    assert dyn.omega_dot(phi, 0.0, -1.01 * u_break, nominal) < 0.0
