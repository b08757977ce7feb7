"""Output-error refinement: recovers the truth from a wrong start, holds fixed values, keeps
bounds, several starts, segment initial speeds as nuisance parameters."""

import numpy as np
import pytest

from sysid.kalman import smooth_log
from sysid.model import theta_names, theta_of
from sysid.output_error import fit_output_error, simulate_log
from sysid.synth import synth_log, true_params


@pytest.fixture(scope="module")
def setup():
    p = true_params()
    df, tr = synth_log(p, seed=41, duration=6.0)
    est = smooth_log(df.time, df.encoder, 8000)
    u = np.concatenate([[df.voltage[0]], df.voltage.to_numpy()[:-1]])
    return p, est, u, df.time.to_numpy(), tr


def test_simulate_log_segmented_matches_the_truth_with_true_theta(setup):
    p, est, u, t, tr = setup
    sim, starts = simulate_log(
        theta_of(p), p.vector(), est, tr["u_applied"], 1e-3, segment=0.5, nsub=8
    )
    assert len(starts) == 12
    # only the smoother's error at each segment start remains: well under 2 counts
    assert np.sqrt(np.mean((sim - tr["phi"]) ** 2)) < 2 * 2 * np.pi / 8000


def test_recovers_truth_from_a_wrong_start_with_several_starts(setup):
    p, est, u, t, _ = setup
    names = theta_names(False, False)
    truth = theta_of(p)
    th0 = {n: truth[n] * f for n, f in zip(names, (1.2, 0.8, 1.25, 1.05, 0.5, 1.6, 0.8, 1.3))}
    fit = fit_output_error([est], [u], [t], p.vector(), names, th0, segment=0.5, starts=2)
    assert len(fit.start_costs) == 2  # the starts (on a quarter of the segments)
    for n in names:  # 6 s of data: within the reported uncertainty
        assert abs(fit.theta[n] - truth[n]) < 4 * fit.std[n], n
    for n in ("a_M", "a_J1", "c_M", "c_F1"):
        assert fit.theta[n] == pytest.approx(truth[n], rel=0.03), n
    # the wrong start reached the same minimum as a start at the truth
    ref = fit_output_error([est], [u], [t], p.vector(), names, truth, segment=0.5, starts=1)
    assert fit.cost == pytest.approx(ref.cost, rel=1e-3)
    assert fit.cov.shape == (8, 8) and np.all(np.linalg.eigvalsh(fit.cov) > 0)
    # the white-residual covariance is far too narrow here (correlated residuals)
    assert np.all(np.diag(fit.cov) > np.diag(fit.cov_white))


def test_fixed_values_held_and_bounds_kept(setup):
    p, est, u, t, _ = setup
    truth = theta_of(p)
    names = ["a_M", "a_J1", "a_J2", "c_M", "c_b2", "c_F1", "c_F2"]
    fixed = {"c_b1": truth["c_b1"]}
    th0 = {n: truth[n] for n in names}
    th0["c_b2"] = -1e-3  # outside the bound: projected inside
    fit = fit_output_error(
        [est], [u], [t], p.vector(), names, th0, fixed=fixed, starts=1, segment=0.5
    )
    assert fit.theta["c_b1"] == truth["c_b1"] and "c_b1" not in fit.std
    assert fit.theta["c_b2"] >= 0.0


def test_initial_speeds_as_nuisance_parameters(setup):
    p, est, u, t, _ = setup
    names = theta_names(False, False)
    truth = theta_of(p)
    fit = fit_output_error(
        [est], [u], [t], p.vector(), names, truth, starts=1, segment=0.5, fit_initial_speed=True
    )
    for n in ("a_M", "a_J1", "c_M", "c_F1"):
        assert fit.theta[n] == pytest.approx(truth[n], rel=0.03), n


def test_jacobian_side_by_side_equals_one_column_after_the_other(setup, monkeypatch):
    """The Jacobian's columns run on two threads (``side_by_side``): the same bits as
    computed one after the other on one, and each column the forward difference of the
    residual itself, with initial speeds as nuisance columns too."""
    import sysid.output_error as oe

    p, est, u, t, _ = setup
    names = theta_names(False, False)
    res = oe.SegmentResidual(
        [est], [u], [t], p.vector(), names, theta_of(p), segment=0.5, fit_initial_speed=True
    )
    x = res.x0(theta_of(p))
    x[res.q :] = 0.1  # off zero, so the speed block is not a special case
    J2 = res.jacobian(x)
    monkeypatch.setattr(oe, "THREADS", 1)
    J1 = res.jacobian(x)
    np.testing.assert_array_equal(J2, J1)
    r0 = res(x)
    for j in (0, res.p - 1):
        h = 1e-4 * max(abs(x[j]), 1e-2)
        xp = x.copy()
        xp[j] += h
        np.testing.assert_array_equal(J2[:, j], (res(xp) - r0) / h)
    assert np.count_nonzero(J2[:, res.q :]) > 0
