"""The one table of the FMU's variables, and what is generated from it.

Every variable of the Dual Smart Drive FMU is one :class:`Variable` row of :func:`variables`.
Both ``modelDescription.xml`` (FMI 2.0 and 3.0, :mod:`dsd_fmu.fmu.xml`) and the C header
``config.h`` (the ``ValueReference`` enum and the table of names, types, causalities, start
values and bounds that the C code checks every ``set`` against, :func:`c_header`) are written
from these rows, so a value reference can never be declared twice (the pitfall of the
Reference-FMUs' issue #117).

Parameter rows are derived from :data:`dsd_fmu.params.FIELDS` (unit, description, admissible
range) where a parameter of the file corresponds; their start values are the given
:class:`~dsd_fmu.params.DriveParams`.

Examples
--------
>>> from dsd_fmu.params import nominal
>>> vs = variables(nominal())
>>> [v.name for v in vs if v.causality == "input"]
['u', 'M_ext']
>>> by_name(vs)["K_G"].start
66.0
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

from ..params import FMU_NAME_TO_PATH, KERNEL_FIELDS, POSITIVE_FLOOR, DriveParams

__all__ = [
    "Variable",
    "variables",
    "by_name",
    "c_header",
    "fmi_unit",
    "UNITS",
    "MODEL_IDENTIFIER",
    "instantiation_token",
    "STATES",
    "DERIVATIVES",
    "EVENT_INDICATORS",
    "KNOWNS",
    "parameter_values",
    "params_from_values",
    "parameter_rows",
]

MODEL_IDENTIFIER = "DualSmartDrive"

#: Bounds the C code enforces on inputs (never a saturation: out of range is an FMI error).
U_LIMIT = 1.0e3  # V
M_EXT_LIMIT = 1.0e6  # N m
BIG = 1.0e12  # bound of "positive" / "non-negative" parameters


@dataclass(frozen=True)
class Variable:
    """One FMU variable (scalar).  ``type`` is ``"Real"`` (Float64) or ``"Integer"`` (Int32)."""

    name: str
    vr: int
    type: str
    causality: str  # independent, input, output, parameter, local
    variability: str  # fixed, tunable, discrete, continuous
    unit: str | None
    description: str
    start: float | int | None = None
    min: float | int | None = None
    max: float | int | None = None
    initial: str | None = None  # exact, calculated (None: the standard's default)
    derivative_of: str | None = None  # name of the state this is the derivative of
    nominal: float | None = None
    source: str | None = None  # dotted DriveParams key this parameter comes from

    @property
    def c_name(self) -> str:
        """Identifier in C: ``der(phi)`` -> ``der_phi``."""
        return self.name.replace("(", "_").replace(")", "")


#: FMI unit names and their SI base-unit exponents (kg, m, s, A, rad).
UNITS = {
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "rad/s2": {"rad": 1, "s": -2},
    "s": {"s": 1},
    "V": {"kg": 1, "m": 2, "s": -3, "A": -1},
    "A": {"A": 1},
    "Ohm": {"kg": 1, "m": 2, "s": -3, "A": -2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "kg.m2": {"kg": 1, "m": 2},
    "N.m/A": {"kg": 1, "m": 2, "s": -2, "A": -1},
    "V.s/rad": {"kg": 1, "m": 2, "s": -2, "A": -1, "rad": -1},
    "V/rad": {"kg": 1, "m": 2, "s": -3, "A": -1, "rad": -1},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
}
_UNIT_OF_FIELD = {
    "kg m^2": "kg.m2",
    "N m/A": "N.m/A",
    "V s/rad": "V.s/rad",
    "ohm": "Ohm",
    "N m s/rad": "N.m.s/rad",
    "N m": "N.m",
    "rad": "rad",
    "1": None,
    "V": "V",
    "Hz": None,
    "1/s": None,
}


def fmi_unit(field_unit: str) -> str | None:
    """FMI unit name of a :data:`~dsd_fmu.params.FIELDS` unit (``None``: dimensionless)."""
    return _UNIT_OF_FIELD[field_unit]


def _bounds(rule: str) -> tuple[float, float]:
    # XML min/max are inclusive: "> 0" and "> 1" become the smallest value the C code accepts.
    return {
        "pos": (POSITIVE_FLOOR, BIG),
        "nonneg": (0.0, BIG),
        "gt1": (1.000000001, 1e6),
        "nonzero": (-BIG, BIG),
    }[rule]


def _variability(f) -> str:
    # the geometry shapes the kinematics (and the regime layout): fixed; the rest tunable
    return "fixed" if f.section == "geometry" else "tunable"


def parameter_values(params: DriveParams) -> dict[str, float]:
    """The plant FMU's physical parameters (``{FMU name: value}``) for ``params``.

    Every row of :data:`~dsd_fmu.params.KERNEL_FIELDS` has a value: a crank drive has
    ``K_D_fixed = 0``, a fixed-ratio drive ``lam = 2`` (unused) and regime 2 equal to regime 1.

    >>> from dsd_fmu.params import nominal
    >>> v = parameter_values(nominal())
    >>> v["K_D_fixed"], v["M_FR_2"]
    (0.0, 0.25)
    """
    values = dict(params.items())
    out = {}
    for f in KERNEL_FIELDS:
        path = f.path
        if path.startswith("link.regime2") and params.regime2 is None:
            path = path.replace("regime2", "regime1")
        default = {"geometry.lam": 2.0, "geometry.K_D": 0.0}.get(path)
        out[f.fmu] = float(values.get(path, default))
    return out


def params_from_values(values, template: DriveParams) -> DriveParams:
    """``template`` with the plant parameters of ``values`` (``{FMU name: value}``, e.g. an
    FMU's start values); the inverse of :func:`parameter_values` for the template's kind of
    drive (its geometry's ``lam`` or ``K_D`` and its regimes decide which rows apply)."""
    defined = dict(template.items())
    new = {
        FMU_NAME_TO_PATH[n]: float(v)
        for n, v in values.items()
        if n in FMU_NAME_TO_PATH and FMU_NAME_TO_PATH[n] in defined
    }
    return template.with_values(new)


STATES = ("phi", "omega")
DERIVATIVES = ("der(phi)", "der(omega)")
EVENT_INDICATORS = ("z_regime", "z_speed")
#: Knowns of the directional derivatives, in the order model.c's evaluateUnknowns takes them.
KNOWNS = ("phi", "omega", "u", "M_ext")


def parameter_rows(params: DriveParams, *, variability=None, prefix: str = "") -> list[dict]:
    """The rows of the drive's physical parameters (one per :data:`KERNEL_FIELDS` entry) as
    keyword arguments of a variable: name, unit, bounds and description from the table,
    start values from ``params``; ``variability`` (default: geometry fixed, the rest tunable)
    and a description ``prefix`` for a model that carries them as its own (the controller)."""
    values = parameter_values(params)
    rows = []
    for f in KERNEL_FIELDS:
        lo, hi = _bounds(f.rule)
        desc = prefix + f.description
        if f.path == "geometry.K_D":
            desc += "; 0 means a crank drive (lam is used)"
        elif f.path == "geometry.lam":
            desc += "; unused when K_D_fixed != 0"
        elif f.path.startswith("link.regime2"):
            desc += " (a fixed-ratio drive uses regime 1 only)"
        rows.append(
            dict(
                name=f.fmu,
                type_="Real",
                causality="parameter",
                variability=variability or _variability(f),
                unit=fmi_unit(f.unit),
                description=desc,
                start=values[f.fmu],
                min=lo,
                max=hi,
                initial="exact",
                source=f.path,
            )
        )
    return rows


def variables(params: DriveParams) -> tuple[Variable, ...]:
    """All variables of the FMU for the parameter set ``params``, value references 0..n-1."""
    rows: list[Variable] = []

    def add(name, type_, causality, variability, unit, description, **kw):
        rows.append(
            Variable(name, len(rows), type_, causality, variability, unit, description, **kw)
        )

    add("time", "Real", "independent", "continuous", "s", "simulation time")
    add(
        "u",
        "Real",
        "input",
        "continuous",
        "V",
        "motor terminal voltage",
        start=0.0,
        min=-U_LIMIT,
        max=U_LIMIT,
    )
    add(
        "M_ext",
        "Real",
        "input",
        "continuous",
        "N.m",
        "external torque on the mobile link",
        start=0.0,
        min=-M_EXT_LIMIT,
        max=M_EXT_LIMIT,
    )
    add(
        "phi",
        "Real",
        "output",
        "continuous",
        "rad",
        "rotor angle (state)",
        initial="calculated",
        nominal=100.0,
    )
    add(
        "omega",
        "Real",
        "output",
        "continuous",
        "rad/s",
        "rotor speed (state)",
        initial="calculated",
        nominal=100.0,
    )
    add(
        "alpha",
        "Real",
        "output",
        "continuous",
        "rad",
        "crank angle phi / K_G",
        initial="calculated",
    )
    add("beta", "Real", "output", "continuous", "rad", "mobile link angle", initial="calculated")
    add(
        "beta_dot",
        "Real",
        "output",
        "continuous",
        "rad/s",
        "mobile link speed g omega / K_G",
        initial="calculated",
    )
    add(
        "g",
        "Real",
        "output",
        "continuous",
        None,
        "inverse transmission ratio 1/K_D (zero at the extreme positions)",
        initial="calculated",
    )
    add(
        "K_D",
        "Real",
        "output",
        "continuous",
        None,
        "transmission ratio d(alpha)/d(beta); infinite at the extreme positions, where it is "
        "reported as +-1e12",
        initial="calculated",
    )
    add(
        "regime",
        "Integer",
        "output",
        "discrete",
        None,
        "1: heavy-load regime (1 + lam cos(alpha) >= 0), 2: light-load regime",
        initial="calculated",
    )
    add(
        "i",
        "Real",
        "output",
        "continuous",
        "A",
        "motor current (u - k_E omega) / R_M",
        initial="calculated",
    )
    add(
        "encoder",
        "Integer",
        "output",
        "discrete",
        None,
        "quantized encoder count floor(phi counts_per_rev / 2 pi)",
        initial="calculated",
    )
    add(
        "der(phi)",
        "Real",
        "local",
        "continuous",
        "rad/s",
        "derivative of phi",
        initial="calculated",
        derivative_of="phi",
    )
    add(
        "der(omega)",
        "Real",
        "local",
        "continuous",
        "rad/s2",
        "derivative of omega",
        initial="calculated",
        derivative_of="omega",
    )
    add(
        "z_regime",
        "Real",
        "local",
        "continuous",
        None,
        "event indicator of the regime boundary, 1 + lam cos(alpha)",
        initial="calculated",
    )
    add(
        "z_speed",
        "Real",
        "local",
        "continuous",
        "rad/s",
        "event indicator of dry friction: s omega while slipping in direction s, "
        "F - |A| while stuck",
        initial="calculated",
    )

    for kw in parameter_rows(params):
        add(**kw)
    add(
        "counts_per_rev",
        "Integer",
        "parameter",
        "tunable",
        None,
        "encoder counts per motor revolution (pulses per revolution x decoding)",
        start=int(params.encoder.counts_per_rev),
        min=1,
        max=100_000_000,
        initial="exact",
        source="encoder.counts_per_rev",
    )
    add(
        "phi_start",
        "Real",
        "parameter",
        "fixed",
        "rad",
        "initial rotor angle",
        start=float(params.phi0),
        min=-1e9,
        max=1e9,
        initial="exact",
        source="experiment.phi0",
    )
    add(
        "omega_start",
        "Real",
        "parameter",
        "fixed",
        "rad/s",
        "initial rotor speed",
        start=0.0,
        min=-1e6,
        max=1e6,
        initial="exact",
    )
    add(
        "cs_max_step",
        "Real",
        "parameter",
        "fixed",
        "s",
        "largest internal RK4 substep of co-simulation (accuracy does not depend on the "
        "communication step)",
        start=2.5e-4,
        min=1e-7,
        max=1e-2,
        initial="exact",
    )
    return tuple(rows)


def by_name(vs) -> dict[str, Variable]:
    """``{name: Variable}``."""
    return {v.name: v for v in vs}


def instantiation_token(vs, fmi_version: int) -> str:
    """A GUID-shaped token that changes whenever the table or a start value changes."""
    h = hashlib.sha1(repr((fmi_version, vs)).encode()).hexdigest()
    return "{%s-%s-%s-%s-%s}" % (h[:8], h[8:12], h[12:16], h[16:20], h[20:32])


def _c_double(x) -> str:
    if x is None:
        return "0.0"
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"non-finite value {x} in the variable table")
    return repr(x)


_C_CAUS = {
    "independent": "C_INDEPENDENT",
    "input": "C_INPUT",
    "output": "C_OUTPUT",
    "parameter": "C_PARAMETER",
    "local": "C_LOCAL",
}
_C_VAR = {
    "fixed": "V_FIXED",
    "tunable": "V_TUNABLE",
    "discrete": "V_DISCRETE",
    "continuous": "V_CONTINUOUS",
}


def _c_array(ctype, name, size, items) -> str:
    # C has no empty arrays: a model without states (the controller) gets one unused slot
    body = ", ".join(items) if items else "0"
    return f"static const {ctype} {name}[{size if items else 1}] = {{{body}}};"


def c_header(
    vs,
    fmi_version: int,
    *,
    model_identifier: str = MODEL_IDENTIFIER,
    states=STATES,
    derivatives=DERIVATIVES,
    event_indicators=EVENT_INDICATORS,
    knowns=KNOWNS,
    n_modes: int = 2,
    n_internal: int = 0,
    model_exchange: bool = True,
    token: str | None = None,
    max_solver_step: str = "cs_max_step",
) -> str:
    """The generated ``config.h``: token, sizes, ``ValueReference`` enum, variable table.

    The keyword arguments describe the model for the shared C plumbing (defaults: the plant):
    its continuous states (``NX``, ``STATE_VRS``, ``STATE_NOMINALS``) and their derivatives
    (one per state; the C code takes them from the model's ``getDerivatives``), the number of
    event indicators (``NZ``), the knowns of directional derivatives, the number of discrete
    modes and of internal values kept in ``ModelData``, whether it has a model-exchange
    interface, and, for a model with states, the parameter that bounds the co-simulation
    substep (``MAX_SOLVER_STEP_VR``).  ``token`` replaces the instantiation token of the
    table (a model with more generated data than the table); ``model_identifier`` names the
    model in the header's comment.  Every macro written here is used by the C code.
    """
    token = token or instantiation_token(vs, fmi_version)
    by = by_name(vs)
    if len(derivatives) != len(states):
        raise ValueError(f"{len(states)} states but {len(derivatives)} derivatives")
    solver = []
    if states:
        if max_solver_step not in by:
            raise ValueError(f"a model with states needs the parameter {max_solver_step!r}")
        solver = [f"#define MAX_SOLVER_STEP_VR vr_{by[max_solver_step].c_name}"]
    lines = [
        f"/* Generated by dsd_fmu.fmu.variables from the variable table of {model_identifier}:"
        " do not edit. */",
        "#ifndef DSD_CONFIG_H",
        "#define DSD_CONFIG_H",
        "",
        f'#define INSTANTIATION_TOKEN "{token}"',
        f"#define N_VARIABLES {len(vs)}",
        f"#define NX {len(states)}",
        f"#define NZ {len(event_indicators)}",
        f"#define N_KNOWNS {len(knowns)}",
        f"#define N_KNOWNS_ALLOC {max(len(knowns), 1)}",
        f"#define N_MODES_ALLOC {max(int(n_modes), 1)}",
        f"#define N_INTERNAL {int(n_internal)}",
        f"#define N_INTERNAL_ALLOC {max(int(n_internal), 1)}",
        f"#define HAS_MODEL_EXCHANGE {int(bool(model_exchange))}",
        f'#define KNOWN_NAMES "{", ".join(knowns) if knowns else "none"}"',
        *solver,
        "",
        "typedef enum {",
        *[f"    vr_{v.c_name} = {v.vr}," for v in vs],
        "} ValueReference;",
        "",
        _c_array("unsigned int", "STATE_VRS", "NX", [f"vr_{by[s].c_name}" for s in states]),
        _c_array(
            "double", "STATE_NOMINALS", "NX", [_c_double(by[s].nominal or 1.0) for s in states]
        ),
        _c_array("unsigned int", "KNOWN_VRS", "N_KNOWNS", [f"vr_{by[k].c_name}" for k in knowns]),
        "",
        "/* name, type, causality, variability, start, min, max, has_bounds */",
        "static const VariableInfo VARIABLES[N_VARIABLES] = {",
    ]
    for v in vs:
        has_bounds = int(v.min is not None)
        lines.append(
            f'    {{"{v.name}", {"T_REAL" if v.type == "Real" else "T_INTEGER"}, '
            f"{_C_CAUS[v.causality]}, {_C_VAR[v.variability]}, {_c_double(v.start)}, "
            f"{_c_double(v.min)}, {_c_double(v.max)}, {has_bounds}}},"
        )
    lines += ["};", "", "#endif", ""]
    return "\n".join(lines)
