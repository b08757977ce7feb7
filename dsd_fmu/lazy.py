"""Package-level names imported on first use (PEP 562), so ``import sysid`` stays cheap.

>>> getattr_, dir_ = lazy_exports("dsd_fmu", {"nominal": "params"}, ["nominal"])
>>> getattr_("nominal").__name__
'nominal'
"""

from __future__ import annotations

import importlib

__all__ = ["lazy_exports"]


def lazy_exports(package: str, home: dict[str, str], public: list[str]):
    """``(__getattr__, __dir__)`` for ``package``: ``name`` comes from ``package.home[name]``."""

    def __getattr__(name):
        if name in home:
            return getattr(importlib.import_module(f"{package}.{home[name]}"), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__():
        return sorted(set(public) | set(home))

    return __getattr__, __dir__
