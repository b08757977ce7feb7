"""Output-error refinement: simulate the model with the logged voltage, fit encoder angles.

The per-volt parameters (:mod:`sysid.model`) are refined by scipy ``least_squares``
(trust-region reflective, bounds) on the difference between the simulated rotor angle and
the encoder's cell centres, all logs at once (multi-experiment), simulating with the compiled
:func:`dsd_fmu.simulate.simulate_zoh` kernel (ZOH input, stick/slip dry friction).

Segments (multiple shooting): each log is cut into segments of ``segment`` seconds, each
simulated from the RTS-smoothed state at its start.  Why: an error in the logged voltage
integrates twice into a drifting angle, so one simulation over 20 s fits the drift, not the
dynamics; restarting every second keeps the residual at the scale of the dynamics.  The
residuals of one segment are correlated, those of different segments nearly independent, so
the covariance is cluster-robust over segments: the jackknife (CR3) form
``(S-1)/S sum_s d_s d_s'`` with the leave-one-segment-out step
``d_s = (J'J - J_s'J_s)^-1 J_s' r_s`` (not ``s^2 (J'J)^-1``, which assumes white residuals and
gives intervals far too narrow, nor the plain sandwich, which is too narrow for parameters
seen in few segments, such as regime 2's).

Several starts against local minima: the inverse-LS estimate and ``starts - 1`` random
multiplicative perturbations of it (log-normal, 30 %), each fitted on every 4th segment (a
quarter of the data: enough to tell minima apart, a quarter of the cost); the lowest wins and
is refined on all segments.  Every start's cost is reported.

>>> from sysid.synth import synth_log, true_params
>>> from sysid.kalman import smooth_log
>>> from sysid.model import theta_names, theta_of
>>> p = true_params(); df, tr = synth_log(p, seed=0, duration=6.0)
>>> est = smooth_log(df.time, df.encoder, 8000)
>>> u = np.concatenate([[0.0], df.voltage.to_numpy()[:-1]])
>>> th0 = {k: v * 1.1 for k, v in theta_of(p).items() if k != "u0"}
>>> fit = fit_output_error([est], [u], [df.time.to_numpy()], p.vector(), theta_names(False, False), th0, starts=1)
>>> abs(fit.theta["a_M"] / theta_of(p)["a_M"] - 1) < 0.03
True
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numba
import numpy as np
from scipy.optimize import least_squares

from dsd_fmu.simulate import substep

from .model import pack_theta

__all__ = ["OutputErrorFit", "fit_output_error", "simulate_segments", "simulate_log",
           "lower_bound"]


@numba.njit(cache=True)
def simulate_segments(P, starts, phi0, om0, u, dt, nsub):
    """Angles of a log simulated segment by segment (restart at ``starts[j]`` from
    ``phi0[j], om0[j]``; ``u[k]`` acts on ``[k dt, (k+1) dt)``)."""
    n = u.shape[0]
    out = np.empty(n)
    h = dt / nsub
    m = 0.0
    nseg = starts.shape[0]
    for j in range(nseg):
        a = starts[j]
        b = starts[j + 1] if j + 1 < nseg else n
        p, o = phi0[j], om0[j]
        out[a] = p
        for k in range(a, b - 1):
            for _ in range(nsub):
                p, o = substep(p, o, u[k], m, P, h)
            out[k + 1] = p
    return out


@numba.njit(cache=True)
def _simulate_selected(P, starts, ends, phi0, om0, u, dt, nsub):
    """Angles of the segments ``[starts[j], ends[j])`` only, concatenated."""
    total = 0
    for j in range(starts.shape[0]):
        total += ends[j] - starts[j]
    out = np.empty(total)
    h = dt / nsub
    i = 0
    for j in range(starts.shape[0]):
        p, o = phi0[j], om0[j]
        out[i] = p
        i += 1
        for k in range(starts[j], ends[j] - 1):
            for _ in range(nsub):
                p, o = substep(p, o, u[k], 0.0, P, h)
            out[i] = p
            i += 1
    return out


def simulate_log(theta, P_template, est, u, dt, segment=None, nsub=1):
    """Simulated angle of one log (whole log from its first smoothed state if no segment)."""
    n = len(u)
    L = n if segment is None else max(int(round(segment / dt)), 2)
    starts = np.arange(0, n, L, dtype=np.int64)
    P = pack_theta(theta, P_template)
    uu = np.asarray(u, float) + theta.get("u0", 0.0)
    return simulate_segments(P, starts, est.phi[starts].copy(), est.omega[starts].copy(),
                             uu, dt, nsub), starts


def lower_bound(name: str) -> float:
    """Physical lower bounds: inertias > 0, friction and damping >= 0, offset free."""
    if name == "u0":
        return -np.inf
    return 1e-12 if name.startswith("a_") else 0.0


@dataclass
class OutputErrorFit:
    """Refined per-volt parameters with their covariance (order ``names``)."""
    theta: dict
    names: list
    cov: np.ndarray
    cov_white: np.ndarray
    std: dict
    cost: float
    start_costs: list
    nfev: int
    n_segments: int
    rms_counts: float
    residuals: list          # per log, rad
    effect_to_noise: dict    # RMS of a parameter's first-order effect / RMS residual

    def corr(self):
        d = np.sqrt(np.diag(self.cov))
        return self.cov / np.outer(d, d)


def fit_output_error(states, voltages, times, P_template, names, theta0, fixed=None,
                     segment=1.0, starts=3, nsub=1, seed=0, counts_per_rev=8000,
                     progress=None, fit_initial_speed=False) -> OutputErrorFit:
    """Fit ``names`` (per-volt) from ``theta0`` on all logs; ``fixed`` per-volt values held.

    With ``fit_initial_speed`` every segment's initial speed is a nuisance parameter (an
    offset to the smoothed speed), so the smoother's error at a segment start does not leak
    into the parameters; its Jacobian columns are found all at once (a segment's start only
    moves that segment), so they cost one simulation per Jacobian.
    ``progress``: a callable taking a line of text.
    """
    fixed = dict(fixed or {})
    q = 2 * math.pi / counts_per_rev
    sig = q / math.sqrt(12.0)
    W_UNIT = 0.1                       # rad/s per unit of a scaled initial-speed offset
    dts = [float(np.mean(np.diff(t))) for t in times]
    p = len(names)
    scale = np.array([max(abs(theta0[n]), 1e-9) for n in names])
    seg_len = [max(int(round(segment / dt)), 2) for dt in dts]
    seg_starts = [np.arange(0, len(u), L, dtype=np.int64) for u, L in zip(voltages, seg_len)]
    nseg_log = [len(a) for a in seg_starts]
    S = int(sum(nseg_log)) if fit_initial_speed else 0
    lb = np.concatenate([np.array([lower_bound(n) for n in names]) / scale, np.full(S, -np.inf)])
    ub = np.full(p + S, np.inf)
    # rows of each segment in the stacked residual, and its column
    rows = []
    off = 0
    for u, a in zip(voltages, seg_starts):
        n = len(u)
        for j, st in enumerate(a):
            rows.append((off + st, off + (a[j + 1] if j + 1 < len(a) else n)))
        off += n
    neval = [0]

    def unpack(x):
        th = dict(fixed)
        th.update({n: float(v) for n, v in zip(names, x[:p] * scale)})
        return th

    def resid(x, per_log=False):
        th = unpack(x)
        P = pack_theta(th, P_template)
        out, k = [], p
        for est, u, dt, a in zip(states, voltages, dts, seg_starts):
            om0 = est.omega[a].copy()
            if S:
                om0 += W_UNIT * x[k:k + len(a)]
                k += len(a)
            uu = np.asarray(u, float) + th.get("u0", 0.0)
            sim = simulate_segments(P, a, est.phi[a].copy(), om0, uu, dt, nsub)
            out.append((sim - est.z) / sig)
        neval[0] += 1
        if progress and neval[0] % 50 == 0:
            c = 0.5 * sum(float(r @ r) for r in out)
            progress(f"  output error: {neval[0]} simulations, cost {c:.6g}")
        return out if per_log else np.concatenate(out)

    # every SUBSET-th segment: where the extra starts look for other minima (cheaper)
    SUBSET = 4
    sub = []
    for est, u, a, L in zip(states, voltages, seg_starts, seg_len):
        st = a[::SUBSET].copy()
        en = np.minimum(st + L, len(u)).astype(np.int64)
        idx = np.concatenate([np.arange(x0_, x1_) for x0_, x1_ in zip(st, en)])
        sub.append((st, en, idx))

    def resid_sub(x):
        th = unpack(x)
        P = pack_theta(th, P_template)
        out = []
        for est, u, dt, (st, en, idx) in zip(states, voltages, dts, sub):
            uu = np.asarray(u, float) + th.get("u0", 0.0)
            sim = _simulate_selected(P, st, en, est.phi[st].copy(), est.omega[st].copy(), uu,
                                     dt, nsub)
            out.append((sim - est.z[idx]) / sig)
        neval[0] += 1
        return np.concatenate(out)

    def jac(x):
        r0 = resid(x)
        J = np.zeros((r0.size, p + S))
        for j in range(p):
            h = 1e-4 * max(abs(x[j]), 1e-2)
            xp = x.copy()
            xp[j] += h
            J[:, j] = (resid(xp) - r0) / h
        if S:
            h = 1e-2
            xp = x.copy()
            xp[p:] += h
            d = (resid(xp) - r0) / h
            for c, (a, b) in enumerate(rows):
                J[a:b, p + c] = d[a:b]
        return J

    x0 = np.concatenate([np.array([theta0[n] for n in names]) / scale, np.zeros(S)])
    x0[:p] = np.maximum(x0[:p], lb[:p] + 1e-9)
    rng = np.random.default_rng(seed)
    cands = [x0]
    for _ in range(max(starts, 1) - 1):
        xc = x0.copy()
        xc[:p] = np.maximum(x0[:p] * np.exp(0.3 * rng.standard_normal(p)), lb[:p] + 1e-9)
        cands.append(xc)
    costs = []
    if len(cands) > 1 and not S:
        # several starts on every 4th segment, then the best one refined on all data
        subs = []
        for k, xs in enumerate(cands):
            r = least_squares(resid_sub, xs[:p], bounds=(lb[:p], ub[:p]), x_scale="jac",
                              diff_step=1e-4, xtol=1e-6, ftol=1e-8, max_nfev=25 * (p + 1))
            subs.append(r)
            costs.append(float(r.cost))
            if progress:
                progress(f"  output error: start {k + 1}/{len(cands)} (every {SUBSET}th "
                         f"segment): cost {r.cost:.6g}")
        cands = [subs[int(np.argmin(costs))].x]
    best = None
    for xs in cands:
        r = least_squares(resid, xs, jac=jac, bounds=(lb, ub), x_scale="jac",
                          xtol=1e-8, ftol=1e-10, max_nfev=40)
        if progress:
            progress(f"  output error: all segments: cost {r.cost:.6g} ({r.nfev} iterations, "
                     f"status {r.status})")
        if len(costs) < len(cands) or S:
            costs.append(float(r.cost))
        if best is None or r.cost < best.cost:
            best = r
    x = best.x
    J = jac(x)
    res = resid(x, per_log=True)
    rall = np.concatenate(res)
    # cluster-robust covariance over segments, jackknife form (CR3, see module docstring)
    H = J.T @ J
    JTJi = np.linalg.pinv(H)
    B = np.zeros((p + S, p + S))
    for a, b in rows:
        Jg = J[a:b]
        g = Jg.T @ rall[a:b]
        try:
            d = np.linalg.solve(H - Jg.T @ Jg, g)      # leave-one-segment-out step
        except np.linalg.LinAlgError:
            d = JTJi @ g
        B += np.outer(d, d)
    nseg = len(rows)
    cov_x = (B * (nseg - 1) / nseg)[:p, :p]
    s2 = float(rall @ rall) / max(len(rall) - p - S, 1)
    cov_white = s2 * JTJi[:p, :p]
    Sc = np.diag(scale)
    cov = Sc @ cov_x @ Sc
    th = unpack(x)
    rr = math.sqrt(float(np.mean(rall ** 2)))
    effect = {n: float(np.sqrt(np.mean((J[:, j] * x[j]) ** 2)) / rr) for j, n in enumerate(names)}
    return OutputErrorFit(theta=th, names=list(names), cov=cov, cov_white=Sc @ cov_white @ Sc,
                          std={n: float(np.sqrt(max(cov[j, j], 0))) for j, n in enumerate(names)},
                          cost=float(best.cost), start_costs=costs, nfev=neval[0],
                          n_segments=nseg, rms_counts=rr / math.sqrt(12),
                          residuals=[r * sig for r in res], effect_to_noise=effect)
