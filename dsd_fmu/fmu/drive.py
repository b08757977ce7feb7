"""Drive a built FMU from Python through FMPy's low-level slave API.

:func:`open_slave` instantiates and initializes a co-simulation instance (FMI 2.0 or 3.0,
taken from the file); :func:`run_cosim` steps it over a time grid with piecewise-constant
inputs and returns the outputs as a :class:`CosimResult` (``.to_pandas()``).  This is what a
controller loop at 1 kHz does, and what the tests and benchmarks use.

Examples
--------
>>> import tempfile, pathlib, numpy as np
>>> from dsd_fmu.params import nominal
>>> from dsd_fmu.fmu import build_fmu
>>> fmu = build_fmu(nominal(), pathlib.Path(tempfile.mkdtemp()) / "d.fmu")
>>> t = np.arange(0, 0.011, 0.001)
>>> r = run_cosim(fmu, t, np.full(t.size, 10.8))
>>> bool(r.omega[-1] > 0)
True
"""

from __future__ import annotations

import shutil
import tempfile
import weakref
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

__all__ = ["Slave", "open_slave", "run_cosim", "CosimResult", "REAL_OUTPUTS", "INT_OUTPUTS"]

REAL_OUTPUTS = ("phi", "omega", "alpha", "beta", "beta_dot", "g", "K_D", "i")
INT_OUTPUTS = ("regime", "encoder")


@dataclass
class Slave:
    """An initialized co-simulation instance with name -> value reference lookup."""

    fmu: object
    model_description: object
    unzip_dir: str
    vr: dict
    fmi_version: int
    time: float = 0.0
    _owns_dir: bool = field(default=True, repr=False)
    _logger: object = field(default=None, repr=False)

    def __post_init__(self):
        # an instance nobody closed still removes its extraction when collected or at exit
        if self._owns_dir:
            weakref.finalize(self, shutil.rmtree, self.unzip_dir, True)

    def set_real(self, names, values):
        refs = [self.vr[n] for n in names]
        if self.fmi_version == 2:
            self.fmu.setReal(refs, list(values))
        else:
            self.fmu.setFloat64(refs, list(values))

    def get_real(self, names):
        refs = [self.vr[n] for n in names]
        return self.fmu.getReal(refs) if self.fmi_version == 2 else self.fmu.getFloat64(refs)

    def get_int(self, names):
        refs = [self.vr[n] for n in names]
        return self.fmu.getInteger(refs) if self.fmi_version == 2 else self.fmu.getInt32(refs)

    def do_step(self, h: float):
        self.fmu.doStep(currentCommunicationPoint=self.time, communicationStepSize=h)
        self.time += h

    def close(self):
        try:
            self.fmu.terminate()
        except Exception:  # already in an error state: free it anyway
            pass
        self.fmu.freeInstance()
        if self._owns_dir:
            shutil.rmtree(self.unzip_dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_slave(
    fmu_path,
    start_values: dict | None = None,
    start_time: float = 0.0,
    instance_name: str = "dsd",
    unzip_dir: str | None = None,
    logger=None,
    logging_on: bool = False,
) -> Slave:
    """Extract, instantiate (co-simulation) and initialize the FMU.

    ``start_values`` maps variable names to values set before initialization (parameters,
    ``phi_start``, inputs).  Pass ``unzip_dir`` (an extracted FMU) to share one extraction
    between several instances.
    """
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave

    md = read_model_description(str(fmu_path))
    owns = unzip_dir is None
    if owns:
        unzip_dir = extract(str(fmu_path), unzipdir=tempfile.mkdtemp(prefix="dsd_fmu_"))
    instantiated = None
    try:
        vr = {v.name: v.valueReference for v in md.modelVariables}
        types = {v.name: v.type for v in md.modelVariables}
        version = 2 if md.fmiVersion == "2.0" else 3
        cls = FMU2Slave if version == 2 else FMU3Slave
        fmu = cls(
            guid=md.guid,
            unzipDirectory=unzip_dir,
            modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName=instance_name,
        )
        kw = {"loggingOn": logging_on}
        keep = None
        if logger is not None:
            keep = _wrap_logger(logger, version)
            kw["logMessage" if version == 3 else "callbacks"] = keep
        fmu.instantiate(**kw)
        instantiated = fmu
        s = Slave(fmu, md, unzip_dir, vr, version, start_time, owns)
        s._logger = keep  # the ctypes callback must outlive the instance
        if version == 2:
            fmu.setupExperiment(startTime=start_time)
        for name, value in (start_values or {}).items():
            if name not in vr:
                raise KeyError(f"the FMU has no variable '{name}'")
            if types[name] in ("Integer", "Int32"):
                (fmu.setInteger if version == 2 else fmu.setInt32)([vr[name]], [int(value)])
            else:
                s.set_real([name], [float(value)])
        if version == 2:
            fmu.enterInitializationMode()
        else:
            fmu.enterInitializationMode(startTime=start_time)
        fmu.exitInitializationMode()
        return s
    except BaseException:
        # a failed instantiation/initialisation must not leave the extraction behind
        if instantiated is not None:
            try:
                instantiated.freeInstance()
            except Exception:
                pass
        if owns:
            shutil.rmtree(unzip_dir, ignore_errors=True)
        raise


def _wrap_logger(logger, version):
    """``logger(status, category, message)`` as the FMI 2.0 callbacks / FMI 3.0 callback."""

    def text(b):
        return b.decode("utf-8", "replace") if b else ""

    if version == 3:
        return lambda env, status, category, message: logger(
            int(status), text(category), text(message)
        )
    from fmpy.fmi2 import defaultCallbacks, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(
        lambda env, name, status, category, message: logger(
            int(status), text(category), text(message)
        )
    )
    cb.allocateMemory = defaultCallbacks.allocateMemory
    cb.freeMemory = defaultCallbacks.freeMemory
    return cb


@dataclass
class CosimResult:
    """Outputs at the communication points (row k after the step ending at ``t[k]``)."""

    t: np.ndarray
    values: dict

    def __getattr__(self, name):
        try:
            return self.__dict__["values"][name]
        except KeyError:
            raise AttributeError(name) from None

    def to_pandas(self) -> pd.DataFrame:
        return pd.DataFrame({"time": self.t, **self.values})


def run_cosim(
    fmu_path, t, u, m_ext=None, start_values=None, slave: Slave | None = None
) -> CosimResult:
    """Step the FMU over the grid ``t`` (any, also non-uniform) with ``u[k]``, ``m_ext[k]`` held
    on ``[t[k], t[k+1])``; returns every output at every ``t[k]``."""
    t = np.asarray(t, float)
    u = np.asarray(u, float)
    m = np.zeros_like(t) if m_ext is None else np.asarray(m_ext, float)
    own = slave is None
    s = slave or open_slave(fmu_path, start_values, start_time=float(t[0]))
    try:
        out = {n: np.empty(t.size) for n in REAL_OUTPUTS}
        out.update({n: np.empty(t.size, dtype=np.int64) for n in INT_OUTPUTS})

        def record(k):
            for n, v in zip(REAL_OUTPUTS, s.get_real(REAL_OUTPUTS)):
                out[n][k] = v
            for n, v in zip(INT_OUTPUTS, s.get_int(INT_OUTPUTS)):
                out[n][k] = v

        s.time = float(t[0])
        s.set_real(("u", "M_ext"), (u[0], m[0]))
        record(0)
        for k in range(t.size - 1):
            s.set_real(("u", "M_ext"), (u[k], m[k]))
            s.fmu.doStep(
                currentCommunicationPoint=float(t[k]), communicationStepSize=float(t[k + 1] - t[k])
            )
            s.time = float(t[k + 1])
            record(k + 1)
    finally:
        if own:
            s.close()
    return CosimResult(t, out)
