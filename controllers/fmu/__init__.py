"""The backstepping controller (or PD + feed-forward) as a second native FMU (FMI 2.0 or 3.0,
co-simulation only).

``build_controller(params, output_path, regime=1, fmi_version=2)`` plans the reference with
:func:`controllers.planner.plan` (or takes a given :class:`~controllers.trajectory.Trajectory`),
samples it like :class:`controllers.backstepping.ReferenceTable` into a generated C header
(``reference.h``) and compiles ``model.c`` of this folder with the package's shared FMI
plumbing (:mod:`dsd_fmu.fmu.build`).  Input: ``encoder`` (Integer counts); output: ``u`` (V)
and diagnostics (``phi_hat``, ``omega_hat``, ``phi_d``, ``omega_d``, ``e1``, ``z2``, ``V2``,
``u_unsat``, ``saturated``; the reference governor's ``lag`` and ``path_speed``, parameters
``governor`` and ``recovery``: :mod:`controllers.governor`; the stiction compensation at
rest ``rest_deadband``, the adapted model and load ``adapt``, ``adapt_prior``,
``adapt_prior_friction``, ``adapt_prior_load``, ``adapt_load_ref``, ``adapt_min``,
``adapt_max``, ``adapt_brake``: :mod:`controllers.adaptation`; the stopping look-ahead ``u_brake``,
``guard_tol``, ``guard_land``, ``guard_speed``: :mod:`controllers.backstepping`; the speed
filter's ``q_omega``, ``q_dist``: :mod:`controllers.speed_filter`; ``law = 1`` with ``Kp``,
``Kd``: PD + feed-forward instead, as :class:`controllers.pid.PDFeedForward`, on the
white-jerk filter of ``jerk_psd``).  A
sampled component: any master step is accepted (the instants inside a step run with the input held at the step's
start); see ``docs/fmu.md`` for the timing.

Examples
--------
>>> import tempfile, pathlib
>>> from dsd_fmu.params import nominal
>>> out = build_controller(nominal(), pathlib.Path(tempfile.mkdtemp()) / "Controller.fmu")
>>> out.name
'Controller.fmu'
"""

from __future__ import annotations

import html
from pathlib import Path

from dsd_fmu.fmu.build import ModelSources, package_fmu
from dsd_fmu.fmu.platforms import resolve
from dsd_fmu.fmu.xml import (
    SOURCE_FILES,
    _attrs,
    _log_categories,
    _num,
    _units,
    variable_table_html,
)
from dsd_fmu.io import UserError
from dsd_fmu.params import DriveParams

from ..backstepping import ReferenceTable
from ..planner import PlanningError, default_move
from .variables import (
    CONTROLLER_IDENTIFIER,
    DEFAULT_T_START_SAMPLES,
    controller_header,
    controller_token,
    controller_variables,
    reference_header,
)

__all__ = [
    "build_controller",
    "controller_variables",
    "CONTROLLER_IDENTIFIER",
    "controller_description",
    "DEFAULT_T_START_SAMPLES",
    "SETTLE",
    "reference_source",
]

MODEL_C = Path(__file__).with_name("model.c")
#: Time simulated after the end of the planned move by default (as ``dsd validate``).
SETTLE = 0.3

_DESCRIPTION = (
    "Backstepping tracking controller of the Dual Smart Drive (finite form, "
    "Kalman speed estimate from the encoder, one-sample delay compensation, "
    "planned time-optimal reference built in)"
)


def controller_description(vs, trajectory, dt, t_start, token, fmi_version: int = 2) -> str:
    """``modelDescription.xml`` (FMI 2.0 or 3.0, co-simulation) of the controller."""
    from dsd_fmu import __version__

    if fmi_version not in (2, 3):
        raise ValueError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
    stop = t_start + trajectory.t_final + SETTLE
    token_attr = "guid" if fmi_version == 2 else "instantiationToken"
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<fmiModelDescription fmiVersion="{fmi_version}.0" '
        f'modelName="{CONTROLLER_IDENTIFIER}" {token_attr}="{token}"'
        f'{_attrs(description=_DESCRIPTION)} generationTool="dsd_fmu {__version__}" '
        'variableNamingConvention="structured"'
        + (' numberOfEventIndicators="0">' if fmi_version == 2 else ">"),
    ]
    # a sampled component: any communication step (the instants inside it run with the input
    # of its start), no interpolation of inputs, FMU state
    caps = 'canHandleVariableCommunicationStepSize="true" maxOutputDerivativeOrder="0" ' + (
        'canInterpolateInputs="false" canGetAndSetFMUstate="true" canSerializeFMUstate="true"'
        if fmi_version == 2
        else 'hasEventMode="false" canGetAndSetFMUState="true" canSerializeFMUState="true"'
    )
    if fmi_version == 2:
        out += [
            f'  <CoSimulation modelIdentifier="{CONTROLLER_IDENTIFIER}" {caps}>',
            "    <SourceFiles>"
            + "".join(f'<File name="{f}"/>' for f in SOURCE_FILES[2])
            + "</SourceFiles>",
            "  </CoSimulation>",
        ]
    else:
        out.append(f'  <CoSimulation modelIdentifier="{CONTROLLER_IDENTIFIER}" {caps}/>')
    out += [
        *_units(),
        *_log_categories(),
        f'  <DefaultExperiment startTime="0.0" stopTime="{_num(round(stop / dt) * dt)}" '
        f'stepSize="{_num(dt)}"/>',
        "  <ModelVariables>",
    ]
    if fmi_version == 2:
        # FMI 2.0 needs no independent variable (and FMI Library rejects one without start)
        vs = [v for v in vs if v.causality != "independent"]
    idx = {v.name: i + 1 for i, v in enumerate(vs)}
    for v in vs:
        t = {"unit": v.unit}
        if v.min is not None:
            t["min"], t["max"] = _num(v.min), _num(v.max)
        if v.start is not None and v.initial != "calculated":
            t["start"] = _num(v.start)
        head = dict(
            name=v.name,
            valueReference=v.vr,
            description=v.description,
            causality=v.causality,
            variability=v.variability,
            initial=v.initial,
        )
        if fmi_version == 2:
            out.append(
                f"    <ScalarVariable{_attrs(**head)}><{v.type}{_attrs(**t)}/></ScalarVariable>"
            )
        else:
            type3 = "Float64" if v.type == "Real" else "Int32"
            out.append(f"    <{type3}{_attrs(**head, **t)}/>")
    out.append("  </ModelVariables>")
    outputs = [v for v in vs if v.causality == "output"]
    # no direct feedthrough: an output is computed in doStep from the input of that step
    if fmi_version == 2:
        out += [
            "  <ModelStructure>",
            "    <Outputs>",
            *[f'      <Unknown index="{idx[v.name]}" dependencies=""/>' for v in outputs],
            "    </Outputs>",
            "    <InitialUnknowns>",
            *[f'      <Unknown index="{idx[v.name]}" dependencies=""/>' for v in outputs],
            "    </InitialUnknowns>",
            "  </ModelStructure>",
        ]
    else:
        out += [
            "  <ModelStructure>",
            *[f'    <Output valueReference="{v.vr}" dependencies=""/>' for v in outputs],
            *[f'    <InitialUnknown valueReference="{v.vr}" dependencies=""/>' for v in outputs],
            "  </ModelStructure>",
        ]
    out += ["</fmiModelDescription>", ""]
    return "\n".join(out)


def _documentation(vs, trajectory, t_start, dt, fmi_version: int = 2) -> str:
    m = trajectory.meta
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{CONTROLLER_IDENTIFIER} FMU</title></head>
<body><h1>{CONTROLLER_IDENTIFIER} (FMI {fmi_version}.0, co-simulation)</h1>
<p>{html.escape(_DESCRIPTION)}. Built by <code>dsd fmu build-controller</code>; the same
equations as <code>controllers.backstepping.Backstepping</code>.</p>
<h2>Reference</h2><p>Regime {m.get("regime")}, from {m.get("phi0")} rad to
{m.get("phi_final")} rad, switch at {m.get("t_switch")} s, end at {trajectory.t_final} s
(reference time; reference time 0 is simulation time t_start = {t_start} s).</p>
<h2>Timing</h2><p>The controller samples at t_start + k dt (dt = {dt:g} s), whatever the
master's step.  doStep(t, h) runs every sample instant in [t, t + h) with the input
<code>encoder</code> held at its value at t, and leaves in <code>u</code> the voltage held at
t + h; a step with no instant in it (shorter than dt, a last step of a few ulps) only advances
time.  With h = dt on the grid: the reading at t gives the voltage for [t + h, t + 2h)
(one-sample computation delay).  The reading at t_start - dt is the first one (the drive at
rest); u = 0 V before t_start.</p>
<h2>Variables</h2>{variable_table_html(vs)}</body></html>
"""


def reference_source(trajectory, dt: float) -> str:
    """``reference.h`` of ``trajectory`` at sample time ``dt``: the reference as
    :class:`controllers.backstepping.ReferenceTable` samples it, the feed-forward as
    :class:`controllers.pid.PDFeedForward` does (from reference time 0)."""
    from ..closed_loop import sample_means

    return reference_header(ReferenceTable(trajectory, dt), dt, sample_means(trajectory, dt))


def build_controller(
    params: DriveParams,
    output_path,
    regime: int = 1,
    *,
    trajectory=None,
    t_start: float | None = None,
    fmi_version: int = 2,
    cc: str | None = None,
    extra_cflags=(),
    platforms=None,
) -> Path:
    """Build the controller FMU for the model ``params`` (atomically).

    Parameters
    ----------
    params : the controller's model, gains, saturation, encoder and sample rate.
    output_path : the ``.fmu`` to write.
    regime : 1 or 2, the paper's move planned by :func:`controllers.planner.plan` (ignored
        when ``trajectory`` is given).
    trajectory : a :class:`~controllers.trajectory.Trajectory` to track instead.
    t_start : simulation time of reference time 0 (default two samples).
    fmi_version : 2 (FMI 2.0, default) or 3 (FMI 3.0), co-simulation either way.
    cc, extra_cflags : C compiler and more compiler flags (as :func:`dsd_fmu.fmu.build_fmu`).
    platforms : the binaries it carries: None (this machine's), names or ``"all"`` (as
        :func:`dsd_fmu.fmu.build_fmu`).
    """
    if not isinstance(params, DriveParams):
        raise TypeError(f"params must be a DriveParams, got {type(params).__name__}")
    if fmi_version not in (2, 3) or isinstance(fmi_version, bool):
        raise UserError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
    resolve(platforms, fmi_version, cc)  # a bad platform fails before the planning
    if trajectory is None:
        if regime not in (1, 2) or isinstance(regime, bool):
            raise UserError(f"regime must be 1 or 2, got {regime!r}")
        if regime == 2 and params.fixed_ratio:
            raise UserError(f"{params.source}: a fixed-ratio drive has only regime 1")
        try:
            trajectory = default_move(params, regime)
        except PlanningError as e:
            raise UserError(f"planning regime {regime} on {params.source}: {e}") from None
    dt = 1.0 / params.experiment.sample_rate
    vs = controller_variables(params, t_start=t_start)
    t0 = next(v for v in vs if v.name == "t_start").start
    ref_h = reference_source(trajectory, dt)
    v = fmi_version
    ms = ModelSources(
        CONTROLLER_IDENTIFIER,
        MODEL_C,
        controller_header(vs, ref_h, v),
        controller_description(vs, trajectory, dt, t0, controller_token(vs, ref_h, v), v),
        _documentation(vs, trajectory, t0, dt, v),
        (("reference.h", ref_h),),
    )
    return package_fmu(ms, output_path, v, cc=cc, extra_cflags=extra_cflags, platforms=platforms)
