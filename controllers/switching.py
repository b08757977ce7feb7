"""The switching curve gamma = gamma+ U gamma- and the bang-bang state feedback of eq. (10).

``gamma-`` is the set of states that reach the target ``(phi1, 0)`` under ``-u_max`` (moving
forward, ``omega > 0``); ``gamma+`` those that reach it under ``+u_max`` (moving backwards).
Both are computed by integrating the plant *backwards in time* from the target
(:func:`controllers.planner.integrate_arc`, DOP853, ``rtol=1e-10``, restarted at the extreme
positions), with the friction sign fixed by the direction of motion.

The curve is stored as a function of the rotor angle through ``W(phi) = omega |omega|`` on
the curve (``> 0`` on gamma-, ``< 0`` on gamma+).  Unlike ``omega(phi)``, which has a square
root at the target, ``W`` is smooth there: ``dW/dphi = 2 sign(omega) domega/dt`` is finite and
continuous across ``phi1`` (both branches give ``-2 (K_Mb u_max + F) / M``).  ``W`` is a cubic
Hermite spline on the integrator's own samples with those exact slopes (interpolation error
O(h^4): on the paper's moves the speed on the curve is off by < 3e-6 rad/s, see
``docs/planner.md``).

The law (eq. 10): with ``sigma(phi, omega) = omega |omega| - W(phi)``, ``u = +u_max`` left of
the curve (``sigma < 0``) and on gamma+, ``u = -u_max`` right of it (``sigma > 0``) and on
gamma-, ``u = 0`` at the target.  :func:`simulate_feedback` runs it as a sampled controller
(zero-order hold at the sample rate) on the plant until the drive first comes to rest.

Examples
--------
>>> from dsd_fmu.params import nominal
>>> p = nominal()
>>> curve = switching_curve(p, phi1=145.4, phi_range=(-150.0, 150.0))
>>> law = BangBangLaw(curve)
>>> float(law(-145.4, 0.0)), float(law(145.0, 300.0)), float(law(145.4, 0.0))
(10.8, -10.8, 0.0)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike
from scipy.interpolate import CubicHermiteSpline

from dsd_fmu.dynamics import terms_nb
from dsd_fmu.params import DriveParams
from dsd_fmu.simulate import substep

from .planner import PlanningError, _check_u_max, _finite, integrate_arc

__all__ = [
    "SwitchingCurve",
    "switching_curve",
    "BangBangLaw",
    "FeedbackResult",
    "simulate_feedback",
]


def _branch_samples(params, arc, n_per_piece):
    """(phi, omega, domega/dt) along an arc: uniform in time per piece + the solver's steps."""
    P = params.vector()
    ts = []
    for ta, tb, sol in arc.pieces:
        ts.append(np.linspace(ta, tb, n_per_piece))
        ts.append(np.asarray(sol.ts))
    t = np.unique(np.concatenate(ts))
    y = arc(t)
    acc = np.array(
        [
            (lambda M, A, F: (A - F * arc.s) / M)(*terms_nb(a, b, arc.u, 0.0, P))
            for a, b in zip(y[0], y[1])
        ]
    )
    return y[0], y[1], acc


@dataclass
class SwitchingCurve:
    """gamma+ and gamma- through the target ``(phi1, 0)`` for the bound ``u_max``.

    ``minus`` / ``plus`` hold sample arrays ``(phi, omega)`` of gamma- (``phi <= phi1``,
    ``omega >= 0``) and gamma+ (``phi >= phi1``, ``omega <= 0``); ``W`` is the spline of
    ``omega |omega|`` over ``phi_range``.
    """

    phi1: float
    u_max: float
    phi_range: tuple
    minus: tuple
    plus: tuple
    W: CubicHermiteSpline = field(repr=False)

    def omega(self, phi: ArrayLike) -> np.ndarray:
        """Speed on the curve at rotor angle(s) ``phi`` (gamma- left, gamma+ right)."""
        w = self.W(self._check(phi))
        return np.sign(w) * np.sqrt(np.abs(w))

    def sigma(self, phi: ArrayLike, omega: ArrayLike) -> np.ndarray:
        """Switching function ``omega |omega| - W(phi)``: < 0 left of the curve (R+)."""
        omega = np.asarray(omega, float)
        return omega * np.abs(omega) - self.W(self._check(phi))

    def _check(self, phi):
        phi = np.asarray(phi, float)
        lo, hi = self.phi_range
        bad = ~((phi >= lo) & (phi <= hi))  # nan is outside too
        if np.any(bad):
            raise PlanningError(
                f"rotor angle {np.asarray(phi)[bad].flat[0]:.6g} rad outside the "
                f"switching curve's range [{lo:.6g}, {hi:.6g}] rad: rebuild "
                "it with a wider phi_range"
            )
        return phi

    def to_pandas(self) -> pd.DataFrame:
        """Columns: branch ('gamma-'/'gamma+'), phi, omega."""
        return pd.concat(
            [
                pd.DataFrame({"branch": name, "phi": b[0], "omega": b[1]})
                for name, b in (("gamma-", self.minus), ("gamma+", self.plus))
            ],
            ignore_index=True,
        )


def switching_curve(
    params: DriveParams,
    phi1: float,
    u_max: float | None = None,
    phi_range: tuple[float, float] | None = None,
    n_per_piece: int = 4000,
) -> SwitchingCurve:
    """Build gamma+/gamma- through ``(phi1, 0)`` by backward integration with ``-/+ u_max``.

    Parameters
    ----------
    params : DriveParams
    phi1 : target rotor angle (rad).
    u_max : voltage bound (default ``params.experiment.u_max``).
    phi_range : ``(lo, hi)`` with ``lo < phi1 < hi``: the angles the curve must cover
        (default ``phi1 -+ 2 pi K_G``, one crank turn each way).
    n_per_piece : samples per integration piece (added to the solver's own steps).
    """
    phi1 = _finite("phi1", phi1)
    u_max = _check_u_max(params, u_max)
    if phi_range is None:
        span = 2 * math.pi * params.geometry.K_G
        phi_range = (phi1 - span, phi1 + span)
    lo, hi = (_finite("phi_range", v) for v in phi_range)
    if not lo < phi1 < hi:
        raise PlanningError(f"phi_range ({lo:g}, {hi:g}) must contain phi1 = {phi1:g}")
    # gamma-: reached under -u_max moving forward (s = +1); backwards in time phi decreases
    am = integrate_arc(
        params, phi1, 0.0, -u_max, +1, stop_phi=lo, stop_at_zero=False, backward=True
    )
    ap = integrate_arc(
        params, phi1, 0.0, +u_max, -1, stop_phi=hi, stop_at_zero=False, backward=True
    )
    for a, end in ((am, lo), (ap, hi)):
        if a.reason != "phi":
            raise PlanningError(f"the switching curve does not reach phi = {end:g} rad")
    pm, om, accm = _branch_samples(params, am, n_per_piece)
    pp, op, accp = _branch_samples(params, ap, n_per_piece)
    im, ip = np.argsort(pm), np.argsort(pp)
    pm, om, accm = pm[im], om[im], accm[im]
    pp, op, accp = pp[ip], op[ip], accp[ip]
    # the ends sit on the stop events (located to ~1e-12 s): pin them to the range exactly
    pm[0], pp[-1] = lo, hi
    # W = omega|omega|, dW/dphi = 2 sign(omega) domega/dt (gamma-: omega > 0, gamma+: < 0)
    x = np.concatenate([pm[:-1], pp])  # pm[-1] == pp[0] == phi1
    w = np.concatenate([om[:-1] ** 2, -(op**2)])
    dw = np.concatenate([2 * accm[:-1], -2 * accp])
    keep = np.concatenate([[True], np.diff(x) > 0])
    W = CubicHermiteSpline(x[keep], w[keep], dw[keep], extrapolate=False)
    return SwitchingCurve(phi1, u_max, (lo, hi), (pm, om), (pp, op), W)


class BangBangLaw:
    """State feedback of eq. (10) on a :class:`SwitchingCurve`.

    ``u = +u_max`` on gamma+ and left of the curve, ``-u_max`` on gamma- and right of it,
    ``0`` at the target (or inside the optional capture box ``|phi - phi1| <= tol_phi``,
    ``|omega| <= tol_omega``).
    """

    def __init__(self, curve: SwitchingCurve, tol_phi: float = 0.0, tol_omega: float = 0.0):
        self.curve = curve
        self.u_max = curve.u_max
        self.tol_phi = float(tol_phi)
        self.tol_omega = float(tol_omega)

    def __call__(self, phi: ArrayLike, omega: ArrayLike) -> np.ndarray:
        phi = np.asarray(phi, float)
        omega = np.asarray(omega, float)
        sg = self.curve.sigma(phi, omega)
        phi1, um = self.curve.phi1, self.u_max
        u = np.where(sg < 0, um, np.where(sg > 0, -um, np.where(phi > phi1, um, -um)))
        at = (np.abs(phi - phi1) <= self.tol_phi) & (np.abs(omega) <= self.tol_omega)
        return np.where(at, 0.0, u)


@dataclass
class FeedbackResult:
    """Sampled closed loop of the eq. (10) law: samples until the first stop.

    ``t_arrival`` is when the drive first comes back to rest (located inside the RK4
    substep by linear interpolation of the speed), ``phi_arrival`` the angle there.
    """

    t: np.ndarray
    phi: np.ndarray
    omega: np.ndarray
    u: np.ndarray
    t_arrival: float
    phi_arrival: float
    phi_target: float
    n_switches: int

    @property
    def miss(self) -> float:
        return self.phi_arrival - self.phi_target

    def to_pandas(self) -> pd.DataFrame:
        return pd.DataFrame(
            {"time": self.t, "phi": self.phi, "omega": self.omega, "voltage": self.u}
        )


def simulate_feedback(
    params: DriveParams,
    law: BangBangLaw,
    phi0: float | None = None,
    omega0: float = 0.0,
    *,
    dt: float | None = None,
    nsub: int = 20,
    t_max: float = 60.0,
) -> FeedbackResult:
    """Run ``law`` as a sampled controller on the plant from ``(phi0, omega0)``.

    The voltage is computed from the state at each sample ``k dt`` (``dt`` default
    ``1/sample_rate``) and held for one sample; the plant advances with ``nsub`` RK4
    substeps per sample (:func:`dsd_fmu.simulate.substep`, stick/slip dry friction).  Stops at
    the first return to rest after the drive has moved, or after ``t_max`` s.

    Examples
    --------
    >>> from dsd_fmu.params import nominal
    >>> p = nominal()
    >>> law = BangBangLaw(switching_curve(p, 10.0, phi_range=(-1.0, 20.0)))
    >>> r = simulate_feedback(p, law, phi0=0.0)
    >>> abs(r.miss) < 0.1, round(r.t_arrival, 3), r.n_switches
    (True, 0.065, 1)
    """
    phi, om, dt, t_max = _check_feedback(params, phi0, omega0, dt, nsub, t_max)
    P = params.vector()
    h = dt / nsub
    ts, ps, os_, us = [0.0], [phi], [om], []
    moving = om != 0.0
    direction = np.sign(om)
    t_arr = phi_arr = math.nan
    n_sw, u_prev = 0, None
    k = 0
    while k * dt < t_max:
        u = float(law(phi, om))
        if u_prev is not None and u != u_prev:
            n_sw += 1
        u_prev = u
        us.append(u)
        for j in range(nsub):
            p1, o1 = substep(phi, om, u, 0.0, P, h)
            if not moving and o1 != 0.0:
                moving, direction = True, np.sign(o1)
            elif moving and o1 * direction <= 0.0:
                # first return to rest: locate the zero of the speed inside this substep
                theta = om / (om - o1) if om != o1 else 1.0
                t_arr = (k * nsub + j + theta) * h
                phi_arr = phi + theta * (p1 - phi) if o1 != 0.0 else p1
                phi, om = p1, o1
                break
            phi, om = p1, o1
        k += 1
        ts.append(k * dt)
        ps.append(phi)
        os_.append(om)
        if not math.isnan(t_arr):
            break
    us.append(0.0)
    return FeedbackResult(
        np.array(ts),
        np.array(ps),
        np.array(os_),
        np.array(us),
        t_arr,
        phi_arr,
        law.curve.phi1,
        n_sw,
    )


def _check_feedback(params, phi0, omega0, dt, nsub, t_max) -> tuple[float, float, float, float]:
    """``(phi0, omega0, dt, t_max)`` of :func:`simulate_feedback` with the defaults filled in;
    a :class:`~controllers.planner.PlanningError` names a bad one."""
    phi0 = params.phi0 if phi0 is None else _finite("phi0", phi0)
    omega0 = _finite("omega0", omega0)
    dt = 1.0 / params.experiment.sample_rate if dt is None else _finite("dt", dt)
    if dt <= 0:
        raise PlanningError(f"dt must be > 0 s, got {dt:g}")
    if isinstance(nsub, bool) or not isinstance(nsub, (int, np.integer)) or nsub < 1:
        raise PlanningError(f"nsub must be a whole number >= 1, got {nsub!r}")
    return phi0, omega0, dt, _finite("t_max", t_max)
