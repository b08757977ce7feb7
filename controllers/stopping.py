"""The governor's stopping look-ahead: the reference and the drive kept able to stop at the target.

Braking at ``u_brake`` (:data:`BRAKE_FRACTION` of the supply; the rest is the feedback's
margin) on the controller's (adapted) model, :func:`stop_rate` caps the governed reference's
path speed so that it never runs faster than the model stops from within the distance to
go, and :func:`stop_guard` lowers the voltage of the next sample where holding it would
leave the drive unable to stop there.  Both act only where the plan itself could not stop
(idle on the model: every sample of the nominal plan with ``u_brake`` above the plan's
``u_max``).  The same functions, in the same order of operations, are in
``controllers/fmu/model.c``.
"""

from __future__ import annotations

import math

import numba

from .governor import table_at
from .law import _predict, _rk2

__all__ = [
    "BRAKE_FRACTION",
    "GUARD_BISECTIONS",
    "GUARD_LAND_COUNTS",
    "GUARD_TOL_COUNTS",
    "GUARD_SPEED",
    "stop_rate",
    "stop_guard",
]

#: Braking voltage of the governor's stopping look-ahead, a fraction of the supply.
BRAKE_FRACTION = 0.95
#: Bisections of the stop guard's voltage (24 V / 2^40: 2e-11 V).
GUARD_BISECTIONS = 40
#: The stop guard lands the drive on the braking curve that ends this far short (counts).
GUARD_LAND_COUNTS = 5.0
#: The stop guard acts where the drive would stop more than this past the target (counts).
GUARD_TOL_COUNTS = 3.8
#: The stop guard acts above this many friction-smoothing widths of speed (two counts per
#: sample each): below, the speed estimate is encoder noise at rest.
GUARD_SPEED = 4.0


@numba.njit(cache=True)
def _stop_distance(phi, om, sgn, u_b, P, eps, h):
    """Distance (along ``sgn``, the move's direction) the model needs to stop from ``(phi,
    om)`` braking at ``-sgn u_b``: RK2 steps of ``h`` until the speed turns, the last step cut
    at the turn (constant deceleration within it)."""
    phi0 = phi
    for _ in range(100000):
        if sgn * om <= 0.0:
            break
        p1, o1 = _rk2(phi, om, -sgn * u_b, P, h, eps, 0.0)
        if sgn * o1 <= 0.0:
            a = (om - o1) / h
            phi = phi + 0.5 * om * om / a
            break
        phi, om = p1, o1
    return sgn * (phi - phi0)


@numba.njit(cache=True)
def stop_rate(Rp, Ro, Ra, x, h, P, eps, u_b, tol):
    """The largest path speed ``r <= 1`` at which the reference at the fractional half-sample
    index ``x`` could still stop at the target braking at ``u_b`` on the law's model: the
    governed reference ``(phi_d(s), r omega_d(s))`` never runs faster than the model stops
    from within the distance to go.  1 where the plan itself can (every sample of the
    nominal model with ``u_b`` above the plan's ``u_max``).

    Elsewhere ``r`` with ``(d + tol) / (D_r + tol) = 1`` (``d`` the distance to go, ``D_r``
    the stop distance at path speed ``r``; ``sqrt`` of it and two corrections, the stop
    distance going as the speed squared): ``sqrt(d / D)`` far from the target, above zero at
    it (no dead-lock at the plan's end) and continuous in the state.  The rule before (1
    within ``tol`` of the target, ``sqrt(d / D)`` outside) jumped at ``D = d + tol``: the
    governed reference stuttered in its last samples and the drive overshot (1.45 counts on
    the Inteco servo's inertia +20 % row)."""
    if u_b <= 0.0:
        return 1.0
    n = Rp.shape[0]
    target = Rp[n - 1]
    sgn = 1.0 if target >= Rp[0] else -1.0
    pd_, od, _ = table_at(Rp, Ro, Ra, x, h)
    d = sgn * (target - pd_)
    if sgn * od <= 0.0:
        return 1.0
    eps = eps if eps > 0.0 else 1e-9
    D = _stop_distance(pd_, od, sgn, u_b, P, eps, 2.0 * h)
    if D <= d:
        return 1.0
    if d + tol <= 0.0:
        return 0.0
    r = math.sqrt((d + tol) / (D + tol))  # stop distance ~ speed^2: two corrections
    for _ in range(2):
        Dr = _stop_distance(pd_, r * od, sgn, u_b, P, eps, 2.0 * h)
        if Dr <= 0.0:
            break
        r = min(1.0, r * math.sqrt((d + tol) / (Dr + tol)))
    return r


@numba.njit(cache=True)
def _overrun(phi, om, u, sgn, target, u_b, P, eps, dt):
    """How far (along ``sgn``) past ``target`` the model stops when ``u`` is held for one
    sample from ``(phi, om)`` and it brakes at ``u_b`` from then on (<= 0: it stops short)."""
    p2, o2 = _rk2(phi, om, u, P, dt, eps, 0.0)
    return _stop_distance(p2, o2, sgn, u_b, P, eps, dt) - sgn * (target - p2)


@numba.njit(cache=True)
def stop_guard(phi, om, phi2, om2, u, Rp, P, eps, dt, lim, u_b, tol, om_min, land):
    """The voltage for the next sample with the drive still able to stop at the target.

    ``(phi, om)`` is the model state at the start of that sample, ``u`` the law's voltage.
    If holding ``u`` for the sample leaves a state from which braking at ``u_b`` (below the
    supply ``lim``: the rest is the feedback's margin) stops past the target, the voltage is
    lowered (along the move's direction) to the one that lands on that braking curve
    (bisection), at most to ``-lim``.  Returns ``(u, guarded)``."""
    if u_b <= 0.0:
        return u, False
    n = Rp.shape[0]
    target = Rp[n - 1]
    sgn = 1.0 if target >= Rp[0] else -1.0
    if sgn * om <= om_min or not sgn * om2 > om_min:
        return u, False
    eps = eps if eps > 0.0 else 1e-9
    if _overrun(phi, om, u, sgn, target, u_b, P, eps, dt) <= tol:
        return u, False
    # the same state predicted one sample earlier must agree: at a bang-bang switch the
    # Kalman speed lags the switch for a sample or two, the model prediction does not
    if _overrun(phi2, om2, u, sgn, target, u_b, P, eps, dt) <= tol:
        return u, False
    lo = -sgn * lim  # the strongest braking
    if _overrun(phi, om, lo, sgn, target, u_b, P, eps, dt) >= -land:
        return lo, True
    hi = u
    for _ in range(GUARD_BISECTIONS):
        mid = 0.5 * (lo + hi)
        if _overrun(phi, om, mid, sgn, target, u_b, P, eps, dt) > -land:
            hi = mid
        else:
            lo = mid
    return lo, True


@numba.njit(cache=True)
def _guard_states(phi, om, u_now, dt, P, eps, G):
    """The model state at the start of the next sample from this estimate and from the last
    one (``G``: its prediction for this sample's start, NaN at first; updated)."""
    ps, os_ = _predict(phi, om, u_now, dt, u_now, 0.0, P, eps, 0.0)
    p2, o2 = math.nan, math.nan
    if G[0] == G[0]:
        p2, o2 = _predict(G[0], G[1], u_now, dt, u_now, 0.0, P, eps, 0.0)
    G[0], G[1] = ps, os_
    return ps, os_, p2, o2
