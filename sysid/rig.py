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
    encoder_zero = 0.0  # rotor angle (rad) at encoder count 0
    zero_speed = 3.0    # |omega| (rad/s) below which inverse LS drops a sample

Examples
--------
>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> _ = (d / "rig.toml").write_text(RIG_EXAMPLE)
>>> rig = load_rig(d / "rig.toml")
>>> rig.counts_per_rev, rig.fixed_ratio, rig.fixed
(8000, False, {'motor.R_M': 2.3})
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dsd_fmu.io import UserError
from dsd_fmu.params import FIELDS, DriveParams, ParamError

__all__ = ["Rig", "load_rig", "FIXABLE", "RIG_EXAMPLE"]

#: Parameters the identification estimates, hence that ``[fixed]`` may fix.
FIXABLE = tuple(f.path for f in FIELDS if f.section.startswith(("motor", "link.")))

_OPTIONS = {"offset": (bool, False), "input_delay": (int, 0), "encoder_zero": (float, 0.0),
            "zero_speed": (float, 3.0)}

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
_PLACEHOLDER = {"motor": {"J_M": 1.0, "k_m": 1.0, "k_E": 1.0, "R_M": 1.0, "b_M": 0.0},
                "link": {"regime1": {"J": 1.0, "b": 0.0, "M_FR": 0.0},
                         "regime2": {"J": 1.0, "b": 0.0, "M_FR": 0.0}}}


@dataclass(frozen=True)
class Rig:
    """What is known about a rig (see the module docstring for the file format)."""
    known: dict                      # geometry, encoder, experiment, backstepping tables
    fixed: dict = field(default_factory=dict)    # dotted key -> value
    offset: bool = False
    input_delay: int = 0
    encoder_zero: float = 0.0
    zero_speed: float = 3.0
    source: str = "<memory>"

    @property
    def fixed_ratio(self) -> bool:
        return "K_D" in self.known["geometry"]

    @property
    def K_G(self) -> float:
        return float(self.known["geometry"]["K_G"])

    @property
    def counts_per_rev(self) -> int:
        e = self.known["encoder"]
        return int(e["ppr"]) * int(e["decoding"])

    def params_with(self, values: dict) -> DriveParams:
        """A complete DriveParams: the rig's known sections plus ``values`` (dotted keys)."""
        d = {k: dict(v) for k, v in self.known.items()}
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
        vals = {f"motor.{k}": v for k, v in _PLACEHOLDER["motor"].items()}
        for r in ("regime1",) if self.fixed_ratio else ("regime1", "regime2"):
            vals.update({f"link.{r}.{k}": v for k, v in _PLACEHOLDER["link"][r].items()})
        vals.update(self.fixed)
        return self.params_with(vals)


def _flatten(d, prefix=""):
    for k, v in d.items():
        p = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            yield from _flatten(v, p)
        else:
            yield p, v


def load_rig(path) -> Rig:
    """Read and validate a rig file; errors name the file and the key (UserError)."""
    path = Path(path)
    src = str(path)
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise UserError(f"{src}: no such rig file") from None
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{src}: not valid TOML: {e}") from None
    allowed = {"geometry", "encoder", "experiment", "backstepping", "fixed", "options"}
    for k in data:
        if k not in allowed:
            raise UserError(f"{src}: unknown section [{k}] (a rig file has "
                            f"{', '.join(sorted(allowed))}; motor and link values go in [fixed])")
    for sec in ("geometry", "encoder", "experiment", "backstepping"):
        if sec not in data:
            raise UserError(f"{src}: missing section [{sec}] (copied into the identified file)")
    known = {k: dict(data[k]) for k in ("geometry", "encoder", "experiment", "backstepping")}
    fixed = {}
    for p, v in _flatten(data.get("fixed", {})):
        if p not in FIXABLE:
            raise UserError(f"{src}: [fixed] key '{p}' is not an identified parameter "
                            f"(expected one of {', '.join(FIXABLE)})")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise UserError(f"{src}: [fixed] '{p}' must be a finite number >= 0, got {v!r}")
        fixed[p] = float(v)
    opts = {}
    for k, v in data.get("options", {}).items():
        if k not in _OPTIONS:
            raise UserError(f"{src}: unknown key 'options.{k}' (known: {', '.join(_OPTIONS)})")
        typ = _OPTIONS[k][0]
        ok = isinstance(v, bool) if typ is bool else (
            isinstance(v, int) and not isinstance(v, bool) and v >= 0 if typ is int else
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v))
        if not ok:
            need = {bool: "true or false", int: "an integer >= 0", float: "a finite number"}[typ]
            raise UserError(f"{src}: 'options.{k}' must be {need}, got {v!r}")
        opts[k] = typ(v)
    rig = Rig(known=known, fixed=fixed, source=src,
              **{k: opts.get(k, d) for k, (_, d) in _OPTIONS.items()})
    if rig.fixed_ratio and any(p.startswith("link.regime2") for p in fixed):
        raise UserError(f"{src}: a fixed-ratio drive (geometry.K_D) has no link.regime2")
    try:
        rig.template()
    except ParamError as e:
        raise UserError(str(e)) from None
    return rig
