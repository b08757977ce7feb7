"""Simulation of the drive for a voltage input (and an optional external link torque).

Two integrators of the same equations (:mod:`dsd_fmu.dynamics`):

``method="rk4"`` (default, fast)
    Compiled fixed-step RK4 on the sample grid with ``substeps`` steps per sample; the input is
    held constant over each sample (zero-order hold, as a digital controller or a PWM stage
    applies it).  Dry friction is handled by stick/slip: a speed zero crossing inside a substep
    is located by regula falsi on the RK4 step length, the drive stops there and sticks while
    ``|A| <= F``.  Cost of the approximation: global error O(h^4) in smooth motion; the kink of
    the right-hand side at a regime change adds an O(h^2) local error, the located zero crossing
    an O(h^5) one.  With the default 8 substeps at 1 kHz (h = 125 us, motor time constant about
    16 ms) the position error against the reference is about 1e-10 rad on the paper's moves
    (fourth order: 4e-7 rad with 1 substep, 1.5e-9 with 4).

``method="reference"``
    scipy ``solve_ivp`` (DOP853, ``rtol=1e-11``) restarted at every input breakpoint and at every
    speed zero crossing (event location), with the stick/slip decision taken exactly there.
    Slow; used as the ground truth the FMU and the fast integrator are tested against.

Examples
--------
>>> from dsd_fmu.params import nominal
>>> import numpy as np
>>> p = nominal()
>>> t = np.arange(0, 1.183, 1e-3)
>>> r = simulate(p, t, np.where(t < 1.165, 10.8, -10.8))
>>> r.to_pandas().columns[:4].tolist()
['time', 'phi', 'omega', 'alpha']
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numba
import numpy as np
import pandas as pd
from numpy.typing import ArrayLike
from scipy.integrate import solve_ivp

from . import kinematics as kin
from .dynamics import current, link_arrays, terms_nb
from .errors import UserError
from .params import DriveParams

__all__ = [
    "SimResult",
    "simulate",
    "simulate_zoh",
    "encoder_counts",
    "step_profile",
    "paper_bang_bang",
]


# ---- compiled fixed-step kernel ----------------------------------------------------------
@numba.njit(cache=True)
def _acc(phi, om, u, m, P, s):
    M, A, F = terms_nb(phi, om, u, m, P)
    return (A - F * s) / M


@numba.njit(cache=True)
def _rk4(phi, om, u, m, P, s, h):
    k1p, k1o = om, _acc(phi, om, u, m, P, s)
    k2p, k2o = om + 0.5 * h * k1o, _acc(phi + 0.5 * h * k1p, om + 0.5 * h * k1o, u, m, P, s)
    k3p, k3o = om + 0.5 * h * k2o, _acc(phi + 0.5 * h * k2p, om + 0.5 * h * k2o, u, m, P, s)
    k4p, k4o = om + h * k3o, _acc(phi + h * k3p, om + h * k3o, u, m, P, s)
    return (
        phi + h / 6.0 * (k1p + 2 * k2p + 2 * k3p + k4p),
        om + h / 6.0 * (k1o + 2 * k2o + 2 * k3o + k4o),
    )


@numba.njit(cache=True)
def _slip_sign(phi, om, u, m, P):
    """Friction sign for the next step: sign(omega), or at rest sign(A) / 0 when stuck."""
    if om > 0.0:
        return 1.0
    if om < 0.0:
        return -1.0
    M, A, F = terms_nb(phi, 0.0, u, m, P)
    if abs(A) <= F:
        return 0.0
    return 1.0 if A > 0.0 else -1.0


@numba.njit(cache=True)
def substep(phi, om, u, m, P, h):
    """Advance (phi, omega) by ``h`` with constant input, stick/slip at zero speed."""
    s = _slip_sign(phi, om, u, m, P)
    if s == 0.0:
        return phi, 0.0
    phi1, om1 = _rk4(phi, om, u, m, P, s, h)
    if om1 * s >= 0.0:
        return phi1, om1
    # speed crossed zero inside the step: locate the crossing (Illinois regula falsi on the
    # RK4 sub-step length, a few iterations to ~1e-12 of h), stop there, then stick or reverse
    lo, hi, wlo, whi = 0.0, 1.0, om, om1
    theta = 1.0
    side = 0
    for _ in range(12):
        theta = lo + (hi - lo) * wlo / (wlo - whi) if wlo != whi else 0.5 * (lo + hi)
        _, w = _rk4(phi, om, u, m, P, s, theta * h)
        if w * s > 0.0:
            lo, wlo = theta, w
            if side == -1:
                whi *= 0.5
            side = -1
        else:
            hi, whi = theta, w
            if side == 1:
                wlo *= 0.5
            side = 1
        if hi - lo < 1e-12 or abs(w) < 1e-12 * (abs(om) + 1.0):
            break
    phic, _ = _rk4(phi, om, u, m, P, s, theta * h)
    rest = (1.0 - theta) * h
    s2 = _slip_sign(phic, 0.0, u, m, P)
    if s2 == 0.0 or rest <= 0.0:
        return phic, 0.0
    phi2, om2 = _rk4(phic, 0.0, u, m, P, s2, rest)
    if om2 * s2 < 0.0:  # cannot reverse twice within one substep: it sticks
        return phic, 0.0
    return phi2, om2


@numba.njit(cache=True)
def simulate_zoh(P, phi0, om0, u, m_ext, dt, nsub):
    """Compiled ZOH simulation: states at ``k*dt`` for ``k = 0..len(u)``.

    ``u[k]`` and ``m_ext[k]`` act on ``[k dt, (k+1) dt)``; ``nsub`` RK4 substeps per sample.
    """
    n = u.shape[0]
    phi = np.empty(n + 1)
    om = np.empty(n + 1)
    phi[0] = phi0
    om[0] = om0
    h = dt / nsub
    p, o = phi0, om0
    for k in range(n):
        for _ in range(nsub):
            p, o = substep(p, o, u[k], m_ext[k], P, h)
        phi[k + 1] = p
        om[k + 1] = o
    return phi, om


# ---- results -----------------------------------------------------------------------------
@dataclass
class SimResult:
    """Time histories of a simulation; derived signals are computed from (phi, omega)."""

    params: DriveParams
    t: np.ndarray
    phi: np.ndarray
    omega: np.ndarray
    u: np.ndarray
    m_ext: np.ndarray

    @property
    def link(self) -> kin.LinkState:
        """``(alpha, beta, beta_dot)`` of the link (:func:`dsd_fmu.kinematics.link_state`)."""
        return kin.link_state(self.phi, self.omega, self.params)

    @property
    def alpha(self) -> np.ndarray:
        return self.link.alpha

    @property
    def g(self) -> np.ndarray:
        return link_arrays(self.phi, self.params)[0]

    @property
    def regime(self) -> np.ndarray:
        return link_arrays(self.phi, self.params)[2]

    @property
    def beta(self) -> np.ndarray:
        return self.link.beta

    @property
    def beta_dot(self) -> np.ndarray:
        return self.link.beta_dot

    @property
    def current(self) -> np.ndarray:
        return current(self.omega, self.u, self.params)

    @property
    def encoder(self) -> np.ndarray:
        return encoder_counts(self.phi, self.params.encoder.counts_per_rev)

    def to_pandas(self) -> pd.DataFrame:
        """Columns: time, phi, omega, alpha, beta, beta_dot, regime, current, voltage, M_ext."""
        alpha, beta, beta_dot = self.link
        return pd.DataFrame(
            {
                "time": self.t,
                "phi": self.phi,
                "omega": self.omega,
                "alpha": alpha,
                "beta": beta,
                "beta_dot": beta_dot,
                "regime": self.regime,
                "current": self.current,
                "voltage": self.u,
                "M_ext": self.m_ext,
            }
        )


def encoder_counts(phi: ArrayLike, counts_per_rev: int, phi_ref: float = 0.0) -> np.ndarray:
    """Quantized encoder reading: ``floor((phi - phi_ref) * counts_per_rev / 2 pi)`` (int64)."""
    counts = np.floor((np.asarray(phi, float) - phi_ref) * counts_per_rev / (2 * np.pi))
    return counts.astype(np.int64)


# ---- inputs ------------------------------------------------------------------------------
def step_profile(steps: Sequence[tuple[float, float]]) -> Callable[[ArrayLike], np.ndarray]:
    """Piecewise-constant input from ``[(t_start, value), ...]``; ``.breakpoints`` lists the
    switch times so the reference integrator restarts there.  Zero before the first step.

    >>> f = step_profile([(0.0, 10.8), (1.165, -10.8)])
    >>> f([-1.0, 0.0, 1.2]).tolist(), f.breakpoints.tolist()
    ([0.0, 10.8, -10.8], [0.0, 1.165])
    """
    ts = np.array([s[0] for s in steps], float)
    vs = np.array([s[1] for s in steps], float)
    if ts.size == 0:
        raise UserError("a step profile needs at least one step (t_start, value), got none")
    if not (np.all(np.isfinite(ts)) and np.all(np.isfinite(vs))):
        i = int(np.flatnonzero(~(np.isfinite(ts) & np.isfinite(vs)))[0])
        raise UserError(f"step {i + 1} ({ts[i]:g} s, {vs[i]:g}): times and values must be finite")
    if np.any(np.diff(ts) <= 0):
        i = int(np.flatnonzero(np.diff(ts) <= 0)[0]) + 1
        raise UserError(
            f"step {i + 1} starts at {ts[i]:g} s, not after step {i} at "
            f"{ts[i - 1]:g} s: step times must be strictly increasing"
        )

    def f(t):
        i = np.searchsorted(ts, t, side="right") - 1
        return np.where(i < 0, 0.0, vs[np.clip(i, 0, None)])

    f.breakpoints = ts
    return f


def paper_bang_bang(regime: int) -> tuple[Callable[[ArrayLike], np.ndarray], float]:
    """The paper's time-optimal voltages of eq. (23) as a step profile and its end time."""
    if regime == 1:
        return step_profile([(0.0, 10.8), (1.165, -10.8)]), 1.183
    if regime == 2:
        return step_profile([(0.0, -10.8), (0.500, 10.8)]), 0.518
    raise UserError(f"regime must be 1 or 2, got {regime!r}")


def _as_fun(x):
    if callable(x):
        return x
    return None


def _check_times(t) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise UserError(f"t must be a 1-D array of >= 2 times (s), got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        i = int(np.flatnonzero(~np.isfinite(t))[0])
        raise UserError(f"t must be finite, got t[{i}] = {t[i]}")
    if np.any(np.diff(t) <= 0):
        i = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise UserError(
            f"t must be strictly increasing, got t[{i}] = {t[i]:.9g} s after "
            f"t[{i - 1}] = {t[i - 1]:.9g} s"
        )
    return t


def _sampled(name, x, fun, t) -> np.ndarray:
    """Input ``x`` at the times ``t``: ``fun(t)`` for a function, else ``x`` broadcast to the
    shape of ``t`` (a number or an array like ``t``)."""
    what = f"{name} must be a number, a function of time or an array of the shape of t {t.shape}"
    try:
        a = np.asarray(fun(t) if fun is not None else x, dtype=float)
        if fun is None:
            a = np.broadcast_to(a, t.shape).copy()
    except (TypeError, ValueError):
        raise UserError(f"{what}, got {type(x).__name__} {np.shape(x)}") from None
    if a.shape != t.shape:
        raise UserError(f"{what}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        i = int(np.flatnonzero(~np.isfinite(a))[0])
        raise UserError(f"{name} must be finite, got {name}[{i}] = {a[i]} at t = {t[i]:g} s")
    return a


def _initial_value(name, v) -> float:
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise UserError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(v):
        raise UserError(f"the initial state must be finite, got {name} = {v!r}")
    return v


def _uniform_step(t) -> float:
    """The step of the uniform grid ``t`` (method ``"rk4"`` needs one)."""
    dts = np.diff(t)
    dt = dts.mean()
    if np.max(np.abs(dts - dt)) > 1e-9 * max(dt, 1.0):
        raise UserError(
            f"method='rk4' needs a uniform time grid, got steps from "
            f"{dts.min():.9g} to {dts.max():.9g} s; use method='reference'"
        )
    return dt


# ---- entry point ---------------------------------------------------------------------------
def simulate(
    params: DriveParams,
    t: ArrayLike,
    u: ArrayLike | Callable,
    m_ext: ArrayLike | Callable = 0.0,
    *,
    phi0: float | None = None,
    omega0: float = 0.0,
    method: str = "rk4",
    substeps: int = 8,
    rtol: float = 1e-11,
    atol: float = 1e-12,
) -> SimResult:
    """Simulate the drive on the time grid ``t``.

    Parameters
    ----------
    params : DriveParams
    t : array of output times, increasing (uniform for ``method="rk4"``).
    u : array like ``t`` (held from ``t[k]`` to ``t[k+1]``) or callable ``u(t)`` (V).
        With ``method="rk4"`` a callable is sampled at ``t[k]``.
    m_ext : scalar, array like ``t`` or callable: external torque on the link (N m).
    phi0, omega0 : initial state; ``phi0=None`` takes ``params.phi0``.
    method : ``"rk4"`` (compiled, fast) or ``"reference"`` (solve_ivp with event location).
    substeps : RK4 steps per sample of ``t`` (``method="rk4"``).

    A bad input raises :class:`~dsd_fmu.errors.UserError` naming it.
    """
    t = _check_times(t)
    phi0 = _initial_value("phi0", params.phi0 if phi0 is None else phi0)
    omega0 = _initial_value("omega0", omega0)
    ufun, mfun = _as_fun(u), _as_fun(m_ext)
    u_s, m_s = _sampled("u", u, ufun, t), _sampled("m_ext", m_ext, mfun, t)
    P = params.vector()
    if method == "rk4":
        if not (
            isinstance(substeps, (int, np.integer))
            and not isinstance(substeps, bool)
            and substeps >= 1
        ):
            raise UserError(f"substeps must be a whole number >= 1, got {substeps!r}")
        # simulate_zoh returns the states at t[0], ..., t[-1]: len(u_s) - 1 samples
        phi, om = simulate_zoh(
            P, phi0, omega0, u_s[:-1].copy(), m_s[:-1].copy(), _uniform_step(t), int(substeps)
        )
    elif method == "reference":
        phi, om = _reference(P, t, u_s, m_s, ufun, mfun, phi0, omega0, rtol, atol)
    else:
        raise UserError(f"method must be 'rk4' or 'reference', got {method!r}")
    return SimResult(params, t, phi, om, u_s, m_s)


def _reference(P, t, u_s, m_s, ufun, mfun, phi0, om0, rtol, atol):
    # Breakpoints: every sample for sampled signals, the declared ones for callables.
    bps = {t[0], t[-1]}
    for fun in (ufun, mfun):
        if fun is None:
            bps.update(t.tolist())
        else:
            bps.update(b for b in getattr(fun, "breakpoints", []) if t[0] < b < t[-1])
    bps = np.array(sorted(bps))

    def held(fun, samples):
        if fun is not None:
            return lambda tt: float(fun(tt))
        return lambda tt: float(
            samples[min(max(np.searchsorted(t, tt, side="right") - 1, 0), len(t) - 1)]
        )

    uf, mf = held(ufun, u_s), held(mfun, m_s)
    phi_out = np.empty_like(t)
    om_out = np.empty_like(t)
    y = np.array([phi0, om0])
    for a, b in zip(bps[:-1], bps[1:]):
        # a held sample is fixed over the segment; a callable is evaluated inside [a, b) (its
        # value at b belongs to the next segment)
        lo, hi, mid = a, np.nextafter(b, a), 0.5 * (a + b)
        useg = _clamped(uf, lo, hi) if ufun else _const(uf(mid))
        mseg = _clamped(mf, lo, hi) if mfun else _const(mf(mid))
        y = _segment(P, a, b, y, useg, mseg, t, phi_out, om_out, rtol, atol)
    phi_out[-1], om_out[-1] = y
    return phi_out, om_out


def _const(v):
    return lambda tt: v


def _clamped(f, lo, hi):
    return lambda tt: f(min(max(tt, lo), hi))


def _segment(P, a, b, y, uf, mf, t, phi_out, om_out, rtol, atol):
    """Integrate one input segment [a, b], splitting at speed zero crossings."""
    tc = a
    sel_all = (t >= a) & (t < b)
    forced = 0.0  # slip direction right after a breakaway
    while tc < b:
        phi, om = float(y[0]), float(y[1])
        if om == 0.0 and forced != 0.0:
            s, forced = forced, 0.0
        else:  # sign(omega); at rest sign(A), or 0 while stuck
            s = _slip_sign(phi, om, uf(tc), mf(tc), P)
        if s == 0.0:
            te = _breakaway_time(P, phi, tc, b, uf, mf, rtol, atol)
            sel = sel_all & (t >= tc) & (t < te)
            phi_out[sel], om_out[sel] = phi, 0.0
            if te >= b:
                return np.array([phi, 0.0])
            tc = te
            # at breakaway |A| = F and rising: slip in the direction of A
            tb = tc + 1e-9 * (b - tc)
            M, A, F = terms_nb(phi, 0.0, uf(tb), mf(tb), P)
            forced = 1.0 if A > 0 else -1.0
            y = np.array([phi, 0.0])
            continue
        sol = _slip(P, tc, b, y, s, uf, mf, rtol, atol)
        te = sol.t[-1]
        sel = sel_all & (t >= tc) & (t < te)
        if sel.any():
            yy = sol.sol(t[sel])
            phi_out[sel], om_out[sel] = yy[0], yy[1]
        if sol.status != 1:
            return sol.y[:, -1].copy()
        # stopped: omega exactly zero, decide stick/slip there
        y = np.array([sol.y_events[0][0][0], 0.0])
        tc = te
        if te >= b:
            return y
    return y


def _breakaway_time(P, phi, tc, b, uf, mf, rtol, atol) -> float:
    """First time in ``[tc, b]`` at which the drive stuck at ``phi`` breaks away,
    ``|A(t)| > F`` (only possible if the input varies); ``b`` if it stays stuck."""

    def brk(tt, yy):
        M, A, F = terms_nb(phi, 0.0, uf(tt), mf(tt), P)
        return abs(A) - F

    brk.terminal, brk.direction = True, 1
    sol = solve_ivp(
        lambda tt, yy: [0.0],
        (tc, b),
        [0.0],
        events=brk,
        rtol=rtol,
        atol=atol,
        max_step=(b - tc) / 4,
    )
    return sol.t_events[0][0] if sol.t_events[0].size else b


def _slip(P, tc, b, y, s, uf, mf, rtol, atol):
    """DOP853 from ``(tc, y)`` to ``b`` with friction sign ``s``, ending where the speed
    falls to zero (``status == 1``)."""

    def rhs(tt, yy):
        M, A, F = terms_nb(yy[0], yy[1], uf(tt), mf(tt), P)
        return [yy[1], (A - F * s) / M]

    def zero(tt, yy):
        return yy[1]

    zero.terminal, zero.direction = True, -s
    sol = solve_ivp(
        rhs, (tc, b), y, method="DOP853", rtol=rtol, atol=atol, events=zero, dense_output=True
    )
    if not sol.success:
        raise RuntimeError(f"reference integration failed at t={tc}: {sol.message}")
    return sol
