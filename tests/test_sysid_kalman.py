"""Encoder Kalman filter and RTS smoother against independent computations."""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from dsd_fmu.params import nominal
from dsd_fmu.simulate import encoder_counts, simulate
from sysid.kalman import EncoderKalman, filter_log, process_noise, smooth_log, transition, tune_jerk

CPR = 8000
Q_STEP = 2 * np.pi / CPR


def _log(seed=0, n=4000, variable_dt=False):
    """A drive log: nominal plant, multi-sine voltage around a bias, quantized encoder."""
    rng = np.random.default_rng(seed)
    p = nominal()
    t = np.arange(n) * 1e-3
    u = 6 + 3 * np.sin(2 * np.pi * 1.3 * t) + 2 * np.sin(2 * np.pi * 4.1 * t + 1)
    r = simulate(p, t, u)
    om, counts = r.omega, encoder_counts(r.phi, CPR)
    if variable_dt:
        keep = np.sort(rng.choice(n, n // 2, replace=False))
        return t[keep], counts[keep], om[keep]
    return t, counts, om


def test_measurement_noise_is_quantization_and_F_Q_rebuilt_for_dt():
    kf = EncoderKalman(CPR, dt=1e-3, jerk_psd=1e6)
    assert kf.R[0, 0] == pytest.approx(Q_STEP**2 / 12)
    kf.step(0)
    kf.step(3, dt=2.5e-3)
    np.testing.assert_allclose(kf.F, transition(2.5e-3))
    np.testing.assert_allclose(kf.Q, process_noise(2.5e-3, 1e6))
    # Q is the exact discretisation: integral of F(s) G G^T F(s)^T ds, by quadrature
    dt, s = 2.5e-3, np.linspace(0, 2.5e-3, 20001)
    Fs = np.stack([transition(x) for x in s])
    integrand = Fs[:, :, 2][:, :, None] * Fs[:, :, 2][:, None, :]
    np.testing.assert_allclose(
        np.trapezoid(integrand, s, axis=0) * 1e6, process_noise(dt, 1e6), rtol=1e-6
    )


def test_compiled_step_equals_filterpy():
    """predict_update against filterpy's generic KalmanFilter on the same model (variable dt,
    missed readings): states, covariance and gain."""
    t, c, _ = _log(1, n=1500, variable_dt=True)
    a = EncoderKalman(CPR, jerk_psd=1e7)
    b = EncoderKalman(CPR, jerk_psd=1e7, use_filterpy=True)
    ref = KalmanFilter(dim_x=3, dim_z=1)  # filterpy alone, set up here
    ref.H, ref.R = np.array([[1.0, 0.0, 0.0]]), np.array([[Q_STEP**2 / 12]])
    ref.P = np.diag([Q_STEP**2 / 12, 1e2, 1e6])
    prev = None
    for k, (tk, ck) in enumerate(zip(t, c)):
        dt = None if prev is None else tk - prev
        ck = None if k % 97 == 50 else ck  # a missed reading: predict only
        ra, rb = a.step(ck, dt), b.step(ck, dt)
        if prev is None:
            ref.x = np.array([[(ck + 0.5) * Q_STEP], [0.0], [0.0]])
        else:
            ref.F, ref.Q = transition(dt), process_noise(dt, 1e7)
            ref.predict()
            ref.update(None if ck is None else (ck + 0.5) * Q_STEP)
        prev = tk
        np.testing.assert_allclose(ra, rb, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ra, ref.x[:2, 0], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(a.P, b.P, rtol=1e-7, atol=1e-14)
    np.testing.assert_allclose(a.P, ref.P, rtol=1e-7, atol=1e-14)
    np.testing.assert_allclose(a.K, ref.K, rtol=1e-7)
    assert a.S == pytest.approx(float(ref.S[0, 0]), rel=1e-9)
    assert isinstance(ra[1], float)


def test_batch_filter_is_the_causal_step():
    """filter_log runs the same predict_update: equal on every sample, and its likelihood is
    that of the causal filter's innovations."""
    t, c, _ = _log(1, n=1500, variable_dt=True)
    a = EncoderKalman(CPR, jerk_psd=1e7)
    out, ll, prev = [], 0.0, None
    for tk, ck in zip(t, c):
        out.append(a.step(ck, None if prev is None else tk - prev))
        if prev is not None:
            ll += -0.5 * (np.log(2 * np.pi * a.S) + a.y**2 / a.S)
        prev = tk
    est = filter_log(t, c, CPR, jerk_psd=1e7)
    np.testing.assert_array_equal(np.column_stack([est.phi, est.omega]), np.array(out))
    assert est.log_likelihood == pytest.approx(ll, rel=1e-12)


def _own_rts(xs, Ps, t, jerk):
    """Textbook RTS (Rauch, Tung, Striebel 1965) written independently of filterpy."""
    n = len(xs)
    xsm, Psm = xs.copy(), Ps.copy()
    for k in range(n - 2, -1, -1):
        F = transition(t[k + 1] - t[k])
        Pp = F @ Ps[k] @ F.T + process_noise(t[k + 1] - t[k], jerk)
        C = Ps[k] @ F.T @ np.linalg.inv(Pp)
        xsm[k] = xs[k] + C @ (xsm[k + 1] - F @ xs[k])
        Psm[k] = Ps[k] + C @ (Psm[k + 1] - Pp) @ C.T
    return xsm, Psm


def _batch_ls(t, c, jerk, omega_var0=1e2, acc_var0=1e6):
    """Exact MAP of all states at once: the normal equations of every prior, process and
    measurement factor (the smoother must reproduce its mean and its marginal covariances)."""
    n = len(t)
    z = (np.asarray(c, float) + 0.5) * Q_STEP
    z0 = z[0]  # solve for the offset from the first reading: better conditioned
    z = z - z0
    R = Q_STEP**2 / 12
    A = np.zeros((3 * n, 3 * n))
    b = np.zeros(3 * n)
    A[1, 1] += 1 / omega_var0
    A[2, 2] += 1 / acc_var0
    for k in range(n):
        A[3 * k, 3 * k] += 1 / R
        b[3 * k] += z[k] / R
    for k in range(n - 1):
        F = transition(t[k + 1] - t[k])
        Qi = np.linalg.inv(process_noise(t[k + 1] - t[k], jerk))
        G = np.zeros((3, 3 * n))
        G[:, 3 * k : 3 * k + 3] = -F
        G[:, 3 * k + 3 : 3 * k + 6] = np.eye(3)
        A += G.T @ Qi @ G
    cov = np.linalg.inv(A)
    x = (cov @ b).reshape(n, 3)
    x[:, 0] += z0
    return x, np.array([cov[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] for k in range(n)])


@pytest.mark.parametrize("variable_dt", [False, True])
def test_filterpy_smoother_matches_own_rts_and_batch_least_squares(variable_dt):
    t, c, _ = _log(2, n=400, variable_dt=variable_dt)
    t, c = t[:150], c[:150]
    jerk = 1e7
    f = filter_log(t, c, CPR, jerk_psd=jerk)
    s = smooth_log(t, c, CPR, jerk_psd=jerk)
    # own RTS from the same filtered states (covariances rebuilt from the batch variances is
    # not possible, so rerun the causal filter to get full covariances)
    kf = EncoderKalman(CPR, jerk_psd=jerk, omega_var0=1e2, acc_var0=1e6)
    xs, Ps, prev = [], [], None
    for tk, ck in zip(t, c):
        kf.step(ck, None if prev is None else tk - prev)
        prev = tk
        xs.append(kf.x[:, 0].copy())
        Ps.append(kf.P.copy())
    xs, Ps = np.array(xs), np.array(Ps)
    np.testing.assert_allclose(xs[:, 1], f.omega, rtol=1e-7, atol=1e-7)
    xr, Pr = _own_rts(xs, Ps, t, jerk)
    np.testing.assert_allclose(s.phi, xr[:, 0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(s.omega, xr[:, 1], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(s.var_omega, Pr[:, 1, 1], rtol=1e-5)
    xb, Pb = _batch_ls(t, c, jerk)
    np.testing.assert_allclose(s.phi, xb[:, 0], rtol=0, atol=1e-8)
    np.testing.assert_allclose(s.omega, xb[:, 1], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(s.acc, xb[:, 2], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(s.var_omega, Pb[:, 1, 1], rtol=1e-4)


@pytest.mark.parametrize("variable_dt", [False, True])
def test_compiled_rts_equals_filterpy_to_rounding(variable_dt):
    """The smoother that runs (:func:`sysid.kalman.rts`, compiled, scipy's BLAS and LAPACK)
    against filterpy's ``rts_smoother`` (numpy's BLAS and LAPACK) on the same filtered states:
    equal to rounding, each state to 1e-11 of its largest value, each covariance entry to 1e-8
    of its largest (observed: 2e-12 and 1.5e-9; the predicted covariance is ill-conditioned,
    its condition number about 1e12, so no bit-for-bit claim is made)."""
    from filterpy.kalman import rts_smoother

    from sysid.kalman import _forward, rts

    t, c, _ = _log(5, n=3000, variable_dt=variable_dt)
    _, (xs, Ps, Fs, Qs), _ = _forward(t, c, CPR, None, 1e2, 1e6)
    x_ref, P_ref, _, _ = rts_smoother(xs, Ps, Fs, Qs)
    x, P = rts(xs, Ps, Fs, Qs)
    scale = np.abs(x_ref).max(axis=0)
    assert np.all(np.abs(x - x_ref) <= 1e-11 * scale)
    assert np.all(np.abs(P - P_ref) <= 1e-8 * np.abs(P_ref).max(axis=0))
    assert not np.array_equal(x, xs)  # the backward pass did change the filtered states


@pytest.mark.slow  # numba's @ and np.linalg.solve overloads: about 10 s of compilation
def test_compiled_rts_is_numbas_matmul_and_solve_bit_for_bit():
    """:func:`sysid.kalman.rts` makes the BLAS/LAPACK calls numba's ``@`` and
    ``np.linalg.solve`` make: on the same filtered states it equals the recursion written with
    them (the smoother before issue 22's compile-time cut, f325b7b) bit for bit, so the
    identified estimates are that code's to the last bit (issue 22: within 1e-9)."""
    import numba

    from sysid.kalman import _forward, rts

    @numba.njit
    def rts_matmul(xs, Ps, Fs, Qs):
        x, P = xs.copy(), Ps.copy()
        for k in range(xs.shape[0] - 2, -1, -1):
            F = Fs[k]
            pP = F @ P[k] @ F.T + Qs[k]
            K = P[k] @ F.T @ np.linalg.solve(pP, np.eye(3))
            x[k] += K @ (x[k + 1] - F @ x[k])
            P[k] += K @ (P[k + 1] - pP) @ K.T
        return x, P

    t, c, _ = _log(5, n=3000)
    _, (xs, Ps, Fs, Qs), _ = _forward(t, c, CPR, None, 1e2, 1e6)
    x_ref, P_ref = rts_matmul(xs, Ps, Fs, Qs)
    x, P = rts(xs, Ps, Fs, Qs)
    assert np.array_equal(x, x_ref) and np.array_equal(P, P_ref)


def test_smoothed_speed_ten_times_better_than_differencing():
    t, c, om = _log(3, n=6000)
    s = smooth_log(t, c, CPR)
    diff = np.diff(c) * Q_STEP / np.diff(t)  # backward difference at each sample
    e_diff = np.sqrt(np.mean((diff - om[1:]) ** 2))
    e_kf = np.sqrt(np.mean((s.omega[1:] - om[1:]) ** 2))
    assert e_kf * 10 < e_diff, (e_kf, e_diff)
    # the reported variance is honest: normalised errors have unit-order spread
    zsc = (s.omega - om) / np.sqrt(s.var_omega)
    assert 0.3 < np.std(zsc[100:-100]) < 3.0


def test_tuned_jerk_maximises_likelihood():
    t, c, _ = _log(4, n=3000)
    j = tune_jerk(t, c, CPR)
    ll = lambda x: filter_log(t, c, CPR, jerk_psd=x).log_likelihood
    assert ll(j) >= ll(j * 10) and ll(j) >= ll(j / 10)


def test_likelihood_alone_equals_the_full_filters_bit_for_bit():
    """The jerk search runs the batch filter without keeping its states (``keep=False``,
    the update's work arrays given once): the same log-likelihood to the last bit as the
    filter that keeps them, on a log with jittered stamps (its ``dt`` changes every sample)."""
    from sysid.kalman import _kf_batch, _p0, _prepare

    rng = np.random.default_rng(5)
    t = np.cumsum(1e-3 * (1.0 + 0.05 * rng.standard_normal(3000)))
    counts = np.floor(8000 / (2 * np.pi) * 40.0 * np.sin(3.0 * t))
    tt, z, R = _prepare(t, counts, 8000)
    for jerk in (1.0, 1e5, 1e9):
        full = _kf_batch(tt, z, R, jerk, _p0(1e2, 1e6))
        alone = _kf_batch(tt, z, R, jerk, _p0(1e2, 1e6), False)
        assert alone[4] == full[4] and np.isfinite(full[4])
