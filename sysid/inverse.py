"""Inverse-dynamics weighted least squares on smoothed states.

With the smoothed angle, speed and acceleration of every log (RTS smoother of
:mod:`sysid.kalman`) the per-volt equation of :mod:`sysid.model` is a linear regression
``u = Phi(phi, omega, acc) theta`` over all samples of all logs, both regimes together (the
regime of each sample follows from its crank angle).  Samples with ``|omega|`` below
``zero_speed`` are dropped: there ``sign(omega)`` and so the dry friction is undefined
(stick/slip).  Known (fixed) parameters move to the left-hand side.

Weights: a first ordinary fit gives the equation's residual scale; each sample is then
weighted by the inverse of ``sigma_r^2 + M_k^2 var(acc_k)``, where ``M_k = a_M + a_J g^2``
(about ``a_M``) is its per-volt inertia, so that samples whose acceleration the smoother knows
poorly (at voltage steps) count less.

Covariance: the equation errors of smoothed states are correlated over many samples, so the
white-noise formula gives intervals far too narrow; the covariance is cluster-robust over
blocks of ``cluster`` seconds (the jackknife form of :mod:`sysid.output_error`).  It covers
the noise, not a bias (errors in the smoothed acceleration attenuate the inertias, dynamics
the model lacks move everything): the output-error refinement and the held-out choice of
:mod:`sysid.choice` are there for that.

>>> from sysid.synth import synth_log, true_params
>>> from sysid.kalman import smooth_log
>>> from sysid.model import theta_names, theta_of
>>> p = true_params(); df, tr = synth_log(p, seed=0, duration=8.0, u_noise=0.0)
>>> est = smooth_log(df.time, df.encoder, 8000)
>>> u = np.concatenate([[0.0], df.voltage.to_numpy()[:-1]])   # one-sample delay
>>> r = inverse_ls([est], [u], p, theta_names(False, False))
>>> abs(r.theta["a_M"] / theta_of(p)["a_M"] - 1) < 0.05
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import IdentificationError

from .identifiability import combinations, condition_number
from .model import physical_name, regressor

__all__ = ["InverseResult", "inverse_ls"]


def _cluster_cov(X, r, cluster) -> np.ndarray:
    """Jackknife (CR3) covariance of the LS estimate of ``X th = y`` (residual ``r``) over
    the clusters ``cluster`` (a label per row): ``(G-1)/G sum_g d_g d_g'``,
    ``d_g = (X'X - X_g'X_g)^-1 X_g' r_g`` (``(X'X)^-1 X_g' r_g`` for a cluster without which
    the fit is singular); the white-noise one if fewer than 3 clusters."""
    A = X.T @ X
    order = np.argsort(cluster, kind="stable")  # rows of a block are contiguous
    X, r, cluster = X[order], r[order], np.asarray(cluster)[order]
    first = np.flatnonzero(np.r_[True, cluster[1:] != cluster[:-1]])
    G = len(first)
    if G < 3:
        return float(r @ r) / max(len(r) - X.shape[1], 1) * np.linalg.pinv(A)
    p = X.shape[1]
    Ag = np.add.reduceat(X[:, :, None] * X[:, None, :], first, axis=0)
    bg = np.add.reduceat(X * r[:, None], first, axis=0)
    B = np.zeros((p, p))
    Ai = np.linalg.pinv(A)
    n = np.sqrt(np.maximum(np.diag(A), 1e-300))
    An = A / np.outer(n, n)
    for g in range(G):
        M = A - Ag[g]
        # a block holding nearly all of the information on some direction (a regime seen
        # only there): leaving it out is (nearly) singular; its term is the sandwich's
        lam = np.linalg.eigvals(np.linalg.solve(An, M / np.outer(n, n))).real.min()
        d = np.linalg.solve(M, bg[g]) if lam > 1e-3 else Ai @ bg[g]
        B += np.outer(d, d)
    return B * (G - 1) / G


@dataclass
class InverseResult:
    """Per-volt estimates of the inverse fit."""

    theta: dict
    std: dict
    names: list
    condition_number: float
    n_used: int
    n_total: int
    combinations: list
    Phi: np.ndarray
    weights: np.ndarray
    cov: np.ndarray | None = None  # of the free values, order ``names``
    effect_to_noise: dict | None = None  # RMS of a term's share of the voltage / RMS residual
    y: np.ndarray | None = None  # the left-hand side (voltage minus held terms)
    row_log: np.ndarray | None = None  # log of each row of Phi
    row_k: np.ndarray | None = None  # its sample index in that log

    def without(self, drop) -> dict:
        """The weighted LS estimate without the rows ``drop`` (a boolean mask or indices):
        the exact downdate of the normal equations, for cross-validation."""
        sw = np.sqrt(self.weights)
        keep = np.ones(len(self.y), bool)
        keep[drop] = False
        X, y = self.Phi[keep] * sw[keep, None], self.y[keep] * sw[keep]
        th = np.linalg.lstsq(X, y, rcond=None)[0]
        return {n: float(v) for n, v in zip(self.names, th)}


def inverse_ls(
    states,
    voltages,
    template,
    names,
    fixed=None,
    zero_speed=3.0,
    edge=20,
    tied=None,
    cluster=0.5,
    unknown=None,
) -> InverseResult:
    """Weighted LS of the per-volt parameters ``names``.

    Parameters
    ----------
    states : list of KalmanEstimate
        Smoothed states per log.
    voltages : list of ndarray
        The applied voltage per log (already shifted by the input delay).
    template : DriveParams
        The rig's geometry (kinematics of the regressor).
    names : list of str
        Per-volt parameters to fit; ``fixed`` the known ones (moved to the left-hand side).
    tied : dict, optional
        ``name -> (c0, c1)``: values ``c0 + c1 s_K`` of the fitted scale ``s_K`` (in ``names``).
    zero_speed : float
        Samples with ``|omega|`` at or below it (rad/s) are dropped.
    edge : int
        Samples dropped at each end of a log (the smoother's start-up).
    cluster : float
        Block length (s) of the cluster-robust covariance.
    unknown : list of ndarray or None, optional
        Per log, a boolean mask of the samples whose applied voltage is unknown (a command
        the drive clipped): dropped.

    Raises
    ------
    IdentificationError
        Too few moving samples, or a parameter the logs do not excite (named).
    """
    fixed = dict(fixed or {})
    tied = dict(tied or {})
    held = [n for n in (*fixed, *tied) if n not in names]
    cols = [n for n in names if n != "s_K"] + held
    rows, ys, vars_, logs_, ks, blocks = [], [], [], [], [], []
    n_total = 0
    for li, (est, u) in enumerate(zip(states, voltages)):
        sl = slice(edge, len(est.t) - edge)
        R = regressor(est.phi[sl], est.omega[sl], est.acc[sl], template, cols)
        col = {n: R[:, j] for j, n in enumerate(cols)}
        base = sum((col[n] * v for n, v in fixed.items() if n not in names), np.zeros(R.shape[0]))
        base = base + sum((col[n] * c0 for n, (c0, _) in tied.items()), np.zeros(R.shape[0]))
        if "s_K" in names:
            col["s_K"] = sum((col[n] * c1 for n, (_, c1) in tied.items()), np.zeros(R.shape[0]))
        Phi = np.column_stack([col[n] for n in names] + [base])
        keep = np.abs(est.omega[sl]) > zero_speed
        if unknown is not None and unknown[li] is not None:
            keep &= ~np.asarray(unknown[li], bool)[sl]
        n_total += keep.size
        rows.append(Phi[keep])
        ys.append(np.asarray(u, float)[sl][keep])
        vars_.append(est.var_acc[sl][keep])
        logs_.append(np.full(int(keep.sum()), li))
        ks.append(np.arange(sl.start, sl.stop)[keep])
        tt = np.asarray(est.t, float)
        blocks.append(li * 10**7 + np.floor((tt[sl] - tt[0]) / cluster)[keep].astype(int))
    Phi_all = np.vstack(rows)
    y = np.concatenate(ys)
    va = np.concatenate(vars_)
    if len(y) < 10 * len(names):
        raise IdentificationError(
            f"not exciting enough: only {len(y)} samples move faster than {zero_speed:g} rad/s "
            f"(need at least {10 * len(names)}); the drive must turn to identify its inertias "
            "and friction"
        )
    y = y - Phi_all[:, -1]
    Phi = Phi_all[:, :-1]
    row_log, row_k = np.concatenate(logs_), np.concatenate(ks)
    if not names:
        return InverseResult(
            {},
            {},
            [],
            float("nan"),
            len(y),
            n_total,
            [],
            Phi,
            np.ones(len(y)),
            np.zeros((0, 0)),
            {},
            y,
            row_log,
            row_k,
        )
    norms = np.linalg.norm(Phi, axis=0)
    for j, n in enumerate(names):
        if norms[j] == 0 or np.count_nonzero(Phi[:, j]) < 50:
            raise IdentificationError(
                f"not exciting enough: {physical_name(n)} ({n}) is not excited by these logs"
                + (
                    " (that regime is never reached while moving)"
                    if "regime" in physical_name(n)
                    else ""
                )
            )
    combos = combinations(Phi, names)
    th, *_ = np.linalg.lstsq(Phi, y, rcond=None)
    r = y - Phi @ th
    s2 = float(np.mean(r**2))
    # per-volt inertia a_M + a_Ji g^2: the a_J column is (g^2 acc + ...), so g^2 is not at
    # hand here; a_M is the larger part and sets the scale of the acceleration error
    full = {**fixed, **dict(zip(names, th))}
    for n, (c0, c1) in tied.items():
        full[n] = c0 + c1 * full["s_K"]
    M = full["a_M"]
    w = 1.0 / (s2 + M**2 * va)
    sw = np.sqrt(w)
    th, *_ = np.linalg.lstsq(Phi * sw[:, None], y * sw, rcond=None)
    r = (y - Phi @ th) * sw
    cov = _cluster_cov(Phi * sw[:, None], r, np.concatenate(blocks))
    rr = float(np.sqrt(np.mean(r**2)))
    effect = {
        n: float(np.sqrt(np.mean((Phi[:, j] * sw * th[j]) ** 2))) / max(rr, 1e-300)
        for j, n in enumerate(names)
    }
    return InverseResult(
        theta={n: float(v) for n, v in zip(names, th)},
        std={n: float(np.sqrt(max(cov[j, j], 0))) for j, n in enumerate(names)},
        names=list(names),
        condition_number=condition_number(Phi * sw[:, None]),
        n_used=len(y),
        n_total=n_total,
        combinations=combos,
        Phi=Phi,
        weights=w,
        cov=cov,
        effect_to_noise=effect,
        y=y,
        row_log=row_log,
        row_k=row_k,
    )
