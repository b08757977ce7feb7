"""Kinematics against finite differences of eq. (2) and the regime boundary."""

from __future__ import annotations

import numpy as np
import pytest

from dsd_fmu import kinematics as kin

LAM = 1.6922
# crank angles away from the extreme positions (K_D is infinite there)
A_STAR = float(kin.alpha_extreme(LAM))
ALPHA = np.concatenate(
    [
        np.linspace(-A_STAR + 0.05, A_STAR - 0.05, 41),
        np.linspace(A_STAR + 0.05, 2 * np.pi - A_STAR - 0.05, 17),
    ]
)


def test_K_D_is_dalpha_dbeta_of_eq2():
    h = 1e-6
    dbeta = (kin.beta(ALPHA + h, LAM) - kin.beta(ALPHA - h, LAM)) / (2 * h)
    np.testing.assert_allclose(kin.K_D(ALPHA, LAM), 1.0 / dbeta, rtol=1e-7)


def test_eq2_as_written_in_the_paper():
    # beta = arctg(sin(phi/K_G) / (lam + cos(phi/K_G)))
    K_G = 66.0
    phi = ALPHA * K_G
    np.testing.assert_allclose(
        kin.beta(phi / K_G, LAM),
        np.arctan(np.sin(phi / K_G) / (LAM + np.cos(phi / K_G))),
        atol=1e-15,
    )


def test_g_and_dg_against_finite_differences():
    alpha = np.linspace(-np.pi, np.pi, 201)  # g is finite everywhere, extremes included
    h = 1e-6
    dbeta = (kin.beta(alpha + h, LAM) - kin.beta(alpha - h, LAM)) / (2 * h)
    np.testing.assert_allclose(kin.g(alpha, LAM), dbeta, atol=1e-9)
    dg = (kin.g(alpha + h, LAM) - kin.g(alpha - h, LAM)) / (2 * h)
    np.testing.assert_allclose(kin.dg_dalpha(alpha, LAM), dg, atol=1e-8)


def test_g_is_zero_and_K_D_infinite_at_extremes():
    for a in (A_STAR, -A_STAR, A_STAR + 2 * np.pi):
        assert abs(kin.g(a, LAM)) < 1e-12
        assert abs(kin.K_D(a, LAM)) > 1e12
    assert kin.beta(A_STAR, LAM) == pytest.approx(kin.beta_max(LAM), abs=1e-12)
    assert np.max(np.abs(kin.beta(np.linspace(-10, 10, 10001), LAM))) <= kin.beta_max(LAM) + 1e-15


def test_regime_flips_exactly_at_the_boundary():
    eps = 1e-9
    for a in (A_STAR, -A_STAR):
        inside = a - np.sign(a) * eps
        outside = a + np.sign(a) * eps
        assert kin.regime(inside, LAM) == 1 and kin.regime(outside, LAM) == 2
        assert kin.g(inside, LAM) > 0 > kin.g(outside, LAM)
    assert np.all(kin.regime(ALPHA[ALPHA < A_STAR], LAM) == 1)
    assert np.all(kin.regime(ALPHA[ALPHA > A_STAR], LAM) == 2)
    # periodic: the crank turns continuously
    np.testing.assert_array_equal(kin.regime(ALPHA, LAM), kin.regime(ALPHA + 2 * np.pi * 3, LAM))


def test_ratio_bounds_per_regime():
    k = kin.K_D(ALPHA, LAM)
    r = kin.regime(ALPHA, LAM)
    assert np.all(k[r == 1] >= 1 + LAM - 1e-12)
    assert np.all(k[r == 2] <= -(LAM - 1) + 1e-12)


def test_extreme_positions_listed():
    K_G = 66.0
    ph = kin.extreme_positions(LAM, K_G, -300, 300)
    assert np.all(np.abs(np.cos(ph / K_G) + 1 / LAM) < 1e-12)
    assert ph.size == 4 and np.all(np.diff(ph) > 0)


def _fixed_ratio(nominal, K_D=4.0):
    from dsd_fmu.params import DriveParams

    d = nominal.to_dict()
    d["geometry"] = {"K_G": 66.0, "K_D": K_D}
    del d["link"]["regime2"]
    return DriveParams.from_dict(d)


def test_link_state_of_a_crank_drive(nominal):
    K_G, lam = nominal.geometry.K_G, nominal.geometry.lam
    phi = ALPHA * K_G
    omega = np.linspace(-300.0, 300.0, phi.size)
    alpha, beta, beta_dot = kin.link_state(phi, omega, nominal)
    np.testing.assert_array_equal(alpha, phi / K_G)
    np.testing.assert_array_equal(beta, kin.beta(phi / K_G, lam))
    np.testing.assert_array_equal(beta_dot, kin.g(phi / K_G, lam) * omega / K_G)


def test_link_state_of_a_fixed_ratio_drive(nominal):
    p = _fixed_ratio(nominal)
    phi = np.linspace(-50.0, 50.0, 11)
    s = kin.link_state(phi, 132.0, p)  # omega broadcast against phi
    np.testing.assert_array_equal(s.beta, phi / 66.0 / 4.0)
    assert s.beta_dot.shape == phi.shape and np.all(s.beta_dot == 0.5)


@pytest.mark.parametrize("drive", ["crank", "fixed"])
def test_link_state_of_one_sample_equals_the_array_one(nominal, drive):
    """Two floats go through the compiled kernel; the numpy path's numbers to 4 ulps.

    Not bit for bit: numpy's ``arctan2``/``cos`` dispatch to SIMD kernels chosen by the CPU
    (AVX-512, AVX2, NEON), the compiled kernel calls libm; both are within an ulp or two of
    the true value, so they may differ by a few ulps on some machines."""
    p = nominal if drive == "crank" else _fixed_ratio(nominal)
    rng = np.random.default_rng(3)
    phi = np.concatenate(
        [rng.uniform(-2000.0, 2000.0, 500), kin.extreme_positions(LAM, 66.0, -300.0, 300.0)]
    )
    omega = rng.normal(0.0, 300.0, phi.size)
    arrays = kin.link_state(phi, omega, p)
    for i in range(phi.size):
        one = kin.link_state(float(phi[i]), float(omega[i]), p)
        assert all(type(v) is float for v in one)
        np.testing.assert_array_max_ulp(np.array(one), np.array([a[i] for a in arrays]), 4)
