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

What the discrete controller adds to the law, and why:

* **Position from the encoder, speed from a causal Kalman filter**
  (:class:`sysid.kalman.EncoderKalman`, no smoother): that is all a real rig measures.
* **One-sample computation delay**: the voltage computed from the counts read at ``t_k`` is
  applied on ``[t_{k+1}, t_{k+2})``; :meth:`Backstepping.step` returns the voltage for
  ``[t_k, t_{k+1})``, i.e. the one computed at the previous sample.  With ``predict=True``
  (default) the law is evaluated at the state predicted for ``t_{k+1}`` from the estimate and
  the voltage already committed for ``[t_k, t_{k+1})`` (one model step), against the
  reference at ``t_{k+1}``: the delay is compensated instead of ignored.
* **Dry friction near zero speed**: ``sign(omega)`` is replaced by ``tanh(omega/omega_eps)``.
  The default ``omega_eps`` is the speed of two encoder counts per sample
  (``2 * 2 pi / counts_per_rev * sample_rate``, 1.57 rad/s nominal): below it the Kalman speed
  estimate is quantisation noise, and a hard sign would flip the friction compensation
  (about 0.13 V nominal) with that noise, i.e. chatter at rest.  ``omega_eps=0`` gives the
  exact sign (used by the continuous-time check of eq. 22).
* **Saturation** to ``+-u_supply``: the time-optimal reference uses ``u_max`` (10.8 V) and
  leaves the headroom up to the supply (12 V) to the feedback.  The law is clipped, not
  re-designed: it has no integrator, so nothing winds up; ``saturated`` flags the samples
  where the clip acted, and eq. 22 is only claimed where it did not.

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
>>> [c.step(k * 1e-3, n0) for k in range(2)][0]    # nothing computed yet at k = 0
0.0
"""
from __future__ import annotations

import math

import numba
import numpy as np

from dsd_fmu.dynamics import terms_nb

__all__ = ["Backstepping", "backstepping_law", "default_omega_eps", "make_estimator",
           "ReferenceTable"]


def default_omega_eps(params) -> float:
    """Speed of two encoder counts per sample (rad/s): the friction-sign smoothing width."""
    return 2.0 * 2.0 * math.pi / params.encoder.counts_per_rev * params.experiment.sample_rate


@numba.njit(cache=True)
def backstepping_law(phi, om, phi_d, om_d, dom_d, P, k1, k2, kappa, omega_eps):
    """Unsaturated voltage of eq. (21) in the finite form, plus ``(e1, z2)``.

    ``omega_eps <= 0`` uses the exact ``sign(omega)``; otherwise ``tanh(omega/omega_eps)``.
    """
    M, A0, F = terms_nb(phi, om, 0.0, 0.0, P)
    if omega_eps > 0.0:
        s = math.tanh(om / omega_eps)
    else:
        s = 1.0 if om > 0.0 else (-1.0 if om < 0.0 else 0.0)
    f = (A0 - F * s) / M
    K = (P[4] / P[6]) / M                      # K_Mb / M(x)
    e1 = phi - phi_d
    z2 = om - om_d + k1 * e1
    u = (-e1 / kappa + dom_d - k1 * (om - om_d) - f - k2 * z2) / K
    return u, e1, z2


@numba.njit(cache=True)
def _predict(phi, om, u, P, h, eps):
    """State one sample ahead under voltage ``u`` (one RK2 step of the model, smooth sign)."""
    eps = eps if eps > 0.0 else 1e-9
    M, A, F = terms_nb(phi, om, u, 0.0, P)
    a1 = (A - F * math.tanh(om / eps)) / M
    pm, omm = phi + 0.5 * h * om, om + 0.5 * h * a1
    M, A, F = terms_nb(pm, omm, u, 0.0, P)
    a2 = (A - F * math.tanh(omm / eps)) / M
    return phi + h * omm, om + h * a2


class ReferenceTable:
    """A trajectory sampled once on the controller's grid, so ``step()`` only indexes arrays.

    ``Trajectory.at`` is vectorised numpy (tens of microseconds for one scalar); sampling it
    up front keeps the per-sample cost of the controller in the microsecond range.  Times off
    the grid fall back to ``Trajectory.at``.
    """

    def __init__(self, trajectory, dt, t0=0.0, extra=2.0):
        self.trajectory = trajectory
        self.dt, self.t0 = float(dt), float(t0)
        n = int(math.ceil((trajectory.t_final + extra - t0) / dt)) + 2
        tk = t0 + dt * np.arange(n)
        phi, om, dom = trajectory.at(tk)
        self.phi, self.omega, self.domega = (np.asarray(a, float).tolist() for a in (phi, om, dom))
        self.n = n

    def at(self, t):
        x = (t - self.t0) / self.dt
        k = int(round(x))
        if abs(x - k) < 1e-6 and 0 <= k < self.n:
            return self.phi[k], self.omega[k], self.domega[k]
        if k >= self.n:
            return self.phi[-1], self.omega[-1], self.domega[-1]
        phi, om, dom = self.trajectory.at(t)
        return float(phi), float(om), float(dom)


def make_estimator(params, dt):
    """The causal encoder Kalman filter of :mod:`sysid.kalman` for this drive and rate."""
    from sysid.kalman import EncoderKalman
    return EncoderKalman(params.encoder.counts_per_rev, dt=dt)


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
        Anything with ``step(counts, dt) -> (phi_hat, omega_hat)`` (default
        :func:`make_estimator`, the causal Kalman filter).
    predict : bool
        Compensate the one-sample delay by a one-step model prediction (default True).
    gains : (k1, k2, kappa), optional
        Override the gains of ``params``.

    Attributes after each step: ``u`` (voltage applied on this sample), ``u_next`` (computed
    for the next one), ``u_unsat``, ``saturated``, ``phi_hat``, ``omega_hat``, ``e1``, ``z2``,
    ``V2`` (all at the current sample).
    """

    name = "backstepping"

    def __init__(self, params, trajectory, *, dt=None, omega_eps=None, estimator=None,
                 predict=True, gains=None, t0=0.0):
        self.params = params
        self.dt = float(dt if dt is not None else 1.0 / params.experiment.sample_rate)
        g = params.backstepping
        self.k1, self.k2, self.kappa = gains if gains is not None else (g.k1, g.k2, g.kappa)
        if min(self.k1, self.k2, self.kappa) <= 0:
            raise ValueError(f"backstepping gains must be > 0, got {self.k1, self.k2, self.kappa}")
        self.omega_eps = float(default_omega_eps(params) if omega_eps is None else omega_eps)
        self.u_supply = float(params.experiment.u_supply)
        self.P = params.vector()
        self.trajectory = trajectory
        self.ref = ReferenceTable(trajectory, self.dt, t0)
        self.estimator = estimator if estimator is not None else make_estimator(params, self.dt)
        self.predict = bool(predict)
        self.reset()

    def reset(self):
        self.u = 0.0            # voltage on [t_k, t_k+1): computed at k-1
        self.u_next = 0.0
        self.u_unsat = 0.0
        self.saturated = False
        self.phi_hat = self.omega_hat = math.nan
        self.e1 = self.z2 = self.V2 = math.nan
        self._t_last = None

    def step(self, t, counts):
        """Read the encoder at ``t``; return the voltage applied on ``[t, t + dt)``."""
        dt = self.dt if self._t_last is None else t - self._t_last
        self._t_last = t
        phi, om = self.estimator.step(counts, dt)
        phi, om = float(phi), float(om)
        self.phi_hat, self.omega_hat = phi, om
        self.u = self.u_next                       # computed last sample, applied now
        pd_, od, dd = self.ref.at(t)
        e1 = phi - pd_
        z2 = om - od + self.k1 * e1
        self.e1, self.z2 = e1, z2
        self.V2 = 0.5 * e1 * e1 + 0.5 * self.kappa * z2 * z2
        if self.predict:
            phi, om = _predict(phi, om, self.u, self.P, self.dt, self.omega_eps)
            pd_, od, dd = self.ref.at(t + self.dt)
        u, _, _ = backstepping_law(phi, om, pd_, od, dd, self.P, self.k1, self.k2, self.kappa,
                                   self.omega_eps)
        self.u_unsat = u
        lim = self.u_supply
        self.saturated = u > lim or u < -lim
        self.u_next = lim if u > lim else (-lim if u < -lim else u)
        return self.u
