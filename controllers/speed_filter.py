"""The controller's speed estimate: a Kalman filter that knows the voltage it applied.

State ``x = [phi, omega, d]``: the rotor angle, its speed and ``d`` (rad/s^2), the part of the
acceleration the controller's model misses (a load, a friction or inertia error).  Over one
sample of length ``dt`` held at the voltage ``u``::

    (phi, omega) <- the model's RK2 step under u (controllers.law._predict, the adapted
                    model the law uses, the friction sign smoothed over omega_eps)
    phi   += d dt^2 / 2,   omega += d dt,   d <- d
    P     <- F P F' + Q,   F = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]],
                           Q = diag(0, q_omega dt, q_dist dt)

then the update with the encoder's cell centre ``(c + 1/2) q`` through
:func:`sysid.kalman.correct`, the encoder filter's own.  ``R`` is what the readings scatter
by: the quantisation's ``q^2 / 12`` at least, and the noise the readings show
(:func:`noise_step`): the mean square of their third difference over the last
:data:`NOISE_SAMPLES` samples, over 20 (a white noise's third difference has 20 times its
variance; a motion with a constant acceleration has none), each square held to at most
:data:`NOISE_CLIP`^2 times the mean so that a bang-bang switch (an acceleration step) moves it
by a bounded amount.  Why: told ``R = q^2/12`` under a noise of counts the filter follows each
reading, and the law pushes a resting drive by the noise (docs/control.md).

Why a model inside the filter: the white-jerk filter of :mod:`sysid.kalman` knows nothing of
the input, so at a bang-bang switch (the acceleration jumps by the full braking torque within
one sample) it must be fast to follow and is then noisy at rest; on a 100 Hz drive under
encoder noise its speed error during braking (0.6 rad/s sd at one count) is what made the
drive overshoot.  Here the switch is in the prediction and the filter can smooth hard.  ``d``
stays inside the filter: the law gets ``(phi, omega)`` only (fed to the law, a lumped
disturbance learned under +u is wrong under -u; docs/control.md).

What the linearisation costs: ``F`` leaves out the model's own ``d(accel)/d(phi, omega)``
(viscous and back-EMF damping, the crank's varying ratio), so ``P`` is that of a double
integrator: the gain is a little too large where the damping is strong (about
``b dt / J`` per sample, under 1 % on the drives here).

``controllers/fmu/model.c`` (``kalmanInput``) repeats the recursion in the same arithmetic
order (tested to 1e-9 V in the voltage, tests/test_controller_fmu.py).

Examples
--------
>>> import numpy as np
>>> from dsd_fmu.params import nominal
>>> p = nominal()
>>> model = np.append(p.vector(), 0.0)              # the controller's packed model and load
>>> kf = InputKalman(p.encoder.counts_per_rev, model, omega_eps=1.57, dt=1e-3)
>>> phi, om = kf.step(1000, u=0.0)                  # the first reading sets the angle
>>> round(phi, 6), om
(0.785791, 0.0)
>>> phi, om = kf.step(1000, u=0.0)                  # at rest, nothing applied: nothing moves
>>> abs(om) < 1e-9, kf.x.shape, kf.P.shape
(True, (3, 1), (3, 3))
"""

from __future__ import annotations

import math

import numba
import numpy as np

from sysid.kalman import correct, count_step, transition

from .law import _predict

__all__ = [
    "InputKalman",
    "Q_OMEGA_SAMPLE",
    "OMEGA_WALK_COUNTS",
    "NOISE_SAMPLES",
    "NOISE_CLIP",
    "speed_density",
    "noise_step",
    "Q_DIST_SAMPLE",
    "dist_density",
    "OMEGA_VAR0",
    "DIST_VAR0",
    "input_step",
]

#: Variance of the speed's random walk per sample ((rad/s)^2), at most: what the model's
#: prediction of the speed misses over one sample that ``d`` does not carry (per sample, as
#: ``d``'s: the prediction misses once a sample).  1e2 rad^2/s^3 at the sample rig's 1 kHz, as
#: measured on the bench's plants (docs/control.md).
Q_OMEGA_SAMPLE = 0.1
#: ... and at most the speed that moves the angle this many counts in a sample
#: (:func:`speed_density`): the filter learns what its model misses from the readings, which
#: resolve a count a sample; a walk beyond that lets it follow their noise instead.  At 100 Hz
#: on the Inteco servo the fixed 1e2 rad^2/s^3 let the angle wander 6.5 counts a sample in the
#: filter's eyes: its angle was the noisy reading and the noise went to the law.  (On a coarse
#: encoder at a fast rate the counts bound is the looser one: 1000 counts at 1 kHz, 2.5 rad/s
#: a sample; held to it alone, that filter overshot 7 counts.)
OMEGA_WALK_COUNTS = 0.4
#: Samples of the readings' noise estimate (:func:`noise_step`): its mean square known to about
#: 20 % (``sqrt(2 / 50)``).
NOISE_SAMPLES = 50
#: Winsorisation of the noise estimate: a third difference counts for at most this many times
#: the estimate's rms (a Gaussian's 3 sigma: 0.3 % of its samples).
NOISE_CLIP = 3.0
#: Variance of the disturbance's random walk per sample ((rad/s^2)^2), at most: its density is
#: ``Q_DIST_SAMPLE / dt`` (:func:`dist_density`), and at most the walk that moves the angle
#: :data:`OMEGA_WALK_COUNTS` counts a sample, as the speed's.  Per sample, because what ``d``
#: follows is the adapted model's error, and the adaptation moves the model once per sample.
#: Measured on the bench's plants and the report's load step (docs/control.md): at 1e4
#: rad^2/s^5 on the 1 kHz rig (10 per sample) a load step mid-move overshot 32 counts, the
#: speed estimate 1 rad/s off at the switch; from 2e5 (200 per sample) it does not.  At 100 Hz
#: on the Inteco servo 300 a sample let the speed jump 1.1 counts a sample in the filter's
#: eyes, and under a count of noise the resting drive's speed estimate scattered by 1.6.
Q_DIST_SAMPLE = 300.0
#: Initial variances of speed ((rad/s)^2) and disturbance ((rad/s^2)^2): the drive at rest,
#: the disturbance unknown.
OMEGA_VAR0 = 1.0e-2
DIST_VAR0 = 1.0e2


@numba.njit(cache=True)
def noise_step(N, R, z, r0):
    """The readings' noise on reading ``z`` (rad; nan: none): ``N = [z_k-3, z_k-2, z_k-1, v,
    n]`` (the last three readings, the mean square third difference ``v``, readings seen ``n``)
    in place, then ``R[0, 0] = max(r0, v / 20)`` (``r0``: the quantisation's ``q^2/12``).  The mean is
    an exponential one over :data:`NOISE_SAMPLES` with each square held to :data:`NOISE_CLIP`^2
    ``v``; it starts at the quantisation's ``20 r0`` and never falls below ``20 r0 /
    NOISE_CLIP^2``, where the clip is the quantisation's (a drive resting for minutes reads
    zeros: fallen to nothing, the clip would shut out a noise that starts then; held at ``20
    r0`` itself, a resting drive's single cell changes would lift ``R`` off ``r0``)."""
    if z != z:
        return
    if N[4] >= 3.0:
        d3 = z - 3.0 * N[2] + 3.0 * N[1] - N[0]
        v = N[3]
        c = NOISE_CLIP * NOISE_CLIP * v
        v += ((d3 * d3 if d3 * d3 < c else c) - v) / NOISE_SAMPLES
        lo = 20.0 * r0 / (NOISE_CLIP * NOISE_CLIP)  # the clip never below the quantisation's
        N[3] = v if v > lo else lo
    else:
        N[3] = 20.0 * r0
        N[4] += 1.0
    N[0], N[1], N[2] = N[1], N[2], z
    R[0, 0] = max(r0, N[3] / 20.0)  # r0 itself, not (20 r0) / 20, where there is no noise


@numba.njit(cache=True)
def input_step(x, P, F, Q, R, z, K, u, dt, model, eps):
    """One predict/update of :class:`InputKalman` in place on ``x`` (3, 1) and ``P`` (3, 3):
    the mean advanced by the model under ``u`` over ``dt`` plus ``d``, the covariance and the
    update with ``z`` (rad; nan: none) by :func:`sysid.kalman.correct`."""
    phi, om = _predict(x[0, 0], x[1, 0], u, dt, 0.0, 0.0, model, eps)
    d = x[2, 0]
    xp = np.empty(3)
    xp[0] = phi + 0.5 * d * dt * dt
    xp[1] = om + d * dt
    xp[2] = d
    return correct(xp, x, P, F, Q, R, z, K)


def dist_density(dt, q):
    """The disturbance's random-walk density (rad^2/s^5) at the sample time ``dt`` and the
    encoder's count ``q`` (rad): the smaller of :data:`Q_DIST_SAMPLE` a sample and the walk
    that moves the angle :data:`OMEGA_WALK_COUNTS` counts a sample (``d dt^2``).

    >>> dist_density(1e-3, 2 * math.pi / 8000) == Q_DIST_SAMPLE / 1e-3   # the rig: per sample
    True
    >>> round(dist_density(1e-2, 2 * math.pi / 4096) * 1e-2, 1)           # 100 Hz, 4096 counts
    37.6
    """
    return min(Q_DIST_SAMPLE, (OMEGA_WALK_COUNTS * q / dt**2) ** 2) / dt


def speed_density(dt, q):
    """The speed's random-walk density (rad^2/s^3) at the sample time ``dt`` and the encoder's
    count ``q`` (rad): the smaller of :data:`Q_OMEGA_SAMPLE` a sample and the walk that moves
    the angle :data:`OMEGA_WALK_COUNTS` counts a sample."""
    return min(Q_OMEGA_SAMPLE / dt, (OMEGA_WALK_COUNTS * q) ** 2 / dt**3)


def process_noise(dt, q_omega, q_dist):
    """``Q = diag(0, q_omega dt, q_dist dt)``: random walks of the speed and the disturbance."""
    return np.diag([0.0, q_omega * dt, q_dist * dt])


class InputKalman:
    """The controller's causal speed filter on the model it controls with.

    One :meth:`step` per sample with the reading and the voltage held over the sample that
    just ended gives ``(phi_hat, omega_hat)``.  State as :class:`sysid.kalman.EncoderKalman`
    keeps it, plain arrays to inspect: ``x`` (3, 1) ``[phi, omega, d]``, ``P``, ``F``, ``Q``
    (3, 3), ``R`` (1, 1, the readings' variance as :func:`noise_step` measures it), ``noise``
    (its state), and after a step the gain ``K``, innovation ``y`` and its variance ``S``.

    Parameters
    ----------
    counts_per_rev : float
        Encoder counts per motor revolution.
    model : ndarray
        The controller's packed model and load (``Backstepping.P``): read at every step, so
        the controller's adaptation reaches the filter by updating it in place.
    omega_eps : float
        Friction-sign smoothing of the model (rad/s; 0: the exact sign).
    dt : float
        Nominal sample interval (s); ``step(..., dt=...)`` overrides it.
    q_omega, q_dist : float
        Random-walk densities of the speed and of the disturbance (:func:`speed_density`,
        :func:`dist_density` of ``dt`` and the count).
    """

    #: ``Backstepping.step`` passes it the voltage held over the last sample.
    input_aware = True

    def __init__(
        self, counts_per_rev, model, omega_eps, dt, q_omega=None, q_dist=None,
        omega_var0=OMEGA_VAR0, dist_var0=DIST_VAR0,
    ):  # fmt: skip
        ok = dt > 0 and counts_per_rev > 0
        if q_dist is None:
            q_dist = dist_density(dt, count_step(counts_per_rev)) if ok else math.nan
        if q_omega is None:
            q_omega = speed_density(dt, count_step(counts_per_rev)) if ok else math.nan
        if not (counts_per_rev > 0 and dt > 0 and q_omega >= 0 and q_dist >= 0):
            raise ValueError(
                f"counts_per_rev, dt must be > 0 and q_omega, q_dist >= 0, got "
                f"{counts_per_rev!r}, {dt!r}, {q_omega!r}, {q_dist!r}"
            )
        self.q = count_step(counts_per_rev)
        self.model = model
        self.omega_eps = float(omega_eps)
        self.q_omega, self.q_dist = float(q_omega), float(q_dist)
        self.x = np.zeros((3, 1))
        self.P = np.diag([self.q**2 / 12.0, float(omega_var0), float(dist_var0)])
        self.R = np.array([[self.q**2 / 12.0]])
        self.noise = np.zeros(5)  # noise_step's readings and mean square third difference
        self.K = np.zeros((3, 1))
        self.y = self.S = math.nan
        self._dt = None
        self._set_dt(float(dt))
        self._started = False

    def _set_dt(self, dt):
        if dt != self._dt:
            if not dt > 0:
                raise ValueError(f"dt must be > 0, got {dt}")
            self._dt = dt
            self.F, self.Q = transition(dt), process_noise(dt, self.q_omega, self.q_dist)

    def step(self, counts, dt=None, u=0.0):
        """Advance one sample with reading ``counts`` (None: a missed sample, predict only),
        the voltage ``u`` held over it; return ``(phi_hat, omega_hat)``.  The first reading
        only sets the angle (the drive at rest)."""
        if not self._started:
            if counts is None:
                raise ValueError("the first step needs a reading")
            self.x[:, 0] = ((float(counts) + 0.5) * self.q, 0.0, 0.0)
            noise_step(self.noise, self.R, self.x[0, 0], self.q * self.q / 12.0)
            self._started = True
            return float(self.x[0, 0]), float(self.x[1, 0])
        if dt is not None:
            self._set_dt(float(dt))
        z = math.nan if counts is None else (float(counts) + 0.5) * self.q
        noise_step(self.noise, self.R, z, self.q * self.q / 12.0)
        self.y, self.S = input_step(
            self.x, self.P, self.F, self.Q, self.R, z, self.K, float(u), self._dt, self.model,
            self.omega_eps,
        )  # fmt: skip
        return float(self.x[0, 0]), float(self.x[1, 0])

    @property
    def disturbance(self) -> float:
        """``d``: the acceleration the model misses (rad/s^2), as the filter sees it."""
        return float(self.x[2, 0])
