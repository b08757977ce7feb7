"""PD + feed-forward baseline: linear model, margins against an independent frequency
response, tracking on the paper's moves."""

import math

import numpy as np
import pytest

from controllers.closed_loop import PythonPlant, run_closed_loop
from controllers.metrics import compute_metrics
from controllers.pid import PDFeedForward, kalman_gain, linear_model, tune_pd
from controllers.planner import plan
from dsd_fmu.dynamics import omega_dot
from dsd_fmu.params import nominal


@pytest.fixture(scope="module")
def p():
    return nominal()


@pytest.mark.parametrize("regime,alpha", [(1, 0.0), (2, math.pi)])
def test_linear_model_matches_finite_differences(p, regime, alpha):
    """d(omega_dot)/du and d(omega_dot)/d(omega) of the nonlinear model at mid regime."""
    G = linear_model(p, regime)
    b = G.num[0][0][-1]
    M, c, _ = G.den[0][0]
    phi = alpha * p.geometry.K_G
    om, u, h = 50.0, 3.0, 1e-4
    dudu = (omega_dot(phi, om, u + h, p) - omega_dot(phi, om, u - h, p)) / (2 * h)
    dom = (omega_dot(phi, om + h, u, p) - omega_dot(phi, om - h, u, p)) / (2 * h)
    assert dudu == pytest.approx(b / M, rel=1e-6)
    assert dom == pytest.approx(-c / M, rel=1e-5)


@pytest.mark.parametrize("regime", [1, 2])
def test_margins_against_independent_frequency_response(p, regime):
    """Rebuild the sampled loop by hand (ZOH plant, z^-1, steady-state Kalman filter, PD) and
    check |L| = 1 at the reported gain crossover with the reported phase margin."""
    t = tune_pd(p, regime)
    assert t.phase_margin_deg >= 45 and t.gain_margin_db > 6
    dt = 1e-3
    M, c = t.M, t.c
    b = p.motor.k_m / p.motor.R_M
    a = c / M
    F, K = kalman_gain(p, dt)
    H = np.array([[1.0, 0.0, 0.0]])

    def L(w):
        z = np.exp(1j * w * dt)
        # ZOH of k/(s (s + a)): (1 - z^-1) Z{G(s)/s} by partial fractions
        # k [1/(a s^2) - 1/(a^2 s) + 1/(a^2 (s + a))] -> k [dt/(a (z-1)) - (1-e)/(a^2 (z-e))]
        k = b / M
        e = math.exp(-a * dt)
        Gz = k * (dt / (a * (z - 1)) - (1 - e) / (a * a * (z - e)))
        A = (np.eye(3) - K @ H) @ F
        # posterior estimate x = (zI - A)^-1 z K phi  (x_k = A x_k-1 + K z_k)
        xe = np.linalg.solve(z * np.eye(3) - A, z * K[:, 0])
        return (t.Kp * xe[0] + t.Kd * xe[1]) * Gz / z

    mag = abs(L(t.w_gain_crossover))
    assert mag == pytest.approx(1.0, rel=2e-3)
    pm = 180.0 + math.degrees(np.angle(L(t.w_gain_crossover)))
    assert ((pm + 180) % 360 - 180) == pytest.approx(t.phase_margin_deg, abs=0.2)
    gm = -20 * math.log10(abs(L(t.w_phase_crossover)))
    assert gm == pytest.approx(t.gain_margin_db, abs=0.05)


@pytest.mark.parametrize("regime", [1, 2])
def test_pd_tracks_nominal(p, regime):
    tr = plan(p, regime)
    r = run_closed_loop(PDFeedForward(p, tr), PythonPlant(p), tr, p)
    m = compute_metrics(r)
    assert abs(m.final_counts) < 1.0
    assert m.rms_beta_deg < 0.5
