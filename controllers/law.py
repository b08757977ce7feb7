"""The backstepping law of the paper (eqs. 11-21) on the finite form, and the model it predicts with.

``domega/dt = f(x) + K(x) u`` with ``M(x) = J_M + J_G g^2``, ``K(x) = K_Mb / M(x)`` and ``f(x)
= (A(x, u=0) - F(x) sign(omega)) / M(x)`` of :func:`dsd_fmu.dynamics.terms_nb` (nothing
divides by ``K_D``, infinite at the extreme positions), on the controller's packed model
``P``: the drive's parameters and, one slot past them, the adapted link load
(:data:`controllers.adaptation.LOAD`, the model's ``m_ext``).  With ``e1 = phi - phi_d``,
``z2 = omega - omega_d + k1 e1`` and ``V2 = e1^2/2 + kappa z2^2/2``::

    u = (-e1/kappa + domega_d - k1 (omega - omega_d) - f(x) - k2 z2) / K(x)

gives ``dV2/dt = -k1 e1^2 - kappa k2 z2^2`` in continuous time without saturation (eq. 22).
What the sampled law adds (the friction sign near zero speed and at rest,
gains the sample rate can carry) is in :mod:`controllers.backstepping`'s module doc; the
functions are here, each the home of its equation, and the C controller
(``controllers/fmu/model.c``) repeats them in the same order of operations.

Examples
--------
>>> sampled_gains(50.0, 80.0, 1.0, 1e-3)        # 1 kHz: the loop carries them
(50.0, 80.0)
>>> [round(g, 1) for g in sampled_gains(50.0, 80.0, 1.0, 1e-2)]   # 100 Hz: scaled down
[12.1, 19.4]
"""

from __future__ import annotations

import math

import numba

from dsd_fmu.dynamics import IDX, terms_nb

from .adaptation import LOAD

__all__ = [
    "sampled_gains",
    "MAX_LOOP_GAIN",
    "default_omega_eps",
    "default_rest_deadband",
    "friction_sign",
    "backstepping_law",
]

_K_M, _R_M = IDX["motor.k_m"], IDX["motor.R_M"]  # kernel slots (compiled in)
#: Largest loop gain of the sampled law on its own voltage (:func:`sampled_gains`).
MAX_LOOP_GAIN = 0.5


def sampled_gains(k1, k2, kappa, dt, max_loop_gain=MAX_LOOP_GAIN):
    """``(k1, k2)`` scaled by one factor ``s <= 1`` so the sampled loop stays stable.

    The law is evaluated 1.5 samples ahead, at the state predicted under the voltage already
    committed: a change ``du`` of that voltage moves the predicted speed by ``K du (3 dt/2)``
    and the angle by ``K du (3 dt/2)^2 / 2``, so the next voltage changes by ``-m du`` with
    ``m = (k1 + k2) (3 dt/2) + (1/kappa + k1 k2) (3 dt/2)^2 / 2``.  With ``m > 1`` the loop
    diverges into a +-u_supply limit cycle at half the sample rate (the Inteco rig's
    k1 = 50, k2 = 80 /s at 100 Hz: m = 2.4).  Gains with ``m <= max_loop_gain`` are returned
    unchanged (the 1 kHz drive: m = 0.2); otherwise both are scaled until ``m =
    max_loop_gain``.  Costs the bandwidth above ``1/(3 dt)`` or so, which the sampled loop
    could not use anyway.
    """
    h = 1.5 * dt
    a = (k1 + k2) * h
    b = k1 * k2 * h * h / 2.0
    c = h * h / (2.0 * kappa)
    if a + b + c <= max_loop_gain:
        return float(k1), float(k2)
    if c >= max_loop_gain:
        raise ValueError(f"kappa = {kappa} is too small for the sample time {dt} s")
    sc = (-a + math.sqrt(a * a - 4.0 * b * (c - max_loop_gain))) / (2.0 * b)
    return float(k1 * sc), float(k2 * sc)


def default_rest_deadband(params) -> float:
    """Half an encoder count (rad): at rest inside it the friction is not compensated."""
    return math.pi / params.encoder.counts_per_rev


def default_omega_eps(params) -> float:
    """Speed of two encoder counts per sample (rad/s): the friction-sign smoothing width."""
    return 2.0 * 2.0 * math.pi / params.encoder.counts_per_rev * params.experiment.sample_rate


@numba.njit(cache=True)
def _load(P):
    """The adapted model's link load (N m): the slot past the parameters
    (:data:`controllers.adaptation.LOAD`), 0 for a bare ``params.vector()``."""
    return P[LOAD] if P.shape[0] > LOAD else 0.0


@numba.njit(cache=True)
def friction_sign(om, e1, omega_eps, e_rest):
    """The sign of the dry friction the law compensates.

    Moving: ``tanh(omega/omega_eps)`` (``omega_eps <= 0``: the exact sign).  At rest the
    smoothed sign is zero, and the linear feedback of a few counts of error is below the
    stiction: the drive sticks short of the target.  With ``e_rest > 0`` the rest of the sign
    goes to the direction the error asks for, ``-sign(e1)``, outside the deadband
    ``|e1| <= e_rest``: ``s = t + (1 - |t|) d``, ``t = tanh(omega/omega_eps)``, ``d =
    -sign(e1)`` if ``|e1| > e_rest`` else 0.  Fully moving (``|t| = 1``) nothing changes.  A
    stiction above the model's is left to the load's integral action at rest
    (:func:`controllers.adaptation.rest_load_step`).
    """
    if omega_eps > 0.0:
        t = math.tanh(om / omega_eps)
    else:
        t = 1.0 if om > 0.0 else (-1.0 if om < 0.0 else 0.0)
    if e_rest > 0.0:
        if e1 > e_rest:
            t = t + (1.0 - abs(t)) * -1.0
        elif e1 < -e_rest:
            t = t + (1.0 - abs(t)) * 1.0
    return t


@numba.njit(cache=True)
def backstepping_law(phi, om, phi_d, om_d, dom_d, P, k1, k2, kappa, omega_eps, e_rest=0.0):
    """Unsaturated voltage of eq. (21) in the finite form, plus ``(e1, z2)``.

    ``omega_eps <= 0`` uses the exact ``sign(omega)``; otherwise ``tanh(omega/omega_eps)``.
    ``e_rest > 0`` (rad): at rest the friction sign is the direction the position error asks
    for, outside the deadband ``|e1| <= e_rest`` (:func:`friction_sign`).
    """
    M, A0, F = terms_nb(phi, om, 0.0, _load(P), P)
    e1 = phi - phi_d
    s = friction_sign(om, e1, omega_eps, e_rest)
    f = (A0 - F * s) / M
    K = (P[_K_M] / P[_R_M]) / M  # K_Mb / M(x)
    z2 = om - om_d + k1 * e1
    u = (-e1 / kappa + dom_d - k1 * (om - om_d) - f - k2 * z2) / K
    return u, e1, z2


@numba.njit(cache=True)
def _accel(phi, om, u, P, eps, stick):
    """Model acceleration, the friction sign smoothed; ``stick > 0``: at rest (``|tanh| < 1``)
    the rest of the sign holds the drive up to ``stick`` times the dry friction, ``clip(A/F,
    -stick, stick)`` (a smooth Karnopp model: stuck while the drive torque is below the
    stiction; ``stick = 1``: the model's stiction, as the law compensates it at rest); 0: off."""
    M, A, F = terms_nb(phi, om, u, _load(P), P)
    t = math.tanh(om / eps)
    if stick > 0.0 and F > 0.0:
        c = A / F
        t = t + (1.0 - abs(t)) * (stick if c > stick else (-stick if c < -stick else c))
    return (A - F * t) / M


@numba.njit(cache=True)
def _rk2(phi, om, u, P, h, eps, stick):
    a1 = _accel(phi, om, u, P, eps, stick)
    pm, omm = phi + 0.5 * h * om, om + 0.5 * h * a1
    a2 = _accel(pm, omm, u, P, eps, stick)
    return phi + h * omm, om + h * a2


@numba.njit(cache=True)
def _predict(phi, om, u_a, h_a, u_b, h_b, P, eps, stick=0.0):
    """Model state after ``h_a`` under ``u_a`` then ``h_b`` under ``u_b`` (RK2, smooth sign;
    ``stick``: see :func:`_accel`)."""
    eps = eps if eps > 0.0 else 1e-9
    if h_a > 0.0:
        phi, om = _rk2(phi, om, u_a, P, h_a, eps, stick)
    if h_b > 0.0:
        phi, om = _rk2(phi, om, u_b, P, h_b, eps, stick)
    return phi, om
