"""The plant as a native C FMU (FMI 2.0 and 3.0, model exchange and co-simulation).

``build_fmu(params, output_path, fmi_version=2)`` writes the FMU; the C sources are in ``c/``
(physics in ``model.c``, FMI plumbing in ``instance.c``, ``fmi2Functions.c``,
``fmi3Functions.c``), the variable table in :mod:`dsd_fmu.fmu.variables`.
"""

from .build import build_cached, build_fmu, find_compiler
from .variables import Variable, by_name, variables

__all__ = ["build_fmu", "build_cached", "find_compiler", "variables", "by_name", "Variable"]
