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

One step
--------
The predict/update is written once, :func:`predict_update` (numba, in place on filterpy-style
arrays ``x, P, F, Q, R``), and ``F``, ``Q`` once (:func:`transition`, :func:`process_noise`).
The causal :class:`EncoderKalman` (the controllers' speed estimate), the batch filter under
:func:`filter_log` and :func:`smooth_log` and the controllers' steady-state gain run it; the
C controller (``controllers/fmu/model.c``) repeats the recursion and is tested equal to
1e-9 V.  filterpy's ``KalmanFilter`` (``use_filterpy=True``) and its ``rts_smoother``
are the independent checks; the smoother that runs is :func:`rts`, filterpy's compiled.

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

__all__ = [
    "EncoderKalman",
    "KalmanEstimate",
    "predict_update",
    "correct",
    "correct_into",
    "transition",
    "process_noise",
    "filter_log",
    "smooth_log",
    "rts",
    "tune_jerk",
    "count_step",
    "DEFAULT_JERK_PSD",
]

#: Default white-jerk density for causal use (rad^2/s^5): a motor acceleration of the order
#: of 1e3 rad/s^2 changing within ~10 ms.  Batch functions tune it from the log instead.
DEFAULT_JERK_PSD = 1.0e7


def count_step(counts_per_rev: float) -> float:
    """Angle of one encoder count, ``q = 2 pi / counts_per_rev`` (rad).

    >>> round(count_step(8000), 8)
    0.0007854
    """
    return 2.0 * math.pi / float(counts_per_rev)


@numba.njit(cache=True)
def _fill_model(F, Q, dt, jerk_psd):
    """Write ``F(dt)`` and ``Q(dt)`` of the constant-acceleration model into ``F``, ``Q``."""
    d2 = dt * dt
    d3 = d2 * dt
    F[0, 0], F[0, 1], F[0, 2] = 1.0, dt, 0.5 * d2
    F[1, 0], F[1, 1], F[1, 2] = 0.0, 1.0, dt
    F[2, 0], F[2, 1], F[2, 2] = 0.0, 0.0, 1.0
    Q[0, 0] = jerk_psd * d3 * d2 / 20.0
    Q[0, 1] = Q[1, 0] = jerk_psd * d2 * d2 / 8.0
    Q[0, 2] = Q[2, 0] = jerk_psd * d3 / 6.0
    Q[1, 1] = jerk_psd * d3 / 3.0
    Q[1, 2] = Q[2, 1] = jerk_psd * d2 / 2.0
    Q[2, 2] = jerk_psd * dt


def transition(dt: float) -> np.ndarray:
    """State transition ``F(dt)`` of the constant-acceleration model.

    >>> transition(0.5)
    array([[1.   , 0.5  , 0.125],
           [0.   , 1.   , 0.5  ],
           [0.   , 0.   , 1.   ]])
    """
    F, Q = np.empty((3, 3)), np.empty((3, 3))
    _fill_model(F, Q, float(dt), 1.0)
    return F


def process_noise(dt: float, jerk_psd: float) -> np.ndarray:
    """Process noise ``Q(dt)`` of white jerk with density ``jerk_psd`` (exact discretisation).

    >>> process_noise(1.0, 120.0)[0]          # 120 * [1/20, 1/8, 1/6]
    array([ 6., 15., 20.])
    """
    F, Q = np.empty((3, 3)), np.empty((3, 3))
    _fill_model(F, Q, float(dt), float(jerk_psd))
    return Q


@numba.njit(cache=True)
def predict_update(x, P, F, Q, R, z, K):
    """One Kalman predict/update of the encoder filter, in place on ``x`` and ``P``.

    The 3-state, 1-measurement case written out (``H = [1, 0, 0]``): ``x <- F x``,
    ``P <- F P F' + Q``, then with the measurement ``z`` (rad; ``nan``: none this sample,
    predict only) the gain ``K = P H' / S``, ``S = H P H' + R``, ``x <- x + K (z - H x)``,
    ``P <- P - K H P``.  ``x`` is a (3, 1) column and ``P``, ``F``, ``Q`` are (3, 3), ``R``
    (1, 1), as in filterpy; ``K`` (3, 1) receives the gain.  Returns the innovation
    ``z - H x_prior`` and its variance ``S`` (both ``nan`` without a measurement).

    This is the one implementation: the causal :class:`EncoderKalman` (the controllers'
    speed estimate), the batch filter under the smoother and the controllers' steady-state
    gain all run it; ``controllers/fmu/model.c`` repeats the recursion (tested equal to
    1e-9 V in the controller's voltage).  ``P`` is symmetrised after each step.

    Examples
    --------
    >>> import numpy as np
    >>> x, P, K = np.zeros((3, 1)), np.eye(3), np.zeros((3, 1))
    >>> y, S = predict_update(x, P, transition(1e-3), process_noise(1e-3, 1e6),
    ...                       np.array([[1e-6]]), 0.01, K)
    >>> round(S, 6), round(float(x[0, 0]), 6)     # S = P_prior[0, 0] + R
    (1.000002, 0.01)
    """
    xp = np.empty(3)
    _advance(F, x, xp)
    return correct(xp, x, P, F, Q, R, z, K)


@numba.njit(cache=True)
def _advance(F, x, xp):
    """``xp = F x`` (``x`` a (3, 1) column, ``xp`` (3,))."""
    for i in range(3):
        s = 0.0
        for j in range(3):
            s += F[i, j] * x[j, 0]
        xp[i] = s


@numba.njit(cache=True)
def correct(xp, x, P, F, Q, R, z, K):
    """The rest of :func:`predict_update` from a prior mean ``xp`` (3,) given by the caller:
    ``P <- F P F' + Q``, then the update with ``z`` into ``x``, ``P`` and ``K``; returns the
    innovation and its variance.  A filter whose mean advances by a model of its own (the
    controllers' input-aware filter, :mod:`controllers.speed_filter`) shares the covariance
    recursion and the update through it.

    Examples
    --------
    >>> import numpy as np
    >>> x, P, K = np.zeros((3, 1)), np.eye(3), np.zeros((3, 1))
    >>> y, S = correct(np.array([0.5, 0.0, 0.0]), x, P, transition(1e-3),
    ...                process_noise(1e-3, 1e6), np.array([[1e-6]]), 0.5, K)
    >>> y, round(float(x[0, 0]), 6)                # the reading equals the prior mean
    (0.0, 0.5)
    """
    return correct_into(xp, x, P, F, Q, R, z, K, np.empty((3, 3)), np.empty((3, 3)))


@numba.njit(cache=True)
def correct_into(xp, x, P, F, Q, R, z, K, FP, Pp):
    """:func:`correct` with its two 3x3 work arrays given (``FP``, ``Pp``: overwritten), for
    the loops over a whole log: an allocation per sample was three quarters of their time."""
    for i in range(3):  # F P
        for j in range(3):
            s = 0.0
            for m in range(3):
                s += F[i, m] * P[m, j]
            FP[i, j] = s
    for i in range(3):  # P = F P F' + Q
        for j in range(3):
            s = Q[i, j]
            for m in range(3):
                s += FP[i, m] * F[j, m]
            Pp[i, j] = s
    r, S = np.nan, np.nan
    if np.isnan(z):  # no reading: the prediction
        for i in range(3):
            x[i, 0] = xp[i]
            for j in range(3):
                P[i, j] = Pp[i, j]
    else:
        S = Pp[0, 0] + R[0, 0]
        r = z - xp[0]
        for i in range(3):  # K = P H' / S, x += K r, P -= K H P
            K[i, 0] = Pp[i, 0] / S
            x[i, 0] = xp[i] + K[i, 0] * r
        for i in range(3):
            for j in range(3):
                P[i, j] = Pp[i, j] - K[i, 0] * Pp[0, j]
    for i in range(3):  # symmetric to rounding
        for j in range(i + 1, 3):
            a = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = a
            P[j, i] = a
    return r, S


class EncoderKalman:
    """Causal encoder filter: one :meth:`step` per sample gives ``(phi_hat, omega_hat)``.

    The state is kept as filterpy keeps it, in plain arrays to inspect or change between
    steps: ``x`` (3, 1), ``P``, ``F``, ``Q`` (3, 3), ``H`` (1, 3), ``R`` (1, 1), and after a
    step with a reading the gain ``K``, innovation ``y`` and its variance ``S``.  A step runs
    the compiled :func:`predict_update` on them in place (about 2 us);
    ``use_filterpy=True`` runs :class:`filterpy.kalman.KalmanFilter`'s ``predict``/``update``
    on the same arrays instead (slower, the same numbers: tested), as a cross-check.

    Parameters
    ----------
    counts_per_rev : float
        Encoder counts per motor revolution (e.g. 8000).
    dt : float
        Nominal sample interval (s); ``step(c, dt=...)`` overrides it per sample.
    jerk_psd : float
        White-jerk spectral density (rad^2/s^5).
    phi0 : float, optional
        Initial angle, or ``None`` to take it from the first reading.
    omega_var0, acc_var0 : float
        Initial variances of speed and acceleration (large = unknown).
    use_filterpy : bool
        Run filterpy's generic predict/update (slower, same result).

    Examples
    --------
    >>> kf = EncoderKalman(8000, dt=1e-3)
    >>> phi, omega = kf.step(100)          # the first reading sets the angle
    >>> round(phi, 6), omega
    (0.078933, 0.0)
    >>> phi, omega = kf.step(103)
    >>> kf.x.shape, kf.P.shape, round(float(kf.K[0, 0]), 3)
    ((3, 1), (3, 3), 0.999)
    """

    def __init__(
        self,
        counts_per_rev: float,
        dt: float = 1e-3,
        jerk_psd: float = DEFAULT_JERK_PSD,
        phi0: float | None = None,
        omega_var0: float = 1e2,
        acc_var0: float = 1e6,
        use_filterpy: bool = False,
    ):
        if not (counts_per_rev > 0 and dt > 0 and jerk_psd > 0):
            raise ValueError("counts_per_rev, dt and jerk_psd must be > 0")
        self.q = count_step(counts_per_rev)
        self.jerk_psd = float(jerk_psd)
        self.use_filterpy = bool(use_filterpy)
        self.x = np.zeros((3, 1))
        self.P = np.diag([self.q**2 / 12.0, float(omega_var0), float(acc_var0)])
        self.H = np.array([[1.0, 0.0, 0.0]])
        self.R = np.array([[self.q**2 / 12.0]])
        self.K = np.zeros((3, 1))
        self.y = self.S = math.nan
        self.F = self.Q = None
        self._dt = None
        self._filterpy = None
        self._set_dt(float(dt))
        self._started = phi0 is not None
        if phi0 is not None:
            self.x[0, 0] = float(phi0)

    def _set_dt(self, dt: float) -> None:
        if dt != self._dt:
            if not dt > 0:
                raise ValueError(f"dt must be > 0, got {dt}")
            self._dt = dt
            self.F, self.Q = transition(dt), process_noise(dt, self.jerk_psd)

    def measurement(self, counts) -> float:
        """Cell centre ``(c + 1/2) q`` of a reading (rad)."""
        return (float(counts) + 0.5) * self.q

    def step(self, counts, dt: float | None = None):
        """Advance one sample with reading ``counts``; return ``(phi_hat, omega_hat)``.

        The first call (without ``phi0``) only initialises the angle from the reading.
        ``counts=None`` predicts without a measurement (a missed sample).
        """
        if not self._started:
            if counts is None:
                raise ValueError("the first step needs a reading")
            self.x[:, 0] = (self.measurement(counts), 0.0, 0.0)
            self._started = True
            return float(self.x[0, 0]), float(self.x[1, 0])
        if dt is not None:
            self._set_dt(float(dt))
        z = math.nan if counts is None else self.measurement(counts)
        if self.use_filterpy:
            self._filterpy_step(z)
        else:
            self.y, self.S = predict_update(self.x, self.P, self.F, self.Q, self.R, z, self.K)
        return float(self.x[0, 0]), float(self.x[1, 0])

    def _filterpy_step(self, z: float) -> None:
        if self._filterpy is None:
            from filterpy.kalman import KalmanFilter

            self._filterpy = KalmanFilter(dim_x=3, dim_z=1)
        kf = self._filterpy
        kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = self.x, self.P, self.F, self.Q, self.H, self.R
        kf.predict()
        kf.update(None if math.isnan(z) else z)
        self.x, self.P = kf.x, kf.P
        if not math.isnan(z):
            self.K, self.y, self.S = kf.K, float(kf.y[0, 0]), float(kf.S[0, 0])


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
    z: np.ndarray | None = None  # the measurements: encoder cell centres (rad)

    def to_pandas(self) -> pd.DataFrame:
        """Columns time, phi, omega, acc, var_phi, var_omega, var_acc."""
        return pd.DataFrame(
            {
                "time": self.t,
                "phi": self.phi,
                "omega": self.omega,
                "acc": self.acc,
                "var_phi": self.var_phi,
                "var_omega": self.var_omega,
                "var_acc": self.var_acc,
            }
        )


@numba.njit(cache=True, nogil=True)  # the logs are smoothed side by side
def _kf_batch(t, z, R, jerk, P0, keep=True):
    """Filtered means/covariances, transitions F[k] (k -> k+1), Q[k] and log-likelihood:
    :func:`predict_update`'s arithmetic per sample on one (3, 1) state and (3, 3) covariance.
    ``keep=False``: the log-likelihood alone (the arrays hold one sample; the same bits)."""
    n = t.shape[0]
    m = n if keep else 1
    xs = np.zeros((m, 3))
    Ps = np.zeros((m, 3, 3))
    Fs = np.zeros((m, 3, 3))
    Qs = np.zeros((m, 3, 3))
    Rm = np.full((1, 1), R)
    x = np.zeros((3, 1))
    x[0, 0] = z[0]
    P = P0.copy()
    P[0, 0] = R
    K = np.zeros((3, 1))
    xp, FP, Pp = np.empty(3), np.empty((3, 3)), np.empty((3, 3))
    _keep(xs, Ps, 0, x, P)
    ll = 0.0
    for k in range(1, n):
        j = k - 1 if keep else 0
        F, Q = Fs[j], Qs[j]
        _fill_model(F, Q, t[k] - t[k - 1], jerk)
        _advance(F, x, xp)
        y, S = correct_into(xp, x, P, F, Q, Rm, z[k], K, FP, Pp)
        ll += -0.5 * (math.log(2.0 * math.pi * S) + y * y / S)
        if keep:
            _keep(xs, Ps, k, x, P)
    for i in range(3):
        Fs[m - 1, i, i] = 1.0
    return xs, Ps, Fs, Qs, ll


@numba.njit(cache=True)
def _keep(xs, Ps, k, x, P):
    """``xs[k] = x[:, 0]; Ps[k] = P`` in loops (a slice assignment compiles numba's
    shape-mismatch message: seconds on a fresh clone, no bit of difference)."""
    for i in range(3):
        xs[k, i] = x[i, 0]
        for j in range(3):
            Ps[k, i, j] = P[i, j]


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
    ll = np.array([_kf_batch(t, z, R, float(j), P0, False)[4] for j in grid])
    i = int(np.argmax(ll))
    if 0 < i < len(grid) - 1:
        xg = np.log10(grid[i - 1 : i + 2])
        a, b, _ = np.polyfit(xg, ll[i - 1 : i + 2], 2)
        if a < 0:
            return float(10 ** np.clip(-b / (2 * a), xg[0], xg[-1]))
    return float(grid[i])


def filter_log(
    t, counts, counts_per_rev, jerk_psd=None, omega_var0=1e2, acc_var0=1e6, phi_offset=0.0
) -> KalmanEstimate:
    """Causal (forward) Kalman estimates for a whole log; variable ``dt`` allowed.

    ``jerk_psd=None`` tunes it by maximum likelihood (:func:`tune_jerk`); ``phi_offset``
    is the rotor angle at count 0 (rad).
    """
    est, _, _ = _forward(t, counts, counts_per_rev, jerk_psd, omega_var0, acc_var0, phi_offset)
    return est


def _forward(t, counts, counts_per_rev, jerk_psd, omega_var0, acc_var0, phi_offset=0.0):
    if jerk_psd is None:
        jerk_psd = tune_jerk(t, counts, counts_per_rev, omega_var0=omega_var0, acc_var0=acc_var0)
    tt, z, R = _prepare(t, counts, counts_per_rev, phi_offset)
    xs, Ps, Fs, Qs, ll = _kf_batch(tt, z, R, float(jerk_psd), _p0(omega_var0, acc_var0))
    est = KalmanEstimate(
        tt,
        xs[:, 0].copy(),
        xs[:, 1].copy(),
        xs[:, 2].copy(),
        Ps[:, 0, 0].copy(),
        Ps[:, 1, 1].copy(),
        Ps[:, 2, 2].copy(),
        float(jerk_psd),
        False,
        float(ll),
        z,
    )
    return est, (xs, Ps, Fs, Qs), ll


# numba's own BLAS/LAPACK wrappers (numba/_lapack.c), the ones its ``@`` and
# ``np.linalg.solve`` call: scipy.linalg.cython_blas / cython_lapack's dgemm, dgemv, dgesv.
# Declared by symbol name, so a function calling them stays cacheable (a ctypes pointer to
# the cython routine is a "dynamic global": recompiled every process).
_VP, _IP = numba.types.voidptr, numba.types.intp
_xxgemm = numba.types.ExternalFunction(
    "numba_xxgemm",
    numba.types.intc(numba.types.char, numba.types.char, numba.types.char, _IP, _IP, _IP,
                     _VP, _VP, _IP, _VP, _IP, _VP, _VP, _IP),
)  # fmt: skip
_xxgemv = numba.types.ExternalFunction(
    "numba_xxgemv",
    numba.types.intc(numba.types.char, numba.types.char, _IP, _IP, _VP, _VP, _IP, _VP, _VP, _VP),
)
_xgesv = numba.types.ExternalFunction(
    "numba_xgesv", numba.types.intc(numba.types.char, _IP, _IP, _VP, _IP, _VP, _VP, _IP)
)
_D, _N, _T = ord("d"), ord("n"), ord("t")


@numba.njit(cache=True)
def _mm(a, b, transb, ab, out):
    """``out = a @ b`` (``transb`` ``_T``: ``a @ b.T``, ``b.T`` Fortran-ordered) of 3x3 C
    arrays as numba's ``@`` calls it: ``dgemm(transb, 'n', 3, 3, 3, 1, b, 3, a, 3, 0, out, 3)``,
    the column-major ``out' = b' a'`` (``ab`` = [1, 0]: alpha, beta)."""
    _xxgemm(_D, transb, _N, 3, 3, 3, ab.ctypes, b.ctypes, 3, a.ctypes, 3,
            ab[1:].ctypes, out.ctypes, 3)  # fmt: skip


@numba.njit(cache=True)
def _mv(a, v, ab, out):
    """``out = a @ v`` of a 3x3 C array and a vector as numba's ``@``:
    ``dgemv('t', 3, 3, 1, a, 3, v, 1, 0, out, 1)``."""
    _xxgemv(_D, _T, 3, 3, ab.ctypes, a.ctypes, 3, v.ctypes, ab[1:].ctypes, out.ctypes)


@numba.njit(cache=True, nogil=True)  # the logs are smoothed side by side
def rts(xs, Ps, Fs, Qs):
    """Rauch-Tung-Striebel backward pass: filterpy 2's ``rts_smoother(Xs, Ps, Fs, Qs)``
    compiled (the same recursion, ``Fs[k]``, ``Qs[k]`` the step from sample ``k`` to
    ``k+1``), smoothed ``(x, P)``.  Tested equal to filterpy's to rounding (1e-12 relative);
    filterpy is the reference, this the one that runs (20 000 samples in milliseconds, not a
    second)::

        pP = F_k P_k F_k' + Q_k,  K = P_k F_k' pP^-1,
        x_k += K (x_k+1 - F_k x_k),  P_k += K (P_k+1 - pP) K'

    The bits of numba's ``pP = F @ P[k] @ F.T + Qs[k]``,
    ``K = P[k] @ F.T @ np.linalg.solve(pP, np.eye(3))``, ``x[k] += K @ (x[k + 1] - F @ x[k])``,
    ``P[k] += K @ (P[k + 1] - pP) @ K.T`` (f325b7b): the same BLAS/LAPACK calls with the same
    arguments through numba's wrappers (:func:`_mm`: dgemm, :func:`_mv`: dgemv; the solve:
    dgesv on a Fortran-order copy against I), the elementwise sums in loops.  Not the
    overloads themselves: they cost seconds of numba compilation on a fresh clone.
    """
    n = xs.shape[0]
    x, P = xs.copy(), Ps.copy()
    ab = np.array([1.0, 0.0])
    # each its own allocation, aligned as numba's temporaries are (a BLAS kernel's path may
    # depend on its operands' alignment); A, Ai: pP and its inverse in Fortran order
    FP, pP, PF = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    K, D, KD = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    KDK, A, Ai = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    Fx, d, Kd = np.empty(3), np.empty(3), np.empty(3)
    piv = np.empty(3, np.int32)
    for k in range(n - 2, -1, -1):
        F = Fs[k]
        _mm(F, P[k], _N, ab, FP)
        _mm(FP, F, _T, ab, pP)
        for i in range(3):
            for j in range(3):
                pP[i, j] += Qs[k, i, j]
                A[j, i] = pP[i, j]
                Ai[i, j] = 1.0 if i == j else 0.0
        if _xgesv(_D, 3, 3, A.ctypes, 3, piv.ctypes, Ai.ctypes, 3) != 0:
            raise np.linalg.LinAlgError("singular predicted covariance")
        _mm(P[k], F, _T, ab, PF)
        _mm(PF, Ai, _T, ab, K)  # Ai's memory is the Fortran-order inverse: b.T
        _mv(F, x[k], ab, Fx)
        for i in range(3):
            d[i] = x[k + 1, i] - Fx[i]
            for j in range(3):
                D[i, j] = P[k + 1, i, j] - pP[i, j]
        _mv(K, d, ab, Kd)
        _mm(K, D, _N, ab, KD)
        _mm(KD, K, _T, ab, KDK)
        for i in range(3):
            x[k, i] += Kd[i]
            for j in range(3):
                P[k, i, j] += KDK[i, j]
    return x, P


def smooth_log(
    t, counts, counts_per_rev, jerk_psd=None, omega_var0=1e2, acc_var0=1e6, phi_offset=0.0
) -> KalmanEstimate:
    """Rauch-Tung-Striebel smoothed estimates (offline): :func:`rts`, filterpy's
    ``rts_smoother`` compiled.

    filterpy 2's ``rts_smoother(Xs, Ps, Fs, Qs)`` uses ``Fs[k]``, ``Qs[k]`` as the step from
    sample ``k`` to ``k+1``; that is how they are passed (the indexing is checked in the
    tests against an independent RTS and an exact batch least-squares solution).
    """
    est, (xs, Ps, Fs, Qs), ll = _forward(
        t, counts, counts_per_rev, jerk_psd, omega_var0, acc_var0, phi_offset
    )
    x, P = rts(xs, Ps, Fs, Qs)
    return KalmanEstimate(
        est.t,
        x[:, 0].copy(),
        x[:, 1].copy(),
        x[:, 2].copy(),
        P[:, 0, 0].copy(),
        P[:, 1, 1].copy(),
        P[:, 2, 2].copy(),
        est.jerk_psd,
        True,
        est.log_likelihood,
        est.z,
    )
