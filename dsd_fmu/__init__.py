"""Dual Smart Drive plant: parameters, kinematics, dynamics, simulation and the native FMU."""
from .params import DriveParams, ParamError, load_params, nominal, save_params

__all__ = ["DriveParams", "ParamError", "load_params", "nominal", "save_params"]
__version__ = "0.1.0"
