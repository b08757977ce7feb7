"""Time-optimal rest-to-rest moves of the drive (paper section III, eqs. 7-10, 23).

The drive is a second-order system whose voltage enters with a positive gain
(``K_Mb / M > 0``), so the minimum-time move from rest to rest under ``|u| <= u_max`` is
bang-bang with one switch: full voltage toward the target, then full voltage against it until
the speed is zero exactly at the target.  The direction of motion is known during both arcs,
so ``sign(omega)`` (dry friction) is fixed per arc and each arc is a smooth ODE.

Method
------
* Each arc is integrated with scipy ``solve_ivp`` (DOP853, ``rtol=1e-10``) on the plant of
  :mod:`dsd_fmu.dynamics` (:func:`~dsd_fmu.dynamics.terms_nb`: viscous, dry friction and the
  ``omega^2`` energy-exchange term), restarted at every extreme position crossed (the
  right-hand side has a kink there: the link parameters change regime while ``g = 0``).
* Arc 1 (``+d u_max``, ``d`` the direction of the move) runs until the rotor reaches the target
  angle (event); the switch must happen before.  Arc 2 (``-d u_max``) from the switch state
  stops at ``omega = 0`` (event location).  The switch time is the root of
  ``phi_stop(t_s) - phi_1`` (brentq, ``xtol=1e-11`` s: far below one 1 ms sample).
* The result is a dense :class:`~controllers.trajectory.Trajectory` (every ``dt_out``,
  default 0.1 ms, plus the switch time twice: left and right limits, and the end time) with
  ``domega_d`` from the model at the reference (:func:`~dsd_fmu.dynamics.omega_dot`).

Examples
--------
>>> from dsd_fmu.params import nominal
>>> tr = plan(nominal(), regime=1)
>>> tr.meta["sequence"], round(tr.meta["t_switch"], 3), round(tr.meta["t_final"], 3)
([10.8, -10.8], 1.168, 1.179)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from dsd_fmu import kinematics as kin
from dsd_fmu.dynamics import link_arrays, omega_dot, terms_nb
from dsd_fmu.errors import DsdError
from dsd_fmu.params import DriveParams

from .trajectory import Trajectory

__all__ = [
    "PlanningError",
    "plan",
    "plan_move",
    "on_sample_grid",
    "default_target",
    "default_move",
    "move_start",
    "headroom_warning",
    "THIN_HEADROOM",
    "plan_moves",
    "FIXED_RATIO_MOVE",
    "integrate_arc",
    "Arc",
    "u_max_of_headroom",
    "RTOL",
    "ATOL",
    "XTOL_SWITCH",
    "SNAP",
    "MAX_ARC_TIME",
]

#: Relative / absolute tolerance of the arc integrations (DOP853).
RTOL = 1e-10
ATOL = 1e-12
#: Absolute tolerance of the switch time (s) in the shooting.
XTOL_SWITCH = 1e-11
#: A plan whose ``u_max`` is within this fraction of the supply leaves the feedback no
#: voltage: ``dsd plan``, ``dsd validate`` and the pipeline warn (:func:`headroom_warning`).
THIN_HEADROOM = 0.02
#: Longest arc the planner integrates (s) before declaring the target out of reach.
MAX_ARC_TIME = 600.0
#: A start this close (rad, rotor) to an extreme position counts as on it for the default
#: target and the regime check of :func:`plan` (1e-3 rad rotor = 1.5e-5 rad of crank at K_G=66).
SNAP = 1e-3


class PlanningError(DsdError, ValueError):
    """The requested move cannot be planned (unreachable target, bad bound, bad input)."""


# ---- one arc of constant voltage --------------------------------------------------------
@dataclass
class Arc:
    """A solution of the plant under constant voltage ``u`` with friction sign ``s``.

    ``pieces`` are ``(t_a, t_b, dense_solution)`` in integration order (restarts at the
    extreme positions); ``reason`` says why it ended: ``"zero"`` (speed reached zero),
    ``"phi"`` (reached the stop angle), ``"time"`` (``t_end`` reached).
    """

    u: float
    s: float
    t0: float
    t1: float
    y1: np.ndarray
    reason: str
    pieces: list = field(default_factory=list)

    def __call__(self, t: ArrayLike) -> np.ndarray:
        """State ``(phi, omega)`` at time(s) ``t`` inside the arc, shape ``(2, n)``."""
        t = np.atleast_1d(np.asarray(t, float))
        out = np.empty((2, t.size))
        lo, hi = min(self.t0, self.t1), max(self.t0, self.t1)
        if np.any((t < lo - 1e-12) | (t > hi + 1e-12)):
            bad = t[(t < lo - 1e-12) | (t > hi + 1e-12)]
            raise PlanningError(
                f"t = {bad[0]:.9g} s is outside the arc: expected a time in [{lo:.9g}, {hi:.9g}] s"
            )
        done = np.zeros(t.size, bool)
        for ta, tb, sol in self.pieces:
            a, b = min(ta, tb), max(ta, tb)
            sel = ~done & (t >= a - 1e-12) & (t <= b + 1e-12)
            if sel.any():
                out[:, sel] = sol(np.clip(t[sel], a, b))
                done |= sel
        return out


def _rhs_factory(P, u, s):
    def rhs(t, y):
        M, A, F = terms_nb(y[0], y[1], u, 0.0, P)
        return np.array([y[1], (A - F * s) / M])

    return rhs


def _next_boundary(params, phi, direction):
    """Rotor angle of the next extreme position strictly ahead of ``phi`` (or None)."""
    if params.fixed_ratio:
        return None
    K_G, lam = params.geometry.K_G, params.geometry.lam
    span = 2 * math.pi * K_G
    xs = kin.extreme_positions(lam, K_G, phi - 1.1 * span, phi + 1.1 * span)
    eps = 1e-9 * max(1.0, abs(phi))
    ahead = xs[xs > phi + eps] if direction > 0 else xs[xs < phi - eps][::-1]
    return float(ahead[0]) if ahead.size else None


def integrate_arc(
    params: DriveParams,
    phi0: float,
    omega0: float,
    u: float,
    s: float,
    *,
    t0: float = 0.0,
    t_end: float | None = None,
    stop_phi: float | None = None,
    stop_at_zero: bool = True,
    backward: bool = False,
    rtol: float = RTOL,
    atol: float = ATOL,
) -> Arc:
    """Integrate the plant under constant voltage ``u`` with dry-friction sign ``s`` fixed.

    Parameters
    ----------
    params : DriveParams
    phi0, omega0 : start state (rad, rad/s) at time ``t0``.
    u : voltage (V), held constant.
    s : +1 or -1, the sign of ``omega`` assumed by the friction term during the arc.
    t_end : stop time (default ``t0 +- MAX_ARC_TIME``).
    stop_phi : stop when the rotor reaches this angle (terminal event).
    stop_at_zero : stop when the speed falls to zero (forward time only).
    backward : integrate backwards in time (used for the switching curve).

    Examples
    --------
    >>> from dsd_fmu.params import nominal
    >>> p = nominal()
    >>> a = integrate_arc(p, p.phi0, 0.0, 10.8, +1, stop_phi=0.0)
    >>> a.reason, round(float(a.y1[0]), 9)
    ('phi', 0.0)
    """
    tdir = -1.0 if backward else 1.0
    if t_end is None:
        t_end = t0 + tdir * MAX_ARC_TIME
    rhs = _rhs_factory(params.vector(), float(u), float(s))
    pdir = s * tdir  # direction in which phi moves
    y = np.array([float(phi0), float(omega0)])
    t = float(t0)
    pieces = []
    while True:
        # restart at the next extreme position ahead (the right-hand side has a kink there)
        nb = _next_boundary(params, y[0], pdir)
        if nb is not None and stop_phi is not None and (nb - stop_phi) * pdir >= 0:
            nb = None  # the stop angle comes first
        events = _arc_events(s, stop_at_zero and not backward, stop_phi, nb)
        sol = solve_ivp(
            rhs,
            (t, t_end),
            y,
            method="DOP853",
            rtol=rtol,
            atol=atol,
            dense_output=True,
            events=[e for _, e in events],
        )
        if not sol.success:
            raise PlanningError(f"integration failed at t = {t:.6g} s: {sol.message}")
        pieces.append((t, float(sol.t[-1]), sol.sol))
        if sol.status != 1:
            return Arc(u, s, t0, float(sol.t[-1]), sol.y[:, -1].copy(), "time", pieces)
        name, ye = _first_event(sol, events, tdir)
        t = float(sol.t[-1])
        y = np.array(ye, float)
        if name == "boundary":
            y[0] = nb  # sit exactly on the boundary, restart beyond it
            continue
        if name == "phi":
            y[0] = float(stop_phi)
        else:
            y[1] = 0.0
        return Arc(u, s, t0, t, y, name, pieces)


def _arc_events(s, zero, stop_phi, boundary) -> list:
    """Terminal events ``[(name, function), ...]`` of one piece of an arc, in this order:
    ``"zero"`` (speed falls to zero while moving in direction ``s``, if ``zero``), ``"phi"``
    (the rotor at ``stop_phi``), ``"boundary"`` (the rotor at the extreme position
    ``boundary``); ``None`` leaves an event out."""
    events = []
    if zero:

        def ev_zero(tt, yy):
            return yy[1]

        ev_zero.terminal, ev_zero.direction = True, -s
        events.append(("zero", ev_zero))
    for name, at in (("phi", stop_phi), ("boundary", boundary)):
        if at is not None:

            def ev(tt, yy, v=float(at)):
                return yy[0] - v

            ev.terminal = True
            events.append((name, ev))
    return events


def _first_event(sol, events, tdir) -> tuple:
    """``(name, state)`` of the event that ended ``sol``: the earliest in the direction of
    time (the first listed of simultaneous ones)."""
    hits = [
        (tdir * float(sol.t_events[i][0]), name, sol.y_events[i][0])
        for i, (name, _) in enumerate(events)
        if sol.t_events[i].size
    ]
    _, name, ye = min(hits, key=lambda h: h[0])
    return name, ye


# ---- checks ------------------------------------------------------------------------------
def _finite(name: str, v) -> float:
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise PlanningError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(v):
        raise PlanningError(f"{name} must be finite, got {v!r}")
    return v


def _check_u_max(params, u_max) -> float:
    u_max = params.experiment.u_max if u_max is None else _finite("u_max", u_max)
    if u_max <= 0:
        raise PlanningError(f"u_max must be > 0 V, got {u_max:g}")
    if u_max > params.experiment.u_supply:
        raise PlanningError(
            f"u_max = {u_max:g} V exceeds the supply voltage "
            f"experiment.u_supply = {params.experiment.u_supply:g} V"
        )
    return u_max


def u_max_of_headroom(params: DriveParams, headroom: float) -> float:
    """The planner's bound for a planned *headroom*: the fraction of ``experiment.u_supply``
    left to the feedback, ``u_max = (1 - headroom) u_supply`` (the paper's 10.8 V of 12 V is
    a headroom of 0.1).

    >>> from dsd_fmu.params import nominal
    >>> round(u_max_of_headroom(nominal(), 0.1), 12), u_max_of_headroom(nominal(), 0.0)
    (10.8, 12.0)
    """
    h = _finite("headroom", headroom)
    if not 0.0 <= h < 1.0:
        raise PlanningError(f"headroom must be a fraction of the supply in [0, 1), got {h:g}")
    return (1.0 - h) * params.experiment.u_supply


def _regimes_between(params, phi0, phi1, tol=None):
    """Regimes traversed from phi0 to phi1, in order (pieces shorter than ``tol`` at the
    ends are ignored; default: rounding only)."""
    if params.fixed_ratio:
        return [1]
    lo, hi = min(phi0, phi1), max(phi0, phi1)
    xs = kin.extreme_positions(params.geometry.lam, params.geometry.K_G, lo, hi)
    eps = 1e-9 * max(1.0, abs(lo), abs(hi)) if tol is None else tol
    xs = xs[(xs > lo + eps) & (xs < hi - eps)]
    knots = np.concatenate([[lo], xs, [hi]])
    mids = 0.5 * (knots[:-1] + knots[1:])
    regs = [int(r) for r in link_arrays(mids, params)[2]]
    return regs if phi1 >= phi0 else regs[::-1]


def _nearest_extreme(params, phi):
    K_G = params.geometry.K_G
    xs = kin.extreme_positions(
        params.geometry.lam, K_G, phi - 4 * math.pi * K_G, phi + 4 * math.pi * K_G
    )
    return float(xs[np.argmin(np.abs(xs - phi))])


def default_target(params: DriveParams, regime: int, phi0: float | None = None) -> float:
    """The far extreme position reached from ``phi0`` through ``regime`` (the paper's move).

    Regime 1 turns the crank forward, regime 2 backwards (as in the paper's experiment);
    from an extreme position the side where ``regime`` lies decides the direction.  A
    ``phi0`` within :data:`SNAP` rad of an extreme position counts as on it (the paper's
    rounded -145.4 rad is 1.4e-4 rad from the extreme -145.39986 rad of the nominal set).

    >>> from dsd_fmu.params import nominal
    >>> p = nominal()
    >>> round(default_target(p, 1), 4), round(default_target(p, 2), 4)
    (145.3999, -269.2904)
    >>> round(default_target(p, 1, -145.4), 4)
    145.3999
    """
    if regime not in (1, 2):
        raise PlanningError(f"regime must be 1 or 2, got {regime!r}")
    if params.fixed_ratio:
        raise PlanningError(
            "a fixed-ratio drive has no extreme position: give the target angle phi1 (dsd plan --to)"
        )
    phi0 = params.phi0 if phi0 is None else _finite("phi0", phi0)
    K_G = params.geometry.K_G
    reg = lambda x: int(link_arrays(np.array([x]), params)[2][0])  # noqa: E731
    preferred = +1 if regime == 1 else -1
    x_e = _nearest_extreme(params, phi0)
    if abs(x_e - phi0) <= SNAP:
        side = {d: reg(x_e + d * SNAP) for d in (+1, -1)}
        d = preferred if side[preferred] == regime else -preferred
        return float(_next_boundary(params, x_e + d * SNAP, d))
    here = reg(phi0)
    if here != regime:
        raise PlanningError(
            f"phi0 = {phi0:.6g} rad (crank angle {phi0 / K_G:.6g} rad) lies in "
            f"regime {here}, not next to regime {regime}"
        )
    return float(_next_boundary(params, phi0, preferred))


# ---- the planner -------------------------------------------------------------------------
def plan_move(
    params: DriveParams,
    phi0: float,
    phi1: float,
    u_max: float | None = None,
    *,
    dt_out: float = 1e-4,
    headroom: float | None = None,
    on_grid: bool = False,
) -> Trajectory:
    """Time-optimal rest-to-rest move from ``phi0`` to ``phi1`` (rotor angles, rad).

    The move may stay in one regime or cross extreme positions.  Raises
    :class:`PlanningError` for a non-finite input, ``u_max`` outside ``(0, u_supply]``, a
    zero-length move, or a target the drive cannot reach (dry friction stalls it).
    ``headroom`` (a fraction of the supply, :func:`u_max_of_headroom`) sets ``u_max`` instead.

    ``on_grid``: the move is slowed uniformly until it lasts a whole number of
    samples of ``params.experiment.sample_rate`` (:func:`on_sample_grid`): a sampled
    controller holds its voltage over a sample and cannot stop between two, and a move that
    ends inside a sample overshoots by up to ``D dt^2 / 8`` (``D`` the braking deceleration;
    2.8 counts on the sample rig).  It costs under one sample of time and uses slightly less
    voltage than ``u_max``.  The moves the toolkit runs in closed loop are on the grid
    (:func:`default_move`, :func:`plan_moves`); the default is the continuous optimum.

    Returns a :class:`~controllers.trajectory.Trajectory` whose ``meta`` holds ``regime``,
    ``regimes``, ``u_max``, ``u_supply``, ``headroom`` (``1 - u_max / u_supply``),
    ``sequence``, ``t_switch``, ``t_final``, ``phi0``, ``phi_final``, ``phi_target``,
    ``switch_state``, the tolerances used and, on the grid, ``t_optimal`` (the continuous
    optimum's duration) and ``slowdown`` (the time scale, >= 1).

    Examples
    --------
    >>> from dsd_fmu.params import nominal
    >>> tr = plan_move(nominal(), 0.0, -10.0)
    >>> tr.meta["sequence"], abs(tr.meta["phi_final"] + 10.0) < 1e-7
    ([-10.8, 10.8], True)
    """
    if headroom is not None:
        if u_max is not None:
            raise PlanningError(f"give u_max ({u_max!r}) or headroom ({headroom!r}), not both")
        u_max = u_max_of_headroom(params, headroom)
    phi0, phi1, u_max, dt_out = _check_move(params, phi0, phi1, u_max, dt_out)
    d = 1.0 if phi1 > phi0 else -1.0  # the sequence: d u_max towards phi1, then -d u_max
    _check_breakaway(params, phi0, d, u_max)
    arc1 = _arc_to_target(params, phi0, phi1, d, u_max)
    arc2 = _shoot_switch(params, arc1, phi0, phi1)
    t, phi, om, dom, u = _reference_table(params, arc1, arc2, dt_out)
    _, beta, beta_dot = kin.link_state(phi, om, params)
    meta = _move_meta(params, arc1, arc2, phi0, phi1, u_max, dt_out)
    tr = Trajectory(t, phi, om, dom, u, beta, beta_dot, meta)
    return on_sample_grid(tr, params) if on_grid else tr


def on_sample_grid(tr: Trajectory, params: DriveParams) -> Trajectory:
    """``tr`` slowed uniformly so that it lasts a whole number of samples (the fewest not
    shorter than it) of ``params.experiment.sample_rate``.

    Time scaled by ``s >= 1``: ``phi(t / s)``, speed over ``s``, acceleration over ``s^2`` (the
    reference's Hermite interpolation scales the same way), the voltage the model needs for
    it (:func:`~dsd_fmu.dynamics.omega_dot` is affine in it).  Slower needs less: every
    inertia and coupling term shrinks by ``s^2`` and the back-EMF by ``s``, so a feasible
    plan stays feasible.

    Examples
    --------
    >>> from dsd_fmu.params import nominal
    >>> p = nominal()
    >>> tr = plan(p, regime=2, on_grid=False)
    >>> g = on_sample_grid(tr, p)
    >>> round(g.t_final * p.experiment.sample_rate, 9), g.t_final - tr.t_final < 1e-3
    (519.0, True)
    """
    dt = 1.0 / float(params.experiment.sample_rate)
    t0, T = float(tr.t[0]), float(tr.t_final - tr.t[0])
    n = max(1, math.ceil(T / dt - 1e-9))
    s = n * dt / T
    m = dict(tr.meta)
    m.update(t_optimal=T, slowdown=s, t_final=t0 + n * dt)
    if m.get("t_switch") is not None:
        m["t_switch"] = t0 + (m["t_switch"] - t0) * s
    if m.get("switch_state") is not None:
        m["switch_state"] = [m["switch_state"][0], m["switch_state"][1] / s]
    om, dom = tr.omega / s, tr.domega / (s * s)
    om_dir = om.copy()  # at rest the motion's direction, as _reference_table
    om_dir[om == 0.0] = m.get("direction", 1) * np.finfo(float).tiny
    a0 = omega_dot(tr.phi, om_dir, 0.0 * om, params)
    a1 = omega_dot(tr.phi, om_dir, 1.0 + 0.0 * om, params)
    u = (dom - a0) / (a1 - a0)
    _, beta, beta_dot = kin.link_state(tr.phi, om, params)
    return Trajectory(t0 + (tr.t - t0) * s, tr.phi, om, dom, u, beta, beta_dot, m)


def _check_move(params, phi0, phi1, u_max, dt_out) -> tuple[float, float, float, float]:
    """The inputs of :func:`plan_move` as floats; a :class:`PlanningError` names a bad one."""
    phi0 = _finite("phi0", phi0)
    phi1 = _finite("phi1", phi1)
    u_max = _check_u_max(params, u_max)
    dt_out = _finite("dt_out", dt_out)
    if dt_out <= 0:
        raise PlanningError(f"dt_out must be > 0 s, got {dt_out:g}")
    if phi1 == phi0:
        raise PlanningError(f"phi1 = phi0 = {phi0:.9g} rad: nothing to move")
    return phi0, phi1, u_max, dt_out


def _check_breakaway(params, phi0, d, u_max) -> None:
    """The drive must break away from rest under ``d u_max``: drive torque > dry friction."""
    _, A0, F0 = terms_nb(phi0, 0.0, d * u_max, 0.0, params.vector())
    if d * A0 <= F0:
        raise PlanningError(
            f"u_max = {u_max:g} V cannot break the drive away from rest at "
            f"phi0 = {phi0:.6g} rad (drive torque {abs(A0):.3g} N m <= dry "
            f"friction {F0:.3g} N m at the motor)"
        )


def _arc_to_target(params, phi0, phi1, d, u_max) -> Arc:
    """Arc 1: from rest at ``phi0`` under ``d u_max`` until the rotor reaches ``phi1`` (the
    switch lies before); a :class:`PlanningError` if the drive stalls or takes too long."""
    arc1 = integrate_arc(params, phi0, 0.0, d * u_max, d, stop_phi=phi1)
    if arc1.reason != "phi":
        where = (
            f"stalls at phi = {arc1.y1[0]:.6g} rad"
            if arc1.reason == "zero"
            else f"does not get there within {MAX_ARC_TIME:g} s"
        )
        raise PlanningError(
            f"target phi1 = {phi1:.6g} rad is out of reach with u_max = "
            f"{u_max:g} V: the drive {where}"
        )
    return arc1


def _shoot_switch(params, arc1, phi0, phi1) -> Arc:
    """Arc 2: from the state of arc 1 at the switch time, under the opposite voltage, to rest
    exactly at ``phi1``.  The switch time (``arc2.t0``) is the root of ``phi_stop(t_s) - phi1``
    in ``[0, arc1.t1]`` (brentq, ``xtol =`` :data:`XTOL_SWITCH`)."""
    d = arc1.s

    def stop_arc(ts):
        ys = arc1(ts)[:, 0]
        return integrate_arc(params, ys[0], ys[1], -arc1.u, d, t0=ts)

    def miss(ts):
        if ts <= 0.0:
            return d * (phi0 - phi1)
        return d * (stop_arc(ts).y1[0] - phi1)

    t_s = brentq(miss, 0.0, arc1.t1, xtol=XTOL_SWITCH, rtol=4 * np.finfo(float).eps, maxiter=200)
    arc2 = stop_arc(t_s)
    if arc2.reason != "zero":
        raise PlanningError("the decelerating arc did not come to rest (numerical failure)")
    return arc2


def _reference_table(params, arc1, arc2, dt_out) -> tuple[np.ndarray, ...]:
    """``(t, phi, omega, domega, u)`` every ``dt_out`` s along arc 1 then arc 2, plus the
    switch time twice (left and right limits) and the end time."""
    t_s, t_f = arc2.t0, arc2.t1
    grid = np.arange(0.0, t_f, dt_out)
    g1 = grid[grid < t_s]
    g2 = grid[(grid > t_s) & (grid < t_f)]
    t = np.concatenate([g1, [t_s, t_s], g2, [t_f]])
    y = np.concatenate([arc1(np.append(g1, t_s)), arc2(np.concatenate([[t_s], g2, [t_f]]))], axis=1)
    phi, om = y[0], y[1]
    om[0], om[-1] = 0.0, 0.0
    u = np.concatenate([np.full(g1.size + 1, arc1.u), np.full(g2.size + 2, arc2.u)])
    # the model acceleration at the reference; at both ends omega = 0 and the motion's
    # direction is known, so take the slipping branch (omega_dot's stick/slip rule at rest
    # would pick sign(A), the wrong friction sign for the left limit at the stop)
    om_dir = om.copy()
    om_dir[0] = om_dir[-1] = arc1.s * np.finfo(float).tiny
    return t, phi, om, omega_dot(phi, om_dir, u, params), u


def _move_meta(params, arc1, arc2, phi0, phi1, u_max, dt_out) -> dict:
    """The ``meta`` of a planned move (see :func:`plan_move`)."""
    regimes = _regimes_between(params, phi0, phi1)
    t_s = arc2.t0
    return {
        "regime": regimes[0] if len(set(regimes)) == 1 else regimes,
        "regimes": regimes,
        "u_max": u_max,
        "u_supply": float(params.experiment.u_supply),
        "headroom": 1.0 - u_max / params.experiment.u_supply,
        "sequence": [arc1.u, arc2.u],
        "t_switch": float(t_s),
        "t_final": float(arc2.t1),
        "phi0": phi0,
        "phi_target": phi1,
        "phi_final": float(arc2.y1[0]),
        "switch_state": [float(v) for v in arc1(t_s)[:, 0]],
        "direction": int(arc1.s),
        "method": "shooting: DOP853 arcs, brentq on the switch time",
        "rtol": RTOL,
        "xtol_switch": XTOL_SWITCH,
        "dt_out": dt_out,
        "params": str(params.source),
    }


def plan(
    params: DriveParams,
    regime: int = 1,
    phi0: float | None = None,
    phi1: float | None = None,
    u_max: float | None = None,
    **kw,
) -> Trajectory:
    """Time-optimal move through one regime; the defaults are the paper's experiment.

    From rest at ``phi0`` (default ``params.phi0``, the extreme position) to ``phi1``
    (default: the far extreme position through ``regime``, see :func:`default_target`) with
    ``|u| <= u_max`` (default ``params.experiment.u_max``; or ``headroom=``, see
    :func:`plan_move`).  A move given explicitly must stay
    inside ``regime`` (its ends may sit on extreme positions, or within :data:`SNAP` of
    them); use :func:`plan_move` for
    moves across extreme positions.

    Examples
    --------
    >>> from dsd_fmu.params import nominal
    >>> tr = plan(nominal(), regime=2)
    >>> tr.meta["regime"], tr.meta["sequence"], round(tr.meta["t_final"], 3)
    (2, [-10.8, 10.8], 0.519)
    """
    if regime not in (1, 2):
        raise PlanningError(f"regime must be 1 or 2, got {regime!r}")
    if regime == 2 and params.fixed_ratio:
        raise PlanningError("a fixed-ratio drive has only regime 1")
    phi0 = params.phi0 if phi0 is None else _finite("phi0", phi0)
    phi1 = default_target(params, regime, phi0) if phi1 is None else _finite("phi1", phi1)
    if phi1 != phi0:
        regs = _regimes_between(params, phi0, phi1, tol=SNAP)
        if regs != [regime]:
            raise PlanningError(
                f"the move {phi0:.6g} -> {phi1:.6g} rad passes through regimes "
                f"{regs}, not only regime {regime}; use plan_move for moves "
                "across extreme positions (dsd plan --cross)"
            )
    tr = plan_move(params, phi0, phi1, u_max, **kw)
    tr.meta["regime"] = regime  # a start within SNAP of the extreme is still this regime
    return tr


#: The default move of a fixed-ratio drive (which has no extreme positions): one radian of the
#: output, forward from ``experiment.phi0`` (``K_G |K_D|`` rad of rotor).
FIXED_RATIO_MOVE = 1.0


def move_start(params: DriveParams, regime: int) -> float:
    """Where the paper's move through ``regime`` starts for a rig resting at
    ``experiment.phi0``: ``phi0`` itself on (within :data:`SNAP` of) an extreme position, else
    the nearer of the two extreme positions that bound the crank's arc around ``phi0``.

    Both ends of that arc are reached without leaving the regime the rig rests in, and each
    extreme position borders both regimes, so every regime's move can start there (the rig
    is brought there first; that positioning move is not part of the plan).  A fixed-ratio
    drive has no extreme position: ``phi0``.

    >>> from dsd_fmu.params import nominal
    >>> p = nominal()
    >>> move_start(p, 1) == p.phi0                        # the paper's start: an extreme
    True
    >>> q = p.with_values({"experiment.phi0": 0.0})      # crank angle 0: inside regime 1
    >>> round(move_start(q, 1), 4), round(move_start(q, 2), 4)
    (-145.3999, -145.3999)
    """
    phi0 = params.phi0
    if params.fixed_ratio:
        return phi0
    x_e = _nearest_extreme(params, phi0)
    if abs(x_e - phi0) <= SNAP:
        return phi0
    ends = [_next_boundary(params, phi0, d) for d in (-1, +1)]
    return float(min(ends, key=lambda x: abs(x - phi0)))


def headroom_warning(params: DriveParams, traj: Trajectory) -> str | None:
    """The warning for a plan whose bound ``u_max`` lies within :data:`THIN_HEADROOM` of the
    supply (the feedback has no voltage left), with what 10 % headroom would cost in move
    time; None when the plan leaves headroom.

    >>> from dsd_fmu.params import nominal
    >>> p = nominal()                                    # the paper's 10.8 V of 12 V
    >>> headroom_warning(p, plan(p, 2)) is None
    True
    >>> print(headroom_warning(p, plan(p, 2, u_max=12.0)))  # doctest: +ELLIPSIS
    regime 2: the plan uses u_max = 12 V of the 12 V supply (0.0 % headroom): no voltage is left for feedback; 10 % headroom (--headroom 10, u_max = 10.8 V) makes the move 0.0... s longer (0.519 s)
    """
    m = traj.meta
    u_s = float(params.experiment.u_supply)
    u_max = float(m.get("u_max", params.experiment.u_max))
    if u_max < (1.0 - THIN_HEADROOM) * u_s:
        return None
    msg = (
        f"regime {m.get('regime', 1)}: the plan uses u_max = {u_max:g} V of the {u_s:g} V "
        f"supply ({100 * (1 - u_max / u_s):.1f} % headroom): no voltage is left for feedback"
    )
    u10 = u_max_of_headroom(params, 0.1)
    try:
        slower = plan_move(params, m["phi0"], m["phi_target"], u10, dt_out=m.get("dt_out", 1e-4))
    except (PlanningError, KeyError):
        return msg + "; plan with headroom (--headroom 10) to leave the feedback some"
    return msg + (
        f"; 10 % headroom (--headroom 10, u_max = {u10:g} V) makes the move "
        f"{slower.t_final - traj.t_final:.3g} s longer ({slower.t_final:.3g} s)"
    )


def plan_moves(params: DriveParams, regimes, **kw) -> tuple[dict, dict]:
    """``(plans, unplanned)``: :func:`default_move` of each regime, and for each regime that
    cannot be planned the reason (a :class:`PlanningError`'s text), so that one regime out
    of reach does not stop the others.  ``kw`` goes to :func:`default_move`."""
    plans, unplanned = {}, {}
    for regime in regimes:
        try:
            plans[regime] = default_move(params, regime, **kw)
        except PlanningError as e:
            unplanned[regime] = str(e)
    return plans, unplanned


def default_move(params: DriveParams, regime: int = 1, **kw) -> Trajectory:
    """The move ``dsd validate`` and the pipeline plan when none is given.

    A crank drive: the paper's move through ``regime`` (:func:`plan`), from
    :func:`move_start` (``experiment.phi0``, or the nearest extreme position when the rig
    rests inside a regime; ``meta["phi_rest"]`` then keeps ``phi0``).  A fixed-ratio drive
    (regime 1 only): :data:`FIXED_RATIO_MOVE` rad of the output forward from its start.
    On the sample grid (``on_grid=True`` unless ``kw`` says otherwise, :func:`on_sample_grid`):
    the move a sampled controller can stop at.

    >>> from dsd_fmu.params import DriveParams, nominal
    >>> d = nominal().to_dict(); d["geometry"] = {"K_G": 25.0, "K_D": 1.0}
    >>> _ = d["link"].pop("regime2"); d["experiment"]["phi0"] = 0.0
    >>> tr = default_move(DriveParams.from_dict(d))
    >>> round(tr.meta["phi_target"], 6), tr.meta["regime"]
    (25.0, 1)
    """
    kw.setdefault("on_grid", True)
    if not params.fixed_ratio:
        start = move_start(params, regime)
        if start == params.phi0:
            return plan(params, regime, **kw)
        tr = plan(params, regime, phi0=start, **kw)
        tr.meta["phi_rest"] = float(params.phi0)
        return tr
    if regime != 1:
        raise PlanningError("a fixed-ratio drive has only regime 1")
    phi0 = params.phi0
    step = FIXED_RATIO_MOVE * params.geometry.K_G * abs(params.geometry.K_D)
    return plan(params, 1, phi0=phi0, phi1=phi0 + step, **kw)
