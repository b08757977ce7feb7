"""External link loads of the closed loop: what a spec such as ``constant:0.8V`` means.

Three kinds, each a frozen dataclass with ``torque(t, beta)``, the link torque ``M_ext`` in N m
(the plant's input, :mod:`dsd_fmu.dynamics`: ``+ g M_ext / K_G`` at the motor shaft):

:class:`ConstantLoad`
    ``M_ext = M`` from the start.
:class:`StepLoad`
    ``M_ext = M`` from ``t_on`` on (mid-move: half the plan's duration), 0 before.
:class:`LegLoad`
    A leg's weight on the link, ``M_ext = -m g l sin(beta)`` (``beta`` the link angle, 0
    hanging straight down).

A :class:`LoadSpec` (:func:`parse`: ``KIND[:VALUE UNIT]``) is the load before it meets a
drive; :meth:`LoadSpec.bind` makes it one of the three for a drive and a planned move.  Its
magnitude is in N m (``Nm``) or, so that one spec means the same to any drive, in volts
(``V``): the **holding voltage**, the voltage that balances the load at rest, from the
plant's own equation at ``omega = 0`` (:func:`holding_voltage`: ``K_Mb u + g M_ext / K_G = 0``,
so ``u = -g M_ext / (K_G K_Mb)``), the largest along the planned move
(:func:`peak_holding_voltage`: a crank drive's ratio ``g`` varies, and is 0 at the extreme
positions where its moves start and end).  A positive value is a load the motor holds with a
positive voltage; for a leg, the value's magnitude is the largest holding voltage of its weight
along the move, its sign the sign of ``m g l`` (positive: a leg hanging at ``beta = 0``).

Loads are callables of ``(t, measurement)`` (a :class:`~controllers.closed_loop.Measurement`,
which carries the plant's ``beta``): what :func:`~controllers.closed_loop.run_closed_loop`
takes as ``m_ext``.

Examples
--------
>>> s = parse("constant:0.8V")
>>> s.kind, s.value, s.unit
('constant', 0.8, 'V')
>>> parse("leg:1.5 Nm").label
'leg weight 1.5 N m'
>>> parse("step").label                      # the kind's default magnitude
'load step 0.8 V mid-move'
>>> LegLoad(weight=2.0, label="leg").torque(0.0, math.pi / 2)
-2.0
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from dsd_fmu.errors import UserError

__all__ = [
    "ConstantLoad",
    "StepLoad",
    "LegLoad",
    "LoadSpec",
    "KINDS",
    "DEFAULT_LOADS",
    "SYNTAX",
    "KIND_HELP",
    "parse",
    "holding_voltage",
    "peak_holding_voltage",
]

#: The kinds of load, each with its default magnitude (value, unit) and what it is.
KINDS = {
    "constant": (0.8, "V", "a constant link torque from the start"),
    "step": (0.8, "V", "a link torque step at half the plan's duration"),
    "leg": (0.8, "V", "a leg's weight on the link, -m g l sin(beta)"),
}
#: The loads of the robustness section of ``dsd validate`` (one of each kind, its default).
DEFAULT_LOADS = tuple(KINDS)
_UNITS = {"v": "V", "nm": "Nm", "n m": "Nm", "n*m": "Nm"}
#: The syntax of a spec, in words (for error messages and ``--help``).
SYNTAX = (
    "KIND[:VALUE UNIT] with KIND constant, step or leg, UNIT V (the largest holding voltage "
    "along the move) or Nm (the link torque M_ext; for a leg its weight m g l), e.g. "
    "constant:0.8V, step:-1.2Nm, leg:0.5V; without a value: "
    + ", ".join(f"{k} {v:g} {u}" for k, (v, u, _) in KINDS.items())
)
#: What each kind is, in words (``--help``).
KIND_HELP = "; ".join(f"{k}: {what}" for k, (_, _, what) in KINDS.items())
_VALUE = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(.*?)\s*$")


@dataclass(frozen=True)
class ConstantLoad:
    """``M_ext = torque`` (N m) at every time and angle."""

    torque_nm: float
    label: str = "constant load"

    def torque(self, t: float, beta: float) -> float:
        """The link torque (N m) at time ``t`` and link angle ``beta``."""
        return self.torque_nm

    def __call__(self, t, y) -> float:
        return self.torque(t, y.beta)


@dataclass(frozen=True)
class StepLoad:
    """``M_ext = torque`` (N m) from ``t_on`` (s) on, 0 before.

    >>> StepLoad(1.0, 0.5).torque(0.4, 0.0), StepLoad(1.0, 0.5).torque(0.5, 0.0)
    (0.0, 1.0)
    """

    torque_nm: float
    t_on: float
    label: str = "load step"

    def torque(self, t: float, beta: float) -> float:
        """The link torque (N m) at time ``t`` and link angle ``beta``."""
        return self.torque_nm if t >= self.t_on else 0.0

    def __call__(self, t, y) -> float:
        return self.torque(t, y.beta)


@dataclass(frozen=True)
class LegLoad:
    """A leg's weight: ``M_ext = -weight sin(beta)``, ``weight = m g l`` (N m)."""

    weight: float
    label: str = "leg weight"

    def torque(self, t: float, beta: float) -> float:
        """The link torque (N m) at time ``t`` and link angle ``beta`` (rad)."""
        return -self.weight * math.sin(beta)

    def __call__(self, t, y) -> float:
        return self.torque(t, y.beta)


def holding_voltage(params, phi: float, torque: float) -> float:
    """The voltage that holds the drive at rest at rotor angle ``phi`` against the link torque
    ``torque`` (N m): the root in ``u`` of the plant's drive torque at ``omega = 0``
    (:func:`dsd_fmu.dynamics.terms_nb`, linear in ``u`` and ``M_ext``).

    >>> from dsd_fmu.params import nominal
    >>> p = nominal()
    >>> phi = 0.0                                # crank at 0: g = 1 / (1 + lam)
    >>> u = holding_voltage(p, phi, 1.0)
    >>> K_Mb = p.motor.k_m / p.motor.R_M
    >>> bool(abs(u + 1.0 / (1 + p.geometry.lam) / p.geometry.K_G / K_Mb) < 1e-12)
    True
    """
    return _holding(params.vector(), phi, torque)


def _holding(P, phi, torque) -> float:
    from dsd_fmu.dynamics import terms_nb  # here: `dsd --help` reads this module's specs

    _, a_load, _ = terms_nb(float(phi), 0.0, 0.0, float(torque), P)
    _, a_volt, _ = terms_nb(float(phi), 0.0, 1.0, 0.0, P)
    return float(-a_load / a_volt)


def peak_holding_voltage(params, trajectory, load, n: int = 1001) -> float:
    """The holding voltage of ``load`` (once applied: its ``torque(inf, beta)``) largest in
    magnitude along the planned move: at ``n`` positions of ``trajectory``, each at rest.

    >>> from dsd_fmu.params import nominal
    >>> from controllers.planner import plan
    >>> p = nominal()
    >>> tr = plan(p, 1)
    >>> u1 = peak_holding_voltage(p, tr, ConstantLoad(1.0))
    >>> bool(abs(peak_holding_voltage(p, tr, ConstantLoad(2.0)) - 2 * u1) < 1e-12)
    True
    """
    phi = np.asarray(trajectory.at(np.linspace(0.0, float(trajectory.t_final), n))[0], float)
    from dsd_fmu import kinematics as kin  # numba: imported when a load is bound

    beta = np.asarray(kin.link_state(phi, 0.0 * phi, params).beta, float)
    P = params.vector()
    u = np.array([_holding(P, x, load.torque(math.inf, b)) for x, b in zip(phi, beta)])
    return float(u[np.argmax(np.abs(u))])


@dataclass(frozen=True)
class LoadSpec:
    """A load before it meets a drive: ``kind`` (of :data:`KINDS`), ``value`` and ``unit``
    (``"V"``: holding voltage at the target, ``"Nm"``: N m)."""

    kind: str
    value: float
    unit: str

    @property
    def label(self) -> str:
        """The row name of the load (``"constant load 0.8 V"``)."""
        mag = f"{self.value:g} {'V' if self.unit == 'V' else 'N m'}"
        return {
            "constant": f"constant load {mag}",
            "step": f"load step {mag} mid-move",
            "leg": f"leg weight {mag}",
        }[self.kind]

    def bind(self, params, trajectory):
        """The load on drive ``params`` during the planned move ``trajectory`` (a step at half
        its duration); a value in volts is the :func:`peak_holding_voltage` along the move
        (for a leg, its magnitude: the sign of the value is the sign of ``m g l``)."""
        nm = self.value
        if self.unit == "V":
            per_nm = peak_holding_voltage(params, trajectory, self._make(1.0, trajectory))
            if not abs(per_nm) > 1e-12:
                raise UserError(
                    f"{self.label}: the link does not act on the motor along this move; "
                    "give the load in Nm"
                )
            nm = self.value / (abs(per_nm) if self.kind == "leg" else per_nm)
        return self._make(nm, trajectory)

    def _make(self, nm, trajectory):
        if self.kind == "constant":
            return ConstantLoad(nm, self.label)
        if self.kind == "step":
            return StepLoad(nm, 0.5 * float(trajectory.t_final), self.label)
        return LegLoad(nm, self.label)


def parse(spec: str) -> LoadSpec:
    """A :class:`LoadSpec` from ``KIND[:VALUE UNIT]`` (:data:`SYNTAX`); a
    :class:`~dsd_fmu.errors.UserError` naming the spec and the syntax otherwise.

    >>> parse("constant:-1.2Nm")
    LoadSpec(kind='constant', value=-1.2, unit='Nm')
    >>> parse("leg:1e-1 V").value
    0.1
    >>> parse("constant:0.8")
    Traceback (most recent call last):
    ...
    dsd_fmu.errors.UserError: load 'constant:0.8': no unit (V or Nm); expected KIND[:VALUE UNIT] ...
    """
    if isinstance(spec, LoadSpec):
        return spec
    kind, sep, rest = str(spec).strip().partition(":")
    kind = kind.strip().lower()
    if kind not in KINDS:
        why = f"unknown kind {kind!r} (known: {', '.join(KINDS)})"
    elif not sep:
        v, u, _ = KINDS[kind]
        return LoadSpec(kind, v, u)
    else:
        why = _value_error(rest)
        if why is None:
            m = _VALUE.match(rest)
            return LoadSpec(kind, float(m.group(1)), _UNITS[m.group(2).strip().lower()])
    raise UserError(f"load {spec!r}: {why}; expected {SYNTAX}")


def _value_error(rest: str) -> str | None:
    """What is wrong with the ``VALUE UNIT`` part of a spec (None: nothing)."""
    if not rest.strip():
        return "no value"
    m = _VALUE.match(rest)
    if m is None:
        return f"{rest.strip()!r} is not a number followed by a unit"
    if not math.isfinite(float(m.group(1))):
        return f"{m.group(1)!r} is not a finite number"
    if not m.group(2).strip():
        return "no unit (V or Nm)"
    if m.group(2).strip().lower() not in _UNITS:
        return f"unknown unit {m.group(2).strip()!r} (V or Nm)"
    return None
