"""Backstepping tracking controller of the paper (eqs. 11-21), discrete time, finite form.

With ``x1 = phi``, ``x2 = omega``, the reference ``(phi_d, omega_d, domega_d)`` of a
:class:`~controllers.trajectory.Trajectory` and the typo fixes of the reading notes
(``x_d1 = phi_d``, ``x_d2 = omega_d``)::

    e1 = phi - phi_d,   z2 = omega - omega_d + k1 e1,   V2 = e1^2/2 + kappa z2^2/2
    u  = (-e1/kappa + domega_d - k1 (omega - omega_d) - f(x) - k2 z2) / K(x)

where ``domega/dt = f(x) + K(x) u`` is the plant written on the finite form of
:func:`dsd_fmu.dynamics.terms`: ``M(x) = J_M + J_G g^2``, ``K(x) = K_Mb / M(x)`` and
``f(x) = (A(x, u=0) - F(x) sign(omega)) / M(x)``.  Nothing here divides by ``K_D`` (infinite at
the extreme positions); ``g = 1/K_D`` is zero there and ``K(x) = K_Mb / J_M`` is finite.
In continuous time and without saturation this gives ``dV2/dt = -k1 e1^2 - kappa k2 z2^2``
(eq. 22).

The controller is four modules: the law and the model it predicts with
(:mod:`controllers.law`), the estimator of the plant's scales and load
(:mod:`controllers.adaptation`), the governor (:mod:`controllers.governor`, its stopping
look-ahead :mod:`controllers.stopping`), and this one, which holds their state and steps them
once per sample (:class:`Backstepping`).

What the discrete controller adds to the law, and why:

* **Position from the encoder, speed from a causal Kalman filter that knows the voltage**
  (:class:`controllers.speed_filter.InputKalman`: the adapted model's prediction under the
  held voltage plus a disturbance state the law does not see; no smoother): that is all a
  real rig measures.
* **One-sample computation delay**: the voltage computed from the counts read at ``t_k`` is
  applied on ``[t_{k+1}, t_{k+2})``; :meth:`Backstepping.step` returns the voltage for
  ``[t_k, t_{k+1})``, i.e. the one computed at the previous sample.  The loop is taken to run
  before the move starts with the drive at rest, so the voltage of the first sample is the
  law at the first reading (computed one sample earlier from the same counts).  With
  ``predict=True`` (default) the law is evaluated at the state predicted for the *middle* of
  the sample it will be held over, ``t_{k+1} + dt/2``, from the estimate and the voltage
  already committed for ``[t_k, t_{k+1})`` (model steps), against the reference there and its
  mean acceleration over that sample (:class:`ReferenceTable`): the delay is compensated
  instead of ignored, and a bang-bang switch between two samples is fed forward correctly.
* **Dry friction near zero speed**: ``sign(omega)`` is replaced by ``tanh(omega/omega_eps)``.
  The default ``omega_eps`` is the speed of two encoder counts per sample
  (``2 * 2 pi / counts_per_rev * sample_rate``, 1.57 rad/s nominal): below it the Kalman speed
  estimate is quantisation noise, and a hard sign would flip the friction compensation
  (about 0.13 V nominal) with that noise, i.e. chatter at rest.  ``omega_eps=0`` gives the
  exact sign (used by the continuous-time check of eq. 22).
  At rest the rest of the sign goes to the direction the error asks for, outside a deadband
  of half a count (:func:`friction_sign`), and the prediction holds the drive up to the
  model's stiction (:func:`_accel`): a drive stuck a few counts off the target breaks away.
* **Integral action at rest** (:func:`controllers.adaptation.rest_load_step`): once the
  reference rests, the estimator's load moves on by the tuning function of adaptive
  backstepping, ``dlam/dt = gamma_l kappa w_l z2``, outside the target's cell: a load the
  move's estimate missed (an angle-dependent weight, a step after the switch) or a stiction
  above the model's is integrated away, and ``V2 + (lam - lam_hat)^2 / (2 gamma_l)`` decreases
  as eq. 22's ``V2``.  ``gamma_l`` puts the integral's corner at ``k1``
  (:func:`~controllers.adaptation.rest_load_gain`).
* **Gains at rest under encoder noise**: where the readings scatter about the model's
  one-step prediction by more than :data:`REST_NOISE_COUNTS` (rms) once the reference rests,
  and the drive floats (no stiction to hold it), the gains drop to :data:`REST_GAIN` of the
  tracking gains: the noise reaches the voltage through the speed estimate times ``k1 + k2``.
* **Sampled gains** (:func:`sampled_gains`): gains too high for the sample rate (the law's
  loop gain on its own voltage above 0.5) are scaled down together.
* **Adapted model** (:mod:`controllers.adaptation`): the plant's inertia, motor-constant
  and friction scales and a constant link load by least squares on the double-integrated
  encoder angle while the reference moves; the law, its prediction, the governor and the
  stop guard use the adapted model and load (certainty equivalence).
* **Saturation** to ``+-u_supply``: the time-optimal reference uses ``u_max`` (10.8 V) and
  leaves the headroom up to the supply (12 V) to the feedback.  The law is clipped, not
  re-designed: it has no integrator, so nothing winds up; ``saturated`` flags the samples
  where the clip (or the stop guard) acted, and eq. 22 is only claimed where it did not.
  With the governor (default) the reference is slowed where the demand would exceed the
  supply, and a stopping look-ahead on the adapted model braking at :data:`BRAKE_FRACTION`
  of the supply caps the path speed (:func:`stop_rate`) and the voltage
  (:func:`stop_guard`) so that the reference and the drive can still stop at the target.

Examples
--------
>>> import numpy as np
>>> from dsd_fmu.params import nominal
>>> from controllers.trajectory import Trajectory
>>> p = nominal()
>>> t = np.linspace(0.0, 1.0, 11)
>>> ref = Trajectory(t, p.phi0 + 0 * t, 0 * t, 0 * t, 0 * t)
>>> c = Backstepping(p, ref)
>>> n0 = int(np.floor(p.phi0 * p.counts_per_rad))
>>> u = [c.step(k * 1e-3, n0) for k in range(3)]    # at rest on the reference
>>> max(abs(v) for v in u) < 0.01                 # only the half-count offset of the cell centre
True
"""

from __future__ import annotations

import math

import numba
import numpy as np

from dsd_fmu.dynamics import IDX, terms_nb

from .adaptation import (
    ADAPT_BOUNDS,
    ADAPT_PRIOR,
    ADAPT_STATE,
    N_ADAPT,
    adapt_step,
    load_reference,
    rest_load_gain,
    rest_load_step,
    reset_state,
)
from .governor import DEFAULT_RECOVERY, governed_law, table_at
from .law import (
    _predict,
    backstepping_law,
    default_omega_eps,
    default_rest_deadband,
    sampled_gains,
)
from .speed_filter import InputKalman
from .stopping import (
    BRAKE_FRACTION,
    GUARD_LAND_COUNTS,
    GUARD_SPEED,
    GUARD_TOL_COUNTS,
    _guard_states,
    stop_guard,
    stop_rate,
)

_K_M, _R_M = IDX["motor.k_m"], IDX["motor.R_M"]  # kernel slots (compiled in)

__all__ = [
    "Backstepping",
    "ReferenceTable",
    "KERNEL_OPTIONS",
    "KERNEL_STATE",
    "make_estimator",
    "CONTROL_JERK_PSD",
    "REST_NOISE_COUNTS",
    "REST_GAIN",
    "NOISE_TIME",
]


#: Encoder noise at rest: the residual of the readings against the model's one-step
#: prediction (rms over :data:`NOISE_TIME`) above this many counts is noise, which quantisation
#: and the model's error at the end of the move stay below (at most 3.4 counts in the
#: noiseless robustness cases of ``dsd validate``; 2 counts of noise give 4-8).
REST_NOISE_COUNTS = 3.7
#: Time constant of that rms (s).
NOISE_TIME = 0.02
#: Gains at rest under encoder noise, a fraction of the tracking gains: the noise reaches the
#: voltage through the speed estimate times ``k1 + k2``.
REST_GAIN = 0.7


@numba.njit(cache=True)
def rest_index(Rp, Ro, Ra):
    """The first half-sample index from which the reference rests to the table's end (its
    speed and mean acceleration zero): the load's integral action
    (:func:`~controllers.adaptation.rest_load_step`) acts only there."""
    j = Ro.shape[0]
    while j > 0 and Ro[j - 1] == 0.0 and Ra[j - 1] == 0.0:
        j -= 1
    return j


class ReferenceTable:
    """A trajectory sampled once on a half-sample grid, so ``step()`` only indexes arrays.

    ``Trajectory.at`` is vectorised numpy (tens of microseconds for one scalar); sampling it
    up front keeps the per-sample cost of the controller in the microsecond range.  Times off
    the half-sample grid fall back to ``Trajectory.at``.

    ``at(t)`` returns ``phi_d(t)``, ``omega_d(t)`` and the *central mean* acceleration
    ``(omega_d(t + dt/2) - omega_d(t - dt/2)) / dt``.  The controller evaluates its law at the
    middle of the sample the voltage is held over (ZOH), so this is the reference's mean
    acceleration over that sample: a bang-bang switch falls between samples, and the point
    value would feed the wrong sign forward for the whole sample that contains it (13 rad/s
    of speed error in one sample on the paper's regime-1 move).  Away from switches the
    midpoint rule makes the feed-forward consistent to O(dt^2).
    """

    def __init__(self, trajectory, dt, t0=0.0, extra=2.0):
        self.trajectory = trajectory
        self.dt, self.t0 = float(dt), float(t0)
        self.h = 0.5 * self.dt
        n = int(math.ceil((trajectory.t_final + extra - t0) / self.h)) + 2
        tj = t0 + self.h * np.arange(-1, n + 1)
        phi, om, _ = (np.asarray(a, float) for a in trajectory.at(tj))
        acc = (om[2:] - om[:-2]) / self.dt
        self.phi, self.omega, self.acc = phi[1:-1].tolist(), om[1:-1].tolist(), acc.tolist()
        self.arrays = (phi[1:-1].copy(), om[1:-1].copy(), acc.copy())  # for the kernel
        self.n = n
        self.j_end = rest_index(*self.arrays)
        # the half-sample index of the move's start (0 for a table from the move's start;
        # later for one that starts before it, as the records' replays do)
        self.j_start = max(0, int(round((float(trajectory.t[0]) - t0) / self.h)))

    def index(self, t):
        """Half-sample index of ``t`` if it is on the grid and inside the table, else -1."""
        x = (t - self.t0) / self.h
        j = int(round(x))
        return j if abs(x - j) < 1e-6 and 0 <= j < self.n else -1

    def at(self, t):
        x = (t - self.t0) / self.h
        j = int(round(x))
        if abs(x - j) < 1e-6 and 0 <= j < self.n:
            return self.phi[j], self.omega[j], self.acc[j]
        if j >= self.n:
            return self.phi[-1], self.omega[-1], self.acc[-1]
        tr = self.trajectory
        phi, om, _ = tr.at(t)
        acc = (tr.at(t + self.h)[1] - tr.at(t - self.h)[1]) / self.dt
        return float(phi), float(om), float(acc)


@numba.njit(cache=True)
def _reference_now(Rp, Ro, Ra, jn, lag, r, dt):
    """``(phi_r, omega_r)`` of the (governed) reference at half-sample index ``jn``."""
    if lag == 0.0 and r == 1.0:
        return Rp[jn], Ro[jn]
    pd_, od, _ = table_at(Rp, Ro, Ra, jn - lag / (0.5 * dt), 0.5 * dt)
    return pd_, r * od


#: The options the step kernel reads, one float64 record in this order
#: (``Backstepping.options``, built at construction; flags as 0 / 1).
KERNEL_OPTIONS = (
    *("kappa", "omega_eps", "dt", "u_supply", "recovery", "rest_deadband", "u_brake"),
    *("guard_tol", "guard_land", "j_end", "predict", "governor"),
)
_KAPPA, _EPS, _DT, _LIM, _RECOVERY, _E_REST, _U_BRAKE = range(7)
_GUARD_TOL, _GUARD_LAND, _J_END, _PREDICT, _GOVERN = range(7, 12)


@numba.njit(cache=True)
def _governed_or_idle(phi, om, j, lag, r, Rp, Ro, Ra, P, k1, k2, opts, r_stop):
    """The law at half-sample index ``j``: ``(u, clipped, r, lag)``, the ungoverned law on the
    table while the governor is idle and the demand fits, :func:`governed_law` otherwise."""
    lim, eps, e_rest = opts[_LIM], opts[_EPS], opts[_E_REST]
    if lag == 0.0 and r == 1.0:
        u, _, _ = backstepping_law(
            phi, om, Rp[j], Ro[j], Ra[j], P, k1, k2, opts[_KAPPA], eps, e_rest
        )
        if opts[_GOVERN] == 0.0 or (-lim <= u <= lim and r_stop >= 1.0):
            return u, u > lim or u < -lim, r, lag
    u, ok, r, lag = governed_law(
        phi, om, float(j), lag, r, Rp, Ro, Ra, P, k1, k2, opts[_KAPPA], eps, opts[_DT], lim,
        opts[_RECOVERY], e_rest, r_stop,
    )  # fmt: skip
    return u, not ok, r, lag


#: The step kernel's state, one float64 record in this order (``Backstepping.state``,
#: updated in place; the C controller's ``X(lag)``, ``X(path_speed)``, ``X(g_phi)``,
#: ``X(g_om)``): the governor's lag (s) and path speed (``0, 1``: idle, the ungoverned law
#: on the table) and the stop guard's prediction of this sample's start (NaN at first).
KERNEL_STATE = ("lag", "path_speed", "g_phi", "g_om")
_LAG, _PATH_SPEED, _G_PHI = range(3)


@numba.njit(cache=True)
def _step_kernel(phi, om, u_now, jn, jl, Rp, Ro, Ra, P, Pb, k1, k2, opts, state):
    """One sample of :meth:`Backstepping.step` on the grid: ``(u_next, clipped, u_unsat, e1,
    z2, V2)`` from the estimate, the voltage applied now, the reference indices of now
    (``jn``) and of the middle of the next sample (``jl``), the options ``opts``
    (:data:`KERNEL_OPTIONS`) and the state ``state`` (:data:`KERNEL_STATE`, updated)."""
    u, sat, u_unsat, e1, z2, V2, lag, r = _kernel(
        phi, om, u_now, jn, jl, Rp, Ro, Ra, P, Pb, k1, k2, opts, state[_LAG],
        state[_PATH_SPEED], state[_G_PHI:],
    )  # fmt: skip
    state[_LAG], state[_PATH_SPEED] = lag, r
    return u, sat, u_unsat, e1, z2, V2


@numba.njit(cache=True)
def _kernel(phi, om, u_now, jn, jl, Rp, Ro, Ra, P, Pb, k1, k2, opts, lag, r, G):
    """:func:`_step_kernel` on the state's parts: returns the governor's ``lag`` and ``r``
    too; ``G`` (the stop guard's prediction) updated in place."""
    dt, eps, lim, kappa = opts[_DT], opts[_EPS], opts[_LIM], opts[_KAPPA]
    pd_, od = _reference_now(Rp, Ro, Ra, jn, lag, r, dt)
    e1 = phi - pd_
    z2 = om - od + k1 * e1
    V2 = 0.5 * e1 * e1 + 0.5 * kappa * z2 * z2
    stick = 1.0 if opts[_E_REST] > 0.0 else 0.0
    j = jn
    ps, os_, p2, o2 = _guard_states(phi, om, u_now, dt, Pb, eps, G)
    if opts[_PREDICT] != 0.0:
        phi, om = _predict(phi, om, u_now, dt, u_now, 0.5 * dt, P, eps, stick)
        j = jl
    r_stop = 1.0
    if opts[_GOVERN] != 0.0:
        x = float(j) - lag / (0.5 * dt)
        r_stop = stop_rate(Rp, Ro, Ra, x, 0.5 * dt, Pb, eps, opts[_U_BRAKE], opts[_GUARD_TOL])
    u, sat, r, lag = _governed_or_idle(phi, om, j, lag, r, Rp, Ro, Ra, P, k1, k2, opts, r_stop)
    uc = lim if u > lim else (-lim if u < -lim else u)
    if opts[_GOVERN] == 0.0:
        return uc, sat, u, e1, z2, V2, lag, r
    # the stop guard, governed or idle: the voltage lowered where the drive could not stop
    ug, g = stop_guard(
        ps, os_, p2, o2, uc, Rp, Pb, eps, dt, lim, opts[_U_BRAKE], opts[_GUARD_TOL],
        GUARD_SPEED * eps, opts[_GUARD_LAND],
    )  # fmt: skip
    if g:
        return ug, True, u, e1, z2, V2, lag, r
    return uc, sat, u, e1, z2, V2, lag, r


#: White-jerk density of the PD law's Kalman filter (rad^2/s^5; the backstepping law's until
#: issue 19, now :class:`~controllers.speed_filter.InputKalman`).  Larger than the
#: logging default of :mod:`sysid.kalman`: at a bang-bang switch the acceleration jumps by
#: about 3e4 rad/s^2 within one sample and the speed estimate must follow within a few
#: samples.  Chosen by a sweep 1e7..1e11 on the paper's moves (closed-loop RMS error of phi
#: smallest at 1e9: 0.65 mrad against 2.3 mrad at 1e7, regime 1); see docs/control.md.
CONTROL_JERK_PSD = 1.0e9


def make_estimator(params, dt, jerk_psd=CONTROL_JERK_PSD):
    """The causal white-jerk encoder Kalman filter of :mod:`sysid.kalman` for this drive and
    rate (the PD law's; ``Backstepping(estimator=...)`` takes it too)."""
    from sysid.kalman import EncoderKalman

    return EncoderKalman(params.encoder.counts_per_rev, dt=dt, jerk_psd=jerk_psd)


class Backstepping:
    """Discrete-time backstepping tracking controller (one :meth:`step` per sample).

    Parameters
    ----------
    params : DriveParams
        The controller's model (nominal or identified) and its gains ``backstepping.k1, k2,
        kappa``, ``experiment.u_supply`` and ``experiment.sample_rate``.
    trajectory : Trajectory
        The reference (planner output).
    dt : float, optional
        Sample time (default ``1 / sample_rate``).
    omega_eps : float, optional
        Friction-sign smoothing width in rad/s (default :func:`default_omega_eps`; 0: exact sign).
    estimator : object, optional
        Anything with ``step(counts, dt) -> (phi_hat, omega_hat)``, or, with ``input_aware =
        True``, ``step(counts, dt, u)`` given the voltage held over the last sample (default
        :class:`~controllers.speed_filter.InputKalman` on the adapted model; the white-jerk
        filter of :mod:`sysid.kalman` is :func:`make_estimator`).
    predict : bool
        Compensate the one-sample delay by a one-step model prediction (default True).
    gains : (k1, k2, kappa), optional
        Override the gains of ``params``.
    governor : bool
        Slow the reference along its path when the demand would exceed the supply
        (:mod:`controllers.governor`; default True).  Idle, and the voltages bit-identical to
        ``governor=False``, as long as no demand exceeds ``u_supply``.
    recovery : float
        Fastest return of the governor's path speed to 1 (1/s, default
        :data:`controllers.governor.DEFAULT_RECOVERY`).
    rest_deadband : float, optional
        Half-width (rad) of the deadband of the stiction compensation at rest (default half
        a count, :func:`default_rest_deadband`; 0: off).
    adapt : bool
        Estimate the plant's scales and use the adapted model (:func:`adapt_step`; default
        True); ``adapt_prior`` (weights of the torque/back-EMF and friction factors and of
        the load per V of holding voltage) overrides
        :data:`controllers.adaptation.ADAPT_PRIOR`; ``adapt_brake`` (V, default ``u_supply``;
        0: the prior's reading alone) is the braking voltage at which the estimator's two
        readings of what the model misses are compared (the weaker braking is kept:
        :func:`~controllers.adaptation._least_favourable`).
    rest_load_gain : float, optional
        ``gamma_l`` of the load's integral action at rest
        (:func:`~controllers.adaptation.rest_load_step`; default
        :func:`~controllers.adaptation.rest_load_gain`, the corner at ``k1``; 0: off; only
        with ``adapt``).
    rest_noise, rest_gain, noise_time : float, optional
        The gains at rest under encoder noise: threshold (rad) of the readings' rms residual
        against the model's one-step prediction, the gains' factor, the rms's time constant
        (s) (defaults :data:`REST_NOISE_COUNTS` counts, :data:`REST_GAIN`,
        :data:`NOISE_TIME`; ``rest_gain = 1``: off).
    u_brake : float, optional
        Braking voltage of the stopping look-ahead (default :data:`BRAKE_FRACTION` of
        ``u_supply``; 0: off); ``guard_tol``, ``guard_land`` (rad) override
        :data:`GUARD_TOL_COUNTS`, :data:`GUARD_LAND_COUNTS`.

    The gains used are ``sampled_gains`` of the given ones (``gains_given``): scaled down
    only where the sample rate is too low for them.

    Attributes after each step: ``u`` (voltage applied on this sample), ``saturated`` (whether
    ``u`` was clipped), ``u_next`` (computed for the next sample), ``u_unsat`` (``u_next``
    before the clip), ``phi_hat``, ``omega_hat``, ``e1``, ``z2``,
    ``V2`` (all at the current sample, against the governed reference); the governor's
    ``lag`` (s of the plan given up so far: the move ends that much later) and path speed
    ``r`` after the computation of ``u_next`` (both in ``state``, the step kernel's record
    :data:`KERNEL_STATE`); ``adapt_state`` (the estimator's state,
    :data:`controllers.adaptation.ADAPT_STATE`: ``alpha, beta, gamma, lam`` last) and ``P``
    (the adapted model's packed parameters and load; ``P0`` the given model's); ``noise_var``
    (the readings' mean square residual, rad^2) and ``noisy`` (the rest gains in use).
    """

    name = "backstepping"

    def __init__(
        self,
        params,
        trajectory,
        *,
        dt=None,
        omega_eps=None,
        estimator=None,
        predict=True,
        gains=None,
        t0=0.0,
        governor=True,
        recovery=DEFAULT_RECOVERY,
        rest_deadband=None,
        u_brake=None,
        adapt=True,
        adapt_prior=None,
        adapt_brake=None,
        guard_tol=None,
        guard_land=None,
        rest_load_gain=None,
        rest_noise=None,
        rest_gain=None,
        noise_time=None,
    ):
        self.params = params
        self.dt = float(dt if dt is not None else 1.0 / params.experiment.sample_rate)
        self._set_gains(params, gains)
        self.omega_eps = float(default_omega_eps(params) if omega_eps is None else omega_eps)
        self._set_rest(params, rest_deadband, rest_noise, rest_gain, noise_time)
        self.u_supply = float(params.experiment.u_supply)
        self.P = np.append(params.vector(), 0.0)  # and the load (adaptation.LOAD)
        self._q = 2.0 * math.pi / params.encoder.counts_per_rev
        self.P0 = self.P.copy()  # the model as given: the estimator's regressors
        self.Pb = self.P  # the adapted model, updated in place
        self._set_adaptation(adapt, adapt_prior, rest_load_gain, adapt_brake)
        self.u_brake = float(BRAKE_FRACTION * self.u_supply if u_brake is None else u_brake)
        self.guard_tol = float(GUARD_TOL_COUNTS * self._q if guard_tol is None else guard_tol)
        self.guard_land = float(GUARD_LAND_COUNTS * self._q if guard_land is None else guard_land)
        self.trajectory = trajectory
        self.ref = ReferenceTable(trajectory, self.dt, t0)
        rp = self.ref.arrays[0]
        self._sgn = 1.0 if rp[-1] >= rp[0] else -1.0  # the move's direction (stop_rate's)
        self._target = float(rp[-1])
        if estimator is None:  # the input-aware filter on the adapted model (shared array)
            q = params.encoder.counts_per_rev
            estimator = InputKalman(q, self.P, self.omega_eps, self.dt)
        self.estimator = estimator
        self._input_aware = bool(getattr(estimator, "input_aware", False))
        self.predict = bool(predict)
        self.governor = bool(governor)
        self.recovery = float(recovery)
        if not self.recovery > 0:
            raise ValueError(f"recovery must be > 0 1/s, got {recovery!r}")
        if not self.governor:
            self.name = "backstepping_clip"
        self.options = np.array([float(self._option(k)) for k in KERNEL_OPTIONS])

        self.reset()

    def _option(self, name):
        """The value of one of :data:`KERNEL_OPTIONS`."""
        return self.ref.j_end if name == "j_end" else getattr(self, name)

    def _set_gains(self, params, gains):
        """``k1, k2, kappa``: the given ones (``gains_given``), ``k1, k2`` scaled down where the
        sample rate cannot carry them (:func:`~controllers.law.sampled_gains`)."""
        g = params.backstepping
        self.k1, self.k2, self.kappa = gains if gains is not None else (g.k1, g.k2, g.kappa)
        if min(self.k1, self.k2, self.kappa) <= 0:
            raise ValueError(f"backstepping gains must be > 0, got {self.k1, self.k2, self.kappa}")
        self.gains_given = (self.k1, self.k2, self.kappa)
        self.k1, self.k2 = sampled_gains(self.k1, self.k2, self.kappa, self.dt)

    def _set_rest(self, params, deadband, noise, gain, noise_time):
        """The options at rest: the stiction compensation's deadband, the rest gains under
        encoder noise."""
        self.rest_deadband = float(default_rest_deadband(params) if deadband is None else deadband)
        q = 2.0 * math.pi / params.encoder.counts_per_rev
        self.rest_noise = float(REST_NOISE_COUNTS * q if noise is None else noise)
        self.rest_gain = float(REST_GAIN if gain is None else gain)
        self.noise_time = float(NOISE_TIME if noise_time is None else noise_time)
        if not (self.rest_gain > 0.0 and self.noise_time > 0.0):
            raise ValueError(f"rest_gain, noise_time must be > 0, got {gain!r}, {noise_time!r}")
        self._noise_a = min(1.0, self.dt / self.noise_time)

    def _set_adaptation(self, adapt, prior, gain, brake):
        """The estimator's options: on or off, its prior weights (the load's given per V of
        holding voltage, kept per (N m)^2), the load's bound (what the supply holds), the
        voltage its two readings brake at and its gain at rest."""
        self.adapt = bool(adapt)
        self.adapt_brake = float(self.u_supply if brake is None else brake)
        if not self.adapt_brake >= 0.0:
            raise ValueError(f"adapt_brake must be >= 0, got {brake!r}")
        pk, pf, pl = tuple(ADAPT_PRIOR if prior is None else prior)
        self.load_ref = load_reference(self.P0)  # N m that 1 V holds
        lr2 = self.load_ref * self.load_ref
        # the two readings (adaptation._least_favourable): as given, and the torque's and the
        # load's weights swapped (the load's per V of holding voltage, the torque's per unit)
        self.adapt_prior = np.array([pk, pf, pl / lr2, pl, pf, pk / lr2])
        self.load_max = self.u_supply * self.load_ref
        self.offset_max = 0.5 * self._q  # the start angle is in its first cell
        if gain is None:
            gain = rest_load_gain(self.P0, self.k1, self.k2, self.kappa)
        self.rest_load_gain = float(gain)
        if not self.rest_load_gain >= 0.0:
            raise ValueError(f"rest_load_gain must be >= 0, got {gain!r}")

    def reset(self):
        self.u = 0.0  # voltage on [t_k, t_k+1): computed at k-1
        self.u_next = 0.0
        self.u_unsat = 0.0
        self.saturated = self._sat_next = False
        self.phi_hat = self.omega_hat = math.nan
        self.e1 = self.z2 = self.V2 = math.nan
        self.state = np.array([0.0, 1.0, math.nan, math.nan])  # KERNEL_STATE
        self.noise_var = 0.0  # mean square residual of the readings (NOISE_TIME)
        self.noisy = False  # encoder noise detected at rest: the rest gains
        self._t_last = None
        self.P[:] = self.P0
        self._G = self.state[_G_PHI:]  # a view: the stop guard's part of the state
        self.adapt_state = np.zeros(N_ADAPT)
        reset_state(self.adapt_state)

    @property
    def lag(self) -> float:
        """The time of the plan the governor has given up (s)."""
        return float(self.state[_LAG])

    @lag.setter
    def lag(self, value):
        self.state[_LAG] = value

    @property
    def r(self) -> float:
        """The governor's path speed (1: the plan's pace)."""
        return float(self.state[_PATH_SPEED])

    @r.setter
    def r(self, value):
        self.state[_PATH_SPEED] = value

    @property
    def governed(self) -> bool:
        """Whether the governor has slowed the reference (it never returns to the plan's
        time axis: the lag is lost time)."""
        return not (self.lag == 0.0 and self.r == 1.0)

    def step(self, t, counts):
        """Read the encoder at ``t``; return the voltage applied on ``[t, t + dt)``."""
        first = self._t_last is None
        dt = self.dt if first else t - self._t_last
        if abs(dt - self.dt) <= 1e-9 * self.dt:
            dt = self.dt  # rounding of t: keep the filter's F and Q (rebuilt on a change)
        self._t_last = t
        om_prev, phi_prev = self.omega_hat, self.phi_hat
        if self._input_aware:  # the voltage held over the sample that just ended
            phi, om = self.estimator.step(counts, dt, self.u)
        else:
            phi, om = self.estimator.step(counts, dt)
        phi, om = float(phi), float(om)
        self.phi_hat, self.omega_hat = phi, om
        z = (counts + 0.5) * self._q
        h = 0.5 * self.dt
        jx = self.ref.index(t)
        x_now = float(jx) if jx >= 0 else (t - self.ref.t0) / h  # half-sample index of now
        at_rest = x_now - self.lag / h >= self.ref.j_end  # the (governed) reference rests
        self._estimate(first or x_now <= self.ref.j_start, at_rest, phi_prev, om_prev, om, z, dt)
        k1, k2 = self._rest_gains(at_rest, phi, z)
        if first:
            self.u, self.saturated = self._first_voltage(phi, om, t)
        else:  # computed last sample, applied now
            self.u, self.saturated = self.u_next, self._sat_next
        jn = self.ref.index(t)
        if jn >= 0 and jn + 3 < self.ref.n:  # on the grid: one compiled call
            self._step_on_grid(phi, om, jn, k1, k2)
        else:
            self._step_off_grid(t, phi, om, k1, k2)
        return self.u

    def _estimate(self, before_move, at_rest, phi_prev, om_prev, om, z, dt):
        """The estimator on this reading: its start angle until the move starts, one more
        sample of :func:`~controllers.adaptation.adapt_step` while the reference moves, of
        :func:`~controllers.adaptation.rest_load_step` once it rests."""
        if before_move:  # the regression starts with the move, the drive at rest
            self.adapt_state[ADAPT_STATE.index("phi0")] = z
        elif self.adapt and at_rest:
            rest_load_step(
                self.adapt_state, self.P0, self.P, self.phi_hat, om, self.phi_hat - self._target,
                self.k1, self.kappa, self.rest_load_gain, dt, self.rest_deadband, self.load_max,
            )  # fmt: skip
        elif self.adapt:
            adapt_step(
                self.adapt_state,
                self.P0,
                self.P,
                phi_prev,
                self.phi_hat,
                om_prev,
                om,
                self.u,
                z,
                dt,
                self._sgn,
                self.adapt_prior,
                ADAPT_BOUNDS[0],
                ADAPT_BOUNDS[1],
                self.load_max,
                self.offset_max,
                self.adapt_brake,
            )

    def _rest_gains(self, at_rest, phi, z):
        """``(k1, k2)`` for this sample: the tracking gains, or :data:`REST_GAIN` of them at
        rest under encoder noise (the readings against the model's prediction of this sample
        from the last estimate, :func:`~controllers.stopping._guard_states`, above
        ``rest_noise`` rms)."""
        if not at_rest:
            self.noisy = False
        elif not self.noisy and math.sqrt(self.noise_var) > self.rest_noise:
            # only where the drive floats: its dry friction below what the linear feedback
            # asks for one count (where stiction holds it, noise below it moves nothing)
            M, _, F = terms_nb(phi, 0.0, 0.0, 0.0, self.P)
            k_lin = 1.0 / self.kappa + self.k1 * self.k2
            self.noisy = not F > 2.0 * self.rest_deadband * k_lin * M
        g0 = self._G[0]
        if g0 == g0:
            res = z - g0
            self.noise_var += (res * res - self.noise_var) * self._noise_a
        g = self.rest_gain if self.noisy else 1.0
        self._ke = (self.k1 * g, self.k2 * g)
        return self._ke

    def _first_voltage(self, phi, om, t):
        """The voltage of the first sample, ``(u, clipped)``.  The loop runs before the move
        starts, with the drive at rest: the voltage for ``[t0, t0 + dt)`` was computed at ``t0
        - dt`` from the same reading (nothing moved).  It is evaluated at the middle of its
        sample, which depends on the voltage itself: a few fixed-point passes."""
        h = 0.5 * self.dt if self.predict else 0.0
        u, sat = 0.0, False
        for _ in range(3 if self.predict else 1):
            pm, om_m = _predict(phi, om, 0.0, 0.0, u, h, self.P, self.omega_eps, self._stick())
            u, sat = self._law(pm, om_m, t + h)
        return u, sat

    def _step_on_grid(self, phi, om, jn, k1, k2):
        """The voltage of the next sample on the reference grid: one :func:`_step_kernel`."""
        ref = self.ref
        (
            self.u_next,
            self._sat_next,
            self.u_unsat,
            self.e1,
            self.z2,
            self.V2,
        ) = _step_kernel(
            phi, om, self.u, jn, jn + 3, *ref.arrays, self.P, self.Pb, k1, k2, self.options,
            self.state,
        )  # fmt: skip

    def _step_off_grid(self, t, phi, om, k1, k2):
        """The voltage of the next sample off the grid or past the table: the reference
        through ``ReferenceTable.at`` while the governor is idle, the table at a fractional
        index once it is not; the same steps as :func:`_step_kernel`."""
        ref, h = self.ref, 0.5 * self.dt
        pd_, od = self._governed_now(t) if self.governed else ref.at(t)[:2]
        e1 = phi - pd_
        z2 = om - od + k1 * e1
        self.e1, self.z2 = e1, z2
        self.V2 = 0.5 * e1 * e1 + 0.5 * self.kappa * z2 * z2
        P, eps = self.P, self.omega_eps
        guard = _guard_states(phi, om, self.u, self.dt, P, eps, self._G)
        t_eval = t
        if self.predict:
            # state at the middle of the next sample: one sample under the voltage already
            # committed, half a sample under the same voltage (the one being computed is not
            # known yet; it differs by the change of the law over one sample)
            phi, om = _predict(phi, om, self.u, self.dt, self.u, h, P, eps, self._stick())
            t_eval = t + self.dt + h
        x = (t_eval - ref.t0) / h
        if abs(x - round(x)) < 1e-6:  # on the grid to rounding (as ReferenceTable.index)
            x = float(round(x))
        r_stop = 1.0
        if self.governor:
            r_stop = stop_rate(
                *ref.arrays, x - self.lag / h, h, P, eps, self.u_brake, self.guard_tol
            )
        if not self.governed:
            self.u_next, self._sat_next = self._law(phi, om, t_eval)
            if not self.governor:
                return
            if not self._sat_next and r_stop >= 1.0:
                self._guard(*guard)
                return
        self._governed_voltage(phi, om, x, k1, k2, r_stop)
        self._guard(*guard)

    def _governed_voltage(self, phi, om, x, k1, k2, r_stop):
        """``u_next`` of the governed law at the half-sample index ``x`` (off the grid)."""
        lim = self.u_supply
        u, ok, self.r, self.lag = governed_law(
            phi, om, x, self.lag, self.r, *self.ref.arrays, self.P, k1, k2, self.kappa,
            self.omega_eps, self.dt, lim, self.recovery, self.rest_deadband, r_stop,
        )  # fmt: skip
        self.u_unsat = u
        self.u_next, self._sat_next = (lim if u > lim else (-lim if u < -lim else u)), not ok

    def _guard(self, ps, os_, p2, o2):
        """:func:`stop_guard` on ``u_next`` (the off-grid path)."""
        ug, g = stop_guard(
            ps,
            os_,
            p2,
            o2,
            self.u_next,
            self.ref.arrays[0],
            self.P,
            self.omega_eps,
            self.dt,
            self.u_supply,
            self.u_brake,
            self.guard_tol,
            GUARD_SPEED * self.omega_eps,
            self.guard_land,
        )
        if g:
            self.u_next, self._sat_next = ug, True

    def _stick(self):
        """The prediction's stiction factor (:func:`_accel`): 1 (the model's stiction), 0
        without the compensation at rest."""
        return 1.0 if self.rest_deadband > 0.0 else 0.0

    def _governed_now(self, t):
        """``(phi_r, omega_r)`` of the governed reference at ``t`` (off the grid)."""
        ref = self.ref
        h = 0.5 * self.dt
        pd_, od, _ = table_at(*ref.arrays, (t - ref.t0) / h - self.lag / h, h)
        return pd_, self.r * od

    def _law(self, phi, om, t):
        """Saturated eq. (21) at ``(phi, om)`` against the reference at ``t``; (u, clipped)."""
        pd_, od, dd = self.ref.at(t)
        u, _, _ = backstepping_law(
            phi,
            om,
            pd_,
            od,
            dd,
            self.P,
            self._ke[0],
            self._ke[1],
            self.kappa,
            self.omega_eps,
            self.rest_deadband,
        )
        self.u_unsat = u
        lim = self.u_supply
        return (lim if u > lim else (-lim if u < -lim else u)), (u > lim or u < -lim)
