"""The drive's dynamics written per volt: the parameters voltage and position can identify.

Dividing the equation of :mod:`dsd_fmu.dynamics` by ``K_Mb = k_m / R_M`` gives, in regime
``i`` and with a constant offset voltage ``u0`` (an offset torque ``M_0 = K_Mb u0`` on the
motor shaft, off unless asked for)::

    u + u0 = a_M dw + a_Ji (g^2 dw + g g' w^2 / K_G) + c_M w + c_bi g^2 w + c_Fi |g| sign(w)

with the per-volt combinations (``theta``)

    ========  ==========================  =================
    a_M       J_M R_M / k_m               (V s^2/rad)
    a_Ji      J_i R_M / (k_m K_G^2)       (V s^2/rad)
    c_M       k_E + b_M R_M / k_m         (V s/rad)
    c_bi      b_i R_M / (k_m K_G^2)       (V s/rad)
    c_Fi      M_FRi R_M / (k_m K_G)       (V)
    u0        M_0 R_M / k_m               (V)
    ========  ==========================  =================

The equation is linear in ``theta`` (inverse least squares) and the simulator needs nothing
else: :func:`pack_theta` builds the compiled kernels' parameter vector with ``k_m = R_M = 1``
so that ``K_Mb = 1`` and every per-volt value is used as it is.

>>> from dsd_fmu.params import nominal
>>> th = theta_of(nominal())
>>> round(th["c_M"], 5)      # k_E + b_M R_M / k_m
0.04245
"""
from __future__ import annotations

import numpy as np

from dsd_fmu.dynamics import IDX, link_arrays

__all__ = ["theta_names", "theta_of", "pack_theta", "regressor", "DESCRIPTION",
           "physical_name"]

DESCRIPTION = {
    "a_M": "J_M R_M/k_m", "a_J1": "J_1 R_M/(k_m K_G^2)", "a_J2": "J_2 R_M/(k_m K_G^2)",
    "c_M": "k_E + b_M R_M/k_m", "c_b1": "b_1 R_M/(k_m K_G^2)", "c_b2": "b_2 R_M/(k_m K_G^2)",
    "c_F1": "M_FR1 R_M/(k_m K_G)", "c_F2": "M_FR2 R_M/(k_m K_G)", "u0": "M_0 R_M/k_m",
}
_PHYS = {"a_M": "motor.J_M", "a_J1": "link.regime1.J", "a_J2": "link.regime2.J",
         "c_b1": "link.regime1.b", "c_b2": "link.regime2.b", "c_F1": "link.regime1.M_FR",
         "c_F2": "link.regime2.M_FR", "u0": "offset.M_0", "c_M": "motor.k_E"}


def physical_name(name: str) -> str:
    """The physical parameter a per-volt value scales to (``a_J1`` -> ``link.regime1.J``)."""
    return _PHYS[name]


def theta_names(fixed_ratio: bool, offset: bool) -> list[str]:
    """Names of the per-volt parameters of a drive, in a fixed order."""
    regs = (1,) if fixed_ratio else (1, 2)
    names = ["a_M", *[f"a_J{i}" for i in regs], "c_M", *[f"c_b{i}" for i in regs],
             *[f"c_F{i}" for i in regs]]
    return names + (["u0"] if offset else [])


def theta_of(p, offset_torque: float = 0.0) -> dict:
    """Per-volt parameters of a DriveParams (for truths and fixed values)."""
    m = p.motor
    K_Mb = m.k_m / m.R_M
    K_G = p.geometry.K_G
    th = {"a_M": m.J_M / K_Mb, "c_M": (m.b_M + m.k_E * m.k_m / m.R_M) / K_Mb}
    for i in ((1,) if p.fixed_ratio else (1, 2)):
        L = p.link(i)
        th[f"a_J{i}"] = L.J / K_G ** 2 / K_Mb
        th[f"c_b{i}"] = L.b / K_G ** 2 / K_Mb
        th[f"c_F{i}"] = L.M_FR / K_G / K_Mb
    th["u0"] = offset_torque / K_Mb
    return th


def pack_theta(theta: dict, P_template: np.ndarray) -> np.ndarray:
    """Kernel parameter vector with ``k_m = R_M = 1``: the per-volt values used directly."""
    P = P_template.copy()
    K_G = P[IDX["geometry.K_G"]]
    P[IDX["motor.k_m"]] = 1.0
    P[IDX["motor.R_M"]] = 1.0
    P[IDX["motor.b_M"]] = 0.0
    P[IDX["motor.J_M"]] = theta["a_M"]
    P[IDX["motor.k_E"]] = theta["c_M"]
    for i in (1, 2):
        j = i if f"a_J{i}" in theta else 1          # fixed-ratio: regime 2 mirrors regime 1
        P[IDX[f"link.regime{i}.J"]] = theta[f"a_J{j}"] * K_G ** 2
        P[IDX[f"link.regime{i}.b"]] = theta[f"c_b{j}"] * K_G ** 2
        P[IDX[f"link.regime{i}.M_FR"]] = theta[f"c_F{j}"] * K_G
    return P


def regressor(phi, omega, acc, template, names) -> np.ndarray:
    """Columns of ``u = Phi @ theta`` at the states (``template``: the rig's geometry)."""
    g, dg, reg, _, _, _ = link_arrays(phi, template)
    K_G = template.geometry.K_G
    cols = {"a_M": acc, "c_M": omega, "u0": -np.ones_like(omega)}
    for i in (1, 2):
        sel = (reg == i).astype(float)
        cols[f"a_J{i}"] = sel * (g * g * acc + g * dg * omega * omega / K_G)
        cols[f"c_b{i}"] = sel * g * g * omega
        cols[f"c_F{i}"] = sel * np.abs(g) * np.sign(omega)
    return np.column_stack([cols[n] for n in names])
