"""Inverse LS, electrical fit and combination detection against known truth."""

import numpy as np
import pytest

from sysid.electrical import fit_electrical
from sysid.identifiability import combinations, condition_number
from sysid.inverse import inverse_ls
from sysid.kalman import smooth_log
from sysid.model import pack_theta, regressor, theta_names, theta_of
from sysid.synth import synth_log, true_params
from dsd_fmu.dynamics import omega_dot


def test_regressor_reproduces_the_foundation_dynamics():
    """u = Phi(phi, omega, domega/dt) theta with domega/dt from dsd_fmu.dynamics.omega_dot."""
    p = true_params()
    rng = np.random.default_rng(0)
    phi = rng.uniform(-300, 300, 500)
    om = rng.uniform(-200, 200, 500)
    u = rng.uniform(-10, 10, 500)
    acc = omega_dot(phi, om, u, p)
    names = theta_names(False, False)
    th = theta_of(p)
    Phi = regressor(phi, om, acc, p, names)
    np.testing.assert_allclose(Phi @ np.array([th[n] for n in names]), u, rtol=1e-9, atol=1e-9)
    # and the per-volt kernel vector gives the same accelerations as the physical one
    from dsd_fmu.dynamics import terms_nb

    P1, P2 = p.vector(), pack_theta(th, p.vector())
    for k in range(20):
        M1, A1, F1 = terms_nb(phi[k], om[k], u[k], 0.0, P1)
        M2, A2, F2 = terms_nb(phi[k], om[k], u[k], 0.0, P2)
        assert (A1 - F1 * np.sign(om[k])) / M1 == pytest.approx(
            (A2 - F2 * np.sign(om[k])) / M2, rel=1e-10
        )


def test_inverse_ls_near_truth_on_a_quantized_log():
    p = true_params()
    df, _ = synth_log(p, seed=3, duration=12.0)
    est = smooth_log(df.time, df.encoder, 8000)
    u = np.concatenate([[df.voltage[0]], df.voltage.to_numpy()[:-1]])
    names = theta_names(False, False)
    r = inverse_ls([est], [u], p, names)
    th = theta_of(p)
    for n in ("a_M", "a_J1", "a_J2", "c_M"):  # the smoother-limited start for OE
        assert r.theta[n] == pytest.approx(th[n], rel=0.05), n
    assert 1 < r.condition_number < 1e3 and r.combinations == []
    assert r.n_used < r.n_total  # samples near zero speed were dropped


def test_fixed_ratio_combinations_detected():
    p = true_params(fixed_ratio_KD=3.0)
    rng = np.random.default_rng(1)
    phi, om, acc = rng.normal(size=(3, 400)) * 50
    names = theta_names(True, True)
    Phi = regressor(phi, om, acc, p, names)
    groups = sorted(sorted(g) for g in combinations(Phi, names))
    assert groups == [["a_J1", "a_M"], ["c_M", "c_b1"]]
    assert condition_number(Phi) > 1e8
    # one direction only: offset and dry friction are one column up to sign
    Phi1 = regressor(phi, np.abs(om), acc, p, names)
    assert any(set(g) == {"c_F1", "u0"} for g in combinations(Phi1, names))


def test_electrical_fit_recovers_R_and_kE_without_bias():
    rng = np.random.default_rng(2)
    w = rng.uniform(-200, 200, 20000)
    i_true = rng.uniform(-2, 2, 20000)
    u = 2.3 * i_true + 0.046 * w
    fit = fit_electrical(
        u + 0.02 * rng.standard_normal(w.size), i_true + 0.05 * rng.standard_normal(w.size), w
    )
    # noise in the current does not bias the fit (it is the regressand)
    assert abs(fit.R_M - 2.3) < 4 * fit.std[0] + 1e-4
    assert abs(fit.k_E - 0.046) < 4 * fit.std[1] + 1e-6
    fixed = fit_electrical(u, i_true, w, R_fixed=2.3)
    assert fixed.k_E == pytest.approx(0.046, rel=1e-9) and fixed.fixed == ("R_M",)


def test_per_volt_scalings_follow_the_parameter_table_and_the_dynamics():
    """Every FIELDS row with a per-volt name is in sysid.model, and its power of K_G is the
    reflection dsd_fmu.dynamics.terms applies (J/K_G^2, b/K_G^2, M_FR/K_G)."""
    from dsd_fmu.dynamics import terms
    from dsd_fmu.params import FIELDS
    from sysid.model import PER_VOLT, gear_factor, per_volt_of

    rows = [f for f in FIELDS if f.per_volt]
    assert {f.per_volt for f in rows} | {"c_M", "u0"} == set(PER_VOLT)
    assert set(theta_names(False, True)) == set(PER_VOLT)
    K_G = 7.0
    base = dict(
        g=1.0,
        dg=0.0,
        omega=1.0,
        u=0.0,
        m_ext=0.0,
        K_G=K_G,
        J_M=0.0,
        k_m=1.0,
        k_E=0.0,
        R_M=1.0,
        b_M=0.0,
        J=0.0,
        b=0.0,
        M_FR=0.0,
    )
    for f in rows:
        assert per_volt_of(f.path) == f.per_volt
        if f.section == "motor":
            assert f.gear_power == 0
            continue
        M, A, F = terms(**{**base, f.key: 1.0})
        reflected = {"J": M, "b": -A, "M_FR": F}[f.key]  # the unit value at the motor
        assert reflected == pytest.approx(1.0 / gear_factor(f.per_volt, K_G), rel=1e-12)
