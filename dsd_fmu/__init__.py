"""Dual Smart Drive plant: parameters, kinematics, dynamics, simulation and the native FMU.

The lowest layer: it imports nothing of ``sysid`` or ``controllers``.

>>> from dsd_fmu import nominal
>>> nominal().geometry.K_G
66.0
"""

from .errors import BuildError, DsdError, ParamError, UserError
from .params import DriveParams, load_params, nominal, save_params

__all__ = [
    "DriveParams",
    "ParamError",
    "DsdError",
    "UserError",
    "BuildError",
    "load_params",
    "nominal",
    "save_params",
    "build_fmu",
    "simulate",
]
__version__ = "0.1.0"


def __getattr__(name):
    # the FMU builder and the simulator load numba / fmpy: imported on first use
    if name == "build_fmu":
        from .fmu import build_fmu

        return build_fmu
    if name == "simulate":
        from .simulate import simulate

        return simulate
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
