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
from .params import KERNEL_FIELDS

__all__ = [
    "terms",
    "omega_dot",
    "current",
    "mechanical_energy",
    "motor_power",
    "pack",
    "IDX",
    "NPAR",
    "link_arrays",
]

# Layout of the packed parameter vector used by the compiled kernels: one slot per plant
# parameter of FIELDS (those with an FMU name), in that order, keyed by dotted path.
IDX = {f.path: i for i, f in enumerate(KERNEL_FIELDS)}
NPAR = len(IDX)
# slots the numba kernels read (module constants: compiled in)
_K_G, _LAM, _K_D = IDX["geometry.K_G"], IDX["geometry.lam"], IDX["geometry.K_D"]
_J_M, _K_M, _K_E = IDX["motor.J_M"], IDX["motor.k_m"], IDX["motor.k_E"]
_R_M, _B_M = IDX["motor.R_M"], IDX["motor.b_M"]
_LINK1, _LINK2 = IDX["link.regime1.J"], IDX["link.regime2.J"]  # then b, M_FR


def pack(p) -> np.ndarray:
    """The kernels' float64 vector of :class:`~dsd_fmu.params.DriveParams` (``p.vector()``).

    >>> from dsd_fmu.params import nominal
    >>> P = pack(nominal())
    >>> float(P[IDX["link.regime2.J"]]), len(P) == NPAR
    (0.02, True)
    """
    return p.vector()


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
    A = K_Mb * u - (K_Ma + bG * g * g) * omega - JG * g * dg * omega * omega / K_G + g * m_ext / K_G
    F = (M_FR / K_G) * np.abs(g)
    return M, A, F


# ---- compiled scalar kernels (shared by the fast simulator, sysid and the controllers) ----
_g_nb = numba.njit(cache=True)(kin.g)
_dg_nb = numba.njit(cache=True)(kin.dg_dalpha)
_terms_nb = numba.njit(cache=True)(terms)


@numba.njit(cache=True)
def kin_nb(phi, P):
    """(g, dg/dalpha, regime) at rotor angle ``phi`` for packed parameters ``P``."""
    if np.isnan(P[_LAM]):  # fixed-ratio drive
        return 1.0 / P[_K_D], 0.0, 1
    a = phi / P[_K_G]
    lam = P[_LAM]
    reg = 1 if 1.0 + lam * np.cos(a) >= 0.0 else 2
    return _g_nb(a, lam), _dg_nb(a, lam), reg


@numba.njit(cache=True)
def terms_nb(phi, omega, u, m_ext, P):
    """Scalar (M, A, F) at a state for packed parameters (see :func:`terms`)."""
    g, dg, reg = kin_nb(phi, P)
    o = _LINK1 if reg == 1 else _LINK2
    return _terms_nb(
        g,
        dg,
        omega,
        u,
        m_ext,
        P[_K_G],
        P[_J_M],
        P[_K_M],
        P[_K_E],
        P[_R_M],
        P[_B_M],
        P[o],
        P[o + 1],
        P[o + 2],
    )


# ---- numpy (vectorised) API --------------------------------------------------------------
def link_arrays(phi, p):
    """g, dg/dalpha, regime and the regime's (J, b, M_FR) at rotor angles ``phi`` (arrays)."""
    phi = np.asarray(phi, dtype=float)
    K_G = p.geometry.K_G
    if p.fixed_ratio:
        one = np.ones_like(phi)
        r = p.regime1
        return (
            one / p.geometry.K_D,
            0.0 * one,
            one.astype(int),
            r.J * one,
            r.b * one,
            r.M_FR * one,
        )
    a = phi / K_G
    lam = p.geometry.lam
    reg = kin.regime(a, lam)
    r1, r2 = p.regime1, p.regime2
    sel = reg == 1
    return (
        kin.g(a, lam),
        kin.dg_dalpha(a, lam),
        reg,
        np.where(sel, r1.J, r2.J),
        np.where(sel, r1.b, r2.b),
        np.where(sel, r1.M_FR, r2.M_FR),
    )


def _terms_np(phi, omega, u, m_ext, p):
    g, dg, _, J, b, M_FR = link_arrays(phi, p)
    m = p.motor
    return terms(
        g,
        dg,
        np.asarray(omega, float),
        u,
        m_ext,
        p.geometry.K_G,
        m.J_M,
        m.k_m,
        m.k_E,
        m.R_M,
        m.b_M,
        J,
        b,
        M_FR,
    )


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
    return 0.5 * (p.motor.J_M + J / K_G**2 * g * g) * np.asarray(omega, float) ** 2


def motor_power(omega, u, p):
    """Mechanical power delivered by the motor's torque ``k_m i omega`` (W)."""
    return p.motor.k_m * current(omega, u, p) * np.asarray(omega, float)
