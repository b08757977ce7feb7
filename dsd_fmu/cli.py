"""The ``dsd`` command: one console script, one subcommand module per package.

Each module in ``COMMAND_MODULES`` has ``register(subparsers)`` that adds its subcommands and
sets ``func`` to a callable ``func(args) -> int``.  A :class:`~dsd_fmu.io.UserError` or a
:class:`~dsd_fmu.params.ParamError` is printed as one line ``dsd: error: ...`` with exit code 2.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from . import __version__
from .io import UserError
from .params import ParamError

#: Modules that contribute subcommands, in the order ``dsd --help`` lists them.
COMMAND_MODULES = [
    "dsd_fmu.cli_plant",      # params, simulate
    "dsd_fmu.cli_fmu",        # fmu build, fmu info
    "controllers.cli_plan",   # plan
    "sysid.cli",              # identify
    "controllers.cli_validate",  # validate, pipeline
    "controllers.sweeps",     # sweep identify
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dsd",
        description="Dual Smart Drive toolkit: plant model and FMU, system identification, "
                    "time-optimal planning, backstepping control and validation.",
        epilog="Run 'dsd COMMAND --help' for the options of a command.")
    parser.add_argument("--version", action="version", version=f"dsd {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (UserError, ParamError) as e:
        print(f"dsd: error: {e}", file=sys.stderr)
        return getattr(e, "code", 2)
    except BrokenPipeError:       # output piped into head & co.
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("dsd: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":   # pragma: no cover
    sys.exit(main())
