"""The controller's input-aware speed filter (controllers.speed_filter) against independent
computations: filterpy's Kalman recursion, the plant's own integration, the acceleration a
load adds."""

import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from controllers.law import _predict, default_omega_eps
from controllers.speed_filter import OMEGA_WALK_COUNTS, InputKalman, dist_density, process_noise
from dsd_fmu.dynamics import omega_dot
from dsd_fmu.params import nominal
from dsd_fmu.simulate import encoder_counts, simulate
from sysid.kalman import EncoderKalman, transition

DT = 1e-3


@pytest.fixture(scope="module")
def p():
    return nominal()


def _bang_bang(p, n=1200, m_ext=0.0, seed=0):
    """A drive log on the nominal plant: +-10 V bang-bang with a random switch pattern,
    quantised encoder; the voltage per sample, the true speed, the readings."""
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.choice([-10.0, 10.0], n // 100), 100) * np.where(np.arange(n) < 50, 0, 1)
    t = np.arange(n + 1) * DT
    r = simulate(p, t, np.append(u, u[-1]), m_ext)
    return u, r.phi, r.omega, encoder_counts(r.phi, p.encoder.counts_per_rev)


def _filter(p, **kw):
    model = np.append(p.vector(), 0.0)
    return InputKalman(p.encoder.counts_per_rev, model, default_omega_eps(p), DT, **kw), model


def test_recursion_is_filterpys_on_the_models_prior(p):
    """Each step is filterpy's predict/update with the model's RK2 prior mean (put in through
    filterpy's control input, B = I) and F, Q, H, R of the filter: states and covariances to
    1e-12 of their scale."""
    u, _, _, c = _bang_bang(p, n=400)
    kf, model = _filter(p)
    ref = KalmanFilter(dim_x=3, dim_z=1)
    ref.F, ref.H, ref.B = transition(DT), np.array([[1.0, 0.0, 0.0]]), np.eye(3)
    ref.Q, ref.R = process_noise(DT, kf.q_omega, kf.q_dist), kf.R.copy()
    kf.step(int(c[0]))
    ref.x, ref.P = kf.x.copy(), kf.P.copy()
    eps = default_omega_eps(p)
    for k in range(1, 400):
        ph, om = _predict(ref.x[0, 0], ref.x[1, 0], u[k - 1], DT, 0.0, 0.0, model, eps)
        d = ref.x[2, 0]
        prior = np.array([[ph + 0.5 * d * DT * DT], [om + d * DT], [d]])
        kf.step(int(c[k]), u=u[k - 1])
        ref.R = kf.R.copy()  # the readings' noise as the filter measured it on this reading
        ref.predict(u=prior - ref.F @ ref.x)
        ref.update((c[k] + 0.5) * kf.q)
        np.testing.assert_allclose(kf.x, ref.x, rtol=0, atol=1e-12 * max(1.0, np.abs(ref.x).max()))
        np.testing.assert_allclose(kf.P, ref.P, rtol=1e-9, atol=1e-12 * np.abs(ref.P).max())


def test_speed_follows_bang_bang_better_than_the_white_jerk_filter(p):
    """On the model's own plant the speed error is about a third of the white-jerk filter's
    (measured 0.17 against 0.58 rad/s rms after the first 50 ms): the switches are in the
    prediction.  What is left is the quantisation (one count per sample is 0.79 rad/s)."""
    u, _, om, c = _bang_bang(p)
    kf, _ = _filter(p)
    wj = EncoderKalman(p.encoder.counts_per_rev, dt=DT, jerk_psd=1e9)
    e_in, e_wj = [], []
    for k in range(len(u)):
        a = kf.step(int(c[k]), u=u[k - 1] if k else 0.0)[1]
        b = wj.step(int(c[k]))[1]
        if k >= 50:
            e_in.append(a - om[k])
            e_wj.append(b - om[k])
    rms_in, rms_wj = (math.sqrt(np.mean(np.square(e))) for e in (e_in, e_wj))
    assert rms_in < 0.4 * rms_wj, (rms_in, rms_wj)
    assert rms_in < 0.25  # rad/s, against speeds of about 230 rad/s


def test_disturbance_is_the_acceleration_a_load_adds(p):
    """A constant link torque the model does not know: ``d`` settles at the acceleration it
    adds (the plant's acceleration with the load minus without, at the same state), within
    10 % over the last 200 ms of a move in one direction, and the speed stays unbiased."""
    n = 800
    u = np.full(n, 10.0)
    t = np.arange(n + 1) * DT
    m_ext = -0.3
    r = simulate(p, t, np.full(n + 1, 10.0), m_ext)
    c = encoder_counts(r.phi, p.encoder.counts_per_rev)
    kf, _ = _filter(p)
    d, err = [], []
    for k in range(n):
        kf.step(int(c[k]), u=u[k - 1] if k else 0.0)
        if k >= n - 200:
            d.append(kf.disturbance)
            err.append(kf.x[1, 0] - r.omega[k])
            want = omega_dot(r.phi[k], r.omega[k], 10.0, p, m_ext) - omega_dot(
                r.phi[k], r.omega[k], 10.0, p, 0.0
            )
    assert np.mean(d) == pytest.approx(float(want), rel=0.1)
    assert abs(np.mean(err)) < 0.02


def test_missed_sample_predicts_only_and_bad_settings_are_refused(p):
    kf, _ = _filter(p)
    kf.step(1000)
    P_before = kf.P.copy()
    kf.step(None, u=5.0)
    assert kf.x[1, 0] > 0.0 and kf.P[0, 0] > P_before[0, 0]  # moved by the model, less sure
    assert math.isnan(kf.y)
    with pytest.raises(ValueError, match="dt"):
        InputKalman(8000, np.append(p.vector(), 0.0), 1.0, 0.0)
    with pytest.raises(ValueError, match="first step needs a reading"):
        _filter(p)[0].step(None)


def test_disturbance_density_is_per_sample_within_what_the_readings_resolve():
    """The same variance per sample at any rate where the walk moves the angle less than
    ``OMEGA_WALK_COUNTS`` counts a sample (``sigma_d dt^2``; a coarse count), and at most
    that walk elsewhere."""
    coarse = 2 * math.pi / 1000
    per_sample = (dist_density(dt, coarse) * dt for dt in (1e-3, 1e-2))
    assert next(per_sample) == pytest.approx(next(per_sample))
    for dt, counts in ((1e-2, 4096), (1e-2, 10_000), (5e-3, 10_000)):
        q = 2 * math.pi / counts
        sigma_d = math.sqrt(dist_density(dt, q) * dt)  # rad/s^2 per sample
        assert sigma_d * dt * dt == pytest.approx(OMEGA_WALK_COUNTS * q)


@pytest.mark.parametrize("sigma", [0.0, 1.0, 3.0])
def test_the_readings_noise_is_measured_through_a_bang_bang_switch(p, sigma):
    """``R`` follows the readings' scatter: on a bang-bang move (the acceleration steps at the
    switch) with whole counts of Gaussian noise of ``sigma`` counts added, 200 samples after
    the switch ``sqrt(R)`` is within 20 % of the readings' own error rms about the true angle
    (computed from the plant, not from the filter: the noise and the quantisation), and never
    below the quantisation's ``q / sqrt(12)``."""
    u, phi, _, c = _bang_bang(p, n=600)
    rng = np.random.default_rng(3)
    c = c + np.rint(rng.normal(0.0, sigma, c.shape)).astype(np.int64) if sigma else c
    kf, _ = _filter(p)
    r = []
    for k in range(600):
        kf.step(int(c[k]), u=u[k - 1] if k else 0.0)
        r.append(math.sqrt(kf.R[0, 0]) / kf.q)
    err = ((c + 0.5) * kf.q - phi[: len(c)]) / kf.q  # the readings' error, counts
    rms = math.sqrt(np.mean(err[350:600] ** 2))
    assert min(r) >= 1.0 / math.sqrt(12.0) - 1e-12
    assert abs(r[-1] / max(rms, 1.0 / math.sqrt(12.0)) - 1.0) <= 0.2, (r[-1], rms)


def test_a_noise_that_starts_after_a_long_rest_is_measured(p):
    """A drive resting for 10 s (readings all the same: the third difference is zero) and then
    read under 3 counts of noise: 150 samples later ``sqrt(R)`` is within 25 % of the noise
    and the quantisation together.  (Let fall with the zeros, the winsorisation's bound
    shuts the noise out: R stays at the quantisation's.)"""
    kf, _ = _filter(p)
    rng = np.random.default_rng(4)
    for _ in range(10_000):
        kf.step(1000)
    for _ in range(150):
        kf.step(1000 + int(np.rint(rng.normal(0.0, 3.0))))
    expect = math.sqrt(9.0 + 1.0 / 12.0)  # rounded to whole counts: a quantisation of its own
    assert abs(math.sqrt(kf.R[0, 0]) / kf.q / expect - 1.0) <= 0.25, math.sqrt(kf.R[0, 0]) / kf.q
