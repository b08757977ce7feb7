"""The rig file: what the user knows about the drive before identifying it.

A TOML file with the sections of a parameter file that are *known* (copied into the
identified output so it is a complete parameter file) plus what the user fixes::

    [geometry]          # K_G and lam (crank drive) or K_D (fixed-ratio drive)
    K_G = 66.0
    lam = 1.6922
    [encoder]           # ppr and decoding -> counts per motor revolution
    ppr = 2000
    decoding = 4
    [experiment]        # copied: phi0, u_max, u_supply, sample_rate
    ...
    [backstepping]      # copied: k1, k2, kappa
    ...
    [fixed]             # parameters known from a datasheet or a measurement (dotted keys)
    motor.R_M = 2.3
    [options]
    offset = false      # estimate a constant offset torque (gravity, bias)
    input_delay = 1     # samples between a logged voltage and the sample it starts acting
    encoder_zero = 0.0  # rotor angle (rad) at encoder count 0, or "estimate" (per log)
    zero_speed = 3.0    # |omega| (rad/s) below which inverse LS drops a sample
    voltage_scale = 1.0 # volts per unit of the voltage column (a normalised command: supply)
    [columns]           # the log's own column names (default: the names themselves)
    time = "time_s"     # also voltage, encoder, current, reference
    [logs."run1.csv"]   # per log (by file name): the part to use, its encoder zero
    from = 0.5          # s, on the log's time column
    until = 13.9
    encoder_zero = 0.0  # rad, or "estimate"
    [controller]        # the position loop that ran while the logs were recorded
    kind = "pd"         # u = kp*kv*(reference - phi) - kv*omega_m, clipped to +-u_limit
    kp = 160.18         # 1/s
    kv = 0.0969         # V s/rad, at the motor shaft
    speed = "average2"  # omega_m = (qf_k - qf_(k-1))/dt, qf_k = (q_k + q_(k-1))/2
    u_limit = 10.0      # V
    # or the project's backstepping controller (a plugin, controllers.didim_loop):
    # kind = "backstepping"
    # model = "controller_model.toml"     # the parameter file it ran with (gains included)
    # trajectory = "plans/moves.csv"      # the reference it tracked (dsd plan -o's CSV)
    # [controller.trajectories]           # per log, instead or overriding
    # "run2.csv" = { file = "plans/back.csv", start = 0.5 }   # log time of its t = 0

The known sections and ``[fixed]`` are each a :class:`PartialParams`: dotted keys of
:data:`dsd_fmu.params.FIELDS`, every value checked by that table's rule (unit, admissible
range), so a bad key or value is an :class:`~sysid.errors.IdentificationError` naming the rig
file and the key.

Examples
--------
>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> _ = (d / "rig.toml").write_text(RIG_EXAMPLE)
>>> rig = load_rig(d / "rig.toml")
>>> rig.counts_per_rev, rig.fixed_ratio, dict(rig.fixed)
(8000, False, {'motor.R_M': 2.3})
>>> _ = (d / "bad.toml").write_text(RIG_EXAMPLE.replace("R_M = 2.3", "R_M = -1"))
>>> load_rig(d / "bad.toml")                # doctest: +ELLIPSIS
Traceback (most recent call last):
...
sysid.errors.IdentificationError: .../bad.toml: 'motor.R_M' must be > 0 [ohm], got -1.0
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dsd_fmu.params import _check as _check_value  # the table's one rule check
from dsd_fmu.params import FIELDS, DriveParams, ParamError

from .errors import IdentificationError

__all__ = [
    "Rig",
    "load_rig",
    "PartialParams",
    "FIXABLE",
    "KNOWN_SECTIONS",
    "RIG_EXAMPLE",
    "LogOptions",
    "COLUMNS",
    "ControllerSpec",
    "CONTROLLER_KINDS",
]

_FIELD = {f.path: f for f in FIELDS}
#: Parameters the identification estimates, hence that ``[fixed]`` may fix.
FIXABLE = tuple(f.path for f in FIELDS if f.section.startswith(("motor", "link.")))
#: Sections copied from the rig file into the identified parameter file.
KNOWN_SECTIONS = ("geometry", "encoder", "experiment", "backstepping")

_OPTIONS = {
    "offset": (bool, False),
    "input_delay": (int, 0),
    "encoder_zero": (float, 0.0),
    "zero_speed": (float, 3.0),
    "voltage_scale": (float, 1.0),
}
#: The columns a log may have (``[columns]`` maps them to the log's own names).
COLUMNS = ("time", "voltage", "encoder", "current", "reference")
#: Keys of a ``[logs."NAME.csv"]`` table.
_LOG_KEYS = ("from", "until", "encoder_zero")
#: The value of ``encoder_zero`` that asks for each log's zero to be fitted.
ESTIMATE = "estimate"

RIG_EXAMPLE = """\
[geometry]
K_G = 66.0
lam = 1.6922
[encoder]
ppr = 2000
decoding = 4
[experiment]
phi0 = "extreme"
u_max = 10.8
u_supply = 12.0
sample_rate = 1000.0
[backstepping]
k1 = 50.0
k2 = 80.0
kappa = 1.0
[fixed]
motor.R_M = 2.3
[options]
offset = false
input_delay = 1
"""

# placeholder values: only used to validate the known sections with the parameter loader
_PLACEHOLDER = {
    "motor.J_M": 1.0,
    "motor.k_m": 1.0,
    "motor.k_E": 1.0,
    "motor.R_M": 1.0,
    "motor.b_M": 0.0,
    **{
        f"link.regime{i}.{k}": v for i in (1, 2) for k, v in (("J", 1.0), ("b", 0.0), ("M_FR", 0.0))
    },
}


def _nest(values: Mapping[str, Any]) -> dict:
    """Dotted keys -> nested tables (``{"link.regime1.J": 1}`` -> ``{"link": {"regime1":
    {"J": 1}}}``)."""
    d: dict = {}
    for path, v in values.items():
        *head, key = path.split(".")
        node = d
        for h in head:
            node = node.setdefault(h, {})
        node[key] = v
    return d


def _flatten(d, prefix=""):
    for k, v in d.items():
        p = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            yield from _flatten(v, p)
        else:
            yield p, v


@dataclass(frozen=True)
class PartialParams(Mapping):
    """Some parameters of a drive: dotted :class:`~dsd_fmu.params.DriveParams` keys to values.

    Every key must be a row of :data:`dsd_fmu.params.FIELDS` (and one of ``allowed`` if
    given) and every value pass that row's rule; integers become floats where the rule says
    so.  Otherwise :class:`IdentificationError` naming ``source`` and the key.  A read-only
    mapping (``in``, ``get``, ``items``).

    Examples
    --------
    >>> fx = PartialParams({"motor.R_M": 2, "link.regime1.J": 0.12}, source="rig.toml")
    >>> fx["motor.R_M"], "motor.k_E" in fx, fx.nested()["link"]
    (2.0, False, {'regime1': {'J': 0.12}})
    >>> PartialParams({"motor.R": 2}, source="rig.toml")      # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    sysid.errors.IdentificationError: rig.toml: key 'motor.R' is not a parameter (expected ...
    """

    values: Mapping[str, Any] = field(default_factory=dict)
    source: str = "<memory>"
    allowed: tuple[str, ...] | None = field(default=None, compare=False, repr=False)
    label: str = field(default="key", compare=False, repr=False)
    kind: str = field(default="a parameter", compare=False, repr=False)

    def __post_init__(self):
        checked = {}
        for path, v in dict(self.values).items():
            if path not in _FIELD or (self.allowed is not None and path not in self.allowed):
                known = self.allowed if self.allowed is not None else tuple(_FIELD)
                raise IdentificationError(
                    f"{self.source}: {self.label} '{path}' is not "
                    f"{self.kind} (expected one of {', '.join(known)})"
                )
            try:
                checked[path] = _check_value(_FIELD[path], v, self.source)
            except ParamError as e:
                raise IdentificationError(str(e)) from None
        object.__setattr__(self, "values", checked)

    @classmethod
    def from_tables(cls, tables: Mapping, source: str, **kw) -> "PartialParams":
        """From nested TOML tables (``{"motor": {"R_M": 2.3}}`` or dotted keys)."""
        return cls(dict(_flatten(dict(tables))), source=source, **kw)

    def __getitem__(self, path: str) -> Any:
        return self.values[path]

    def __iter__(self) -> Iterator[str]:
        return iter(self.values)

    def __len__(self) -> int:
        return len(self.values)

    def nested(self) -> dict:
        """The values as nested tables, the shape of a parameter file."""
        return _nest(self.values)


#: The built-in controller kinds, with their keys (required, optional: default); the other
#: kinds are plugins of the entry-point group ``dsd.loop_controllers``
#: (:mod:`sysid.closed_loop`), which read their own keys.
CONTROLLER_KINDS = {
    "pd": ({"kp", "kv", "u_limit"}, {"speed": "average2"}),
}
#: Speed estimates of a declared PD loop.
SPEEDS = ("average2", "difference")


@dataclass(frozen=True)
class ControllerSpec:
    """The ``[controller]`` that ran while the logs were recorded (see the module docstring).

    ``kind = "pd"``: ``u = kp kv (reference - phi) - kv omega_m`` clipped to ``+-u_limit``
    (``phi`` and the log's ``reference`` column in encoder counts, turned into rad);
    ``speed = "average2"``: ``omega_m = (qf_k - qf_(k-1))/dt`` with
    ``qf_k = (q_k + q_(k-1))/2``, ``"difference"``: ``(q_k - q_(k-1))/dt``.
    Another kind (a plugin, :func:`sysid.closed_loop.loop_kind`; ``"backstepping"``: the
    project's controller, :mod:`controllers.didim_loop`) keeps its keys, as its plugin read
    them, in ``options``."""

    kind: str
    kp: float = 0.0
    kv: float = 0.0
    u_limit: float | None = None
    speed: str = "average2"
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class LogOptions:
    """A ``[logs."NAME.csv"]`` table: the part of the log to use (``start``, ``stop`` in s on
    its time column; None: from its first / to its last sample) and its encoder zero (rad,
    ``"estimate"``, or None: the rig's ``options.encoder_zero``)."""

    start: float | None = None
    stop: float | None = None
    encoder_zero: float | str | None = None


@dataclass(frozen=True)
class Rig:
    """What is known about a rig (see the module docstring for the file format).

    ``known``: the geometry, encoder, experiment and backstepping values (copied into the
    identified file); ``fixed``: the motor and link values the identification holds.
    """

    known: PartialParams
    fixed: PartialParams = field(default_factory=PartialParams)
    offset: bool = False
    input_delay: int = 0
    encoder_zero: float | str = 0.0
    zero_speed: float = 3.0
    source: str = "<memory>"
    voltage_scale: float = 1.0
    columns: Mapping[str, str] = field(default_factory=dict)
    log_options: Mapping[str, LogOptions] = field(default_factory=dict)
    controller: ControllerSpec | None = None

    def column_names(self) -> dict[str, str]:
        """Every log column -> its name in the logs (``[columns]``, else the same name)."""
        return {c: self.columns.get(c, c) for c in COLUMNS}

    def options_of(self, name: str) -> LogOptions:
        """The ``[logs."NAME"]`` table of the log file ``name`` (empty if none)."""
        return self.log_options.get(name, LogOptions())

    def zero_of(self, name: str) -> float | str:
        """The encoder zero of log ``name``: its own, else the rig's (rad or "estimate")."""
        z = self.options_of(name).encoder_zero
        return self.encoder_zero if z is None else z

    @property
    def fixed_ratio(self) -> bool:
        return "geometry.K_D" in self.known

    @property
    def K_G(self) -> float:
        return float(self.known["geometry.K_G"])

    @property
    def counts_per_rev(self) -> int:
        return int(self.known["encoder.ppr"]) * int(self.known["encoder.decoding"])

    def params_with(self, values: Mapping[str, Any]) -> DriveParams:
        """A complete DriveParams: the rig's known sections plus ``values`` (dotted keys)."""
        d = {sec: {} for sec in KNOWN_SECTIONS}
        d.update(self.known.nested())
        d["motor"] = {}
        d["link"] = {"regime1": {}} if self.fixed_ratio else {"regime1": {}, "regime2": {}}
        for path, v in values.items():
            *head, key = path.split(".")
            node = d
            for h in head:
                node = node.setdefault(h, {})
            node[key] = v
        return DriveParams.from_dict(d, source=self.source)

    def template(self) -> DriveParams:
        """The rig's known sections with placeholder motor/link values (for kinematics)."""
        vals = {k: v for k, v in _PLACEHOLDER.items() if not (self.fixed_ratio and "regime2" in k)}
        vals.update(self.fixed)
        return self.params_with(vals)


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise IdentificationError(f"{path}: no such rig file") from None
    except tomllib.TOMLDecodeError as e:
        raise IdentificationError(f"{path}: not valid TOML: {e}") from None


def _sections(data: dict, src: str) -> None:
    allowed = {*KNOWN_SECTIONS, "fixed", "options", "columns", "logs", "controller"}
    for k in data:
        if k not in allowed:
            raise IdentificationError(
                f"{src}: unknown section [{k}] (a rig file has {', '.join(sorted(allowed))}; "
                "motor and link values go in [fixed])"
            )
    for sec in KNOWN_SECTIONS:
        if sec not in data:
            raise IdentificationError(
                f"{src}: missing section [{sec}] (copied into the identified file)"
            )
        if not isinstance(data[sec], dict):
            raise IdentificationError(f"{src}: '{sec}' must be a table")


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _zero(v, where: str, src: str):
    """An ``encoder_zero``: a finite number (rad) or "estimate"."""
    if v == ESTIMATE:
        return ESTIMATE
    if not _number(v):
        raise IdentificationError(
            f"{src}: '{where}' must be a number (rad) or \"estimate\", got {v!r}"
        )
    return float(v)


def _options(table: Mapping, src: str) -> dict:
    opts = {}
    for k, v in table.items():
        if k not in _OPTIONS:
            raise IdentificationError(
                f"{src}: unknown key 'options.{k}' (known: {', '.join(_OPTIONS)})"
            )
        if k == "encoder_zero":
            opts[k] = _zero(v, "options.encoder_zero", src)
            continue
        if k == "voltage_scale" and not (_number(v) and v != 0):
            raise IdentificationError(
                f"{src}: 'options.voltage_scale' must be a non-zero "
                f"number (volts per unit of the voltage column), got {v!r}"
            )
        typ = _OPTIONS[k][0]
        ok = (
            isinstance(v, bool)
            if typ is bool
            else (
                isinstance(v, int) and not isinstance(v, bool) and v >= 0
                if typ is int
                else isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            )
        )
        if not ok:
            need = {bool: "true or false", int: "an integer >= 0", float: "a finite number"}[typ]
            raise IdentificationError(f"{src}: 'options.{k}' must be {need}, got {v!r}")
        opts[k] = typ(v)
    return {k: opts.get(k, d) for k, (_, d) in _OPTIONS.items()}


def _columns(table, src: str) -> dict[str, str]:
    """``[columns]``: known log columns -> non-empty names, no name used twice."""
    if not isinstance(table, dict):
        raise IdentificationError(f"{src}: 'columns' must be a table")
    out = {}
    for k, v in table.items():
        if k not in COLUMNS:
            raise IdentificationError(
                f"{src}: unknown key 'columns.{k}' (a log's columns are {', '.join(COLUMNS)})"
            )
        if not isinstance(v, str) or not v.strip():
            raise IdentificationError(
                f"{src}: 'columns.{k}' must be the name of a column of "
                f"the logs (a string), got {v!r}"
            )
        out[k] = v.strip()
    names = list(out.values())
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        both = [k for k, v in out.items() if v == dup]
        raise IdentificationError(
            f"{src}: [columns] maps {' and '.join(both)} to the same column '{dup}'"
        )
    return out


def _controller(table, src: str, base: Path) -> ControllerSpec | None:
    """``[controller]``: a known kind (built-in or a plugin's), its keys, positive gains and
    limit."""
    if table is None:
        return None
    if not isinstance(table, dict):
        raise IdentificationError(f"{src}: 'controller' must be a table")
    kind = table.get("kind")
    if kind not in CONTROLLER_KINDS:  # a plugin's kind: it reads its own keys
        from .closed_loop import loop_kind

        cls = loop_kind(kind, src)
        rest = {k: v for k, v in table.items() if k != "kind"}
        return ControllerSpec(kind, options=cls.options(rest, src, base))
    required, optional = CONTROLLER_KINDS[kind]
    for k in table:
        if k != "kind" and k not in required and k not in optional:
            raise IdentificationError(
                f"{src}: unknown key 'controller.{k}' for kind = \"{kind}\" (known: "
                f"{', '.join(sorted(required | set(optional)))})"
            )
    for k in sorted(required):
        if k not in table:
            raise IdentificationError(
                f"{src}: 'controller.{k}' is missing (kind = \"{kind}\" "
                f"needs {', '.join(sorted(required))})"
            )
    vals = {}
    for k in ("kp", "kv", "u_limit"):
        if k in table:
            v = table[k]
            if not (_number(v) and v > 0):
                raise IdentificationError(
                    f"{src}: 'controller.{k}' must be a number > 0, got {v!r}"
                )
            vals[k] = float(v)
    speed = table.get("speed", "average2")
    if speed not in SPEEDS:
        raise IdentificationError(
            f"{src}: 'controller.speed' must be one of "
            f"{', '.join(repr(x) for x in SPEEDS)}, got {speed!r}"
        )
    return ControllerSpec(
        kind, vals.get("kp", 0.0), vals.get("kv", 0.0), vals.get("u_limit"), speed
    )


def _log_tables(table, src: str) -> dict[str, LogOptions]:
    """``[logs."NAME.csv"]`` tables: ``from`` < ``until`` (s), ``encoder_zero``."""
    if not isinstance(table, dict):
        raise IdentificationError(f"{src}: 'logs' must be tables [logs.\"NAME.csv\"]")
    out = {}
    for name, t in table.items():
        where = f'logs."{name}"'
        if not isinstance(t, dict):
            raise IdentificationError(
                f"{src}: [{where}] must be a table (from, until, encoder_zero)"
            )
        for k, v in t.items():
            if k not in _LOG_KEYS:
                raise IdentificationError(
                    f"{src}: unknown key '{k}' in [{where}] (known: {', '.join(_LOG_KEYS)})"
                )
            if k in ("from", "until") and not _number(v):
                raise IdentificationError(
                    f"{src}: [{where}] {k} must be a time in s (a number), got {v!r}"
                )
        a, b = t.get("from"), t.get("until")
        if a is not None and b is not None and not b > a:
            raise IdentificationError(
                f"{src}: [{where}] until = {b!r} s is not after from = {a!r} s"
            )
        z = t.get("encoder_zero")
        out[name] = LogOptions(
            None if a is None else float(a),
            None if b is None else float(b),
            None if z is None else _zero(z, f"{where}.encoder_zero", src),
        )
    return out


def load_rig(path) -> Rig:
    """Read and validate a rig file.

    Raises
    ------
    IdentificationError
        The file is missing or not TOML, or a section, key or value is unknown, missing or
        out of its range; the message names the file and the key.
    """
    path = Path(path)
    src = str(path)
    data = _read_toml(path)
    _sections(data, src)
    known_keys = tuple(f.path for f in FIELDS if f.section in KNOWN_SECTIONS)
    known = PartialParams.from_tables(
        {s: data[s] for s in KNOWN_SECTIONS},
        src,
        allowed=known_keys,
        kind="a key of a copied section",
    )
    fixed = PartialParams.from_tables(
        data.get("fixed", {}),
        src,
        allowed=FIXABLE,
        label="[fixed] key",
        kind="an identified parameter",
    )
    rig = Rig(
        known=known,
        fixed=fixed,
        source=src,
        **_options(data.get("options", {}), src),
        columns=_columns(data.get("columns", {}), src),
        log_options=_log_tables(data.get("logs", {}), src),
        controller=_controller(data.get("controller"), src, path.parent),
    )
    if rig.fixed_ratio and any(p.startswith("link.regime2") for p in fixed):
        raise IdentificationError(f"{src}: a fixed-ratio drive (geometry.K_D) has no link.regime2")
    try:
        rig.template()
    except ParamError as e:
        raise IdentificationError(str(e)) from None
    return rig
