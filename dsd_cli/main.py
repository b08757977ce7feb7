"""The ``dsd`` command: one console script, one subcommand module per package.

Each module in ``COMMAND_MODULES`` has ``register(subparsers)`` that adds its subcommands and
sets ``func`` to a callable ``func(args) -> int``; a command that writes report figures also
sets ``renders`` (True, or a predicate of its arguments), and runs inside :func:`dsd_fmu.plotstyle.rendering` (its figures render in
worker processes while it goes on).  Every command is a thin shell over the
library (``dsd_fmu``, ``sysid``, ``controllers``): it parses arguments, calls one library
function and prints or writes its result.  Any :class:`~dsd_fmu.errors.DsdError` the library
raises is printed as one line ``dsd: error: ...`` with its exit code (2).  Nothing imports this
package: it is the top layer.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from dsd_fmu import __version__
from dsd_fmu.errors import DsdError

#: Subcommand -> module that registers it, in the order ``dsd --help`` lists them.  A command
#: imports only its own module (a plain ``dsd params check`` need not load Dask or matplotlib);
#: ``dsd --help`` imports them all to list their own help lines.
COMMANDS = {
    "params": "dsd_cli.plant",
    "simulate": "dsd_cli.plant",
    "fmu": "dsd_cli.fmu",  # fmu build, build-controller, build-system, ...
    "plan": "dsd_cli.plan",
    "identify": "dsd_cli.identify",
    "validate": "dsd_cli.validate",
    "pipeline": "dsd_cli.pipeline",
    "sweep": "dsd_cli.sweep",  # sweep identify
}
COMMAND_MODULES = list(dict.fromkeys(COMMANDS.values()))


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``dsd`` parser; with ``command`` only that command's module is imported."""
    parser = argparse.ArgumentParser(
        prog="dsd",
        description="Dual Smart Drive toolkit: plant model and FMU, system identification, "
        "time-optimal planning, backstepping control and validation.",
        epilog="Run 'dsd COMMAND --help' for the options of a command.",
    )
    parser.add_argument("--version", action="version", version=f"dsd {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    modules = [COMMANDS[command]] if command in COMMANDS else COMMAND_MODULES
    for name in modules:
        importlib.import_module(name).register(sub)
    return parser


def _command_of(argv) -> str | None:
    for a in argv:
        if not a.startswith("-"):
            return a
    return None


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command_of(argv))
    args = parser.parse_args(argv)
    try:
        renders = getattr(args, "renders", False)
        if not (renders(args) if callable(renders) else renders):
            return int(args.func(args) or 0)
        from dsd_fmu.plotstyle import rendering  # a command that writes report figures

        with rendering():
            return int(args.func(args) or 0)
    except DsdError as e:
        print(f"dsd: error: {e}", file=sys.stderr)
        return getattr(e, "code", 2)
    except BrokenPipeError:  # output piped into head & co.
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("dsd: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
