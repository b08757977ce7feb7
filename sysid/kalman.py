"""Kalman filter and RTS smoother for a quantized incremental encoder.

Motion model
------------
State ``x = [phi, omega, acc]`` (rad, rad/s, rad/s^2) of the motor shaft, driven by white
jerk of spectral density ``jerk_psd`` (rad^2/s^5): the *constant-acceleration* (Wiener
process acceleration) model.  Why this model: the drive's acceleration is the voltage and
friction through a first-order motor (time constant ~16 ms at nominal); it is continuous
between voltage steps and changes on a time scale of many 1 kHz samples, so modelling its
rate of change as white noise is the lowest-order model that lets the estimated speed follow
a changing acceleration without lag.  A constant-velocity model (white acceleration) lags
during every speed ramp; its smoothed speed is biased by acc*dt-sized errors.

For a sample interval ``dt`` the discrete model is (exact for this continuous model)::

    F = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]]
    Q = jerk_psd * [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2], [dt^3/6, dt^2/2, dt]]

and ``F`` and ``Q`` are rebuilt whenever ``dt`` changes (variable sample time).

Measurement
-----------
An encoder reading ``c = floor(phi / q)`` with count step ``q = 2 pi / counts_per_rev`` says
``phi`` lies in ``[c q, (c+1) q)``: the measurement is the cell centre ``z = (c + 1/2) q`` with
``H = [1, 0, 0]`` and the variance of a uniform quantization error ``R = q^2 / 12``.

``jerk_psd`` left as ``None`` in the batch functions is chosen by maximum likelihood of the
filter's innovations over a logarithmic grid (:func:`tune_jerk`), so a log fixes its own
smoothing bandwidth.

Examples
--------
>>> import numpy as np
>>> kf = EncoderKalman(counts_per_rev=8000, dt=1e-3, jerk_psd=1e7)
>>> t = np.arange(0, 0.5, 1e-3)
>>> counts = np.floor(20.0 * t * 8000 / (2 * np.pi)).astype(int)   # 20 rad/s
>>> for c in counts:
...     phi_hat, omega_hat = kf.step(c)
>>> abs(omega_hat - 20.0) < 0.5
True
>>> est = smooth_log(t, counts, 8000)
>>> float(np.sqrt(np.mean((est.omega[50:-50] - 20.0) ** 2))) < 0.05
True
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import pandas as pd
from filterpy.kalman import KalmanFilter, rts_smoother

__all__ = ["EncoderKalman", "KalmanEstimate", "transition", "process_noise", "filter_log",
           "smooth_log", "tune_jerk", "count_step", "DEFAULT_JERK_PSD"]

#: Default white-jerk density for causal use (rad^2/s^5): a motor acceleration of the order
#: of 1e3 rad/s^2 changing within ~10 ms.  Batch functions tune it from the log instead.
DEFAULT_JERK_PSD = 1.0e7


def count_step(counts_per_rev: float) -> float:
    """Angle of one encoder count, ``q = 2 pi / counts_per_rev`` (rad)."""
    return 2.0 * math.pi / float(counts_per_rev)


def transition(dt: float) -> np.ndarray:
    """State transition ``F(dt)`` of the constant-acceleration model."""
    return np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])


def process_noise(dt: float, jerk_psd: float) -> np.ndarray:
    """Process noise ``Q(dt)`` of white jerk with density ``jerk_psd`` (exact discretisation)."""
    d2, d3 = dt * dt, dt ** 3
    return jerk_psd * np.array([[d3 * d2 / 20.0, d2 * d2 / 8.0, d3 / 6.0],
                                [d2 * d2 / 8.0, d3 / 3.0, d2 / 2.0],
                                [d3 / 6.0, d2 / 2.0, dt]])


class EncoderKalman:
    """Causal encoder filter: one :meth:`step` per sample gives ``(phi_hat, omega_hat)``.

    Built on :class:`filterpy.kalman.KalmanFilter`; ``x, P, F, Q, H, R`` are the filterpy
    object's own arrays (``x`` is a (3, 1) column), so they can be inspected or changed
    between steps.  The per-step predict/update is written out by hand for the 3-state,
    1-measurement case on Python floats (about 10 us instead of filterpy's ~50 us);
    ``use_filterpy=True`` runs filterpy's ``predict``/``update`` instead and gives the same
    numbers (tested).

    Parameters
    ----------
    counts_per_rev : encoder counts per motor revolution (e.g. 8000).
    dt : nominal sample interval (s); ``step(c, dt=...)`` overrides it per sample.
    jerk_psd : white-jerk spectral density (rad^2/s^5).
    phi0 : initial angle, or ``None`` to take it from the first reading.
    omega_var0, acc_var0 : initial variances of speed and acceleration (large = unknown).
    use_filterpy : run filterpy's generic predict/update (slower, same result).
    """

    def __init__(self, counts_per_rev: float, dt: float = 1e-3,
                 jerk_psd: float = DEFAULT_JERK_PSD, phi0: float | None = None,
                 omega_var0: float = 1e2, acc_var0: float = 1e6, use_filterpy: bool = False):
        if not (counts_per_rev > 0 and dt > 0 and jerk_psd > 0):
            raise ValueError("counts_per_rev, dt and jerk_psd must be > 0")
        self.q = count_step(counts_per_rev)
        self.jerk_psd = float(jerk_psd)
        self.use_filterpy = bool(use_filterpy)
        kf = KalmanFilter(dim_x=3, dim_z=1)
        kf.H = np.array([[1.0, 0.0, 0.0]])
        kf.R = np.array([[self.q ** 2 / 12.0]])
        kf.P = np.diag([self.q ** 2 / 12.0, omega_var0, acc_var0])
        self.kf = kf
        self._dt = None
        self._set_dt(float(dt))
        self._started = phi0 is not None
        if phi0 is not None:
            kf.x = np.array([[float(phi0)], [0.0], [0.0]])

    # filterpy's arrays, exposed as they are
    x = property(lambda self: self.kf.x)
    P = property(lambda self: self.kf.P)
    F = property(lambda self: self.kf.F)
    Q = property(lambda self: self.kf.Q)
    H = property(lambda self: self.kf.H)
    R = property(lambda self: self.kf.R)

    def _set_dt(self, dt: float) -> None:
        if dt != self._dt:
            if not dt > 0:
                raise ValueError(f"dt must be > 0, got {dt}")
            self._dt = dt
            self.kf.F = transition(dt)
            self.kf.Q = process_noise(dt, self.jerk_psd)

    def measurement(self, counts) -> float:
        """Cell centre ``(c + 1/2) q`` of a reading (rad)."""
        return (float(counts) + 0.5) * self.q

    def step(self, counts, dt: float | None = None):
        """Advance one sample with reading ``counts``; return ``(phi_hat, omega_hat)``.

        The first call (without ``phi0``) only initialises the angle from the reading.
        ``counts=None`` predicts without a measurement (a missed sample).
        """
        kf = self.kf
        if not self._started:
            if counts is None:
                raise ValueError("the first step needs a reading")
            kf.x = np.array([[self.measurement(counts)], [0.0], [0.0]])
            self._started = True
            return float(kf.x[0, 0]), float(kf.x[1, 0])
        if dt is not None:
            self._set_dt(float(dt))
        if self.use_filterpy:
            kf.predict()
            kf.update(None if counts is None else self.measurement(counts))
            return float(kf.x[0, 0]), float(kf.x[1, 0])
        # hand-written 3-state / 1-measurement step on Python floats (no numpy temporaries);
        # reads and writes filterpy's arrays, so x, P, F, Q, R stay the ones to inspect
        (f00, f01, f02), (f10, f11, f12), (f20, f21, f22) = kf.F.tolist()
        (q00, q01, q02), (q10, q11, q12), (q20, q21, q22) = kf.Q.tolist()
        (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = kf.P.tolist()
        x0, x1, x2 = kf.x[:, 0].tolist()
        # x = F x
        y0 = f00 * x0 + f01 * x1 + f02 * x2
        y1 = f10 * x0 + f11 * x1 + f12 * x2
        y2 = f20 * x0 + f21 * x1 + f22 * x2
        # A = F P
        a00 = f00 * p00 + f01 * p10 + f02 * p20
        a01 = f00 * p01 + f01 * p11 + f02 * p21
        a02 = f00 * p02 + f01 * p12 + f02 * p22
        a10 = f10 * p00 + f11 * p10 + f12 * p20
        a11 = f10 * p01 + f11 * p11 + f12 * p21
        a12 = f10 * p02 + f11 * p12 + f12 * p22
        a20 = f20 * p00 + f21 * p10 + f22 * p20
        a21 = f20 * p01 + f21 * p11 + f22 * p21
        a22 = f20 * p02 + f21 * p12 + f22 * p22
        # P = A F' + Q (symmetric: upper triangle)
        m00 = a00 * f00 + a01 * f01 + a02 * f02 + q00
        m01 = a00 * f10 + a01 * f11 + a02 * f12 + 0.5 * (q01 + q10)
        m02 = a00 * f20 + a01 * f21 + a02 * f22 + 0.5 * (q02 + q20)
        m11 = a10 * f10 + a11 * f11 + a12 * f12 + q11
        m12 = a10 * f20 + a11 * f21 + a12 * f22 + 0.5 * (q12 + q21)
        m22 = a20 * f20 + a21 * f21 + a22 * f22 + q22
        if counts is not None:
            S = m00 + float(kf.R[0, 0])
            k0, k1, k2 = m00 / S, m01 / S, m02 / S
            r = self.measurement(counts) - y0
            y0, y1, y2 = y0 + k0 * r, y1 + k1 * r, y2 + k2 * r
            # P = P - K (H P) with H P = first row of P
            m00, m01, m02, m11, m12, m22 = (m00 - k0 * m00, m01 - k0 * m01, m02 - k0 * m02,
                                            m11 - k1 * m01, m12 - k1 * m02, m22 - k2 * m02)
        kf.x = np.array([[y0], [y1], [y2]])
        kf.P = np.array([[m00, m01, m02], [m01, m11, m12], [m02, m12, m22]])
        return y0, y1
        return float(x[0, 0]), float(x[1, 0])


@dataclass
class KalmanEstimate:
    """States of a log: angle, speed, acceleration and their variances, per sample."""
    t: np.ndarray
    phi: np.ndarray
    omega: np.ndarray
    acc: np.ndarray
    var_phi: np.ndarray
    var_omega: np.ndarray
    var_acc: np.ndarray
    jerk_psd: float
    smoothed: bool
    log_likelihood: float
    z: np.ndarray | None = None      # the measurements: encoder cell centres (rad)

    def to_pandas(self) -> pd.DataFrame:
        """Columns time, phi, omega, acc, var_phi, var_omega, var_acc."""
        return pd.DataFrame({"time": self.t, "phi": self.phi, "omega": self.omega,
                             "acc": self.acc, "var_phi": self.var_phi,
                             "var_omega": self.var_omega, "var_acc": self.var_acc})


@numba.njit(cache=True)
def _kf_batch(t, z, R, jerk, P0):
    """Filtered means/covariances, transitions F[k] (k -> k+1), Q[k] and log-likelihood.

    Written with preallocated 3x3 work arrays and explicit loops (no allocation per step).
    """
    n = t.shape[0]
    xs = np.zeros((n, 3))
    Ps = np.zeros((n, 3, 3))
    Fs = np.zeros((n, 3, 3))
    Qs = np.zeros((n, 3, 3))
    x = np.zeros(3)
    x[0] = z[0]
    P = P0.copy()
    P[0, 0] = R
    xs[0] = x
    Ps[0] = P
    FP = np.zeros((3, 3))
    Pp = np.zeros((3, 3))
    xp = np.zeros(3)
    K = np.zeros(3)
    ll = 0.0
    for k in range(1, n):
        dt = t[k] - t[k - 1]
        d2 = dt * dt
        d3 = d2 * dt
        F = Fs[k - 1]
        F[0, 0] = 1.0
        F[0, 1] = dt
        F[0, 2] = 0.5 * d2
        F[1, 1] = 1.0
        F[1, 2] = dt
        F[2, 2] = 1.0
        Q = Qs[k - 1]
        Q[0, 0] = jerk * d3 * d2 / 20.0
        Q[0, 1] = Q[1, 0] = jerk * d2 * d2 / 8.0
        Q[0, 2] = Q[2, 0] = jerk * d3 / 6.0
        Q[1, 1] = jerk * d3 / 3.0
        Q[1, 2] = Q[2, 1] = jerk * d2 / 2.0
        Q[2, 2] = jerk * dt
        for i in range(3):
            s = 0.0
            for j in range(3):
                s += F[i, j] * x[j]
            xp[i] = s
            for j in range(3):
                s = 0.0
                for m in range(3):
                    s += F[i, m] * P[m, j]
                FP[i, j] = s
        for i in range(3):
            for j in range(3):
                s = Q[i, j]
                for m in range(3):
                    s += FP[i, m] * F[j, m]
                Pp[i, j] = s
        S = Pp[0, 0] + R
        y = z[k] - xp[0]
        ll += -0.5 * (math.log(2.0 * math.pi * S) + y * y / S)
        for i in range(3):
            K[i] = Pp[i, 0] / S
            x[i] = xp[i] + K[i] * y
        for i in range(3):
            for j in range(3):
                P[i, j] = Pp[i, j] - K[i] * Pp[0, j]
        for i in range(3):
            for j in range(i + 1, 3):
                a = 0.5 * (P[i, j] + P[j, i])
                P[i, j] = a
                P[j, i] = a
        xs[k] = x
        Ps[k] = P
    Fs[n - 1] = np.eye(3)
    return xs, Ps, Fs, Qs, ll


def _prepare(t, counts, counts_per_rev, phi_offset=0.0):
    t = np.asarray(t, dtype=float)
    c = np.asarray(counts, dtype=float)
    if t.ndim != 1 or t.shape != c.shape or t.size < 3:
        raise ValueError("t and counts must be 1-D arrays of the same length >= 3")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(c))):
        raise ValueError("t and counts must be finite")
    if np.any(np.diff(t) <= 0):
        raise ValueError("t must be strictly increasing")
    q = count_step(counts_per_rev)
    return t, (c + 0.5) * q + phi_offset, q * q / 12.0


def _p0(omega_var0, acc_var0):
    return np.diag([0.0, float(omega_var0), float(acc_var0)])


def tune_jerk(t, counts, counts_per_rev, grid=None, omega_var0=1e2, acc_var0=1e6) -> float:
    """Jerk density maximising the innovations' log-likelihood over ``grid`` (log-spaced).

    The maximum is refined by a parabola through the best grid point and its neighbours
    in ``log10(jerk_psd)``.
    """
    t, z, R = _prepare(t, counts, counts_per_rev)
    grid = np.logspace(0, 11, 23) if grid is None else np.asarray(grid, float)
    P0 = _p0(omega_var0, acc_var0)
    ll = np.array([_kf_batch(t, z, R, float(j), P0)[4] for j in grid])
    i = int(np.argmax(ll))
    if 0 < i < len(grid) - 1:
        xg = np.log10(grid[i - 1:i + 2])
        a, b, _ = np.polyfit(xg, ll[i - 1:i + 2], 2)
        if a < 0:
            return float(10 ** np.clip(-b / (2 * a), xg[0], xg[-1]))
    return float(grid[i])


def filter_log(t, counts, counts_per_rev, jerk_psd=None, omega_var0=1e2,
               acc_var0=1e6, phi_offset=0.0) -> KalmanEstimate:
    """Causal (forward) Kalman estimates for a whole log; variable ``dt`` allowed.

    ``jerk_psd=None`` tunes it by maximum likelihood (:func:`tune_jerk`); ``phi_offset``
    is the rotor angle at count 0 (rad).
    """
    est, _, _ = _forward(t, counts, counts_per_rev, jerk_psd, omega_var0, acc_var0,
                         phi_offset)
    return est


def _forward(t, counts, counts_per_rev, jerk_psd, omega_var0, acc_var0, phi_offset=0.0):
    if jerk_psd is None:
        jerk_psd = tune_jerk(t, counts, counts_per_rev, omega_var0=omega_var0,
                             acc_var0=acc_var0)
    tt, z, R = _prepare(t, counts, counts_per_rev, phi_offset)
    xs, Ps, Fs, Qs, ll = _kf_batch(tt, z, R, float(jerk_psd), _p0(omega_var0, acc_var0))
    est = KalmanEstimate(tt, xs[:, 0].copy(), xs[:, 1].copy(), xs[:, 2].copy(),
                         Ps[:, 0, 0].copy(), Ps[:, 1, 1].copy(), Ps[:, 2, 2].copy(),
                         float(jerk_psd), False, float(ll), z)
    return est, (xs, Ps, Fs, Qs), ll


def smooth_log(t, counts, counts_per_rev, jerk_psd=None, omega_var0=1e2,
               acc_var0=1e6, phi_offset=0.0) -> KalmanEstimate:
    """Rauch-Tung-Striebel smoothed estimates (offline): filterpy's ``rts_smoother``.

    filterpy 2's ``rts_smoother(Xs, Ps, Fs, Qs)`` uses ``Fs[k]``, ``Qs[k]`` as the step from
    sample ``k`` to ``k+1``; that is how they are passed (the indexing is checked in the
    tests against an independent RTS and an exact batch least-squares solution).
    """
    est, (xs, Ps, Fs, Qs), ll = _forward(t, counts, counts_per_rev, jerk_psd, omega_var0,
                                         acc_var0, phi_offset)
    x, P, _, _ = rts_smoother(xs, Ps, Fs, Qs)
    return KalmanEstimate(est.t, x[:, 0].copy(), x[:, 1].copy(), x[:, 2].copy(),
                          P[:, 0, 0].copy(), P[:, 1, 1].copy(), P[:, 2, 2].copy(),
                          est.jerk_psd, True, est.log_likelihood, est.z)
