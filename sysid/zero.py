"""The encoder zero of a log: the rotor angle at count 0, when the rig file says "estimate".

An incremental encoder starts at an arbitrary count at power-on; on a crank drive the angle
matters (the link's inertia, viscous and dry friction change with the crank angle through
``g = 1/K_D``), so each such log has its own unknown zero.  It is found in two steps:

1. **Coarse** (:func:`coarse_zeros`): per log, the inverse-LS residual (:mod:`sysid.inverse`
   on every 4th sample, unweighted) over a grid of :data:`GRID` zeros spanning one crank
   revolution (``2 pi K_G`` of rotor angle: the dynamics repeat with it), the best refined
   by a bounded scalar search; the logs in turn, twice (each log's fit uses the others'
   current zeros).
2. **Fine**: the output-error fit (:mod:`sysid.output_error`) takes one offset per such log
   as a nuisance parameter (the log's angles, segment starts and encoder cells shifted
   together), so its interval comes from the same cluster-robust covariance as the
   parameters'.

The zero is reported in ``[0, 2 pi K_G)`` with its interval; where the 95 % interval spans
more than :data:`WEAK_CRANK_DEG` degrees of crank, or another zero fits about as well (a
local minimum of the coarse search not worse by two standard errors in a paired test over
blocks of samples: ``g`` is even in the crank angle, so a log that stays near one crank
angle has two), the data cannot pin it down and a warning says so.  A fixed-ratio drive's
dynamics do not depend on the angle: there is nothing to estimate (a note says so, the zero
is 0).

>>> from sysid.kalman import KalmanEstimate
>>> e = KalmanEstimate(np.arange(3.0), np.zeros(3), np.ones(3), np.zeros(3), np.zeros(3),
...                    np.zeros(3), np.zeros(3), 1.0, True, 0.0, np.zeros(3))
>>> shifted(e, 2.0).phi.tolist(), shifted(e, 2.0).z.tolist(), e.phi.tolist()
([2.0, 2.0, 2.0], [2.0, 2.0, 2.0], [0.0, 0.0, 0.0])
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.optimize import minimize_scalar

from .kalman import KalmanEstimate
from .model import regressor

__all__ = ["shifted", "coarse_zeros", "period", "GRID", "WEAK_CRANK_DEG", "held_out_zero"]

#: Grid points over one crank revolution of the coarse search (7.5 degrees of crank apart).
GRID = 48
#: A 95 % interval of the zero wider than this (degrees of crank, each side) is a warning.
WEAK_CRANK_DEG = 5.0
_EVERY = 4  # the coarse search uses every 4th sample


def period(K_G: float) -> float:
    """Rotor angle of one crank revolution, ``2 pi K_G`` (rad)."""
    return 2.0 * math.pi * float(K_G)


def shifted(est: KalmanEstimate, dz: float) -> KalmanEstimate:
    """The states with the angle (and the encoder cells) shifted by ``dz`` rad."""
    if dz == 0.0:
        return est
    return dataclasses.replace(est, phi=est.phi + dz, z=None if est.z is None else est.z + dz)


def _rows(est, u, template, names, const, tied, zero_speed, edge=20):
    """Regressor rows (free columns then the held part) and voltages of one log's moving
    samples, every :data:`_EVERY`-th."""
    sl = slice(edge, len(est.t) - edge, _EVERY)
    keep = np.abs(est.omega[sl]) > zero_speed
    phi, om, acc = est.phi[sl][keep], est.omega[sl][keep], est.acc[sl][keep]
    cols = [n for n in names if n != "s_K"] + [n for n in (*const, *tied) if n not in names]
    R = regressor(phi, om, acc, template, cols)
    col = {n: R[:, j] for j, n in enumerate(cols)}
    base = sum((col[n] * v for n, v in const.items() if n not in names), np.zeros(len(om)))
    base = base + sum((col[n] * c0 for n, (c0, _) in tied.items()), np.zeros(len(om)))
    if "s_K" in names:
        col["s_K"] = sum((col[n] * c1 for n, (_, c1) in tied.items()), np.zeros(len(om)))
    Phi = np.column_stack([col[n] for n in names]) if names else np.zeros((len(om), 0))
    return Phi, np.asarray(u, float)[sl][keep] - base


def _residual(blocks) -> np.ndarray:
    Phi = np.vstack([b[0] for b in blocks])
    y = np.concatenate([b[1] for b in blocks])
    if Phi.shape[1] == 0:
        return y
    th, *_ = np.linalg.lstsq(Phi, y, rcond=None)
    return y - Phi @ th


def _cost(blocks) -> float:
    r = _residual(blocks)
    return float(r @ r)


#: Samples (of the every-4th) per block of the paired test: about 0.5 s at 1 kHz.
BLOCK = 125


def paired_t(r_best, r_alt, block=BLOCK) -> float:
    """How much worse ``r_alt`` fits than ``r_best``: the sum over blocks of the increase
    of the squared residual, over its standard error (blocks as independent clusters).

    >>> rng = np.random.default_rng(0); r, e = rng.standard_normal((2, 2000))
    >>> paired_t(r, r + 0.02 * e) < 2 < paired_t(r, r + 0.5 * e)
    True
    """
    d = r_alt**2 - r_best**2
    nb = len(d) // block
    if nb < 2:
        return float("inf")
    s = d[: nb * block].reshape(nb, block).sum(axis=1)
    sd = float(np.std(s, ddof=1))
    return float(s.sum() / (math.sqrt(nb) * sd)) if sd > 0 else float("inf")


class _Normal:
    """A log's regressor block as normal equations (``A = Phi' Phi``, ``b = Phi' y``,
    ``yy = y' y``): the residual of a joint fit of several logs is then a small solve."""

    def __init__(self, Phi, y):
        self.A, self.b, self.yy = Phi.T @ Phi, Phi.T @ y, float(y @ y)


def _ss(parts) -> float:
    """Residual sum of squares of the joint least-squares fit of the blocks ``parts``."""
    A = sum(p.A for p in parts)
    bv = sum(p.b for p in parts)
    yy = sum(p.yy for p in parts)
    if np.ndim(A) == 0 or A.shape[0] == 0:
        return yy
    d = np.sqrt(np.maximum(np.diag(A), 1e-300))
    An = A / np.outer(d, d)
    th = np.linalg.lstsq(An, bv / d, rcond=1e-12)[0]
    return float(yy - (bv / d) @ th)


def coarse_zeros(
    states, voltages, template, plan, logs, zero_speed, K_G, sweeps: int = 2
) -> tuple[dict[int, float], dict[int, float]]:
    """The coarse zero (rad, in ``[0, 2 pi K_G)``) of each log of ``logs`` (indices), the
    states given with zero 0 (see the module docstring), and ``{log: another zero that fits
    about as well}`` for the ambiguous ones.

    First each log alone (its own fit: the others' unknown zeros cannot spoil it), then
    ``sweeps`` passes over all logs together (each log's zero with the others' current
    ones; the logs with known zeros anchor the fit)."""
    names, const, tied = plan.free, plan.const, plan.tied
    P = period(K_G)
    step = P / GRID
    grid = np.arange(GRID) * step

    def rows(i, z):
        return _rows(shifted(states[i], z), voltages[i], template, names, const, tied, zero_speed)

    zeros = {i: 0.0 for i in logs}
    blocks = {i: _Normal(*rows(i, 0.0)) for i in range(len(states))}

    def search(i, joint):
        def cost(z):
            own = _Normal(*rows(i, z))
            return _ss([own] + ([blocks[j] for j in blocks if j != i] if joint else []))

        c = np.array([cost(z) for z in grid])
        k = int(np.argmin(c))
        r = minimize_scalar(
            cost,
            bounds=(grid[k] - step, grid[k] + step),
            method="bounded",
            options={"xatol": 1e-3 * step},
        )
        z = float(r.x % P) if r.fun <= c[k] else float(grid[k])
        return z, c, cost

    last = {}
    known = [j for j in range(len(states)) if j not in zeros]
    for i in logs:  # alone (or with the known-zero logs)
        if known:
            break
        zeros[i], last[i], _ = search(i, joint=False)
        blocks[i] = _Normal(*rows(i, zeros[i]))
    for _ in range(sweeps):
        for i in logs:
            zeros[i], c, cost = search(i, joint=True)
            last[i] = (c, cost)
            blocks[i] = _Normal(*rows(i, zeros[i]))
    rivals = {}
    full = [rows(j, zeros.get(j, 0.0)) for j in range(len(states))]
    best = _residual(full)
    for i, (c, cost) in last.items():
        for k in _local_minima(c, exclude=zeros[i] / step):
            r = minimize_scalar(
                cost,
                bounds=(grid[k] - step, grid[k] + step),
                method="bounded",
                options={"xatol": 1e-3 * step},
            )
            alt = list(full)
            alt[i] = rows(i, r.x)
            if paired_t(best, _residual(alt)) < 2.0:
                rivals[i] = float(r.x % P)
                break
    return zeros, rivals


def _local_minima(c, exclude, apart=2) -> list[int]:
    """Grid indices of the local minima of the periodic ``c`` at least ``apart`` points from
    ``exclude`` (a fractional index), best first."""
    n = len(c)
    idx = [k for k in range(n) if c[k] <= c[k - 1] and c[k] <= c[(k + 1) % n]]
    far = [k for k in idx if min(abs(k - exclude) % n, n - abs(k - exclude) % n) >= apart]
    return sorted(far, key=lambda k: c[k])[:3]


def held_out_zero(simulate_cost, K_G) -> float:
    """The zero of a held-out log under an identified model: ``simulate_cost(z)`` (the
    segment-wise simulation error) on the grid, the best refined."""
    P = period(K_G)
    grid = np.arange(GRID) * P / GRID
    c = np.array([simulate_cost(z) for z in grid])
    k = int(np.argmin(c))
    step = P / GRID
    r = minimize_scalar(
        simulate_cost,
        bounds=(grid[k] - step, grid[k] + step),
        method="bounded",
        options={"xatol": 1e-4 * step},
    )
    return float(r.x % P) if r.fun <= c[k] else float(grid[k])
