"""Reference governor: time scaling of the planned move so the tracking demand stays feasible.

The planner's move ``(phi_d(s), omega_d(s), domega_d(s))`` is a path in the rotor angle,
parametrised by its own time ``s``.  The governor tracks it at a *path speed*
``r = ds/dt`` in ``[0, 1]`` instead of ``r = 1``: the governed reference is the same path,
slowed down::

    phi_r = phi_d(s),   omega_r = r omega_d(s),   domega_r = r^2 domega_d(s) + (dr/dt) omega_d(s)

At every sample the controller's law (with the controller's own model) gives its demand as a
function of the path speed chosen for that sample.  For the backstepping law of
:mod:`controllers.backstepping` it is a quadratic in ``r``::

    u(r) = (r^2 A + r O (1/dt + k1 + k2) - r_prev O / dt + c0) / K(x)

(``O = omega_d(s)``, ``A = domega_d(s)``, ``dr/dt = (r - r_prev) / dt``; ``c0`` collects the
terms free of the reference speed).  The governor takes the largest ``r`` in
``[0, min(1, r_prev + recovery dt)]`` with ``|u(r)| <= u_supply`` (:func:`max_feasible_rate`):
when the plant is weaker than the model and the error builds up, the path slows down until
the demand fits the supply, instead of clipping and catching up later.  The time it gave up
is lost, not caught up (``lag = t - s`` only grows): the move ends later, at the target.
``recovery`` (1/s) bounds how fast ``r`` returns to 1 once the demand allows it, and the
stopping look-ahead of :func:`controllers.stopping.stop_rate` caps it where the reference
could not stop at the target braking below the supply on the (adapted) model.

**Inactive unless the demand would saturate.**  While ``lag == 0`` and ``r == 1`` the
controller evaluates its unchanged law on the unchanged reference table; only a sample whose
demand exceeds the supply engages the governor.  A run where nothing saturates therefore gives
bit-identical voltages with and without it.

The governed reference is read off the controller's half-sample table
(:class:`controllers.backstepping.ReferenceTable`) at a fractional index
(:func:`table_at`): ``phi_d`` by cubic Hermite interpolation on ``(phi_d, omega_d)``,
``omega_d`` by cubic Hermite interpolation on ``(omega_d, mean acceleration)`` and the
acceleration linearly; at a node it returns the table's values.

The same functions, in the same order of floating-point operations, are the governor of the C
controller FMU (``controllers/fmu/model.c``).

Examples
--------
>>> u = lambda r: 20.0 * r * r + 2.0 * r - 9.0          # a demand growing with the path speed
>>> r, ok = max_feasible_rate(20.0, 2.0, -9.0, 12.0, 1.0)
>>> ok, round(r, 6), round(u(r), 9)
(True, 0.975914, 12.0)
>>> max_feasible_rate(20.0, 2.0, -9.0, 12.0, 0.5)        # the cap is feasible: take it
(0.5, True)
"""

from __future__ import annotations

import math

import numba

from dsd_fmu.dynamics import IDX, terms_nb

from .law import backstepping_law

_K_M, _R_M = IDX["motor.k_m"], IDX["motor.R_M"]  # kernel slots (compiled in)

__all__ = ["table_at", "max_feasible_rate", "governed_law", "DEFAULT_RECOVERY", "FEASIBLE_TOL"]

#: Fastest return of the path speed to 1 (1/s): at most ``recovery * dt`` per sample.  Slow
#: enough that a slowed move does not re-enter the braking arc at full path speed, fast
#: enough to give little time away once the demand fits again (a sweep 1..50 1/s on the
#: robustness cases: docs/control.md).
DEFAULT_RECOVERY = 5.0
#: A demand within this many volts of the supply counts as feasible (the root of the
#: quadratic evaluated again through the law differs from the bound by rounding).
FEASIBLE_TOL = 1e-9


@numba.njit(cache=True)
def _hermite(s, h, y0, y1, d0, d1):
    s2 = s * s
    s3 = s2 * s
    return (
        (2.0 * s3 - 3.0 * s2 + 1.0) * y0
        + (s3 - 2.0 * s2 + s) * h * d0
        + (-2.0 * s3 + 3.0 * s2) * y1
        + (s3 - s2) * h * d1
    )


@numba.njit(cache=True)
def table_at(Rp, Ro, Ra, x, h):
    """``(phi_d, omega_d, acc)`` at the fractional half-sample index ``x`` of a reference
    table (``h`` the half-sample period); clamped to the table's first and last node."""
    n = Rp.shape[0]
    if x <= 0.0:
        return Rp[0], Ro[0], Ra[0]
    if x >= n - 1:
        return Rp[n - 1], Ro[n - 1], Ra[n - 1]
    j = int(math.floor(x))
    s = x - j
    phi = _hermite(s, h, Rp[j], Rp[j + 1], Ro[j], Ro[j + 1])
    om = _hermite(s, h, Ro[j], Ro[j + 1], Ra[j], Ra[j + 1])
    acc = (1.0 - s) * Ra[j] + s * Ra[j + 1]
    return phi, om, acc


@numba.njit(cache=True)
def _violation(a2, a1, a0, r, lim):
    u = (a2 * r + a1) * r + a0
    return max(abs(u) - lim, 0.0)


@numba.njit(cache=True)
def _roots(a2, a1, c):
    """Real roots of ``a2 r^2 + a1 r + c = 0`` (nan where there is none)."""
    if a2 == 0.0:
        if a1 == 0.0:
            return math.nan, math.nan
        return -c / a1, math.nan
    disc = a1 * a1 - 4.0 * a2 * c
    if disc < 0.0:
        return math.nan, math.nan
    sq = math.sqrt(disc)
    q = -0.5 * (a1 + sq) if a1 >= 0.0 else -0.5 * (a1 - sq)
    if q == 0.0:
        return 0.0, math.nan
    return q / a2, c / q


@numba.njit(cache=True)
def _largest_feasible(a2, a1, a0, lim, lo, hi):
    """The largest ``r`` in ``[lo, hi]`` with ``|a2 r^2 + a1 r + a0| <= lim`` (-1 if none):
    ``hi`` itself, else the largest root of ``u(r) = +-lim`` inside, else ``lo``."""
    tol = FEASIBLE_TOL
    if _violation(a2, a1, a0, hi, lim) <= tol:
        return hi
    best = -1.0
    for c in (a0 - lim, a0 + lim):
        r1, r2 = _roots(a2, a1, c)
        for r in (r1, r2):
            if r == r and lo <= r <= hi and r > best:
                if _violation(a2, a1, a0, r, lim) <= tol:
                    best = r
    if best < 0.0 and _violation(a2, a1, a0, lo, lim) <= tol:
        best = lo
    return best


@numba.njit(cache=True)
def max_feasible_rate(a2, a1, a0, lim, r_cap):
    """The largest path speed ``r`` in ``[0, r_cap]`` whose demand ``u(r) = a2 r^2 + a1 r +
    a0`` satisfies ``|u| <= lim``, and whether one exists.

    Without a feasible ``r`` it returns the one of least excess over ``lim`` among ``0``,
    ``r_cap`` and the vertex of the parabola (the caller clips the voltage)."""
    r = _largest_feasible(a2, a1, a0, lim, 0.0, r_cap)
    if r >= 0.0:
        return r, True
    best, vb = r_cap, _violation(a2, a1, a0, r_cap, lim)
    v0 = _violation(a2, a1, a0, 0.0, lim)
    if v0 < vb:
        best, vb = 0.0, v0
    if a2 != 0.0:
        rv = -a1 / (2.0 * a2)
        if 0.0 < rv < r_cap:
            vv = _violation(a2, a1, a0, rv, lim)
            if vv < vb:
                best, vb = rv, vv
    return best, False


@numba.njit(cache=True)
def governed_law(
    phi,
    om,
    x,
    lag,
    r_prev,
    Rp,
    Ro,
    Ra,
    P,
    k1,
    k2,
    kappa,
    eps,
    dt,
    lim,
    recovery,
    e_rest=0.0,
    r_stop=1.0,
):
    """Eq. (21) at ``(phi, om)`` against the governed reference (:mod:`controllers.governor`).

    ``x`` is the half-sample index of the evaluation time on the planned time axis, ``lag``
    the time the governor gave up so far (the path time is ``x h - lag``), ``r_prev`` the
    path speed of the previous sample.  Returns ``(u, feasible, r, lag_next)``: the demand
    at the largest feasible path speed ``r`` (at most ``r_prev + recovery dt``) and the lag
    at the next sample.  The demand is the quadratic ``a2 r^2 + a1 r + a0`` of the module doc
    of :mod:`controllers.governor`, whose ``a0`` is the law at ``r = 0``.
    """
    h = 0.5 * dt
    pd_, od, ad = table_at(Rp, Ro, Ra, x - lag / h, h)
    M, _, _ = terms_nb(phi, om, 0.0, 0.0, P)
    K = (P[_K_M] / P[_R_M]) / M
    a0, _, _ = backstepping_law(phi, om, pd_, 0.0, -r_prev * od / dt, P, k1, k2, kappa, eps, e_rest)
    a2 = ad / K
    a1 = od * (1.0 / dt + k1 + k2) / K
    r_cap = min(1.0, r_prev + recovery * dt, r_stop)
    r, ok = max_feasible_rate(a2, a1, a0, lim, r_cap)
    u, _, _ = backstepping_law(
        phi,
        om,
        pd_,
        r * od,
        r * r * ad + (r - r_prev) * od / dt,
        P,
        k1,
        k2,
        kappa,
        eps,
        e_rest,
    )
    return u, ok, r, lag + (1.0 - r) * dt
