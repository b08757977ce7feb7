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

The scalings come from the one parameter table: a :class:`~dsd_fmu.params.Field` with a
``per_volt`` name is divided by ``k_m/R_M`` and by ``K_G ** gear_power`` (its reflection to the
motor shaft); ``c_M`` (a combination of three motor constants) and ``u0`` (not a drive
parameter) are the two written here (:data:`PER_VOLT`).

The equation is linear in ``theta`` (inverse least squares) and the simulator needs nothing
else: :func:`pack_theta` builds the compiled kernels' parameter vector with ``k_m = R_M = 1``
so that ``K_Mb = 1`` and every per-volt value is used as it is.

>>> from dsd_fmu.params import nominal
>>> th = theta_of(nominal())
>>> round(th["c_M"], 5)      # k_E + b_M R_M / k_m
0.04245
>>> PER_VOLT["a_J2"]
PerVolt(name='a_J2', path='link.regime2.J', gear_power=2, description='J_2 R_M/(k_m K_G^2)')
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dsd_fmu.dynamics import IDX, link_arrays
from dsd_fmu.params import FIELDS, Field

__all__ = [
    "theta_names",
    "theta_of",
    "pack_theta",
    "regressor",
    "DESCRIPTION",
    "physical_name",
    "PerVolt",
    "PER_VOLT",
    "gear_factor",
    "per_volt_of",
]


@dataclass(frozen=True)
class PerVolt:
    """One per-volt parameter: its name, the dotted key it stands for, its power of ``K_G``."""

    name: str
    path: str
    gear_power: int
    description: str


def _symbol(f: Field) -> str:
    """The paper's symbol of a motor or link parameter (``J_M``, ``J_1``, ``M_FR2``)."""
    if not f.section.startswith("link."):
        return f.key
    return f"{f.key}{'' if '_' in f.key else '_'}{f.section[-1]}"


def _scaled(f: Field) -> PerVolt:
    gear = {0: "k_m", 1: "(k_m K_G)"}.get(f.gear_power, f"(k_m K_G^{f.gear_power})")
    return PerVolt(f.per_volt, f.path, f.gear_power, f"{_symbol(f)} R_M/{gear}")


#: The per-volt parameters: the scalings of FIELDS (those with a ``per_volt`` name), the
#: damping ``c_M`` (reported as ``motor.k_E``) and the offset ``u0`` (``offset.M_0``).
PER_VOLT: dict[str, PerVolt] = {
    **{f.per_volt: _scaled(f) for f in FIELDS if f.per_volt},
    "c_M": PerVolt("c_M", "motor.k_E", 0, "k_E + b_M R_M/k_m"),
    "u0": PerVolt("u0", "offset.M_0", 0, "M_0 R_M/k_m"),
}
#: Per-volt name -> its expression in physical parameters.
DESCRIPTION = {n: pv.description for n, pv in PER_VOLT.items()}
_SCALED = [pv for pv in PER_VOLT.values() if pv.name not in ("c_M", "u0")]
_OF_PATH = {pv.path: pv.name for pv in _SCALED}


def physical_name(name: str) -> str:
    """The physical parameter a per-volt value scales to (``a_J1`` -> ``link.regime1.J``;
    the fitted scale ``s_K`` of :mod:`sysid.physical` is ``R_M/k_m``)."""
    return "the scale R_M/k_m" if name == "s_K" else PER_VOLT[name].path


def per_volt_of(path: str) -> str | None:
    """The per-volt name of a dotted key that scales to one (``motor.J_M`` -> ``a_M``), or None
    (``motor.R_M``, ``motor.b_M``, ...: not a plain scaling).

    >>> per_volt_of("link.regime1.M_FR"), per_volt_of("motor.R_M")
    ('c_F1', None)
    """
    return _OF_PATH.get(path)


def gear_factor(name: str, K_G: float) -> float:
    """``K_G ** gear_power`` of a per-volt parameter: physical = per-volt * factor * k_m/R_M."""
    return K_G ** PER_VOLT[name].gear_power


def theta_names(fixed_ratio: bool, offset: bool) -> list[str]:
    """Names of the per-volt parameters of a drive, in a fixed order.

    >>> theta_names(True, True)
    ['a_M', 'a_J1', 'c_M', 'c_b1', 'c_F1', 'u0']
    """
    regs = (1,) if fixed_ratio else (1, 2)
    names = [
        "a_M",
        *[f"a_J{i}" for i in regs],
        "c_M",
        *[f"c_b{i}" for i in regs],
        *[f"c_F{i}" for i in regs],
    ]
    return names + (["u0"] if offset else [])


def theta_of(p, offset_torque: float = 0.0) -> dict:
    """Per-volt parameters of a DriveParams (for truths and fixed values)."""
    m = p.motor
    K_Mb = m.k_m / m.R_M
    K_G = p.geometry.K_G
    th = {
        pv.name: p.get(pv.path) / K_G**pv.gear_power / K_Mb
        for pv in _SCALED
        if not (p.fixed_ratio and "regime2" in pv.path)
    }
    th["c_M"] = (m.b_M + m.k_E * m.k_m / m.R_M) / K_Mb
    th["u0"] = offset_torque / K_Mb
    return th


def pack_theta(theta: dict, P_template: np.ndarray) -> np.ndarray:
    """Kernel parameter vector with ``k_m = R_M = 1``: the per-volt values used directly."""
    P = P_template.copy()
    K_G = P[IDX["geometry.K_G"]]
    P[IDX["motor.k_m"]] = 1.0
    P[IDX["motor.R_M"]] = 1.0
    P[IDX["motor.b_M"]] = 0.0
    P[IDX["motor.k_E"]] = theta["c_M"]
    for pv in _SCALED:  # fixed-ratio: regime 2 mirrors regime 1
        name = pv.name if pv.name in theta else _OF_PATH[pv.path.replace("regime2", "regime1")]
        P[IDX[pv.path]] = theta[name] * K_G**pv.gear_power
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
