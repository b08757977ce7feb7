"""The closed loop as a System Structure and Parameterization package (SSP 1.0).

:func:`build_system` writes ``DualSmartDrive.ssp``: a zip with ``SystemStructure.ssd`` and
``resources/DualSmartDrive.fmu`` (the plant, :func:`dsd_fmu.fmu.build_fmu`) and
``resources/Controller.fmu`` (:func:`controllers.fmu.build_controller`), connected
``plant.encoder -> controller.encoder`` and ``controller.u -> plant.u``, with the default
experiment (1 kHz, from 0 to ``t_start + t_final + 0.3 s``).  The parameter values are the
FMUs' start values (the plant built from the plant file, the controller from the model file),
and repeated as ``ssd:ParameterBindings`` (inline ``ssv:ParameterSet``) for the values that
define the experiment (the plant's start angle, the controller's start time).

Two runners read it as it is: :func:`run_fmpy` (``fmpy.ssp.simulate_ssp``) and
:func:`run_libcosim` (``libcosimpy.CosimExecution.from_ssp_file``); both return an
:class:`SspRun`, whose :meth:`SspRun.closed_loop` is a
:class:`controllers.closed_loop.ClosedLoopResult` on the reference time of ``dsd validate``
(sample ``k`` at ``t_start + k dt``), so :func:`controllers.metrics.compute_metrics` applies.

Examples
--------
>>> import tempfile, pathlib
>>> from dsd_fmu.params import nominal
>>> ssp = build_system(nominal(), pathlib.Path(tempfile.mkdtemp()) / "DualSmartDrive.ssp")
>>> run = run_fmpy(ssp)
>>> bool(abs(run.closed_loop().phi[-1] - run.trajectory.meta["phi_final"]) < 0.01)
True
"""

from __future__ import annotations

import math
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable
from xml.sax.saxutils import quoteattr

import numpy as np
import pandas as pd

from dsd_fmu.errors import UserError
from dsd_fmu.fmu.variables import UNITS
from dsd_fmu.io import atomic_path
from dsd_fmu.params import DriveParams

if TYPE_CHECKING:
    from .closed_loop import ClosedLoopResult
    from .trajectory import Trajectory

__all__ = [
    "build_system",
    "system_structure",
    "read_system",
    "run_fmpy",
    "run_libcosim",
    "simulate_slaves",
    "SspRun",
    "PLANT",
    "CONTROLLER",
    "PLANT_OUTPUTS",
    "CONTROLLER_OUTPUTS",
    "OSP_NS",
    "OMS_NS",
]

PLANT, CONTROLLER = "plant", "controller"
#: Connectors of the plant (name, kind, type, unit) and of the controller.
# M_ext is left out (it keeps its start value, 0 N m): FMPy 0.3.32's SSP runner connects an
# unconnected input connector to the source of the connection found before it (get_connections
# keeps the previous start path), which would feed the voltage into M_ext.
PLANT_CONNECTORS = (
    ("u", "input", "Real", "V"),
    ("phi", "output", "Real", "rad"),
    ("omega", "output", "Real", "rad/s"),
    ("beta", "output", "Real", "rad"),
    ("beta_dot", "output", "Real", "rad/s"),
    ("i", "output", "Real", "A"),
    ("regime", "output", "Integer", None),
    ("encoder", "output", "Integer", None),
)
CONTROLLER_CONNECTORS = (
    ("encoder", "input", "Integer", None),
    ("u", "output", "Real", "V"),
    ("u_unsat", "output", "Real", "V"),
    ("saturated", "output", "Integer", None),
    ("phi_hat", "output", "Real", "rad"),
    ("omega_hat", "output", "Real", "rad/s"),
    ("phi_d", "output", "Real", "rad"),
    ("omega_d", "output", "Real", "rad/s"),
    ("e1", "output", "Real", "rad"),
    ("z2", "output", "Real", "rad/s"),
    ("V2", "output", "Real", None),
)
PLANT_OUTPUTS = tuple(c[0] for c in PLANT_CONNECTORS if c[1] == "output")
CONTROLLER_OUTPUTS = tuple(c[0] for c in CONTROLLER_CONNECTORS if c[1] == "output")
CONNECTIONS = ((PLANT, "encoder", CONTROLLER, "encoder"), (CONTROLLER, "u", PLANT, "u"))

#: Namespaces of the SSD.  The vendor annotations (``ssc:Annotation``, the SSP standard's
#: mechanism for tool data) are read by tools that match qualified names literally
#: (OMSimulator's pugixml, libcosim's boost property tree): the prefixes are part of the format.
OSP_NS = "http://opensimulationplatform.com/SSP/OSPAnnotations"
OMS_NS = "https://raw.githubusercontent.com/OpenModelica/OMSimulator/master/schema/oms.xsd"
_NS = (
    'xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon" '
    'xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription" '
    'xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues" '
    f'xmlns:osp="{OSP_NS}" xmlns:oms="{OMS_NS}"'
)
#: OMSimulator's fixed-step co-simulation master (its name for it) and the tolerances it writes
#: with it (unused by a fixed-step master of co-simulation FMUs; its schema requires them).
OMS_MASTER, OMS_TOLERANCE = "oms-ma", 1e-4


def _num(x) -> str:
    return repr(float(x))


def _decimal(x) -> str:
    """``x`` as an ``xs:decimal`` (no exponent), every digit of ``repr``: 1e-05 -> 0.00001."""
    from decimal import Decimal

    return format(Decimal(repr(float(x))), "f")


def _connectors(conns, indent) -> list[str]:
    out = [f"{indent}<ssd:Connectors>"]
    for name, kind, type_, unit in conns:
        u = f" unit={quoteattr(unit)}" if unit else ""
        out.append(
            f'{indent}  <ssd:Connector name="{name}" kind="{kind}">'
            f"<ssc:{type_}{u}/></ssd:Connector>"
        )
    out.append(f"{indent}</ssd:Connectors>")
    return out


def _bindings(values, indent) -> list[str]:
    """Inline ``ssv:ParameterSet`` of ``{name: (type, value, unit)}``."""
    out = [
        f"{indent}<ssd:ParameterBindings>",
        f"{indent}  <ssd:ParameterBinding>",
        f"{indent}    <ssd:ParameterValues>",
        f'{indent}      <ssv:ParameterSet version="1.0" name="experiment">',
        f"{indent}        <ssv:Parameters>",
    ]
    for name, (type_, value, unit) in values.items():
        v = str(int(value)) if type_ == "Integer" else _num(value)
        u = f" unit={quoteattr(unit)}" if unit else ""
        out.append(
            f'{indent}          <ssv:Parameter name="{name}"><ssv:{type_} value="{v}"'
            f"{u}/></ssv:Parameter>"
        )
    out += [
        f"{indent}        </ssv:Parameters>",
        f"{indent}      </ssv:ParameterSet>",
        f"{indent}    </ssd:ParameterValues>",
        f"{indent}  </ssd:ParameterBinding>",
        f"{indent}</ssd:ParameterBindings>",
    ]
    return out


def system_structure(
    *,
    plant_source: str,
    controller_source: str,
    phi_start: float,
    t_start: float,
    stop_time: float,
    step_size: float,
    name: str = "DualSmartDrive",
) -> str:
    """The ``SystemStructure.ssd`` text (SSP 1.0)."""
    used = {c[3] for c in PLANT_CONNECTORS + CONTROLLER_CONNECTORS if c[3]} | {"s"}
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<ssd:SystemStructureDescription {_NS} version="1.0" name="{name}" '
        'description="Dual Smart Drive: plant FMU and backstepping controller FMU in '
        'closed loop (encoder counts to the controller, voltage to the plant)">',
        f'  <ssd:System name="{name}">',
        "    <ssd:Elements>",
    ]
    for comp, src, conns, params in (
        (PLANT, plant_source, PLANT_CONNECTORS, {"phi_start": ("Real", phi_start, "rad")}),
        (CONTROLLER, controller_source, CONTROLLER_CONNECTORS, {"t_start": ("Real", t_start, "s")}),
    ):
        out.append(
            f'      <ssd:Component name="{comp}" '
            f'type="application/x-fmu-sharedlibrary" source="{src}">'
        )
        out += _connectors(conns, "        ")
        out += _bindings(params, "        ")
        out.append("      </ssd:Component>")
    out += ["    </ssd:Elements>", "    <ssd:Connections>"]
    for a, ca, b, cb in CONNECTIONS:
        out.append(
            f'      <ssd:Connection startElement="{a}" startConnector="{ca}" '
            f'endElement="{b}" endConnector="{cb}"/>'
        )
    out += [
        "    </ssd:Connections>",
        # OMSimulator: the system's master algorithm (without it the system has no type:
        # "[NewSystem] internal error"); it reads only the first ssc:Annotation here
        "    <ssd:Annotations>",
        '      <ssc:Annotation type="org.openmodelica">',
        "        <oms:Annotations>",
        "          <oms:SimulationInformation>",
        f'            <oms:FixedStepMaster description="{OMS_MASTER}" '
        f'stepSize="{_decimal(step_size)}" absoluteTolerance="{_decimal(OMS_TOLERANCE)}" '
        f'relativeTolerance="{_decimal(OMS_TOLERANCE)}"/>',
        "          </oms:SimulationInformation>",
        "        </oms:Annotations>",
        "      </ssc:Annotation>",
        "    </ssd:Annotations>",
        "  </ssd:System>",
        "  <ssd:Units>",
    ]
    for unit in sorted(used):
        exps = "".join(f' {k}="{v}"' for k, v in UNITS[unit].items())
        out.append(f'    <ssc:Unit name="{unit}"><ssc:BaseUnit{exps}/></ssc:Unit>')
    out += [
        "  </ssd:Units>",
        f'  <ssd:DefaultExperiment startTime="0.0" stopTime="{_num(stop_time)}">',
        "    <ssd:Annotations>",
        '      <ssc:Annotation type="com.opensimulationplatform">',
        # libcosim reads the annotation with boost's property tree: no attribute (not
        # even a namespace declaration) on osp:Algorithm, whose children name the algorithm
        "        <osp:Algorithm>",
        f'          <osp:FixedStepAlgorithm baseStepSize="{_num(step_size)}"/>',
        "        </osp:Algorithm>",
        "      </ssc:Annotation>",
        "    </ssd:Annotations>",
        "  </ssd:DefaultExperiment>",
        "</ssd:SystemStructureDescription>",
        "",
    ]
    return "\n".join(out)


def build_system(
    model: DriveParams,
    output_path: str | Path,
    *,
    plant: DriveParams | None = None,
    regime: int = 1,
    fmi_version: int = 2,
    progress: Callable[[str], None] | None = None,
    platforms=None,
) -> Path:
    """Build both FMUs and write the SSP package (atomically).

    Parameters
    ----------
    model : the controller's model (and the planner's).
    output_path : the ``.ssp`` to write.
    plant : the plant's parameters (default ``model``); the plant starts at its own
        ``phi0``, as in ``dsd validate --plant``.
    regime : 1 or 2, the paper's move.
    fmi_version : 2 (default) or 3: the FMI version of both FMUs.
    progress : ``progress(message)`` or None.
    platforms : the binaries both FMUs carry: None (this machine's), names or ``"all"`` (as
        :func:`dsd_fmu.fmu.build_fmu`).
    """
    from dsd_fmu.fmu import build_fmu
    from dsd_fmu.fmu.platforms import resolve

    from .fmu import build_controller
    from .fmu.variables import DEFAULT_T_START_SAMPLES

    say = progress or (lambda msg: None)
    resolve(platforms, fmi_version)  # a bad platform fails before anything is built
    plant = model if plant is None else plant
    output_path = Path(output_path)
    dt = 1.0 / model.experiment.sample_rate
    t_start = DEFAULT_T_START_SAMPLES * dt
    with tempfile.TemporaryDirectory(prefix="dsd_ssp_") as tmp:
        res = Path(tmp) / "resources"
        res.mkdir()
        say(f"building the FMI {fmi_version}.0 controller FMU (regime {regime})")
        build_controller(
            model,
            res / "Controller.fmu",
            regime,
            t_start=t_start,
            fmi_version=fmi_version,
            platforms=platforms,
        )
        say(f"building the FMI {fmi_version}.0 plant FMU")
        build_fmu(plant, res / "DualSmartDrive.fmu", fmi_version, platforms=platforms)
        # the controller's model file, for tools that plan the reference or compute metrics
        # (an SSP may carry any resource; simulators ignore it)
        from dsd_fmu.params import params_to_toml

        (res / "model.toml").write_text(
            params_to_toml(model, f"controller model of this package (regime {regime} move)"),
            encoding="utf-8",
        )
        from fmpy import read_model_description

        md = read_model_description(str(res / "Controller.fmu"))
        stop = float(md.defaultExperiment.stopTime)
        ssd = system_structure(
            plant_source="resources/DualSmartDrive.fmu",
            controller_source="resources/Controller.fmu",
            phi_start=plant.phi0,
            t_start=t_start,
            stop_time=stop,
            step_size=dt,
        )
        with atomic_path(output_path) as tmp_out:
            with zipfile.ZipFile(tmp_out, "w", zipfile.ZIP_DEFLATED) as zf:
                zf.writestr("SystemStructure.ssd", ssd)
                for f in sorted(res.iterdir()):
                    zf.write(f, f"resources/{f.name}")
    return output_path


@dataclass
class SystemInfo:
    """What a runner needs from the package: the experiment and the controller's setup."""

    stop_time: float
    step_size: float
    t_start: float
    model: DriveParams
    regime: int
    fmi_versions: dict | None = None  # {component: "2.0" or "3.0"}


def _fmi_versions(zf: zipfile.ZipFile, root) -> dict:
    """``{component: fmiVersion}`` of the FMUs the SSD names (read from the nested zips)."""
    import io
    import xml.etree.ElementTree as ET

    out = {}
    for comp in root.iter("{http://ssp-standard.org/SSP1/SystemStructureDescription}Component"):
        src = comp.get("source")
        if src not in zf.namelist():
            raise UserError(f"component '{comp.get('name')}': {src} is not in the package")
        with zipfile.ZipFile(io.BytesIO(zf.read(src))) as fmu:
            md = ET.fromstring(fmu.read("modelDescription.xml"))
        out[comp.get("name")] = md.get("fmiVersion")
    return out


def read_system(ssp_path: str | Path) -> SystemInfo:
    """The default experiment of an SSP written by :func:`build_system`, the controller's
    start time, and the controller's model (``resources/model.toml``) and move, to plan the
    reference for the metrics."""
    import re
    import xml.etree.ElementTree as ET
    from fmpy import read_model_description
    from dsd_fmu.params import ParamError, load_params

    ssp_path = Path(ssp_path)
    if not ssp_path.is_file() or not zipfile.is_zipfile(ssp_path):
        raise UserError(f"{ssp_path}: not an SSP package (no such zip file)")
    with tempfile.TemporaryDirectory(prefix="dsd_ssp_read_") as tmp:
        with zipfile.ZipFile(ssp_path) as zf:
            missing = [
                n
                for n in ("SystemStructure.ssd", "resources/Controller.fmu", "resources/model.toml")
                if n not in zf.namelist()
            ]
            if missing:
                raise UserError(
                    f"{ssp_path}: {', '.join(missing)} missing (not a package of "
                    "'dsd fmu build-system')"
                )
            root = ET.fromstring(zf.read("SystemStructure.ssd"))
            versions = _fmi_versions(zf, root)
            zf.extract("resources/Controller.fmu", tmp)
            zf.extract("resources/model.toml", tmp)
        md = read_model_description(str(Path(tmp) / "resources" / "Controller.fmu"))
        try:
            model = load_params(Path(tmp) / "resources" / "model.toml")
        except ParamError as e:
            raise UserError(f"{ssp_path}: resources/model.toml: {e}") from None
        head = (Path(tmp) / "resources" / "model.toml").read_text(encoding="utf-8")
    ns = {
        "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
        "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    }
    de = root.find("ssd:DefaultExperiment", ns)
    t_start = float(next(v.start for v in md.modelVariables if v.name == "t_start"))
    for comp in root.iter(f"{{{ns['ssd']}}}Component"):
        if comp.get("name") != CONTROLLER:
            continue
        for par in comp.iter(f"{{{ns['ssv']}}}Parameter"):
            if par.get("name") == "t_start":  # the binding wins over the start value
                t_start = float(next(iter(par)).get("value"))
    m = re.search(r"regime ([12]) move", head)
    return SystemInfo(
        float(de.get("stopTime")),
        float(md.defaultExperiment.stepSize),
        t_start,
        model,
        int(m.group(1)) if m else 1,
        versions,
    )


@dataclass
class SspRun:
    """Outputs of one run of the package, sampled at the communication points.

    ``times[i]`` is a communication point, ``values[name][i]`` the connector value there
    (names ``plant.phi``, ``controller.u``, ...).
    """

    tool: str
    times: np.ndarray
    values: dict
    t_start: float
    step_size: float
    trajectory: Trajectory | None = None
    model: DriveParams | None = None

    def to_pandas(self) -> pd.DataFrame:
        return pd.DataFrame({"time": self.times, **self.values})

    def at_reference_samples(self, name: str) -> np.ndarray:
        """``values[name]`` at ``t_start + k dt`` for ``k = 0, 1, ...`` (reference time)."""
        i0 = int(round((self.t_start - self.times[0]) / self.step_size))
        return np.asarray(self.values[name])[i0:]

    def closed_loop(
        self, model: DriveParams | None = None, trajectory: Trajectory | None = None
    ) -> ClosedLoopResult:
        """This run as a :class:`controllers.closed_loop.ClosedLoopResult` on reference time:
        sample ``k`` at ``t_start + k dt``, ``u[k]`` the voltage held on ``[t_k, t_k+1)``."""
        from .closed_loop import ClosedLoopResult
        from dsd_fmu.kinematics import link_state

        p = model or self.model
        traj = trajectory or self.trajectory
        phi = self.at_reference_samples("plant.phi")
        n = phi.size
        t = self.step_size * np.arange(n)
        phi_d, om_d, dom_d = (np.asarray(a, float) for a in traj.at(t))
        _, beta_d, beta_dot_d = link_state(phi_d, om_d, p)
        # the voltage held on [t_k, t_k+1): the controller output at t_k (libcosim observes
        # the plant input before the transfer of that communication point)
        u = self.at_reference_samples("controller.u")
        sat = self.at_reference_samples("controller.saturated").astype(bool)
        # the controller's diagnostics of sample k are output one sample later
        est = {
            k: np.append(self.at_reference_samples(f"controller.{k}")[1:], math.nan)
            for k in ("phi_hat", "omega_hat", "V2")
        }
        return ClosedLoopResult(
            controller=f"backstepping ({self.tool} SSP)",
            plant="fmu",
            t=t,
            phi=phi,
            omega=self.at_reference_samples("plant.omega"),
            encoder=self.at_reference_samples("plant.encoder").astype(np.int64),
            beta=self.at_reference_samples("plant.beta"),
            beta_dot=self.at_reference_samples("plant.beta_dot"),
            current=self.at_reference_samples("plant.i"),
            u=u,
            m_ext=np.zeros(n),
            phi_hat=est["phi_hat"],
            omega_hat=est["omega_hat"],
            V2_hat=est["V2"],
            saturated=sat,
            phi_d=phi_d,
            omega_d=om_d,
            domega_d=dom_d,
            beta_d=beta_d,
            beta_dot_d=beta_dot_d,
            k1=p.backstepping.k1,
            kappa=p.backstepping.kappa,
            u_supply=p.experiment.u_supply,
            phi_target=float(traj.meta.get("phi_final", traj.phi[-1])),
            t_final=traj.t_final,
            counts_per_rev=p.encoder.counts_per_rev,
        )


def _stop_time(info: SystemInfo, stop_time) -> float:
    """The run's end: the package's default experiment, or ``stop_time`` (> one step)."""
    if stop_time is None:
        return info.stop_time
    try:
        stop = float(stop_time)
    except (TypeError, ValueError):
        stop = math.nan
    if not (math.isfinite(stop) and stop >= info.step_size):
        raise UserError(
            f"stop_time must be a number of seconds >= one step "
            f"({info.step_size:g} s), got {stop_time!r}"
        )
    return stop


def _attach_reference(run: SspRun, info: SystemInfo) -> SspRun:
    from .planner import default_move

    run.model = info.model
    run.trajectory = default_move(info.model, info.regime)
    return run


def run_fmpy(
    ssp_path: str | Path, stop_time: float | None = None, *, slaves: bool | None = None
) -> SspRun:
    """Run the package with FMPy: its SSP runner (``fmpy.ssp.simulate_ssp``) as it is, or, for
    FMI 3.0 FMUs (which FMPy 0.3.32's runner cannot instantiate: it knows FMI 1.0 and 2.0),
    FMPy's slave classes in the same loop (:func:`simulate_slaves`).

    FMPy steps every component from ``time`` to ``time + h`` and then moves the values along
    the connections (Jacobi); a row of its result holds the values after the step, i.e. at
    ``time + h``.  FMPy 0.3.32 does not apply the package's ``ssd:ParameterBindings`` by
    itself; they are handed to it as its ``parameter_set`` (with the values written by
    :func:`build_system` this changes nothing: they equal the FMUs' start values).  Nor does
    it read the package's default experiment: the stop time and step are passed.
    ``slaves=None`` picks the slave loop where an FMU is FMI 3.0; ``True`` forces it.
    """
    from fmpy.ssp.simulation import simulate_ssp

    info = read_system(ssp_path)
    stop = _stop_time(info, stop_time)
    h = info.step_size
    if slaves is None:
        slaves = any(v != "2.0" for v in (info.fmi_versions or {}).values())
    # FMPy advances its time by repeated addition; stop half a step early so that rounding
    # cannot add one more step
    if slaves:
        res = simulate_slaves(ssp_path, stop_time=stop - 0.5 * h, step_size=h)
        tool = "FMPy slaves"
    else:
        res = simulate_ssp(
            str(ssp_path),
            start_time=0.0,
            stop_time=stop - 0.5 * h,
            step_size=h,
            parameter_set=_bindings_of(ssp_path),
        )
        res = {n: np.asarray(res[n]) for n in res.dtype.names}
        tool = "FMPy"
    times = res.pop("time") + h
    return _attach_reference(SspRun(tool, times, res, info.t_start, h), info)


def simulate_slaves(
    ssp_path: str | Path,
    stop_time: float,
    step_size: float,
    start_time: float = 0.0,
    *,
    clip: bool = False,
) -> dict:
    """The loop of ``fmpy.ssp.simulate_ssp`` on FMPy's ``FMU2Slave`` / ``FMU3Slave``: FMI 2.0
    and 3.0 components alike, the package's parameter bindings applied before initialization.

    Every connector starts at 0; at ``time`` each component (in the order of the SSD) gets its
    inputs, steps to ``time + step_size`` and gives its outputs, then the values move along
    the connections and a row is recorded; ``time += step_size`` while ``time < stop_time``.
    Returns ``{"time": ..., "component.connector": ...}`` (arrays), as ``simulate_ssp``'s
    columns.  ``clip=True`` ends the last step at ``stop_time`` exactly, as OMSimulator's
    fixed-step master (``oms-ma``: ``min(time + h, stop)``, time advanced by addition), which
    makes the last step a few ulps long where ``stop_time`` is a multiple of the step.
    """
    import xml.etree.ElementTree as ET
    from dsd_fmu.fmu.drive import open_slave

    ssd_ns = "{http://ssp-standard.org/SSP1/SystemStructureDescription}"
    with tempfile.TemporaryDirectory(prefix="dsd_ssp_run_") as tmp:
        with zipfile.ZipFile(ssp_path) as zf:
            zf.extractall(tmp)
        root = ET.parse(Path(tmp) / "SystemStructure.ssd").getroot()
        bindings: dict = {}
        for p in _bindings_of(ssp_path).parameters:
            comp, var = p.name.split(".", 1)
            bindings.setdefault(comp, {})[var] = p.value
        comps, conns = [], []
        for el in root.iter(f"{ssd_ns}Component"):
            cs = [
                (c.get("name"), c.get("kind"), next(iter(c)).tag.rsplit("}", 1)[-1])
                for c in el.iter(f"{ssd_ns}Connector")
            ]
            comps.append((el.get("name"), el.get("source"), cs))
        for c in root.iter(f"{ssd_ns}Connection"):
            conns.append(
                (
                    (c.get("startElement"), c.get("startConnector")),
                    (c.get("endElement"), c.get("endConnector")),
                )
            )
        values = {(name, c): 0.0 for name, _, cs in comps for c, _, _ in cs}
        opened = []
        try:
            for name, src, cs in comps:
                s = open_slave(
                    Path(tmp) / src, bindings.get(name), start_time=start_time, instance_name=name
                )
                opened.append((name, s, cs))
            rows, time = [], float(start_time)
            while time < stop_time:
                h = min(time + step_size, stop_time) - time if clip else step_size
                for name, s, cs in opened:
                    for c, kind, typ in cs:
                        if kind == "input":
                            _set(s, c, typ, values[(name, c)])
                    s.fmu.doStep(currentCommunicationPoint=time, communicationStepSize=h)
                    for c, kind, typ in cs:
                        if kind == "output":
                            values[(name, c)] = _get(s, c, typ)
                for a, b in conns:
                    values[b] = values[a]
                rows.append([time] + list(values.values()))
                time += h
        finally:
            for _, s, _ in opened:
                s.close()
    cols = np.array(rows, dtype=float).T if rows else np.zeros((len(values) + 1, 0))
    out = {"time": cols[0]}
    for (name, c), col in zip(values, cols[1:]):
        out[f"{name}.{c}"] = col
    return out


def _set(s, name, typ, value):
    if typ == "Integer":
        (s.fmu.setInteger if s.fmi_version == 2 else s.fmu.setInt32)([s.vr[name]], [int(value)])
    else:
        s.set_real([name], [float(value)])


def _get(s, name, typ):
    return s.get_int([name])[0] if typ == "Integer" else s.get_real([name])[0]


def _bindings_of(ssp_path):
    """The inline parameter bindings of the package as FMPy's ``parameter_set``
    (``.parameters``, each with ``name = "component.variable"`` and ``value``)."""
    import xml.etree.ElementTree as ET
    from types import SimpleNamespace

    ssd_ns = "{http://ssp-standard.org/SSP1/SystemStructureDescription}"
    ssv_ns = "{http://ssp-standard.org/SSP1/SystemStructureParameterValues}"
    with zipfile.ZipFile(ssp_path) as zf:
        root = ET.fromstring(zf.read("SystemStructure.ssd"))
    pars = []
    for comp in root.iter(f"{ssd_ns}Component"):
        for par in comp.iter(f"{ssv_ns}Parameter"):
            v = next(iter(par))
            value = int(v.get("value")) if v.tag == f"{ssv_ns}Integer" else float(v.get("value"))
            pars.append(SimpleNamespace(name=f"{comp.get('name')}.{par.get('name')}", value=value))
    return SimpleNamespace(parameters=pars)


def run_libcosim(ssp_path: str | Path, stop_time: float | None = None) -> SspRun:
    """Run the package with libcosim (``CosimExecution.from_ssp_file``) as it is.

    libcosim reads the package file, uses the fixed-step algorithm of the OSP annotation and
    applies the parameter bindings; the values are read with a last-value observer after
    every step (libcosim's fixed-step algorithm is Jacobi as well: it steps every component,
    then moves the values along the connections).
    """
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    info = read_system(ssp_path)
    stop = _stop_time(info, stop_time)
    h = info.step_size
    newer = sorted({v for v in (info.fmi_versions or {}).values() if v != "2.0"})
    if newer:
        raise UserError(
            f"{ssp_path}: libcosim (libcosimpy 0.0.6) loads FMI 2.0 FMUs only, "
            f"this package holds FMI {', '.join(newer)} (run it with FMPy)"
        )
    log_output_level(CosimLogLevel.ERROR)
    # the package itself: libcosim unpacks it, takes the step size from the OSP annotation
    # of the default experiment and applies the parameter bindings
    ex = CosimExecution.from_ssp_file(str(ssp_path))
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    idx = {}
    for comp in (PLANT, CONTROLLER):
        idx[comp] = ex.slave_index_from_instance_name(comp)
        if idx[comp] is None or idx[comp] < 0:
            raise UserError(f"{ssp_path}: libcosim has no component '{comp}'")
    refs = {
        c: {v.name.decode(): (v.reference, v.type) for v in ex.slave_variables(i)}
        for c, i in idx.items()
    }
    outs = [(PLANT, n) for n in PLANT_OUTPUTS + ("u",)] + [
        (CONTROLLER, n) for n in CONTROLLER_OUTPUTS
    ]
    n_steps = int(round(stop / h))
    values = {f"{c}.{n}": np.empty(n_steps) for c, n in outs}
    for k in range(n_steps):
        if not ex.step():
            raise UserError(f"{ssp_path}: libcosim failed at step {k} (t = {k * h:g} s)")
        for c, n in outs:
            ref, typ = refs[c][n]
            get = obs.last_integer_values if _is_int(typ) else obs.last_real_values
            values[f"{c}.{n}"][k] = get(idx[c], [ref])[0]
    del ex
    times = h * (np.arange(n_steps) + 1)
    return _attach_reference(SspRun("libcosim", times, values, info.t_start, h), info)


def _is_int(typ) -> bool:
    from libcosimpy.CosimEnums import CosimVariableType

    return typ == CosimVariableType.INTEGER.value or typ == CosimVariableType.INTEGER
