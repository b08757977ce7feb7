"""Typed parameters of the Dual Smart Drive, loaded from and saved to TOML.

The file has the shape of ``data/nominal.toml``: sections ``geometry``, ``motor``,
``link.regime1``, ``link.regime2``, ``experiment``, ``encoder``, ``backstepping`` and an
optional free-form ``identification`` table written by ``dsd identify``.  Every key is
required; unknown keys, non-finite numbers and out-of-range values are rejected with a
:class:`ParamError` naming the file and the dotted key.  Nothing is defaulted silently.

A conventional (fixed-ratio) drive is described by ``geometry.K_D`` instead of
``geometry.lam``; it has one regime, so ``link.regime2`` must then be absent.

``FIELDS`` is the single table of parameters (section, key, unit, rule, description, FMU
name): the loader, the saver, the FMU's variable table, the compiled kernels' parameter vector
(:data:`KERNEL_FIELDS`), sysid's per-volt scalings and the docs all read it.

Examples
--------
>>> p = load_params(NOMINAL_PATH)
>>> round(p.phi0, 2)
-145.4
>>> p.with_values({"motor.J_M": 2e-5}).motor.J_M
2e-05
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .errors import ParamError
from .io import atomic_write_text

__all__ = [
    "ParamError",
    "Field",
    "FIELDS",
    "Geometry",
    "Motor",
    "Link",
    "Experiment",
    "Encoder",
    "Gains",
    "DriveParams",
    "load_params",
    "save_params",
    "NOMINAL_PATH",
    "nominal",
    "params_to_toml",
    "KERNEL_FIELDS",
    "FMU_NAME_TO_PATH",
    "PATH_TO_FMU_NAME",
    "field_of",
]

#: The smallest value written for a "pos" (> 0) parameter that has none of its own (a link
#: inertia a fixed-ratio drive only sees in the motor's sum); also the FMU's XML minimum of
#: such parameters (XML bounds are inclusive).  Its cost: 1e-12 kg m^2 beside inertias of
#: 1e-5 .. 1e-1.
POSITIVE_FLOOR = 1e-12
#: The nominal parameter file shipped with the package (a copy of ``data/nominal.toml``).
NOMINAL_PATH = Path(__file__).with_name("nominal.toml")


@dataclass(frozen=True)
class Field:
    """One parameter: where it lives in the file, its unit and its admissible range."""

    section: str  # dotted TOML table, e.g. "link.regime1"
    key: str
    unit: str
    rule: str  # "pos" (> 0), "nonneg" (>= 0), "gt1" (> 1), "nonzero", "int_pos", "decoding", "phi0"
    description: str
    optional: bool = False  # present in some drive kinds only (lam vs K_D)
    fmu: str | None = None  # name of the plant FMU's parameter (and the kernel slot), if any
    per_volt: str | None = None  # sysid's per-volt name: value R_M / (k_m K_G^gear_power)
    gear_power: int = 0  # power of K_G reflecting it to the motor shaft (J_G = J / K_G^2)

    @property
    def path(self) -> str:
        return f"{self.section}.{self.key}"

    def check(self, value: Any, source: str = "<memory>") -> Any:
        """``value`` checked against this row's rule (and converted: int or float).

        >>> field_of("motor.R_M").check(2)
        2.0
        >>> field_of("motor.R_M").check(-1.0, "rig.toml")
        Traceback (most recent call last):
        ...
        dsd_fmu.errors.ParamError: rig.toml: 'motor.R_M' must be > 0 [ohm], got -1.0
        """
        return _check(self, value, source)


_LINK_FIELDS = [  # key, unit, rule, description, per-volt prefix, gear power
    ("J", "kg m^2", "pos", "equivalent link inertia", "a_J", 2),
    ("b", "N m s/rad", "nonneg", "link viscous friction", "c_b", 2),
    ("M_FR", "N m", "nonneg", "link dry (Coulomb) friction", "c_F", 1),
]

FIELDS: tuple[Field, ...] = (
    Field("geometry", "K_G", "1", "pos", "gear ratio, phi = K_G * alpha", fmu="K_G"),
    Field(
        "geometry",
        "lam",
        "1",
        "gt1",
        "l_ML / l_C of the crank linkage (> 1)",
        optional=True,
        fmu="lam",
    ),
    Field(
        "geometry",
        "K_D",
        "1",
        "nonzero",
        "constant transmission ratio of a fixed-ratio drive",
        optional=True,
        fmu="K_D_fixed",
    ),
    Field("motor", "J_M", "kg m^2", "pos", "rotor (+ gear) inertia", fmu="J_M", per_volt="a_M"),
    Field("motor", "k_m", "N m/A", "pos", "torque constant", fmu="k_m"),
    Field("motor", "k_E", "V s/rad", "pos", "back-EMF constant", fmu="k_E"),
    Field("motor", "R_M", "ohm", "pos", "terminal resistance", fmu="R_M"),
    Field("motor", "b_M", "N m s/rad", "nonneg", "viscous friction on the motor shaft", fmu="b_M"),
    *[
        Field(
            f"link.regime{i}",
            k,
            u,
            r,
            f"{d}, regime {i}",
            optional=(i == 2),
            fmu=f"{k}_{i}",
            per_volt=f"{pv}{i}",
            gear_power=gp,
        )
        for i in (1, 2)
        for (k, u, r, d, pv, gp) in _LINK_FIELDS
    ],
    Field("experiment", "phi0", "rad", "phi0", 'start rotor angle, or "extreme"'),
    Field("experiment", "u_max", "V", "pos", "voltage bound of the time-optimal planner"),
    Field("experiment", "u_supply", "V", "pos", "voltage the PWM stage can deliver"),
    Field("experiment", "sample_rate", "Hz", "pos", "controller and logging rate"),
    Field("encoder", "ppr", "1", "int_pos", "encoder pulses per motor revolution"),
    Field("encoder", "decoding", "1", "decoding", "quadrature decoding factor (1, 2 or 4)"),
    Field("backstepping", "k1", "1/s", "pos", "backstepping gain k1"),
    Field("backstepping", "k2", "1/s", "pos", "backstepping gain k2"),
    Field("backstepping", "kappa", "1", "pos", "backstepping weight kappa"),
)
_FIELD_BY_PATH = {f.path: f for f in FIELDS}
#: The physical parameters of the plant (those with an FMU name), in FIELDS order: the plant
#: FMU's parameters and the slots of the compiled kernels' parameter vector.
KERNEL_FIELDS: tuple[Field, ...] = tuple(f for f in FIELDS if f.fmu)
#: FMU parameter name -> dotted key, and back.
FMU_NAME_TO_PATH = {f.fmu: f.path for f in KERNEL_FIELDS}
PATH_TO_FMU_NAME = {f.path: f.fmu for f in KERNEL_FIELDS}


def field_of(path: str) -> Field:
    """The :class:`Field` of a dotted key (``"link.regime1.J"``).

    >>> field_of("motor.R_M").unit
    'ohm'
    """
    try:
        return _FIELD_BY_PATH[path]
    except KeyError:
        raise ParamError(
            f"unknown parameter '{path}' (known: {', '.join(_FIELD_BY_PATH)})"
        ) from None


_SECTIONS = (
    "geometry",
    "motor",
    "link.regime1",
    "link.regime2",
    "experiment",
    "encoder",
    "backstepping",
)
_FREEFORM = ("identification",)  # tables kept as they are (written by sysid)


@dataclass(frozen=True)
class Geometry:
    K_G: float
    lam: float | None = None  # crank drive
    K_D: float | None = None  # fixed-ratio drive

    @property
    def fixed_ratio(self) -> bool:
        return self.K_D is not None


@dataclass(frozen=True)
class Motor:
    J_M: float
    k_m: float
    k_E: float
    R_M: float
    b_M: float


@dataclass(frozen=True)
class Link:
    J: float
    b: float
    M_FR: float


@dataclass(frozen=True)
class Experiment:
    phi0: float | str
    u_max: float
    u_supply: float
    sample_rate: float


@dataclass(frozen=True)
class Encoder:
    ppr: int
    decoding: int

    @property
    def counts_per_rev(self) -> int:
        return self.ppr * self.decoding


@dataclass(frozen=True)
class Gains:
    k1: float
    k2: float
    kappa: float


@dataclass(frozen=True)
class DriveParams:
    """All parameters of one drive, SI units.  Immutable: use :meth:`with_values`."""

    geometry: Geometry
    motor: Motor
    regime1: Link
    regime2: Link | None
    experiment: Experiment
    encoder: Encoder
    backstepping: Gains
    identification: Mapping[str, Any] = field(default_factory=dict, compare=False)
    source: str = field(default="<memory>", compare=False)

    # -- derived quantities -------------------------------------------------------------
    @property
    def fixed_ratio(self) -> bool:
        return self.geometry.fixed_ratio

    @property
    def alpha_extreme(self) -> float:
        """Crank angle of the extreme position, acos(-1/lam) (crank drive only)."""
        if self.fixed_ratio:
            raise ParamError(f"{self.source}: a fixed-ratio drive has no extreme position")
        return math.acos(-1.0 / self.geometry.lam)

    @property
    def phi0(self) -> float:
        """Start rotor angle in rad (``"extreme"`` resolved to -K_G acos(-1/lam))."""
        p = self.experiment.phi0
        if p == "extreme":
            return -self.geometry.K_G * self.alpha_extreme
        return float(p)

    @property
    def counts_per_rad(self) -> float:
        return self.encoder.counts_per_rev / (2.0 * math.pi)

    def link(self, regime: int) -> Link:
        if regime == 2 and self.regime2 is not None:
            return self.regime2
        return self.regime1

    # -- access by dotted path ----------------------------------------------------------
    def get(self, path: str) -> Any:
        """Value of a dotted key such as ``"link.regime1.J"`` or ``"motor.R_M"``."""
        obj, attr = self._locate(path)
        return getattr(obj, attr)

    def with_values(self, values: Mapping[str, Any]) -> "DriveParams":
        """A copy with the dotted keys replaced, validated like a file."""
        d = self.to_dict()
        for path, v in values.items():
            if path not in _FIELD_BY_PATH:
                raise ParamError(f"{self.source}: unknown parameter '{path}'")
            node = d
            *head, key = path.split(".")
            for h in head:
                node = node.setdefault(h, {})
            node[key] = v
        return DriveParams.from_dict(d, source=self.source)

    def _locate(self, path: str):
        if path not in _FIELD_BY_PATH:
            raise ParamError(f"{self.source}: unknown parameter '{path}'")
        sec, key = path.rsplit(".", 1)
        obj = {
            "geometry": self.geometry,
            "motor": self.motor,
            "link.regime1": self.regime1,
            "link.regime2": self.regime2,
            "experiment": self.experiment,
            "encoder": self.encoder,
            "backstepping": self.backstepping,
        }[sec]
        if obj is None:
            raise ParamError(f"{self.source}: '{path}' is not defined for this drive")
        return obj, key

    def items(self):
        """(dotted key, value) of every parameter the drive defines, in FIELDS order."""
        for f in FIELDS:
            try:
                v = self.get(f.path)
            except ParamError:
                continue
            if v is not None:
                yield f.path, v

    # -- conversion ---------------------------------------------------------------------
    def to_dict(self) -> dict:
        g = {"K_G": self.geometry.K_G}
        if self.geometry.lam is not None:
            g["lam"] = self.geometry.lam
        if self.geometry.K_D is not None:
            g["K_D"] = self.geometry.K_D
        link = {"regime1": dataclasses.asdict(self.regime1)}
        if self.regime2 is not None:
            link["regime2"] = dataclasses.asdict(self.regime2)
        d = {
            "geometry": g,
            "motor": dataclasses.asdict(self.motor),
            "link": link,
            "experiment": dataclasses.asdict(self.experiment),
            "encoder": dataclasses.asdict(self.encoder),
            "backstepping": dataclasses.asdict(self.backstepping),
        }
        if self.identification:
            d["identification"] = dict(self.identification)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "<memory>") -> "DriveParams":
        """Validate a nested mapping (as read from TOML) into parameters."""
        return _parse(d, source)

    def save(self, path: str | os.PathLike) -> None:
        save_params(self, path)

    def vector(self) -> np.ndarray:
        """Parameters packed for the compiled kernels: one slot per :data:`KERNEL_FIELDS`
        row, in that order (``dsd_fmu.dynamics.IDX``).  A crank drive has ``K_D = nan``; a
        fixed-ratio drive has ``lam = nan`` and regime 2 equal to regime 1 (never used)."""
        values = dict(self.items())
        return np.array(
            [
                values.get(
                    f.path.replace("regime2", "regime1") if self.regime2 is None else f.path, np.nan
                )
                for f in KERNEL_FIELDS
            ],
            dtype=np.float64,
        )


# ---------------------------------------------------------------------------------------
def _check(f: Field, v: Any, source: str) -> Any:
    where = f"{source}: '{f.path}'"
    if f.rule == "phi0":
        if isinstance(v, str):
            if v != "extreme":
                raise ParamError(f'{where} must be a number (rad) or "extreme", got "{v}"')
            return v
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ParamError(f"{where} must be a number, got {v!r} ({type(v).__name__})")
    if not math.isfinite(v):
        raise ParamError(f"{where} must be finite, got {v!r}")
    if f.rule in ("int_pos", "decoding"):
        if int(v) != v:
            raise ParamError(f"{where} must be a whole number, got {v!r}")
        v = int(v)
        if f.rule == "int_pos" and v <= 0:
            raise ParamError(f"{where} must be a positive integer, got {v}")
        if f.rule == "decoding" and v not in (1, 2, 4):
            raise ParamError(f"{where} must be 1, 2 or 4, got {v}")
        return v
    v = float(v)
    bad = {"pos": v <= 0, "nonneg": v < 0, "gt1": v <= 1, "nonzero": v == 0}.get(f.rule, False)
    if bad:
        need = {"pos": "> 0", "nonneg": ">= 0", "gt1": "> 1", "nonzero": "non-zero"}[f.rule]
        raise ParamError(f"{where} must be {need} [{f.unit}], got {v!r}")
    return v


def _table(d: Mapping, dotted: str) -> Any:
    node: Any = d
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def _check_layout(d: Mapping[str, Any], source: str) -> None:
    """No unknown section or key anywhere."""
    if not isinstance(d, Mapping):
        raise ParamError(f"{source}: expected a table of sections, got {type(d).__name__}")
    allowed_top = {"geometry", "motor", "link", "experiment", "encoder", "backstepping", *_FREEFORM}
    for k in d:
        if k not in allowed_top:
            raise ParamError(
                f"{source}: unknown section [{k}] (expected one of "
                f"{', '.join(sorted(allowed_top))})"
            )
    link = d.get("link", {})
    if isinstance(link, Mapping):
        for k in link:
            if k not in ("regime1", "regime2"):
                raise ParamError(
                    f"{source}: unknown section [link.{k}] (expected regime1, regime2)"
                )
    for sec in _SECTIONS:
        t = _table(d, sec)
        if t is None:
            continue
        if not isinstance(t, Mapping):
            raise ParamError(f"{source}: '{sec}' must be a table")
        for k in t:
            if f"{sec}.{k}" not in _FIELD_BY_PATH:
                known = ", ".join(f.key for f in FIELDS if f.section == sec)
                raise ParamError(f"{source}: unknown key '{sec}.{k}' (known: {known})")


def _drive_kind(d: Mapping[str, Any], source: str) -> tuple[bool, bool, bool]:
    """``(has lam, has K_D, has regime 2)``, consistent: a crank drive or a fixed-ratio one."""
    geo = _table(d, "geometry") or {}
    has_lam, has_kd = "lam" in geo, "K_D" in geo
    if has_lam and has_kd:
        raise ParamError(
            f"{source}: give either 'geometry.lam' (crank drive) or 'geometry.K_D' "
            "(fixed-ratio drive), not both"
        )
    if not has_lam and not has_kd:
        raise ParamError(
            f"{source}: missing key 'geometry.lam' (or 'geometry.K_D' for a fixed-ratio drive)"
        )
    has_r2 = _table(d, "link.regime2") is not None
    if has_kd and has_r2:
        raise ParamError(
            f"{source}: a fixed-ratio drive (geometry.K_D) has one regime; remove [link.regime2]"
        )
    if has_lam and not has_r2:
        raise ParamError(
            f"{source}: missing section [link.regime2] (a crank drive has two regimes)"
        )
    return has_lam, has_kd, has_r2


def _values(d: Mapping[str, Any], source: str) -> dict[str, Any]:
    """Every FIELDS value the drive's kind needs, checked against its rule."""
    has_lam, has_kd, has_r2 = _drive_kind(d, source)
    vals: dict[str, Any] = {}
    for f in FIELDS:
        if f.path == "geometry.lam" and not has_lam or f.path == "geometry.K_D" and not has_kd:
            continue
        if f.section == "link.regime2" and not has_r2:
            continue
        t = _table(d, f.section)
        if t is None or f.key not in t:
            raise ParamError(f"{source}: missing key '{f.path}' ({f.description}, {f.unit})")
        vals[f.path] = _check(f, t[f.key], source)
    return vals


def _parse(d: Mapping[str, Any], source: str) -> DriveParams:
    _check_layout(d, source)
    vals = _values(d, source)

    def link(i):
        s = f"link.regime{i}"
        return Link(vals[f"{s}.J"], vals[f"{s}.b"], vals[f"{s}.M_FR"]) if f"{s}.J" in vals else None

    exp = Experiment(
        vals["experiment.phi0"],
        vals["experiment.u_max"],
        vals["experiment.u_supply"],
        vals["experiment.sample_rate"],
    )
    if exp.u_max > exp.u_supply:
        raise ParamError(
            f"{source}: 'experiment.u_max' = {exp.u_max} V exceeds "
            f"'experiment.u_supply' = {exp.u_supply} V"
        )
    ident = d.get("identification", {})
    if not isinstance(ident, Mapping):
        raise ParamError(f"{source}: 'identification' must be a table")
    return DriveParams(
        geometry=Geometry(vals["geometry.K_G"], vals.get("geometry.lam"), vals.get("geometry.K_D")),
        motor=Motor(*(vals[f"motor.{k}"] for k in ("J_M", "k_m", "k_E", "R_M", "b_M"))),
        regime1=link(1),
        regime2=link(2),
        experiment=exp,
        encoder=Encoder(vals["encoder.ppr"], vals["encoder.decoding"]),
        backstepping=Gains(
            vals["backstepping.k1"], vals["backstepping.k2"], vals["backstepping.kappa"]
        ),
        identification=dict(ident),
        source=source,
    )


def load_params(path: str | os.PathLike) -> DriveParams:
    """Read and validate a parameter file.

    Raises
    ------
    ParamError
        If the file is missing, is not TOML, or any key is missing, unknown or invalid.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ParamError(f"{path}: no such parameter file") from None
    except tomllib.TOMLDecodeError as e:
        raise ParamError(f"{path}: not valid TOML: {e}") from None
    return _parse(data, str(path))


def nominal() -> DriveParams:
    """The nominal parameter set shipped with the package."""
    return load_params(NOMINAL_PATH)


# -- TOML writing (tomllib reads only; the shape here is small and fixed) ------------------
def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, np.generic):
        return _fmt(v.item())
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _emit(lines: list[str], prefix: str, table: Mapping) -> None:
    scalars = {k: v for k, v in table.items() if not isinstance(v, Mapping)}
    subs = {k: v for k, v in table.items() if isinstance(v, Mapping)}
    if scalars or not subs:
        if prefix:
            lines.append(f"\n[{prefix}]")
        for k, v in scalars.items():
            f = _FIELD_BY_PATH.get(f"{prefix}.{k}")
            note = f"  # {f.unit}, {f.description}" if f else ""
            lines.append(f"{k} = {_fmt(v)}{note}")
    for k, v in subs.items():
        _emit(lines, f"{prefix}.{k}" if prefix else k, v)


def params_to_toml(p: DriveParams, header: str = "") -> str:
    """The TOML text of a parameter set (loadable by :func:`load_params`)."""
    lines = [f"# {h}" for h in header.splitlines()] if header else []
    lines.append("# Dual Smart Drive parameters, SI units (rad, s, V, A, ohm, N m, kg m^2)")
    _emit(lines, "", p.to_dict())
    return "\n".join(lines).lstrip("\n") + "\n"


def save_params(p: DriveParams, path: str | os.PathLike, header: str = "") -> None:
    """Write parameters to TOML atomically; the result round-trips through load_params."""
    atomic_write_text(path, params_to_toml(p, header))
