"""The closed loop of two FMUs stepped in C: the plant FMU and the controller FMU, no Python
per sample.

:func:`run_compiled` is :func:`controllers.closed_loop.run_closed_loop` with the controller
replaced by the controller FMU (:func:`controllers.fmu.build_controller`) or by the open-loop
voltage table, both stepped by a small FMI 2.0 master in C (``compiled_loop.c``) called once
per run through ctypes.  It goes through the FMUs' FMI interfaces only (value references from
their ``modelDescription.xml``, generated from :mod:`dsd_fmu.fmu.variables` and
:mod:`controllers.fmu.variables`), never the controller's internals.  The encoder noise is the
same precomputed array of whole counts as the Python loop's, the link torque
:class:`LinkLoad` (``a + b sin(beta) + step from t_on``) or a table per sample.

Timing (``docs/fmu.md``): the controller FMU runs on its own clock ``t_start + t_k``; its
step at reference sample ``k`` is fed the reading of ``t_k`` and leaves the voltage of
``[t_k+1, t_k+2)``; its first step at sample ``-1`` (the drive at rest) leaves ``u_0``.  So
the plant sees the same voltages as under :func:`~controllers.closed_loop.run_closed_loop`
with :class:`~controllers.backstepping.Backstepping` (one-sample computation delay).

The master is compiled on first use with the system's C compiler (``cc``, ``$CC``) into a
shared library kept in the user's cache directory (``$DSD_CACHE_DIR``, else
``$XDG_CACHE_HOME/dual-smart-drive``, else ``~/.cache/dual-smart-drive``), one file per
source content, so Dask workers and later commands load it without compiling.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dsd_fmu.errors import BuildError, UserError
from dsd_fmu.fmu.build import find_compiler, fmi_headers_dir

from .closed_loop import FmuImage, closed_loop_result, count_noise, plant_start_values

__all__ = [
    "LinkLoad",
    "ControllerImage",
    "run_compiled",
    "step_costs",
    "library_path",
    "COMPILED_CONTROLLERS",
    "controller_fmu",
    "plant_fmu",
    "link_load",
]

SOURCE = Path(__file__).with_name("compiled_loop.c")
#: Plant and controller variables the master reads and writes, in the order of its enums.
PLANT_VARS = ("u", "M_ext", "phi", "omega", "beta", "beta_dot", "i", "encoder")
CONTROLLER_VARS = ("encoder", "u", "saturated", "phi_hat", "omega_hat", "V2", "lag")
#: Validation's controllers the compiled loop runs (through the controller FMU, and the open
#: loop as a voltage table); the others (PD + feed-forward) stay on the Python loop.
COMPILED_CONTROLLERS = ("backstepping", "backstepping_clip", "pd_ff", "pd_ff_gov", "open_loop")
_N_COLS = 11


@dataclass(frozen=True)
class LinkLoad:
    """External link torque ``M_ext(t, beta) = a + b sin(beta) + (step if t >= t_on)``
    (N m): a constant, a gravity-like term of the link angle, a step.

    >>> LinkLoad(step=-1.0, t_on=0.5)(0.6), LinkLoad(a=0.1)(0.0)
    (-1.0, 0.1)
    """

    a: float = 0.0
    b: float = 0.0
    t_on: float = math.inf
    step: float = 0.0

    def __call__(self, t: float, beta: float = 0.0) -> float:
        return (
            self.a
            + (self.b * math.sin(beta) if self.b != 0.0 else 0.0)
            + (self.step if t >= self.t_on else 0.0)
        )

    def array(self) -> np.ndarray:
        return np.array([self.a, self.b, self.t_on, self.step], float)


def link_load(load) -> LinkLoad | None:
    """The :class:`LinkLoad` of a bound load of :mod:`controllers.loads` (the same torque
    at every ``(t, beta)``, bit for bit: ``ConstantLoad`` is ``a``, ``StepLoad`` the step,
    ``LegLoad`` ``b = -m g l``), a :class:`LinkLoad` as it is, a number as ``a``, or None."""
    from .loads import ConstantLoad, LegLoad, StepLoad

    if load is None or isinstance(load, LinkLoad):
        return load
    if isinstance(load, ConstantLoad):
        return LinkLoad(a=float(load.torque_nm))
    if isinstance(load, StepLoad):
        return LinkLoad(t_on=float(load.t_on), step=float(load.torque_nm))
    if isinstance(load, LegLoad):
        return LinkLoad(b=-float(load.weight))
    if isinstance(load, (int, float)):
        return LinkLoad(a=float(load))
    raise TypeError(f"the compiled loop cannot evaluate the load {load!r}")


class _Spec(ctypes.Structure):
    _fields_ = [
        ("library", ctypes.c_char_p),
        ("guid", ctypes.c_char_p),
        ("resources", ctypes.c_char_p),
        ("instance", ctypes.c_char_p),
        ("n_real", ctypes.c_int),
        ("real_vr", ctypes.POINTER(ctypes.c_uint)),
        ("real_value", ctypes.POINTER(ctypes.c_double)),
        ("n_int", ctypes.c_int),
        ("int_vr", ctypes.POINTER(ctypes.c_uint)),
        ("int_value", ctypes.POINTER(ctypes.c_int)),
    ]


def _cache_dir() -> Path:
    d = os.environ.get("DSD_CACHE_DIR")
    if d:
        return Path(d)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "dual-smart-drive"


_LIB: list = []
_LIB_LOCK = threading.Lock()


def library_path(cc: str | None = None) -> Path:
    """The compiled master (built now if this source has not been built on this machine).

    Raises
    ------
    BuildError
        No C compiler (the message says to install gcc or set CC), or the compiler failed
        (its message).
    """
    src = SOURCE.read_bytes()
    compiler = find_compiler(cc)
    key = hashlib.sha256(src + compiler.encode() + os.uname().machine.encode()).hexdigest()[:16]
    out = _cache_dir() / f"compiled_loop-{key}.so"
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".compiled_loop-", suffix=".so", dir=out.parent)
    os.close(fd)
    cmd = [
        compiler,
        "-shared",
        "-fPIC",
        "-O2",
        "-std=c11",
        "-Wall",
        "-I",
        str(fmi_headers_dir()),
        str(SOURCE),
        "-o",
        tmp,
        "-ldl",
        "-lm",
    ]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise BuildError(
                f"compiling the closed-loop master {SOURCE.name} with {compiler} failed:\n"
                f"{r.stderr.strip()}"
            )
        os.replace(tmp, out)  # atomic: a concurrent build leaves one complete file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


def controller_fmu(model, trajectory, cc: str | None = None) -> Path:
    """The controller FMU (FMI 2.0) of ``model`` tracking ``trajectory``, from the cache
    directory when the same one was built before (:func:`controllers.fmu.build_controller`
    otherwise, then kept): keyed by its variable table, its sampled reference, the C sources
    (``controllers/fmu/model.c`` and the shared plumbing) and the compiler, so any change to
    one builds anew."""
    from .fmu import MODEL_C, build_controller, reference_source
    from .fmu.variables import controller_variables

    dt = 1.0 / model.experiment.sample_rate
    parts = [repr(controller_variables(model)).encode(), reference_source(trajectory, dt).encode()]
    return _cached_fmu(
        "controllers",
        parts,
        MODEL_C,
        cc,
        lambda out: build_controller(model, out, trajectory=trajectory, cc=cc),
    )


def plant_fmu(params, cc: str | None = None) -> Path:
    """The plant FMU (FMI 2.0, this machine's binary) of ``params``, from the cache directory
    when the same one was built before (:func:`dsd_fmu.fmu.build_fmu` otherwise, then kept):
    keyed by every parameter, the C sources and the compiler.  A build is most of a second
    of ``dsd validate``'s time and of the pipeline's FMU stage."""
    from dsd_fmu.fmu import build_fmu
    from dsd_fmu.fmu.build import C_DIR

    parts = [repr(sorted(params.to_dict().items())).encode()]
    return _cached_fmu(
        "plants", parts, C_DIR / "model.c", cc, lambda out: build_fmu(params, out, 2, cc=cc)
    )


def _cached_fmu(kind: str, parts, model_c: Path, cc, build) -> Path:
    """``cache/kind/<hash>.fmu`` of ``parts``, the model's C file, the shared C plumbing and
    the compiler; ``build(path)`` makes it the first time (atomically: a concurrent build
    leaves one complete file)."""
    from dsd_fmu.fmu.build import C_DIR

    h = hashlib.sha256()
    for b in [*parts, model_c.name.encode() + model_c.read_bytes()]:
        h.update(hashlib.sha256(b).digest())
    for f in sorted(C_DIR.iterdir()):
        if f.suffix in (".c", ".h"):
            h.update(hashlib.sha256(f.name.encode() + f.read_bytes()).digest())
    h.update(hashlib.sha256(find_compiler(cc).encode()).digest())
    out = _cache_dir() / kind / f"{h.hexdigest()[:20]}.fmu"
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".build-") as d:
        built = build(Path(d) / "built.fmu")
        os.replace(built, out)
    return out


def _lib():
    with _LIB_LOCK:
        if not _LIB:
            lib = ctypes.CDLL(str(library_path()))
            P = ctypes.POINTER
            lib.dsd_closed_loop.restype = ctypes.c_int
            lib.dsd_closed_loop.argtypes = [
                P(_Spec),
                P(_Spec),
                P(ctypes.c_uint),
                P(ctypes.c_uint),
                ctypes.c_double,
                ctypes.c_int,
                ctypes.c_int,
                P(ctypes.c_int),
                P(ctypes.c_double),
                P(ctypes.c_double),
                P(ctypes.c_double),
                P(ctypes.c_double),
                P(ctypes.c_int),
                P(ctypes.c_int),
                ctypes.c_char_p,
                ctypes.c_int,
            ]
            _LIB.append(lib)
        return _LIB[0]


def _binary(image: FmuImage) -> str:
    """The FMU's shared library for this machine (where FMPy loads it from)."""
    from fmpy import platform, sharedLibraryExtension

    ident = image.md.coSimulation.modelIdentifier
    return str(Path(image.unzipdir) / "binaries" / platform / (ident + sharedLibraryExtension))


class ControllerImage(FmuImage):
    """An extracted controller FMU (co-simulation), instantiated once per compiled run."""

    required = CONTROLLER_VARS + ("t_start",)


def _vrs(image: FmuImage, names) -> ctypes.Array:
    missing = [n for n in names if n not in image.vr]
    if missing:
        raise ValueError(f"{image.path}: FMU lacks variables {missing}")
    return (ctypes.c_uint * len(names))(*[image.vr[n] for n in names])


class _SpecHolder:
    """A :class:`_Spec` and the buffers it points into (kept alive for the call)."""

    def __init__(self, image: FmuImage, start: dict, instance: str):
        from pathlib import PurePath

        reals = {k: float(v) for k, v in start.items() if image.types.get(k) == "Real"}
        ints = {k: int(v) for k, v in start.items() if image.types.get(k) == "Integer"}
        unknown = [k for k in start if k not in reals and k not in ints]
        if unknown:
            raise ValueError(f"{image.path}: no Real or Integer variables {unknown}")
        self.keep = [
            (ctypes.c_uint * len(reals))(*[image.vr[k] for k in reals]),
            (ctypes.c_double * len(reals))(*reals.values()),
            (ctypes.c_uint * len(ints))(*[image.vr[k] for k in ints]),
            (ctypes.c_int * len(ints))(*ints.values()),
        ]
        resources = PurePath(image.unzipdir, "resources").as_uri()
        self.spec = _Spec(
            _binary(image).encode(),
            image.md.guid.encode(),
            resources.encode(),
            instance.encode(),
            len(reals),
            self.keep[0],
            self.keep[1],
            len(ints),
            self.keep[2],
            self.keep[3],
        )


def _pre_steps(ctl: ControllerImage, start: dict, dt: float) -> int:
    t_start = float(start.get("t_start", ctl.start("t_start")))
    k0 = int(round(t_start / dt))
    if k0 < 1 or abs(k0 * dt - t_start) > 1e-9 * dt:
        raise UserError(f"controller t_start = {t_start:g} s is not a whole number >= 1 of samples")
    return k0


def run_compiled(
    plant: FmuImage,
    plant_params,
    trajectory,
    params,
    *,
    controller: ControllerImage | None = None,
    controller_start: dict | None = None,
    u_table=None,
    t_end: float | None = None,
    settle: float = 0.3,
    m_ext: LinkLoad | float | None = None,
    m_table=None,
    encoder_noise: float = 0.0,
    rng: np.random.Generator | None = None,
    dt: float | None = None,
    name: str | None = None,
    phi0: float | None = None,
):
    """One closed loop of the plant FMU and the controller FMU (or the open-loop voltages
    ``u_table``), stepped in C; the :class:`~controllers.closed_loop.ClosedLoopResult` of
    :func:`~controllers.closed_loop.run_closed_loop`.

    Parameters
    ----------
    plant : the extracted plant FMU; plant_params : its parameter values (set by name).
    trajectory, params : the reference and the controller's model (as ``run_closed_loop``).
    controller : the extracted controller FMU, or None for the open loop ``u_table``
        (voltage of ``[t_k, t_k+1)`` per sample, zero after its end).
    controller_start : start values of the controller FMU by name (``{"governor": 0}``).
    m_ext : :class:`LinkLoad`, a load of :mod:`controllers.loads` (:func:`link_load`) or a
        constant (N m); m_table : a torque per sample added to it.
    encoder_noise, rng : as ``run_closed_loop`` (the same draws: the same noise).
    name : the result's controller name.
    phi0 : the plant's start angle at rest (None: ``plant_params.phi0``).
    """
    if (controller is None) == (u_table is None):
        raise ValueError("give either controller or u_table")
    dt = float(dt if dt is not None else 1.0 / params.experiment.sample_rate)
    t_end = trajectory.t_final + settle if t_end is None else float(t_end)
    n = int(round(t_end / dt))
    noise = np.ascontiguousarray(count_noise(encoder_noise, rng, n + 1), dtype=np.intc)
    load = link_load(m_ext) or LinkLoad()
    load_a = np.ascontiguousarray(load.array())
    P = ctypes.POINTER
    mt = None
    if m_table is not None:
        mt = np.ascontiguousarray(np.broadcast_to(np.asarray(m_table, float), (n + 1,)))
    ut = None
    if u_table is not None:
        ut = np.zeros(n, float)
        u = np.asarray(u_table, float)[:n]
        ut[: len(u)] = u
    ps = _SpecHolder(plant, plant_start_values(plant, plant_params, phi0), "plant")
    pvr = _vrs(plant, PLANT_VARS)
    cs = cvr = None
    k0 = 0
    if controller is not None:
        start = dict(controller_start or {})
        cs = _SpecHolder(controller, start, "controller")
        cvr = _vrs(controller, CONTROLLER_VARS)
        k0 = _pre_steps(controller, start, dt)
    out = np.empty((n + 1, _N_COLS), float)
    enc = np.empty(n + 1, np.intc)
    sat = np.zeros(n + 1, np.intc)
    err = ctypes.create_string_buffer(1024)

    def ptr(a, t):
        return None if a is None else a.ctypes.data_as(P(t))

    clock = time.perf_counter()
    rc = _lib().dsd_closed_loop(
        ctypes.byref(ps.spec),
        None if cs is None else ctypes.byref(cs.spec),
        pvr,
        cvr,
        dt,
        n,
        k0,
        ptr(noise, ctypes.c_int),
        ptr(ut, ctypes.c_double),
        ptr(load_a, ctypes.c_double),
        ptr(mt, ctypes.c_double),
        ptr(out, ctypes.c_double),
        ptr(enc, ctypes.c_int),
        ptr(sat, ctypes.c_int),
        err,
        len(err),
    )
    seconds = time.perf_counter() - clock
    if rc != 0:
        msg = err.value.decode(errors="replace") or f"error {rc}"
        if rc == -2:
            what = getattr(plant_params, "source", None) or "the parameters given"
            raise UserError(f"an FMU refused the start values of {what}: {msg}")
        raise RuntimeError(f"compiled closed loop: {msg}")
    cols = out[:, :10]
    if controller is not None and int(start.get("law", 0)) == 1:
        cols[:, 9] = np.nan  # PD + feed-forward has no Lyapunov function (as run_closed_loop)
    res = closed_loop_result(
        name or ("open_loop" if controller is None else "backstepping"),
        "fmu",
        cols,
        enc.astype(np.int64),
        sat.astype(bool),
        trajectory,
        params,
        dt,
        n,
    )
    res.meta["lags"] = out[:, 10].copy()
    res.meta["c_seconds"] = seconds  # the C call alone (instantiation and n steps)
    return res


def step_costs(plant: FmuImage, params, controller: ControllerImage, trajectory, repeat=5):
    """``(plant doStep, controller step)`` in seconds per sample, timed on the C master's
    own loop (best of ``repeat``): the open loop of ``trajectory`` (the plant alone) and the
    closed loop with ``controller`` (the plant and the controller; the difference is the
    controller's share).  The compute floor of one closed-loop sample."""
    from .closed_loop import OpenLoop

    dt = 1.0 / params.experiment.sample_rate
    table = OpenLoop(trajectory, dt).table
    n = int(round((trajectory.t_final + 0.3) / dt))
    plant_only = min(
        run_compiled(plant, params, trajectory, params, u_table=table).meta["c_seconds"]
        for _ in range(repeat)
    )
    both = min(
        run_compiled(plant, params, trajectory, params, controller=controller).meta["c_seconds"]
        for _ in range(repeat)
    )
    return plant_only / n, max(both - plant_only, 0.0) / n
