"""System identification of the Dual Smart Drive from CSV logs.

The public API (the rest is in the topic modules)::

    rig = sysid.load_rig("data/rig.toml")             # what is known: rig.known, rig.fixed
    res = sysid.identify(["run1.csv"], rig)           # -> Identification; res.params
    res.to_pandas()                                   # the parameter table

Names are imported on first use, so ``import sysid`` stays cheap.
"""

from __future__ import annotations

from dsd_fmu.lazy import lazy_exports

__all__ = [
    "load_rig",
    "Rig",
    "PartialParams",
    "identify",
    "Identification",
    "IdentificationError",
    "read_log",
    "Log",
    "sweep_identify",
]

_HOME = {
    "load_rig": "rig",
    "Rig": "rig",
    "PartialParams": "rig",
    "identify": "identification",
    "Identification": "identification",
    "IdentificationError": "errors",
    "read_log": "logs",
    "Log": "logs",
    "sweep_identify": "sweep",
}


__getattr__, __dir__ = lazy_exports(__name__, _HOME, __all__)
