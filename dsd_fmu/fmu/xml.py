"""``modelDescription.xml`` (FMI 2.0 and 3.0), ``buildDescription.xml`` and the documentation
page, all written from the one variable table of :mod:`dsd_fmu.fmu.variables`.

Examples
--------
>>> from dsd_fmu.params import nominal
>>> from dsd_fmu.fmu.variables import variables
>>> xml = model_description(variables(nominal()), 3)
>>> '<Float64 name="u" valueReference="1"' in xml
True
"""

from __future__ import annotations

import html
from xml.sax.saxutils import quoteattr

from .. import __version__
from .variables import (
    DERIVATIVES,
    EVENT_INDICATORS,
    MODEL_IDENTIFIER,
    UNITS,
    by_name,
    instantiation_token,
)

__all__ = [
    "model_description",
    "build_description",
    "documentation_html",
    "SOURCE_FILES",
    "LIBRARIES",
    "LOG_CATEGORIES",
]

#: C sources compiled into the binary, per FMI version (the headers come along).
SOURCE_FILES = {
    2: ("model.c", "instance.c", "cosimulation.c", "fmi2Functions.c"),
    3: ("model.c", "instance.c", "cosimulation.c", "fmi3Functions.c"),
}
#: Libraries the binary links (``-lm``; ``<Library>`` of FMI 3.0's ``buildDescription.xml``).
LIBRARIES = {"m": "C math library (libm)"}

#: Log categories in the order of the C enum ``LogCategory``.
LOG_CATEGORIES = (
    ("logEvents", "mode changes: regime boundary, stop, stick and breakaway of dry friction"),
    ("logStatusWarning", "messages with status Warning"),
    ("logStatusDiscard", "messages with status Discard"),
    ("logStatusError", "messages with status Error (on by default)"),
    ("logStatusFatal", "messages with status Fatal (on by default)"),
    ("logAll", "every message"),
)

_DESCRIPTION = (
    "Dual Smart Drive: DC motor, gearbox and crank-slider whose transmission ratio "
    "is infinite at the two extreme positions (finite form with g = 1/K_D, "
    "stick/slip dry friction)"
)


def _num(x) -> str:
    if isinstance(x, int) and not isinstance(x, bool):
        return str(x)
    return repr(float(x))


def _attrs(**kw) -> str:
    return "".join(f" {k}={quoteattr(str(v))}" for k, v in kw.items() if v is not None)


def _units() -> list[str]:
    out = ["  <UnitDefinitions>"]
    for name, exps in UNITS.items():
        out.append(f'    <Unit name="{name}"><BaseUnit{_attrs(**exps)}/></Unit>')
    out.append("  </UnitDefinitions>")
    return out


def _log_categories() -> list[str]:
    return (
        ["  <LogCategories>"]
        + [f"    <Category{_attrs(name=n, description=d)}/>" for n, d in LOG_CATEGORIES]
        + ["  </LogCategories>"]
    )


def _experiment(params) -> str:
    # No stopTime: the plant has no end of its own (a move's end belongs to the experiment that
    # drives it, e.g. the controller FMU's default experiment); hosts use their default (FMPy:
    # startTime + 1 s).  The step is the controller's sample period of the parameters.
    return (
        f'  <DefaultExperiment startTime="0.0" '
        f'stepSize="{_num(1.0 / params.experiment.sample_rate)}"/>'
    )


def model_description(vs, fmi_version: int, params=None) -> str:
    """The ``modelDescription.xml`` text for FMI ``fmi_version`` (2 or 3)."""
    if params is None:
        from ..params import nominal

        params = nominal()
    if fmi_version == 2:
        return _md2(vs, params)
    if fmi_version == 3:
        return _md3(vs, params)
    raise ValueError(f"fmi_version must be 2 or 3, got {fmi_version!r}")


def _md2(vs, params) -> str:
    token = instantiation_token(vs, 2)
    # FMI 2.0 needs no independent variable, and FMI Library (libcosim's loader) rejects one
    # without a start value, which the standard forbids it to have: leave it out in 2.0.
    vs = [v for v in vs if v.causality != "independent"]
    idx = {v.name: i + 1 for i, v in enumerate(vs)}
    files = "".join(f'<File name="{f}"/>' for f in SOURCE_FILES[2])
    caps = (
        'canGetAndSetFMUstate="true" canSerializeFMUstate="true" '
        'providesDirectionalDerivative="true"'
    )
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<fmiModelDescription fmiVersion="2.0" modelName="{MODEL_IDENTIFIER}" '
        f'guid="{token}"{_attrs(description=_DESCRIPTION)} '
        f'generationTool="dsd_fmu {__version__}" variableNamingConvention="structured" '
        f'numberOfEventIndicators="{len(EVENT_INDICATORS)}">',
        f'  <ModelExchange modelIdentifier="{MODEL_IDENTIFIER}" {caps}>',
        f"    <SourceFiles>{files}</SourceFiles>",
        "  </ModelExchange>",
        f'  <CoSimulation modelIdentifier="{MODEL_IDENTIFIER}" '
        f'canHandleVariableCommunicationStepSize="true" canInterpolateInputs="false" '
        f'maxOutputDerivativeOrder="0" {caps}>',
        f"    <SourceFiles>{files}</SourceFiles>",
        "  </CoSimulation>",
        *_units(),
        *_log_categories(),
        _experiment(params),
        "  <ModelVariables>",
    ]
    for v in vs:
        head = _attrs(
            name=v.name,
            valueReference=v.vr,
            description=v.description,
            causality=v.causality,
            variability=v.variability,
            initial=v.initial,
        )
        tattrs = {"unit": v.unit}
        if v.derivative_of:
            tattrs["derivative"] = idx[v.derivative_of]
        if v.nominal is not None:
            tattrs["nominal"] = _num(v.nominal)
        if v.min is not None:
            tattrs["min"] = _num(v.min)
            tattrs["max"] = _num(v.max)
        if v.start is not None and v.initial != "calculated":
            tattrs["start"] = _num(v.start)
        out.append(f"    <ScalarVariable{head}><{v.type}{_attrs(**tattrs)}/></ScalarVariable>")
    out.append("  </ModelVariables>")
    outputs = [v for v in vs if v.causality == "output"]
    by = by_name(vs)
    initial = sorted({idx[v.name] for v in outputs} | {idx[d] for d in DERIVATIVES})
    out += [
        "  <ModelStructure>",
        "    <Outputs>",
        *[f'      <Unknown index="{idx[v.name]}"/>' for v in outputs],
        "    </Outputs>",
        "    <Derivatives>",
        *[f'      <Unknown index="{idx[by[d].name]}"/>' for d in DERIVATIVES],
        "    </Derivatives>",
        "    <InitialUnknowns>",
        *[f'      <Unknown index="{i}"/>' for i in initial],
        "    </InitialUnknowns>",
        "  </ModelStructure>",
        "</fmiModelDescription>",
        "",
    ]
    return "\n".join(out)


def _md3(vs, params) -> str:
    token = instantiation_token(vs, 3)
    by = by_name(vs)
    caps = (
        'canGetAndSetFMUState="true" canSerializeFMUState="true" '
        'providesDirectionalDerivatives="true"'
    )
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<fmiModelDescription fmiVersion="3.0" modelName="{MODEL_IDENTIFIER}" '
        f'instantiationToken="{token}"{_attrs(description=_DESCRIPTION)} '
        f'generationTool="dsd_fmu {__version__}" variableNamingConvention="structured">',
        f'  <ModelExchange modelIdentifier="{MODEL_IDENTIFIER}" {caps}/>',
        f'  <CoSimulation modelIdentifier="{MODEL_IDENTIFIER}" '
        f'canHandleVariableCommunicationStepSize="true" hasEventMode="false" '
        f'maxOutputDerivativeOrder="0" {caps}/>',
        *_units(),
        *_log_categories(),
        _experiment(params),
        "  <ModelVariables>",
    ]
    for v in vs:
        t = "Float64" if v.type == "Real" else "Int32"
        a = dict(
            name=v.name,
            valueReference=v.vr,
            description=v.description,
            causality=v.causality,
            variability=v.variability,
            initial=v.initial,
            unit=v.unit,
        )
        if v.nominal is not None:
            a["nominal"] = _num(v.nominal)
        if v.min is not None:
            a["min"], a["max"] = _num(v.min), _num(v.max)
        if v.start is not None and v.initial != "calculated":
            a["start"] = _num(v.start)
        if v.derivative_of:
            a["derivative"] = by[v.derivative_of].vr
        out.append(f"    <{t}{_attrs(**a)}/>")
    out.append("  </ModelVariables>")
    outputs = [v for v in vs if v.causality == "output"]
    initial = sorted({v.vr for v in outputs} | {by[d].vr for d in DERIVATIVES})
    out += [
        "  <ModelStructure>",
        *[f'    <Output valueReference="{v.vr}"/>' for v in outputs],
        *[f'    <ContinuousStateDerivative valueReference="{by[d].vr}"/>' for d in DERIVATIVES],
        *[f'    <InitialUnknown valueReference="{r}"/>' for r in initial],
        *[f'    <EventIndicator valueReference="{by[z].vr}"/>' for z in EVENT_INDICATORS],
        "  </ModelStructure>",
        "</fmiModelDescription>",
        "",
    ]
    return "\n".join(out)


def build_description(model_identifier: str = MODEL_IDENTIFIER) -> str:
    """``sources/buildDescription.xml`` (FMI 3.0): how to rebuild the binary elsewhere."""
    files = "".join(f'      <SourceFile name="{f}"/>\n' for f in SOURCE_FILES[3])
    libs = "".join(f"    <Library{_attrs(name=n, description=d)}/>\n" for n, d in LIBRARIES.items())
    return (
        f'<?xml version="1.0" encoding="UTF-8"?>\n'
        f'<fmiBuildDescription fmiVersion="3.0">\n'
        f'  <BuildConfiguration modelIdentifier="{model_identifier}">\n'
        f'    <SourceFileSet language="C99">\n{files}    </SourceFileSet>\n'
        f"{libs}  </BuildConfiguration>\n</fmiBuildDescription>\n"
    )


_EQUATIONS = """\
Kinematics (alpha = phi / K_G, lam = l_ML / l_C > 1):
    beta  = atan2(sin alpha, lam + cos alpha)
    g     = 1/K_D = (1 + lam cos alpha) / (1 + lam^2 + 2 lam cos alpha)
    dg/dalpha = -lam (lam^2 - 1) sin alpha / (1 + lam^2 + 2 lam cos alpha)^2
    regime 1 where 1 + lam cos alpha >= 0, regime 2 elsewhere
    (fixed-ratio drive, K_D_fixed != 0: g = 1/K_D_fixed, dg/dalpha = 0, regime 1)

Dynamics in regime i (J_Gi = J_i/K_G^2, b_Gi = b_i/K_G^2, K_Mb = k_m/R_M,
K_Ma = b_M + k_E k_m/R_M):
    M = J_M + J_Gi g^2
    A = K_Mb u - (K_Ma + b_Gi g^2) omega - J_Gi g (dg/dalpha) omega^2 / K_G + g M_ext / K_G
    F = (M_FR_i / K_G) |g|
    dphi/dt = omega,   M domega/dt = A - F s

Dry friction (stick/slip): s = sign(omega) while moving.  At omega = 0 the drive sticks
(s = 0, domega/dt = 0) while |A| <= F and breaks away in the direction of A otherwise.

Outputs: i = (u - k_E omega) / R_M,  beta_dot = g omega / K_G,
encoder = floor(phi counts_per_rev / (2 pi)),  K_D = 1/g (reported as +-1e12 where |g| < 1e-12).
"""

_NUMERICS = """\
Co-simulation: each communication step of length H is split into n = ceil(H / cs_max_step)
equal RK4 substeps (cs_max_step = 250 us by default: 1.5e-9 rad on the paper's moves, the
error scales as cs_max_step^4), so the accuracy does not depend on H.
A zero crossing of an event indicator inside a substep (a stop, a regime change) is located
(Illinois root finding on the step fraction, to 1e-14 s), the integration stops there, the
event update changes the modes and it continues.  Inputs are held constant over a step; the
start of a step is an event too (stick or breakaway under the new inputs).  The FMU's time is
the host's communication point plus H.

Model exchange: states (phi, omega); event indicators z_regime = 1 + lam cos(alpha) and
z_speed (s omega while slipping, F - |A| while stuck); the modes change in the event update,
the same function that co-simulation calls.

Directional derivatives: 4th-order central differences inside the FMU with the modes frozen,
knowns phi, omega, u, M_ext.
"""


def variable_table_html(vs) -> str:
    """The variables as an HTML table (name, value reference, causality, variability, type,
    unit, start, range, description): the documentation page of every FMU of the project.

    >>> from dsd_fmu.params import nominal
    >>> from dsd_fmu.fmu.variables import variables
    >>> variable_table_html(variables(nominal())).count("<tr>") == len(variables(nominal())) + 1
    True
    """
    rows = "\n".join(
        "<tr>"
        + "".join(
            f"<td>{html.escape(str(x))}</td>"
            for x in (
                v.name,
                v.vr,
                v.causality,
                v.variability,
                v.type,
                v.unit or "",
                "" if v.start is None or v.initial == "calculated" else v.start,
                "" if v.min is None else f"[{v.min}, {v.max}]",
                v.description,
            )
        )
        + "</tr>"
        for v in vs
    )
    return (
        "<table><tr><th>name</th><th>value reference</th><th>causality</th><th>variability</th>"
        "<th>type</th><th>unit</th><th>start</th><th>range</th><th>description</th></tr>\n"
        f"{rows}\n</table>"
    )


def documentation_html(vs, fmi_version: int) -> str:
    """``documentation/index.html``: the equations, the numerics and the variable table."""
    from .platforms import by_name

    cats = "\n".join(f"<li><code>{n}</code>: {html.escape(d)}</li>" for n, d in LOG_CATEGORIES)
    win = by_name("x86_64-windows")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{MODEL_IDENTIFIER} FMU</title>
<style>body{{font-family:sans-serif;max-width:60em;margin:auto}}td,th{{border:1px solid #ccc;
padding:2px 6px}}table{{border-collapse:collapse}}pre{{background:#f4f4f4;padding:1em}}</style>
</head><body>
<h1>{MODEL_IDENTIFIER} (FMI {fmi_version}.0, model exchange and co-simulation)</h1>
<p>{html.escape(_DESCRIPTION)}. Built by <code>dsd fmu build</code> (dsd_fmu {__version__})
from the project's Python variable table; the same equations as <code>dsd_fmu.dynamics</code>.
</p>
<h2>Equations</h2>
<pre>{html.escape(_EQUATIONS)}</pre>
<h2>Numerics</h2>
<pre>{html.escape(_NUMERICS)}</pre>
<h2>Log categories</h2>
<ul>
{cats}
</ul>
<h2>Variables</h2>
{variable_table_html(vs)}
<h2>Rebuilding</h2>
<p>The <code>sources/</code> folder holds every file needed, including the FMI headers:
<code>cc -shared -fPIC -O2 -std=c99 -o {MODEL_IDENTIFIER}.so \
{" ".join(SOURCE_FILES[fmi_version])} {" ".join("-l" + n for n in LIBRARIES)}</code>
(Windows: <code>{win.triplet}-gcc -shared -O2 -std=c99 {" ".join(win.flags)} -o
{MODEL_IDENTIFIER}{win.suffix} ...</code>).  On Linux the binary needs libm: a source build that
leaves <code>-lm</code> out (FMPy's, for example) gives a binary a master without libm cannot
load.</p>
</body></html>
"""
