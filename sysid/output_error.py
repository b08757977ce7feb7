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

The residual is an object, :class:`SegmentResidual` (the logs, their segments, the packing
of the parameters, ``r(x)``, its Jacobian and the covariance); :func:`fit_output_error`
screens the starts, refines the best and summarises.

>>> from sysid.synth import synth_log, true_params
>>> from sysid.kalman import smooth_log
>>> from sysid.model import theta_names, theta_of
>>> p = true_params(); df, tr = synth_log(p, seed=0, duration=6.0)
>>> est = smooth_log(df.time, df.encoder, 8000)
>>> u = np.concatenate([[0.0], df.voltage.to_numpy()[:-1]])
>>> th0 = {k: v * 1.1 for k, v in theta_of(p).items() if k != "u0"}
>>> fit = fit_output_error([est], [u], [df.time.to_numpy()], p.vector(),
...                        theta_names(False, False), th0, starts=1)
>>> abs(fit.theta["a_M"] / theta_of(p)["a_M"] - 1) < 0.03
True
"""

from __future__ import annotations

import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numba
import numpy as np
from scipy.optimize import least_squares

from dsd_fmu.simulate import substep

from .errors import IdentificationError
from .model import pack_theta

__all__ = [
    "OutputErrorFit",
    "SegmentResidual",
    "fit_output_error",
    "side_by_side",
    "simulate_segments",
    "simulate_segments_var",
    "simulate_states_var",
    "sample_steps",
    "simulate_log",
    "lower_bound",
    "SUBSET",
    "W_UNIT",
]


#: Threads of the independent fits and simulations run side by side (the machine's 2 cores).
THREADS = 2


def side_by_side(fn, items) -> list:
    """``[fn(x) for x in items]``, in order, on up to :data:`THREADS` threads: for
    computations that release the GIL (the compiled simulations and filters), each the same
    computation as alone."""
    items = list(items)
    threads = min(len(items), os.cpu_count() or 1, THREADS)
    if threads <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(threads) as ex:
        return list(ex.map(fn, items))


@numba.njit(cache=True, nogil=True)  # the screen's starts run in threads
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


@numba.njit(cache=True, nogil=True)  # the screen's starts run in threads
def simulate_segments_var(P, starts, phi0, om0, u, steps, nsub):
    """:func:`simulate_segments` on the logged time stamps: ``u[k]`` acts on
    ``[t_k, t_k+1)`` of length ``steps[k]``."""
    n = u.shape[0]
    out = np.empty(n)
    m = 0.0
    nseg = starts.shape[0]
    for j in range(nseg):
        a = starts[j]
        b = starts[j + 1] if j + 1 < nseg else n
        p, o = phi0[j], om0[j]
        out[a] = p
        for k in range(a, b - 1):
            h = steps[k] / nsub
            for _ in range(nsub):
                p, o = substep(p, o, u[k], m, P, h)
            out[k + 1] = p
    return out


@numba.njit(cache=True, nogil=True)  # the screen's starts run in threads
def _simulate_selected_var(P, starts, ends, phi0, om0, u, steps, nsub):
    """:func:`_simulate_selected` on the logged time stamps (``steps[k] = t_k+1 - t_k``)."""
    total = 0
    for j in range(starts.shape[0]):
        total += ends[j] - starts[j]
    out = np.empty(total)
    i = 0
    for j in range(starts.shape[0]):
        p, o = phi0[j], om0[j]
        out[i] = p
        i += 1
        for k in range(starts[j], ends[j] - 1):
            h = steps[k] / nsub
            for _ in range(nsub):
                p, o = substep(p, o, u[k], 0.0, P, h)
            out[i] = p
            i += 1
    return out


@numba.njit(cache=True)
def simulate_states_var(P, phi0, om0, u, steps, nsub):
    """States at the logged stamps from ``(phi0, om0)``: ``u[k]`` acts on a step of
    ``steps[k]`` (the variable-step form of :func:`dsd_fmu.simulate.simulate_zoh`)."""
    n = u.shape[0]
    phi = np.empty(n + 1)
    om = np.empty(n + 1)
    phi[0], om[0] = phi0, om0
    p, o = phi0, om0
    for k in range(n):
        h = steps[k] / nsub
        for _ in range(nsub):
            p, o = substep(p, o, u[k], 0.0, P, h)
        phi[k + 1], om[k + 1] = p, o
    return phi, om


def sample_steps(t) -> np.ndarray | None:
    """The sample intervals of ``t`` if they are not uniform (to 1e-9 relative), else None.

    >>> sample_steps(np.arange(5) * 0.01) is None, sample_steps(np.array([0.0, 1.0, 2.5]))
    (True, array([1. , 1.5]))
    """
    d = np.diff(np.asarray(t, float))
    return None if np.max(np.abs(d - d.mean())) <= 1e-9 * d.mean() else d


@numba.njit(cache=True, nogil=True)  # the screen's starts run in threads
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


def simulate_log(theta, P_template, est, u, dt=None, segment=None, nsub=1):
    """Simulated angle of one log (whole log from its first smoothed state if no segment),
    on the time base of ``est.t`` (``dt``: its mean interval, taken from it if None)."""
    n = len(u)
    steps = sample_steps(est.t)
    dt = float(np.mean(np.diff(est.t))) if dt is None else dt
    L = n if segment is None else max(int(round(segment / dt)), 2)
    starts = np.arange(0, n, L, dtype=np.int64)
    P = pack_theta(theta, P_template)
    uu = np.asarray(u, float) + theta.get("u0", 0.0)
    phi0, om0 = est.phi[starts].copy(), est.omega[starts].copy()
    if steps is not None:
        return simulate_segments_var(P, starts, phi0, om0, uu, steps, nsub), starts
    return simulate_segments(P, starts, phi0, om0, uu, dt, nsub), starts


def lower_bound(name: str) -> float:
    """Physical lower bounds: inertias and the scale > 0, friction and damping >= 0, offset
    free."""
    if name == "u0":
        return -np.inf
    return 1e-12 if name.startswith(("a_", "s_")) else 0.0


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
    residuals: list  # per log, rad
    effect_to_noise: dict  # RMS of a parameter's first-order effect / RMS residual
    zeros: list = field(default_factory=list)  # per log: fitted encoder-zero offset (rad)
    zero_std: list = field(default_factory=list)  # its standard error (0: not fitted)
    zero_logs: list = field(default_factory=list)  # the logs whose zero was fitted
    x: np.ndarray | None = field(default=None, repr=False)  # the packed optimum
    residual: "SegmentResidual | None" = field(default=None, repr=False)
    folds: list = field(default_factory=list, repr=False)  # segment indices
    fold_x: list = field(default_factory=list, repr=False)  # x without each fold

    def corr(self):
        d = np.sqrt(np.diag(self.cov))
        return self.cov / np.outer(d, d)


#: Every SUBSET-th segment is where the extra starts look for other minima (a quarter of the
#: data: enough to tell minima apart, a quarter of the cost).
SUBSET = 4
#: rad/s per unit of a scaled initial-speed offset (``fit_initial_speed``).
W_UNIT = 0.1
#: Finite-difference step of an encoder-zero offset (rad at the motor shaft).
ZERO_STEP = 1e-3


class SegmentResidual:
    """The output-error residual of all logs, segment by segment, as a function of ``x``.

    Holds the logs (smoothed states, applied voltages, sample intervals), their segments and
    the parameter packing: ``x`` is the free per-volt values divided by their start
    magnitudes (``scale``), then one encoder-zero offset (rad) per log of ``zero_logs`` (the
    log's angles, its segment starts and its encoder cells shifted together: only the
    crank-angle-dependent dynamics see it), then with ``fit_initial_speed`` one
    initial-speed offset per segment (in :data:`W_UNIT`).  ``q`` counts the first two
    blocks.  ``r(x)`` is ``(simulated - encoder cell centre) / sigma``
    stacked over all logs, ``sigma = q / sqrt(12)``; :meth:`subset` the same on every
    :data:`SUBSET`-th segment; :meth:`jacobian` by forward differences.

    Examples
    --------
    >>> from sysid.synth import synth_log, true_params
    >>> from sysid.kalman import smooth_log
    >>> from sysid.model import theta_names, theta_of
    >>> p = true_params(); df, _ = synth_log(p, seed=0, duration=2.0)
    >>> est = smooth_log(df.time, df.encoder, 8000)
    >>> u = np.concatenate([[0.0], df.voltage.to_numpy()[:-1]])
    >>> names = theta_names(False, False)
    >>> r = SegmentResidual([est], [u], [df.time.to_numpy()], p.vector(), names, theta_of(p))
    >>> x = r.x0(theta_of(p))
    >>> r(x).shape, len(r.rows), r.unpack(x)["a_M"] == theta_of(p)["a_M"]
    ((2000,), 2, True)
    """

    def __init__(
        self,
        states,
        voltages,
        times,
        P_template,
        names,
        theta0,
        fixed=None,
        segment=1.0,
        nsub=1,
        counts_per_rev=8000,
        fit_initial_speed=False,
        progress=None,
        tied=None,
        zero_logs=(),
        unknown=None,
    ):
        self.states, self.voltages, self.P_template = states, voltages, P_template
        self.names, self.fixed = list(names), dict(fixed or {})
        self.tied = dict(tied or {})
        self.nsub, self.progress = nsub, progress
        self.sig = 2 * math.pi / counts_per_rev / math.sqrt(12.0)
        self.dts = [float(np.mean(np.diff(t))) for t in times]
        self.steps = [sample_steps(t) for t in times]  # None: uniform
        self.p = len(self.names)
        self.zero_logs = list(zero_logs)
        self.Z = len(self.zero_logs)
        self.q = self.p + self.Z
        self.scale = np.array([max(abs(theta0[n]), 1e-9) for n in self.names])
        self.seg_len = [max(int(round(segment / dt)), 2) for dt in self.dts]
        self.seg_starts = [
            np.arange(0, len(u), L, dtype=np.int64) for u, L in zip(voltages, self.seg_len)
        ]
        self.S = int(sum(len(a) for a in self.seg_starts)) if fit_initial_speed else 0
        self.w = _segment_weights(self.seg_starts, voltages, unknown)
        self.lb = np.concatenate(
            [
                np.array([lower_bound(n) for n in self.names]) / self.scale,
                np.full(self.Z + self.S, -np.inf),
            ]
        )
        self.ub = np.full(self.q + self.S, np.inf)
        self.rows = self._rows()
        self.sub = self._subset_segments()
        self.nfev = 0
        self._lock = threading.Lock()

    def _rows(self):
        """``(first, end)`` rows of each segment in the stacked residual."""
        rows, off = [], 0
        for u, a in zip(self.voltages, self.seg_starts):
            n = len(u)
            for j, st in enumerate(a):
                rows.append((off + st, off + (a[j + 1] if j + 1 < len(a) else n)))
            off += n
        return rows

    def _subset_segments(self):
        sub = []
        for u, a, L in zip(self.voltages, self.seg_starts, self.seg_len):
            st = a[::SUBSET].copy()
            en = np.minimum(st + L, len(u)).astype(np.int64)
            idx = np.concatenate([np.arange(x0_, x1_) for x0_, x1_ in zip(st, en)])
            sub.append((st, en, idx))
        return sub

    def x0(self, theta0) -> np.ndarray:
        """The packed start of ``theta0`` (projected inside the bounds)."""
        x0 = np.concatenate(
            [np.array([theta0[n] for n in self.names]) / self.scale, np.zeros(self.Z + self.S)]
        )
        x0[: self.p] = np.maximum(x0[: self.p], self.lb[: self.p] + 1e-9)
        return x0

    def unpack(self, x) -> dict:
        """Per-volt values of ``x``, the fixed and the tied ones included (a tied value is
        ``c0 + c1 s_K``, :mod:`sysid.physical`)."""
        th = dict(self.fixed)
        th.update({n: float(v) for n, v in zip(self.names, x[: self.p] * self.scale)})
        for n, (c0, c1) in self.tied.items():
            th[n] = c0 + c1 * th["s_K"]
        return th

    def __call__(self, x) -> np.ndarray:
        return np.concatenate(self.per_log(x))

    def zeros(self, x) -> list:
        """The encoder-zero offset (rad) of every log (0 for those not fitted)."""
        z = [0.0] * len(self.states)
        for j, i in enumerate(self.zero_logs):
            z[i] = float(x[self.p + j])
        return z

    def per_log(self, x) -> list:
        """The residual of each log (scaled by ``1/sigma``)."""
        th = self.unpack(x)
        P = pack_theta(th, self.P_template)
        out, k = [], self.q
        for est, u, dt, a, st, dz in zip(
            self.states, self.voltages, self.dts, self.seg_starts, self.steps, self.zeros(x)
        ):
            om0 = est.omega[a].copy()
            if self.S:
                om0 += W_UNIT * x[k : k + len(a)]
                k += len(a)
            uu = np.asarray(u, float) + th.get("u0", 0.0)
            phi0 = est.phi[a] + dz
            if st is None:
                sim = simulate_segments(P, a, phi0, om0, uu, dt, self.nsub)
            else:
                sim = simulate_segments_var(P, a, phi0, om0, uu, st, self.nsub)
            out.append((sim - (est.z + dz)) / self.sig)
        out = [r if w is None else r * w for r, w in zip(out, self.w)]
        with self._lock:
            self.nfev += 1
        if self.progress and self.nfev % 50 == 0:
            c = 0.5 * sum(float(r @ r) for r in out)
            self.progress(f"  output error: {self.nfev} simulations, cost {c:.6g}")
        return out

    def subset(self, x) -> np.ndarray:
        """The residual on every :data:`SUBSET`-th segment only (``x`` without speeds)."""
        th = self.unpack(x)
        P = pack_theta(th, self.P_template)
        out = []
        for est, u, dt, (st, en, idx), steps, dz, w in zip(
            self.states, self.voltages, self.dts, self.sub, self.steps, self.zeros(x), self.w
        ):
            uu = np.asarray(u, float) + th.get("u0", 0.0)
            phi0 = est.phi[st] + dz
            if steps is None:
                sim = _simulate_selected(P, st, en, phi0, est.omega[st].copy(), uu, dt, self.nsub)
            else:
                sim = _simulate_selected_var(
                    P, st, en, phi0, est.omega[st].copy(), uu, steps, self.nsub
                )
            r = (sim - (est.z[idx] + dz)) / self.sig
            out.append(r if w is None else r * w[idx])
        with self._lock:  # the screen's starts call this from threads
            self.nfev += 1
        return np.concatenate(out)

    def segments(self, x, segs) -> np.ndarray:
        """The residual (scaled by ``1/sigma``) of the segments ``segs`` only (indices into
        :attr:`rows`, in order), simulating only them (``x`` without speeds)."""
        th = self.unpack(x)
        P = pack_theta(th, self.P_template)
        zs = self.zeros(x)
        out = []
        off = np.cumsum([0] + [len(a) for a in self.seg_starts])
        segs = np.asarray(segs)
        for i, (est, u, dt, a, steps, w) in enumerate(
            zip(self.states, self.voltages, self.dts, self.seg_starts, self.steps, self.w)
        ):
            mine = segs[(segs >= off[i]) & (segs < off[i + 1])] - off[i]
            if mine.size == 0:
                continue
            st = a[mine].astype(np.int64)
            en = np.array([a[j + 1] if j + 1 < len(a) else len(u) for j in mine], np.int64)
            idx = np.concatenate([np.arange(x0_, x1_) for x0_, x1_ in zip(st, en)])
            uu = np.asarray(u, float) + th.get("u0", 0.0)
            phi0 = est.phi[st] + zs[i]
            if steps is None:
                sim = _simulate_selected(P, st, en, phi0, est.omega[st].copy(), uu, dt, self.nsub)
            else:
                sim = _simulate_selected_var(
                    P, st, en, phi0, est.omega[st].copy(), uu, steps, self.nsub
                )
            r = (sim - (est.z[idx] + zs[i])) / self.sig
            out.append(r if w is None else r * w[idx])
        return np.concatenate(out) if out else np.zeros(0)

    def jacobian(self, x) -> np.ndarray:
        """Forward differences; all initial-speed columns from one simulation (a segment's
        start only moves that segment)."""
        p, q, S = self.p, self.q, self.S
        steps = [1e-4 * max(abs(x[j]), 1e-2) if j < p else ZERO_STEP for j in range(q)]
        points = [x]
        for j in range(q):
            xp = x.copy()
            xp[j] += steps[j]
            points.append(xp)
        if S:
            steps.append(1e-2)
            xp = x.copy()
            xp[q:] += steps[-1]
            points.append(xp)
        rs = side_by_side(self, points)  # the columns are independent simulations
        r0 = rs[0]
        J = np.zeros((r0.size, q + S))
        for j in range(q):
            J[:, j] = (rs[1 + j] - r0) / steps[j]
        if S:
            d = (rs[-1] - r0) / steps[-1]
            for c, (a, b) in enumerate(self.rows):
                J[a:b, q + c] = d[a:b]
        return J

    def covariance(self, x, J, r) -> tuple[np.ndarray, np.ndarray]:
        """Cluster-robust (jackknife CR3 over segments) and white-residual covariances of
        the per-volt values and the zero offsets at ``x`` (see the module docstring)."""
        q, S = self.q, self.S
        H = J.T @ J
        JTJi = np.linalg.pinv(H)
        B = np.zeros((q + S, q + S))
        for a, b in self.rows:
            Jg = J[a:b]
            g = Jg.T @ r[a:b]
            try:
                d = np.linalg.solve(H - Jg.T @ Jg, g)  # leave-one-segment-out step
            except np.linalg.LinAlgError:
                d = JTJi @ g
            B += np.outer(d, d)
        nseg = len(self.rows)
        cov_x = (B * (nseg - 1) / nseg)[:q, :q]
        s2 = float(r @ r) / max(len(r) - q - S, 1)
        cov_white = s2 * JTJi[:q, :q]
        Sc = np.diag(np.concatenate([self.scale, np.ones(self.Z)]))
        return Sc @ cov_x @ Sc, Sc @ cov_white @ Sc


def _segment_weights(seg_starts, voltages, unknown) -> list:
    """Per log the residual's weight of each sample: 0 in every segment holding a sample
    whose applied voltage is unknown (``unknown[i]``, a boolean mask: a command the drive
    clipped), 1 elsewhere; None for a log without such samples (its residual untouched)."""
    out = []
    for i, (a, u) in enumerate(zip(seg_starts, voltages)):
        m = None if unknown is None else unknown[i]
        if m is None or not np.any(m):
            out.append(None)
            continue
        ends = np.append(a[1:], len(u))
        bad = np.array([np.any(m[x0_:x1_]) for x0_, x1_ in zip(a, ends)])
        out.append(np.repeat(np.where(bad, 0.0, 1.0), ends - a))
    return out


def _candidates(res: SegmentResidual, x0, starts, seed) -> list:
    """The start and ``starts - 1`` log-normal (30 %) perturbations of it."""
    p, lb = res.p, res.lb
    rng = np.random.default_rng(seed)
    cands = [x0]
    for _ in range(max(starts, 1) - 1):
        xc = x0.copy()
        xc[:p] = np.maximum(x0[:p] * np.exp(0.3 * rng.standard_normal(p)), lb[:p] + 1e-9)
        cands.append(xc)
    return cands


def _finite_starts(res: SegmentResidual, cands, f) -> list:
    """The candidates whose residual ``f(x)`` is finite; none is an
    :class:`IdentificationError` (the model from the start values diverges)."""
    ok = [xs for xs in cands if np.all(np.isfinite(f(xs)))]
    if not ok:
        th = res.unpack(cands[0])
        vals = ", ".join(f"{n} = {th[n]:.3g}" for n in res.names)
        raise IdentificationError(
            "output error: the model simulated from the inverse-LS estimate diverges "
            f"({vals}): these logs do not determine the dynamics (check the time column's "
            "unit and jitter, the encoder's sign and counts per revolution, the voltage scale)"
        )
    return ok


def _screen(res: SegmentResidual, cands, progress) -> tuple[list, list]:
    """Fit every start on every :data:`SUBSET`-th segment; the best one and all costs."""
    p = res.q
    cands = _finite_starts(res, cands, lambda xs: res.subset(xs[:p]))

    def fit(xs):
        return least_squares(
            res.subset,
            xs[:p],
            bounds=(res.lb[:p], res.ub[:p]),
            x_scale="jac",
            diff_step=1e-4,
            xtol=1e-6,
            ftol=1e-8,
            max_nfev=25 * (p + 1),
        )

    fits = side_by_side(fit, cands)  # the starts are independent: in start order
    costs = [float(r.cost) for r in fits]
    for k, r in enumerate(fits):
        if progress:
            progress(
                f"  output error: start {k + 1}/{len(cands)} (every {SUBSET}th "
                f"segment): cost {r.cost:.6g}"
            )
    return [fits[int(np.argmin(costs))].x], costs


def _refine(res: SegmentResidual, cands, costs, progress):
    """Each candidate on all segments; the lowest cost wins (``costs`` extended if the
    candidates were not screened)."""
    best = None
    for xs in _finite_starts(res, cands, res):
        r = least_squares(
            res,
            xs,
            jac=res.jacobian,
            bounds=(res.lb, res.ub),
            x_scale="jac",
            xtol=1e-8,
            ftol=1e-10,
            max_nfev=40,
        )
        if progress:
            progress(
                f"  output error: all segments: cost {r.cost:.6g} ({r.nfev} iterations, "
                f"status {r.status})"
            )
        if len(costs) < len(cands) or res.S:
            costs.append(float(r.cost))
        if best is None or r.cost < best.cost:
            best = r
    return best


def _held(res: SegmentResidual) -> OutputErrorFit:
    """Nothing to fit (every value held): the residual of the held values."""
    x = np.zeros(0)
    per_log = res.per_log(x)
    rall = np.concatenate(per_log)
    rr = math.sqrt(float(np.mean(rall**2)))
    return OutputErrorFit(
        theta=res.unpack(x),
        names=[],
        cov=np.zeros((0, 0)),
        cov_white=np.zeros((0, 0)),
        std={},
        cost=0.5 * float(rall @ rall),
        start_costs=[],
        nfev=res.nfev,
        n_segments=len(res.rows),
        rms_counts=rr / math.sqrt(12),
        residuals=[r * res.sig for r in per_log],
        effect_to_noise={},
        x=x,
        residual=res,
    )


def fit_output_error(
    states,
    voltages,
    times,
    P_template,
    names,
    theta0,
    fixed=None,
    segment=1.0,
    starts=3,
    nsub=1,
    seed=0,
    counts_per_rev=8000,
    progress=None,
    fit_initial_speed=False,
    tied=None,
    zero_logs=(),
    unknown=None,
) -> OutputErrorFit:
    """Fit the per-volt parameters ``names`` from ``theta0`` on all logs at once.

    Parameters
    ----------
    states : list of KalmanEstimate
        Smoothed states per log (segment starts and the encoder cell centres ``z``).
    voltages : list of ndarray
        The voltage acting on each sample, per log (input delay applied).
    times : list of ndarray
        Sample times per log (their mean interval is the simulation step).
    P_template : ndarray
        The rig's kernel vector (geometry); :func:`sysid.model.pack_theta` fills the rest.
    names : list of str
        The per-volt parameters to fit; ``theta0`` holds their start values.
    fixed : dict, optional
        Per-volt values held.
    tied : dict, optional
        ``name -> (c0, c1)``: per-volt values ``c0 + c1 s_K`` of the fitted scale ``s_K``
        (held physical values when the scale is unknown, :mod:`sysid.physical`).
    zero_logs : sequence of int
        Logs whose encoder zero is fitted too: an offset (rad) to their angles
        (``OutputErrorFit.zeros``, with standard errors in ``zero_std``).
    segment : float
        Segment length (s).
    starts : int
        Starts against local minima; more than one are screened on a quarter of the
        segments first (not with ``fit_initial_speed``).
    fit_initial_speed : bool
        Every segment's initial speed is a nuisance parameter (an offset to the smoothed
        speed), so the smoother's error at a segment start does not leak into the
        parameters; its Jacobian columns cost one simulation per Jacobian.
    progress : callable, optional
        Takes a line of text.

    Returns
    -------
    OutputErrorFit
        Values, cluster-robust covariance, costs of every start, residuals.
    """
    res = SegmentResidual(
        states,
        voltages,
        times,
        P_template,
        names,
        theta0,
        fixed,
        segment=segment,
        nsub=nsub,
        counts_per_rev=counts_per_rev,
        fit_initial_speed=fit_initial_speed,
        progress=progress,
        tied=tied,
        zero_logs=zero_logs,
        unknown=unknown,
    )
    if not res.q and not res.S:
        return _held(res)
    cands = _candidates(res, res.x0(theta0), starts, seed)
    costs = []
    if len(cands) > 1 and not res.S:
        cands, costs = _screen(res, cands, progress)
    best = _refine(res, cands, costs, progress)
    x = best.x
    J = res.jacobian(x)
    per_log = res.per_log(x)
    rall = np.concatenate(per_log)
    cov_q, cov_white_q = res.covariance(x, J, rall)
    from .choice import folds_of, leave_out_steps

    folds = folds_of(res)
    fold_x = leave_out_steps(res, x, J, rall, folds) if res.q and not res.S else []
    p = res.p
    cov, cov_white = cov_q[:p, :p], cov_white_q[:p, :p]
    rr = math.sqrt(float(np.mean(rall**2)))
    effect = {
        n: float(np.sqrt(np.mean((J[:, j] * x[j]) ** 2)) / rr) for j, n in enumerate(res.names)
    }
    zeros = res.zeros(x)
    zero_std = [0.0] * len(zeros)
    for j, i in enumerate(res.zero_logs):
        zero_std[i] = float(np.sqrt(max(cov_q[p + j, p + j], 0.0)))
    return OutputErrorFit(
        theta=res.unpack(x),
        names=list(names),
        cov=cov,
        cov_white=cov_white,
        std={n: float(np.sqrt(max(cov[j, j], 0))) for j, n in enumerate(res.names)},
        cost=float(best.cost),
        start_costs=costs,
        nfev=res.nfev,
        n_segments=len(res.rows),
        rms_counts=rr / math.sqrt(12),
        residuals=[r * res.sig for r in per_log],
        effect_to_noise=effect,
        zeros=zeros,
        zero_std=zero_std,
        zero_logs=list(res.zero_logs),
        x=x,
        residual=res,
        folds=folds,
        fold_x=fold_x,
    )
