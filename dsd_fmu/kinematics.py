"""Kinematics of the crank-slider linkage (paper eqs. 1-3), in the finite form.

All functions take numpy arrays or scalars.  ``g = 1/K_D`` is used throughout because it is
finite and smooth for every crank angle (zero at the extreme positions), whereas ``K_D`` is
infinite there.

Conventions: ``phi`` rotor angle, ``alpha = phi / K_G`` crank angle, ``beta`` link angle,
``lam = l_ML / l_C > 1``.  Regime 1 (the paper's Gamma_1, heavy load) is
``1 + lam cos(alpha) > 0``; regime 2 (Gamma_2, light load) is ``1 + lam cos(alpha) < 0``.
At the boundary ``cos(alpha) = -1/lam`` the link decouples (``g = 0``); it is counted in
regime 1.

:func:`link_state` gives ``(alpha, beta, beta_dot)`` at a rotor state of a drive (crank or
fixed-ratio): every place that reports the link (the simulator, the plants of the closed
loop, the planner's reference) calls it.  ``beta``, ``g`` and ``beta_dot`` can be called from
numba-compiled code as well (``register_jitable``: from Python they are plain numpy).

Examples
--------
>>> import numpy as np
>>> lam = 1.6922
>>> abs(float(g(0.0, lam)) - 1.0 / (1.0 + lam)) < 1e-15
True
>>> float(abs(g(alpha_extreme(lam), lam))) < 1e-12
True
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numba
import numpy as np
from numba.extending import register_jitable
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from .params import DriveParams

__all__ = [
    "beta",
    "g",
    "dg_dalpha",
    "K_D",
    "regime",
    "alpha_extreme",
    "beta_max",
    "beta_dot",
    "extreme_positions",
    "LinkState",
    "link_state",
]


@register_jitable
def beta(alpha: ArrayLike, lam: float) -> np.ndarray:
    """Link angle, eq. (2): ``atan(sin a / (lam + cos a))``; bounded by ``asin(1/lam)``."""
    return np.arctan2(np.sin(alpha), lam + np.cos(alpha))


@register_jitable
def g(alpha: ArrayLike, lam: float) -> np.ndarray:
    """``1/K_D = d(beta)/d(alpha) = (1 + lam cos a) / (1 + lam^2 + 2 lam cos a)``."""
    c = np.cos(alpha)
    return (1.0 + lam * c) / (1.0 + lam * lam + 2.0 * lam * c)


def dg_dalpha(alpha: ArrayLike, lam: float) -> np.ndarray:
    """``dg/d(alpha) = -lam (lam^2 - 1) sin a / (1 + lam^2 + 2 lam cos a)^2``."""
    d = 1.0 + lam * lam + 2.0 * lam * np.cos(alpha)
    return -lam * (lam * lam - 1.0) * np.sin(alpha) / (d * d)


def K_D(alpha: ArrayLike, lam: float) -> np.ndarray:
    """Transmission ratio of eq. (3); infinite (``inf``) at the extreme positions."""
    c = np.cos(alpha)
    num = 1.0 + lam * lam + 2.0 * lam * c
    den = 1.0 + lam * c
    with np.errstate(divide="ignore"):
        return num / den


def regime(alpha: ArrayLike, lam: float) -> np.ndarray:
    """1 where ``1 + lam cos(alpha) >= 0`` (Gamma_1), else 2 (Gamma_2); int array."""
    return np.where(1.0 + lam * np.cos(alpha) >= 0.0, 1, 2)


def alpha_extreme(lam: float) -> float:
    """Crank angle of the extreme position in (0, pi): ``acos(-1/lam)``."""
    return np.arccos(-1.0 / lam)


def beta_max(lam: float) -> float:
    """Largest link deflection ``beta_0 = asin(1/lam)``, eq. (1)."""
    return np.arcsin(1.0 / lam)


@register_jitable
def beta_dot(alpha: ArrayLike, omega: ArrayLike, lam: float, K_G: float) -> np.ndarray:
    """Link speed ``g(alpha) * omega / K_G``."""
    return g(alpha, lam) * omega / K_G


def extreme_positions(lam: float, K_G: float, phi_min: float, phi_max: float) -> np.ndarray:
    """Rotor angles of all extreme positions in ``[phi_min, phi_max]``, sorted."""
    a0 = float(alpha_extreme(lam))
    out = []
    k_lo = int(np.floor(phi_min / K_G / (2 * np.pi))) - 1
    k_hi = int(np.ceil(phi_max / K_G / (2 * np.pi))) + 1
    for k in range(k_lo, k_hi + 1):
        for a in (a0 + 2 * np.pi * k, -a0 + 2 * np.pi * k):
            phi = a * K_G
            if phi_min <= phi <= phi_max:
                out.append(phi)
    return np.array(sorted(out))


class LinkState(NamedTuple):
    """Crank angle ``alpha`` (rad), link angle ``beta`` (rad), link speed ``beta_dot`` (rad/s)."""

    alpha: np.ndarray
    beta: np.ndarray
    beta_dot: np.ndarray


@register_jitable
def _link(phi, omega, K_G, lam, K_D):
    """``(alpha, beta, beta_dot)``; ``lam`` is nan for a fixed-ratio drive (``K_D`` is used)."""
    alpha = phi / K_G
    if np.isnan(lam):
        return alpha, alpha / K_D, (1.0 / K_D) * omega / K_G
    return alpha, beta(alpha, lam), beta_dot(alpha, omega, lam, K_G)


# one sample (a plant's output at every control step): the same code compiled, 10x cheaper
# than numpy's dispatch on scalars
_link_nb = numba.njit(cache=True)(_link)


def link_state(phi: ArrayLike, omega: ArrayLike, params: DriveParams) -> LinkState:
    """The mobile link at rotor angle(s) ``phi`` and speed(s) ``omega`` of a drive.

    ``alpha = phi / K_G``; a crank drive has ``beta`` of eq. (2) and ``beta_dot = g omega /
    K_G`` (:func:`beta`, :func:`beta_dot`); a fixed-ratio drive (``params.fixed_ratio``)
    ``beta = alpha / K_D`` and ``beta_dot = omega / K_D / K_G``.  ``phi`` and ``omega`` are
    scalars or arrays that broadcast; the results have their broadcast shape.  Two floats (one
    sample of a plant) go through the same code compiled by numba; the results are the same.

    Examples
    --------
    >>> from dsd_fmu.params import nominal
    >>> p = nominal()
    >>> s = link_state(0.0, p.geometry.K_G, p)        # crank at 0 turning at 1 rad/s
    >>> float(s.beta), bool(abs(s.beta_dot - 1.0 / (1.0 + p.geometry.lam)) < 1e-15)
    (0.0, True)
    >>> s = link_state([p.phi0, 0.0], 0.0, p)         # at rest, at the start's extreme position
    >>> bool(abs(s.beta[0] + beta_max(p.geometry.lam)) < 1e-6), s.beta_dot.tolist()
    (True, [0.0, 0.0])
    """
    geo = params.geometry
    lam, K_D = (math.nan, geo.K_D) if geo.fixed_ratio else (geo.lam, math.nan)
    if isinstance(phi, float) and isinstance(omega, float):
        return LinkState(*_link_nb(phi, omega, geo.K_G, lam, K_D))
    phi, omega = np.broadcast_arrays(np.asarray(phi, dtype=float), np.asarray(omega, dtype=float))
    return LinkState(*_link(phi, omega, geo.K_G, lam, K_D))
