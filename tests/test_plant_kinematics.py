"""Kinematics against finite differences of eq. (2) and the regime boundary."""
from __future__ import annotations

import numpy as np
import pytest

from dsd_fmu import kinematics as kin

LAM = 1.6922
# crank angles away from the extreme positions (K_D is infinite there)
A_STAR = float(kin.alpha_extreme(LAM))
ALPHA = np.concatenate([np.linspace(-A_STAR + 0.05, A_STAR - 0.05, 41),
                        np.linspace(A_STAR + 0.05, 2 * np.pi - A_STAR - 0.05, 17)])


def test_K_D_is_dalpha_dbeta_of_eq2():
    h = 1e-6
    dbeta = (kin.beta(ALPHA + h, LAM) - kin.beta(ALPHA - h, LAM)) / (2 * h)
    np.testing.assert_allclose(kin.K_D(ALPHA, LAM), 1.0 / dbeta, rtol=1e-7)


def test_eq2_as_written_in_the_paper():
    # beta = arctg(sin(phi/K_G) / (lam + cos(phi/K_G)))
    K_G = 66.0
    phi = ALPHA * K_G
    np.testing.assert_allclose(kin.beta(phi / K_G, LAM),
                               np.arctan(np.sin(phi / K_G) / (LAM + np.cos(phi / K_G))), atol=1e-15)


def test_g_and_dg_against_finite_differences():
    alpha = np.linspace(-np.pi, np.pi, 201)     # g is finite everywhere, extremes included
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
