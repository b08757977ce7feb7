"""Dynamics of the drive in the finite form of the reading notes (eq. 6 multiplied out).

Per regime ``i`` (link inertia ``J_i``, viscous ``b_i``, dry friction ``M_FRi``)::

    (J_M + J_Gi g^2) domega/dt = K_Mb u - (K_Ma + b_Gi g^2) omega
                                 - J_Gi g (dg/dalpha) omega^2 / K_G
                                 - M_FRGi |g| sign(omega) + g M_ext / K_G

with ``J_Gi = J_i/K_G^2``, ``b_Gi = b_i/K_G^2``, ``M_FRGi = M_FRi/K_G``, ``K_Mb = k_m/R_M``,
``K_Ma = b_M + k_E k_m/R_M``.  Every link term carries a factor ``g``, so the right-hand
side is continuous across the regime boundary (only its slope in ``alpha`` jumps).

The equation is written once, in :func:`terms`, as plain arithmetic that works on numpy arrays
and inside numba kernels alike; it returns the effective inertia ``M``, the drive torque ``A``
(everything but dry friction) and the dry-friction magnitude ``F`` at the motor shaft, so
``domega/dt = (A - F sign(omega)) / M`` while slipping.

Dry friction at zero speed (stick/slip): at ``omega = 0`` the drive sticks while
``|A| <= F`` (static = kinetic friction) and breaks away in the direction of ``A`` otherwise.
This is what :func:`omega_dot` returns at ``omega == 0`` and what the simulators do; it has
no chattering because a stuck drive stays exactly at rest.
"""
from __future__ import annotations

import numba
import numpy as np

from . import kinematics as kin

__all__ = ["terms", "omega_dot", "current", "mechanical_energy", "motor_power", "pack",
           "IDX", "NPAR", "link_arrays"]

# Layout of the packed parameter vector used by the compiled kernels (one place).
IDX = {name: i for i, name in enumerate(
    ["K_G", "lam", "K_D", "J_M", "k_m", "k_E", "R_M", "b_M",
     "J1", "b1", "MFR1", "J2", "b2", "MFR2"])}
NPAR = len(IDX)


def pack(p) -> np.ndarray:
    """Pack :class:`~dsd_fmu.params.DriveParams` into the kernels' float64 vector.

    A crank drive has ``K_D = nan``; a fixed-ratio drive has ``lam = nan`` and regime 2
    equal to regime 1 (never used).
    """
    r2 = p.regime2 if p.regime2 is not None else p.regime1
    m = p.motor
    lam = p.geometry.lam if p.geometry.lam is not None else np.nan
    kd = p.geometry.K_D if p.geometry.K_D is not None else np.nan
    return np.array([p.geometry.K_G, lam, kd, m.J_M, m.k_m, m.k_E, m.R_M, m.b_M,
                     p.regime1.J, p.regime1.b, p.regime1.M_FR, r2.J, r2.b, r2.M_FR],
                    dtype=np.float64)


def terms(g, dg, omega, u, m_ext, K_G, J_M, k_m, k_E, R_M, b_M, J, b, M_FR):
    """Effective inertia ``M``, drive torque ``A`` and friction magnitude ``F`` (motor side).

    ``g`` and ``dg`` are ``1/K_D`` and ``dg/dalpha`` at the current crank angle; ``J, b, M_FR``
    the link parameters of the current regime.  Arrays broadcast.
    """
    JG = J / (K_G * K_G)
    bG = b / (K_G * K_G)
    K_Mb = k_m / R_M
    K_Ma = b_M + k_E * k_m / R_M
    M = J_M + JG * g * g
    A = (K_Mb * u - (K_Ma + bG * g * g) * omega - JG * g * dg * omega * omega / K_G
         + g * m_ext / K_G)
    F = (M_FR / K_G) * np.abs(g)
    return M, A, F


# ---- compiled scalar kernels (shared by the fast simulator, sysid and the controllers) ----
_g_nb = numba.njit(cache=True)(kin.g)
_dg_nb = numba.njit(cache=True)(kin.dg_dalpha)
_terms_nb = numba.njit(cache=True)(terms)


@numba.njit(cache=True)
def kin_nb(phi, P):
    """(g, dg/dalpha, regime) at rotor angle ``phi`` for packed parameters ``P``."""
    if np.isnan(P[1]):                      # fixed-ratio drive
        return 1.0 / P[2], 0.0, 1
    a = phi / P[0]
    lam = P[1]
    reg = 1 if 1.0 + lam * np.cos(a) >= 0.0 else 2
    return _g_nb(a, lam), _dg_nb(a, lam), reg


@numba.njit(cache=True)
def terms_nb(phi, omega, u, m_ext, P):
    """Scalar (M, A, F) at a state for packed parameters (see :func:`terms`)."""
    g, dg, reg = kin_nb(phi, P)
    o = 8 if reg == 1 else 11
    return _terms_nb(g, dg, omega, u, m_ext, P[0], P[3], P[4], P[5], P[6], P[7],
                     P[o], P[o + 1], P[o + 2])


# ---- numpy (vectorised) API --------------------------------------------------------------
def link_arrays(phi, p):
    """g, dg/dalpha, regime and the regime's (J, b, M_FR) at rotor angles ``phi`` (arrays)."""
    phi = np.asarray(phi, dtype=float)
    K_G = p.geometry.K_G
    if p.fixed_ratio:
        one = np.ones_like(phi)
        r = p.regime1
        return (one / p.geometry.K_D, 0.0 * one, one.astype(int), r.J * one, r.b * one,
                r.M_FR * one)
    a = phi / K_G
    lam = p.geometry.lam
    reg = kin.regime(a, lam)
    r1, r2 = p.regime1, p.regime2
    sel = reg == 1
    return (kin.g(a, lam), kin.dg_dalpha(a, lam), reg, np.where(sel, r1.J, r2.J),
            np.where(sel, r1.b, r2.b), np.where(sel, r1.M_FR, r2.M_FR))


def _terms_np(phi, omega, u, m_ext, p):
    g, dg, _, J, b, M_FR = link_arrays(phi, p)
    m = p.motor
    return terms(g, dg, np.asarray(omega, float), u, m_ext, p.geometry.K_G, m.J_M, m.k_m,
                 m.k_E, m.R_M, m.b_M, J, b, M_FR)


def omega_dot(phi, omega, u, p, m_ext=0.0):
    """Rotor acceleration ``domega/dt`` (rad/s^2), vectorised.

    At ``omega == 0`` the stick/slip rule applies: zero while ``|A| <= F``, else
    ``(A - F sign(A)) / M``.
    """
    M, A, F = _terms_np(phi, omega, u, m_ext, p)
    omega = np.asarray(omega, float)
    s = np.where(omega != 0.0, np.sign(omega), np.sign(A))
    stuck = (omega == 0.0) & (np.abs(A) <= F)
    return np.where(stuck, 0.0, (A - F * s) / M)


def current(omega, u, p):
    """Motor current ``(u - k_E omega) / R_M`` (armature inductance neglected, as the paper)."""
    return (np.asarray(u, float) - p.motor.k_E * np.asarray(omega, float)) / p.motor.R_M


def mechanical_energy(phi, omega, p):
    """Kinetic energy of rotor and link: ``(J_M + J_Gi g^2) omega^2 / 2`` (J)."""
    g, _, _, J, _, _ = link_arrays(phi, p)
    K_G = p.geometry.K_G
    return 0.5 * (p.motor.J_M + J / K_G ** 2 * g * g) * np.asarray(omega, float) ** 2


def motor_power(omega, u, p):
    """Mechanical power delivered by the motor's torque ``k_m i omega`` (W)."""
    return p.motor.k_m * current(omega, u, p) * np.asarray(omega, float)
