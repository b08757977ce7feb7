"""Kinematics of the crank-slider linkage (paper eqs. 1-3), in the finite form.

All functions take numpy arrays or scalars.  ``g = 1/K_D`` is used throughout because it is
finite and smooth for every crank angle (zero at the extreme positions), whereas ``K_D`` is
infinite there.

Conventions: ``phi`` rotor angle, ``alpha = phi / K_G`` crank angle, ``beta`` link angle,
``lam = l_ML / l_C > 1``.  Regime 1 (the paper's Gamma_1, heavy load) is
``1 + lam cos(alpha) > 0``; regime 2 (Gamma_2, light load) is ``1 + lam cos(alpha) < 0``.
At the boundary ``cos(alpha) = -1/lam`` the link decouples (``g = 0``); it is counted in
regime 1.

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

import numpy as np

__all__ = ["beta", "g", "dg_dalpha", "K_D", "regime", "alpha_extreme", "beta_max",
           "beta_dot", "extreme_positions"]


def beta(alpha, lam):
    """Link angle, eq. (2): ``atan(sin a / (lam + cos a))``; bounded by ``asin(1/lam)``."""
    return np.arctan2(np.sin(alpha), lam + np.cos(alpha))


def g(alpha, lam):
    """``1/K_D = d(beta)/d(alpha) = (1 + lam cos a) / (1 + lam^2 + 2 lam cos a)``."""
    c = np.cos(alpha)
    return (1.0 + lam * c) / (1.0 + lam * lam + 2.0 * lam * c)


def dg_dalpha(alpha, lam):
    """``dg/d(alpha) = -lam (lam^2 - 1) sin a / (1 + lam^2 + 2 lam cos a)^2``."""
    d = 1.0 + lam * lam + 2.0 * lam * np.cos(alpha)
    return -lam * (lam * lam - 1.0) * np.sin(alpha) / (d * d)


def K_D(alpha, lam):
    """Transmission ratio of eq. (3); infinite (``inf``) at the extreme positions."""
    c = np.cos(alpha)
    num = 1.0 + lam * lam + 2.0 * lam * c
    den = 1.0 + lam * c
    with np.errstate(divide="ignore"):
        return num / den


def regime(alpha, lam):
    """1 where ``1 + lam cos(alpha) >= 0`` (Gamma_1), else 2 (Gamma_2); int array."""
    return np.where(1.0 + lam * np.cos(alpha) >= 0.0, 1, 2)


def alpha_extreme(lam):
    """Crank angle of the extreme position in (0, pi): ``acos(-1/lam)``."""
    return np.arccos(-1.0 / lam)


def beta_max(lam):
    """Largest link deflection ``beta_0 = asin(1/lam)``, eq. (1)."""
    return np.arcsin(1.0 / lam)


def beta_dot(alpha, omega, lam, K_G):
    """Link speed ``g(alpha) * omega / K_G``."""
    return g(alpha, lam) * omega / K_G


def extreme_positions(lam, K_G, phi_min, phi_max):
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
