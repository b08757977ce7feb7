"""The planner reproduces the paper's experiment (eq. 23) and returns a consistent, dense table."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.planner import plan
from dsd_fmu import kinematics as kin
from dsd_fmu.dynamics import omega_dot

# eq. (23): (sign of the first voltage, switch time, end time)
PAPER = {1: (+1, 1.165, 1.183), 2: (-1, 0.500, 0.518)}


@pytest.fixture(scope="module", params=[1, 2])
def paper_plan(request):
    from dsd_fmu.params import nominal

    p = nominal()
    return request.param, p, plan(p, regime=request.param)


def test_times_and_signs_match_eq_23(paper_plan):
    regime, p, tr = paper_plan
    sign, t_sw, t_end = PAPER[regime]
    m = tr.meta
    assert m["regime"] == regime
    assert m["sequence"] == [sign * 10.8, -sign * 10.8]
    assert abs(m["t_switch"] - t_sw) < 10e-3
    assert abs(m["t_final"] - t_end) < 10e-3
    assert m["t_switch"] < m["t_final"] == tr.t_final


def test_move_goes_extreme_to_extreme_through_its_regime(paper_plan):
    regime, p, tr = paper_plan
    m = tr.meta
    lam, K_G = p.geometry.lam, p.geometry.K_G
    assert m["phi0"] == p.phi0
    # both ends are extreme positions (the link decouples, g = 0)
    for phi in (m["phi0"], m["phi_final"]):
        assert abs(float(kin.g(phi / K_G, lam))) < 1e-9
    assert abs(m["phi_final"] - m["phi_target"]) < 1e-8
    # the link ends at the far extreme +beta_0 both ways
    assert tr.beta[-1] == pytest.approx(kin.beta_max(lam), abs=1e-9)
    assert tr.beta[0] == pytest.approx(-kin.beta_max(lam), abs=1e-9)
    inner = tr.phi[5:-5]
    assert set(np.unique(kin.regime(inner / K_G, lam))) == {regime}
    # regime 2 goes backwards over the rest of the crank circle, to the same crank angle
    if regime == 2:
        first = plan(p, regime=1).meta["phi_final"]
        assert m["phi_final"] == pytest.approx(first - 2 * np.pi * K_G, abs=1e-8)


def test_table_is_dense_with_the_switch_twice(paper_plan):
    regime, p, tr = paper_plan
    m = tr.meta
    dt = np.diff(tr.t)
    assert np.all(dt >= 0) and dt.max() <= 1e-4 + 1e-12
    i = np.flatnonzero(tr.t == m["t_switch"])
    assert i.size == 2 and i[1] == i[0] + 1
    s0, s1 = m["sequence"]
    assert tr.u[i[0]] == s0 and tr.u[i[1]] == s1
    assert np.all(tr.u[: i[0] + 1] == s0) and np.all(tr.u[i[1] :] == s1)
    # state continuous at the switch, acceleration jumps
    assert tr.phi[i[0]] == pytest.approx(tr.phi[i[1]], abs=1e-9)
    assert tr.omega[i[0]] == pytest.approx(tr.omega[i[1]], abs=1e-6)
    assert abs(tr.domega[i[0]] - tr.domega[i[1]]) > 1000.0
    assert tr.omega[0] == 0.0 and tr.omega[-1] == 0.0
    # the direction of motion never changes
    assert np.all(np.sign(tr.omega[1:-1]) == np.sign(s0))


def test_columns_are_consistent_with_each_other(paper_plan):
    """omega is d(phi)/dt and domega is d(omega)/dt (finite differences), domega is the
    model's acceleration, beta and beta_dot follow from the kinematics."""
    regime, p, tr = paper_plan
    m = tr.meta
    K_G, lam = p.geometry.K_G, p.geometry.lam
    sel = tr.t < m["t_switch"] - 1e-3
    t, phi, om, dom = tr.t[sel], tr.phi[sel], tr.omega[sel], tr.domega[sel]
    # fourth-order central differences on the uniform part of the grid (error ~ dt^4)
    h = t[1] - t[0]
    assert np.allclose(np.diff(t), h, rtol=1e-9, atol=1e-12)

    def d4(f):
        return (-f[4:] + 8 * f[3:-1] - 8 * f[1:-3] + f[:-4]) / (12 * h)

    assert np.max(np.abs(d4(phi) - om[2:-2])) < 1e-5  # |omega| up to 255 rad/s
    assert np.max(np.abs(d4(om) - dom[2:-2])) < 1e-3  # |domega| up to 1.6e4 rad/s^2
    np.testing.assert_allclose(
        tr.domega[1:-1], omega_dot(tr.phi[1:-1], tr.omega[1:-1], tr.u[1:-1], p), rtol=1e-12
    )
    np.testing.assert_allclose(tr.beta, kin.beta(tr.phi / K_G, lam), atol=1e-14)
    np.testing.assert_allclose(tr.beta_dot, kin.g(tr.phi / K_G, lam) * tr.omega / K_G, atol=1e-12)
    # the end rows carry the slipping branch (direction of motion), not the stick rule
    d = np.sign(m["sequence"][0])
    for k in (0, -1):
        M_A = omega_dot(tr.phi[k], d * 1e-300, tr.u[k], p)
        assert tr.domega[k] == pytest.approx(float(M_A), rel=1e-12)


def test_evaluation_between_samples(paper_plan):
    """Trajectory.at interpolates the table: compare with the table on a shifted grid."""
    regime, p, tr = paper_plan
    even, odd = slice(0, None, 2), slice(1, None, 2)
    t = tr.t[odd][:-1]
    t = t[np.abs(t - tr.meta["t_switch"]) > 2e-4]
    from controllers.trajectory import Trajectory

    half = Trajectory(tr.t[even], tr.phi[even], tr.omega[even], tr.domega[even], tr.u[even])
    ph, om, _ = half.at(t)
    idx = np.searchsorted(tr.t, t)
    assert np.max(np.abs(ph - tr.phi[idx])) < 1e-8
    assert np.max(np.abs(om - tr.omega[idx])) < 1e-3


@pytest.mark.parametrize("regime", [1, 2])
def test_paper_rounded_start_counts_as_the_extreme(nominal, regime):
    """The paper starts at -145.4 rad, 1.4e-4 rad from the nominal extreme: same move."""
    p = nominal.with_values({"experiment.phi0": -145.4})
    tr = plan(p, regime=regime)
    exact = plan(nominal, regime=regime)
    assert tr.meta["regime"] == regime and tr.meta["phi0"] == -145.4
    assert tr.meta["phi_final"] == pytest.approx(exact.meta["phi_final"], abs=1e-8)
    # 1.4e-4 rad more (regime 1) or less (regime 2) to go, near zero speed: microseconds
    assert tr.meta["t_final"] == pytest.approx(exact.meta["t_final"], abs=1e-4)
    longer = abs(tr.meta["phi_final"] + 145.4) > abs(exact.meta["phi_final"] - nominal.phi0)
    assert (tr.meta["t_final"] > exact.meta["t_final"]) == longer
