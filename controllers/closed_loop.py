"""Closed-loop co-simulation: a sampled controller against a plant, one sample at a time.

Two plant back-ends with the same small interface (``output() -> Measurement`` at the
current time, ``step(u, m_ext, dt)`` to advance one sample with the voltage and link torque
held):

:class:`FmuPlant`
    The plant FMU (``dsd_fmu.fmu.build_fmu``) driven through FMPy's slave API
    (:class:`fmpy.fmi2.FMU2Slave`): inputs ``u`` and ``M_ext``, outputs ``encoder`` (the
    quantised counts the controller sees), ``phi``, ``omega``, ``beta``, ``beta_dot``, ``i``.
    Plant parameters are set by name, so one FMU serves every parameter variation.
:class:`PythonPlant`
    The same equations integrated by the compiled ZOH stepper of :mod:`dsd_fmu.simulate`
    (stick/slip dry friction); no FMU needed, fast for tests and Monte-Carlo.

:func:`run_closed_loop` reads the encoder at ``t_k``, asks the controller for the voltage of
``[t_k, t_k+1)`` (the controllers model their own computation delay) and advances the plant.
It returns a :class:`ClosedLoopResult` with the reference, the true and estimated states and
the Lyapunov function ``V2`` of the backstepping design evaluated on the true state.

:class:`OpenLoop` is the open-loop baseline: the planned time-optimal voltage (eq. 23).

Examples
--------
>>> from dsd_fmu.params import nominal
>>> from dsd_fmu.simulate import paper_bang_bang
>>> p = nominal()
>>> plant = PythonPlant(p)
>>> plant.output().encoder == int(np.floor(p.phi0 * p.counts_per_rad))
True
"""

from __future__ import annotations

import inspect
import math
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, NamedTuple, Protocol

import numba
import numpy as np
import pandas as pd

from dsd_fmu import kinematics as kin
from dsd_fmu.errors import UserError
from dsd_fmu.fmu.variables import parameter_values
from dsd_fmu.simulate import substep

if TYPE_CHECKING:
    from dsd_fmu.params import DriveParams

    from .trajectory import Trajectory

__all__ = [
    "Controller",
    "Measurement",
    "PythonPlant",
    "FmuPlant",
    "FmuImage",
    "OpenLoop",
    "ClosedLoopResult",
    "run_closed_loop",
    "fmu_parameters",
    "sample_means",
]


class Controller(Protocol):
    """What :func:`run_closed_loop` needs of a controller: the voltage for ``[t, t + dt)``
    from the encoder counts read at ``t``.  Attributes ``phi_hat``, ``omega_hat``, ``V2`` and
    ``saturated`` are logged after each step when the controller has them."""

    def step(self, t: float, counts: int) -> float: ...


class Measurement(NamedTuple):
    """Plant outputs at one sample (true state and the encoder reading)."""

    phi: float
    omega: float
    encoder: int
    beta: float
    beta_dot: float
    current: float


@numba.njit(cache=True)
def _advance(phi, om, u, m, P, h, nsub):
    for _ in range(nsub):
        phi, om = substep(phi, om, u, m, P, h)
    return phi, om


class PythonPlant:
    """The drive integrated by :func:`dsd_fmu.simulate.substep` (RK4, stick/slip), ZOH input."""

    name = "python"

    def __init__(
        self, params: DriveParams, phi0: float | None = None, omega0: float = 0.0, substeps: int = 8
    ):
        self.params = params
        self.P = params.vector()
        self.cpr = params.encoder.counts_per_rev
        self.substeps = int(substeps)
        self.phi = float(params.phi0 if phi0 is None else phi0)
        self.omega = float(omega0)
        self.u = 0.0

    def output(self) -> Measurement:
        p = self.params
        phi, om = self.phi, self.omega
        _, beta, beta_dot = kin.link_state(phi, om, p)
        enc = math.floor(phi * self.cpr / (2.0 * math.pi))
        i = (self.u - p.motor.k_E * om) / p.motor.R_M
        return Measurement(phi, om, int(enc), beta, beta_dot, i)

    def step(self, u: float, m_ext: float, dt: float) -> None:
        self.u = float(u)
        self.phi, self.omega = _advance(
            self.phi, self.omega, float(u), float(m_ext), self.P, dt / self.substeps, self.substeps
        )

    def close(self) -> None:
        pass


def fmu_parameters(params: DriveParams) -> dict:
    """FMU parameter values (by the FMU's variable names) for a :class:`DriveParams`: the
    plant FMU's own table (:func:`dsd_fmu.fmu.variables.parameter_values`)."""
    return parameter_values(params)


class FmuImage:
    """An FMU extracted once and instantiated many times (one :class:`FmuPlant` per run).

    Extracted into a new directory under ``tmpdir`` (default: the system's), removed by
    :meth:`close` (or the ``with`` block).
    """

    #: Variables the FMU must have (the plant's inputs, outputs and start state).
    required = (
        "u",
        "M_ext",
        "phi",
        "omega",
        "encoder",
        "beta",
        "beta_dot",
        "i",
        "phi_start",
        "omega_start",
    )

    def __init__(self, fmu_path: str | Path, tmpdir: str | Path | None = None):
        from fmpy import extract, read_model_description

        self.path = Path(fmu_path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such FMU")
        self.md = read_model_description(str(self.path))
        if self.md.coSimulation is None:
            raise ValueError(f"{self.path}: the FMU has no co-simulation interface")
        self._tmp = tempfile.mkdtemp(prefix="dsd_cosim_", dir=tmpdir)
        self.unzipdir = extract(str(self.path), unzipdir=self._tmp)
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.types = {v.name: v.type for v in self.md.modelVariables}
        missing = [n for n in self.required if n not in self.vr]
        if missing:
            self.close()
            raise ValueError(f"{self.path}: FMU lacks variables {missing}")
        self._n = 0

    def start(self, name: str):
        """The start value of variable ``name`` in the FMU's description (None: none)."""
        v = next(v for v in self.md.modelVariables if v.name == name)
        if v.start is None:
            return None
        return int(v.start) if v.type == "Integer" else float(v.start)

    def close(self) -> None:
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def plant_start_values(image: FmuImage, params=None, phi0=None, omega0: float = 0.0) -> dict:
    """The plant FMU's start values by name for :class:`DriveParams` ``params`` (None: the
    FMU's own) and the start state, the variables the FMU has: what :class:`FmuPlant` and
    the compiled loop (:mod:`controllers.compiled_loop`) set before initialisation."""
    start = {}
    if params is not None:
        start.update(fmu_parameters(params))
        if "counts_per_rev" in image.vr:
            start["counts_per_rev"] = params.encoder.counts_per_rev
        if phi0 is None:
            phi0 = params.phi0
    if phi0 is not None:
        start["phi_start"] = float(phi0)
    start["omega_start"] = float(omega0)
    return {k: v for k, v in start.items() if k in image.vr}


def _failed(function: str, status: int):
    """An FMI call returned more than a warning: FMPy's exception, as its wrapper raises it."""
    from fmpy.fmi1 import FMICallException

    raise FMICallException(function=function, status=status)


class FmuPlant:
    """The plant FMU through FMPy's FMI 2 slave API, stepped at the control rate.

    Parameters
    ----------
    image : FmuImage or path
    params : DriveParams, optional
        Plant parameter values to set by name before initialisation (default: the FMU's own).
    phi0, omega0 : start state (``phi0=None``: ``params.phi0`` or the FMU's start value).
    """

    name = "fmu"

    def __init__(
        self,
        image: FmuImage | str | Path,
        params: DriveParams | None = None,
        phi0: float | None = None,
        omega0: float = 0.0,
    ):
        from fmpy.fmi2 import FMU2Slave

        self._own = not isinstance(image, FmuImage)
        self.image = image if not self._own else FmuImage(image)
        im = self.image
        im._n += 1
        fmu = FMU2Slave(
            guid=im.md.guid,
            unzipDirectory=im.unzipdir,
            modelIdentifier=im.md.coSimulation.modelIdentifier,
            instanceName=f"plant{im._n}",
        )
        fmu.instantiate()
        self.fmu = fmu
        vr = im.vr
        start = plant_start_values(im, params, phi0, omega0)
        reals = {k: v for k, v in start.items() if k in vr and im.types[k] == "Real"}
        ints = {k: v for k, v in start.items() if k in vr and im.types[k] == "Integer"}
        fmu.setupExperiment(startTime=0.0)
        from fmpy.fmi1 import FMICallException

        try:
            if reals:
                fmu.setReal([vr[k] for k in reals], [float(v) for v in reals.values()])
            if ints:
                fmu.setInteger([vr[k] for k in ints], [int(v) for v in ints.values()])
        except FMICallException:
            what = getattr(params, "source", None) or "the parameters given"
            raise UserError(
                f"the plant FMU refused the parameters of {what} (its message above names "
                "the value and its range)"
            ) from None
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        # ctypes arrays allocated once: FMPy's getReal/setReal build them on every call
        from fmpy.fmi2 import fmi2Integer, fmi2Real, fmi2ValueReference

        self._c = fmu.component
        self._vr_in = (fmi2ValueReference * 2)(vr["u"], vr["M_ext"])
        self._in = (fmi2Real * 2)()
        self._vr_out = (fmi2ValueReference * 5)(
            *[vr[n] for n in ("phi", "omega", "beta", "beta_dot", "i")]
        )
        self._out = (fmi2Real * 5)()
        self._vr_enc = (fmi2ValueReference * 1)(vr["encoder"])
        self._enc = (fmi2Integer * 1)()
        # per sample, the FMI functions FMPy loaded (its argument types set) are called
        # without its Python wrapper, the status checked here: the same calls, less overhead
        dll = fmu.dll
        self._get_real, self._get_int = dll.fmi2GetReal, dll.fmi2GetInteger
        self._set_real, self._do_step = dll.fmi2SetReal, dll.fmi2DoStep
        self.t = 0.0
        self._k = 0
        self._dt = None

    def output(self) -> Measurement:
        if (st := self._get_real(self._c, self._vr_out, 5, self._out)) > 1:
            _failed("fmi2GetReal", st)
        if (st := self._get_int(self._c, self._vr_enc, 1, self._enc)) > 1:
            _failed("fmi2GetInteger", st)
        o = self._out
        return Measurement(o[0], o[1], int(self._enc[0]), o[2], o[3], o[4])

    def step(self, u: float, m_ext: float, dt: float) -> None:
        self._in[0], self._in[1] = float(u), float(m_ext)
        if (st := self._set_real(self._c, self._vr_in, 2, self._in)) > 1:
            _failed("fmi2SetReal", st)
        # communication points from an integer count so they do not drift
        if (st := self._do_step(self._c, self._k * dt, dt, 1)) > 1:
            _failed("fmi2DoStep", st)
        self._k += 1
        self.t = self._k * dt

    def close(self) -> None:
        try:
            self.fmu.terminate()
        finally:
            self.fmu.freeInstance()
            if self._own:
                self.image.close()


def sample_means(
    trajectory: Trajectory, dt: float, t0: float = 0.0, extra: float = 2.0, sub: int = 64
) -> np.ndarray:
    """Mean planned voltage over each sample ``[t0 + k dt, t0 + (k+1) dt)`` (zero after the end).

    The plan switches between samples; the mean is what a PWM stage with duty-cycle
    resolution applies over the sample (midpoint rule on ``sub`` points: exact for a
    piecewise-constant plan up to the position of the switch, 1/sub of a sample).
    """
    n = int(math.ceil((trajectory.t_final + extra - t0) / dt)) + 1
    tq = t0 + dt * (np.arange(n)[:, None] + (np.arange(sub)[None, :] + 0.5) / sub)
    u = np.where(tq <= trajectory.t_final, trajectory.u_at(tq), 0.0)
    return u.mean(axis=1)


class OpenLoop:
    """Open-loop baseline: the planned voltage ``u_d(t)`` of the trajectory (eq. 23).

    Each sample applies the mean of ``u_d`` over ``[t_k, t_k + dt)`` (:func:`sample_means`),
    zero after the end.  The encoder is ignored.
    """

    name = "open_loop"

    def __init__(self, trajectory: Trajectory, dt: float, t0: float = 0.0):
        self.trajectory = trajectory
        self.dt, self.t0 = float(dt), float(t0)
        self.table = sample_means(trajectory, self.dt, t0).tolist()
        self.u = 0.0
        self.saturated = False

    def step(self, t: float, counts: int) -> float:
        k = int(round((t - self.t0) / self.dt))
        self.u = self.table[k] if 0 <= k < len(self.table) else 0.0
        return self.u


@dataclass
class ClosedLoopResult:
    """One closed-loop run.  Arrays per sample ``t_k``; ``u[k]`` acts on ``[t_k, t_k+1)``."""

    controller: str
    plant: str
    t: np.ndarray
    phi: np.ndarray
    omega: np.ndarray
    encoder: np.ndarray
    beta: np.ndarray
    beta_dot: np.ndarray
    current: np.ndarray
    u: np.ndarray
    m_ext: np.ndarray
    phi_hat: np.ndarray
    omega_hat: np.ndarray
    V2_hat: np.ndarray
    saturated: np.ndarray
    phi_d: np.ndarray
    omega_d: np.ndarray
    domega_d: np.ndarray
    beta_d: np.ndarray
    beta_dot_d: np.ndarray
    k1: float
    kappa: float
    u_supply: float
    phi_target: float
    t_final: float
    counts_per_rev: int
    meta: dict = field(default_factory=dict)

    @property
    def e1(self) -> np.ndarray:
        return self.phi - self.phi_d

    @property
    def z2(self) -> np.ndarray:
        return self.omega - self.omega_d + self.k1 * self.e1

    @property
    def V2(self) -> np.ndarray:
        """``e1^2/2 + kappa z2^2/2`` on the true plant state (eq. 19)."""
        return 0.5 * self.e1**2 + 0.5 * self.kappa * self.z2**2

    def to_pandas(self) -> pd.DataFrame:
        return pd.DataFrame(
            {
                "time": self.t,
                "phi": self.phi,
                "omega": self.omega,
                "encoder": self.encoder,
                "beta": self.beta,
                "beta_dot": self.beta_dot,
                "current": self.current,
                "voltage": self.u,
                "M_ext": self.m_ext,
                "phi_hat": self.phi_hat,
                "omega_hat": self.omega_hat,
                "saturated": self.saturated.astype(int),
                "phi_d": self.phi_d,
                "omega_d": self.omega_d,
                "domega_d": self.domega_d,
                "beta_d": self.beta_d,
                "beta_dot_d": self.beta_dot_d,
                "e1": self.e1,
                "z2": self.z2,
                "V2": self.V2,
                "V2_hat": self.V2_hat,
            }
        )


def _as_fun(m_ext) -> Callable[[float, Measurement], float]:
    """``m_ext`` of :func:`run_closed_loop` as a function of ``(t, measurement)``: a number,
    a function of time, or a function of time and the plant's :class:`Measurement` (two
    positional parameters without defaults, e.g. a load of :mod:`controllers.loads`)."""
    if m_ext is None:
        return lambda t, y: 0.0
    if callable(m_ext):
        if _n_required(m_ext) >= 2:
            return m_ext
        return lambda t, y: m_ext(t)
    v = float(m_ext)
    return lambda t, y: v


def _n_required(f) -> int:
    """Positional parameters of ``f`` without a default (2 for ``lambda t, y: ...``)."""
    try:
        sig = inspect.signature(f)
    except (TypeError, ValueError):
        return 1
    kinds = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    return sum(
        1
        for q in sig.parameters.values()
        if q.kind in kinds and q.default is inspect.Parameter.empty
    )


def run_closed_loop(
    controller: Controller,
    plant: FmuPlant | PythonPlant,
    trajectory: Trajectory,
    params: DriveParams,
    *,
    t_end: float | None = None,
    settle: float = 0.3,
    m_ext: float | Callable[[float], float] | Callable[[float, Measurement], float] | None = None,
    encoder_noise: float = 0.0,
    rng: np.random.Generator | None = None,
    dt: float | None = None,
) -> ClosedLoopResult:
    """Co-simulate ``controller`` against ``plant`` at the control rate.

    Parameters
    ----------
    controller : object with ``step(t, counts) -> voltage`` (and optionally ``phi_hat``,
        ``omega_hat``, ``V2``, ``saturated`` attributes after each step).
    plant : :class:`FmuPlant` or :class:`PythonPlant` (closed by the caller).
    trajectory : the reference (for the logs and the metrics).
    params : the controller's model (gains ``k1, kappa`` for ``V2``, ``u_supply``, encoder).
    t_end : end time (default ``trajectory.t_final + settle``).
    m_ext : external link torque (N m): a number, a function of time ``m_ext(t)``, or a
        function of time and the plant's outputs at that sample ``m_ext(t, y)`` (``y`` a
        :class:`Measurement`: ``y.beta`` the link angle; :mod:`controllers.loads`).
    encoder_noise : standard deviation of noise added to the counts the controller reads
        (counts, rounded to whole counts); needs ``rng``.
    """
    dt = float(dt if dt is not None else 1.0 / params.experiment.sample_rate)
    t_end = trajectory.t_final + settle if t_end is None else float(t_end)
    n = int(round(t_end / dt))
    noise = count_noise(encoder_noise, rng, n + 1)
    cols, enc, sat = _co_simulate(controller, plant, _as_fun(m_ext), noise, dt, n)
    return closed_loop_result(
        getattr(controller, "name", type(controller).__name__),
        getattr(plant, "name", type(plant).__name__),
        cols,
        enc,
        sat,
        trajectory,
        params,
        dt,
        n,
    )


def closed_loop_result(
    controller, plant, cols, enc, sat, trajectory, params, dt, n
) -> ClosedLoopResult:
    """The :class:`ClosedLoopResult` of a loop's columns (``phi, omega, beta, beta_dot,
    current, u, m_ext, phi_hat, omega_hat, V2_hat`` per sample ``k = 0..n``), its encoder
    readings and saturation flags, with the reference sampled at the same instants."""
    t = dt * np.arange(n + 1)
    phi_d, om_d, dom_d = (np.asarray(a, float) for a in trajectory.at(t))
    _, beta_d, beta_dot_d = kin.link_state(phi_d, om_d, params)
    target = float(trajectory.meta.get("phi_final", trajectory.phi[-1]))
    return ClosedLoopResult(
        controller=controller,
        plant=plant,
        t=t,
        phi=cols[:, 0],
        omega=cols[:, 1],
        encoder=enc,
        beta=cols[:, 2],
        beta_dot=cols[:, 3],
        current=cols[:, 4],
        u=cols[:, 5],
        m_ext=cols[:, 6],
        phi_hat=cols[:, 7],
        omega_hat=cols[:, 8],
        V2_hat=cols[:, 9],
        saturated=sat,
        phi_d=phi_d,
        omega_d=om_d,
        domega_d=dom_d,
        beta_d=beta_d,
        beta_dot_d=beta_dot_d,
        k1=params.backstepping.k1,
        kappa=params.backstepping.kappa,
        u_supply=params.experiment.u_supply,
        phi_target=target,
        t_final=trajectory.t_final,
        counts_per_rev=params.encoder.counts_per_rev,
    )


def count_noise(encoder_noise, rng, n) -> np.ndarray:
    """``n`` whole counts of encoder noise (standard deviation ``encoder_noise``), or zeros."""
    if not encoder_noise > 0:
        return np.zeros(n, np.int64)
    if rng is None:
        raise UserError(
            f"encoder_noise = {encoder_noise:g} counts needs rng, a numpy "
            "Generator (np.random.default_rng(seed))"
        )
    return np.rint(rng.normal(0.0, encoder_noise, n)).astype(np.int64)


def _co_simulate(controller, plant, mf, noise, dt, n) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The loop of :func:`run_closed_loop` over samples ``k = 0..n``: ``(columns, encoder,
    saturated)``, the columns ``phi, omega, beta, beta_dot, current, u, m_ext, phi_hat,
    omega_hat, V2_hat`` (nan where the controller has no estimate)."""
    rows = [None] * (n + 1)
    enc = np.zeros(n + 1, np.int64)
    sat = np.zeros(n + 1, bool)
    noise_l = noise.tolist()
    has_est = hasattr(controller, "phi_hat")
    has_v2 = hasattr(controller, "V2")
    has_sat = hasattr(controller, "saturated")
    nan = math.nan
    for k in range(n + 1):
        t = k * dt
        y = plant.output()
        enc[k] = y.encoder
        m = mf(t, y)
        if k < n:
            u = controller.step(t, y.encoder + noise_l[k])
            plant.step(u, m, dt)
        else:
            u = 0.0
        sat[k] = controller.saturated if has_sat else False
        rows[k] = (
            y.phi,
            y.omega,
            y.beta,
            y.beta_dot,
            y.current,
            u,
            m,
            controller.phi_hat if has_est else nan,
            controller.omega_hat if has_est else nan,
            controller.V2 if has_v2 else nan,
        )
    return np.array(rows, dtype=float), enc, sat
