"""Subcommands of the native FMU: ``dsd fmu build`` and ``dsd fmu info``."""
from __future__ import annotations

import sys
import zipfile
from pathlib import Path

from .io import UserError
from .params import NOMINAL_PATH, load_params

__all__ = ["register"]


def register(sub) -> None:
    p = sub.add_parser("fmu", help="build or inspect the native plant FMU (FMI 2.0 / 3.0)",
                       description="Build the plant as a native C FMU (model exchange and "
                                   "co-simulation) or list the variables of an FMU.")
    fsub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    b = fsub.add_parser("build", help="compile the FMU with the machine's C compiler",
                        description="Compile the Dual Smart Drive FMU (C, no Python needed "
                                    "by the importer). Parameters become the FMU's start "
                                    "values; the output appears only if the build succeeds.")
    b.add_argument("--params", default=str(NOMINAL_PATH),
                   help="parameter file (default: the shipped nominal set)")
    b.add_argument("--fmi", type=int, choices=(2, 3), default=2,
                   help="FMI version (default 2)")
    b.add_argument("--cc", default=None, help="C compiler (default: $CC, cc, gcc)")
    b.add_argument("-o", "--output", default="DualSmartDrive.fmu",
                   help="output file (default DualSmartDrive.fmu)")
    b.add_argument("--quiet", action="store_true", help="no progress message on stderr")
    b.set_defaults(func=_build)
    i = fsub.add_parser("info", help="list the variables of an FMU",
                        description="Print the FMI version, capabilities and variables "
                                    "(value reference, causality, variability, type, unit, "
                                    "start, description) of an FMU.")
    i.add_argument("file", help="an .fmu file")
    i.set_defaults(func=_info)


def _build(args) -> int:
    from .fmu import build_fmu
    params = load_params(args.params)
    if not args.output.endswith(".fmu"):
        raise UserError(f"-o {args.output}: the output file must end in .fmu")
    if not args.quiet:
        print(f"building FMI {args.fmi}.0 FMU from {args.params} ...", file=sys.stderr)
    out = build_fmu(params, args.output, fmi_version=args.fmi, cc=args.cc)
    if not args.quiet:
        print(f"wrote {out} ({Path(out).stat().st_size} bytes)", file=sys.stderr)
    return 0


def _info(args) -> int:
    from fmpy import read_model_description
    path = Path(args.file)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    if not zipfile.is_zipfile(path):
        raise UserError(f"{path}: not an FMU (not a zip archive)")
    try:
        md = read_model_description(str(path))
    except Exception as e:   # fmpy raises plain Exceptions for broken descriptions
        raise UserError(f"{path}: cannot read modelDescription.xml: {e}") from None
    kinds = [k for k, x in (("model exchange", md.modelExchange),
                            ("co-simulation", md.coSimulation)) if x is not None]
    print(f"{path}: FMI {md.fmiVersion}, {md.modelName}, {', '.join(kinds)}")
    print(f"{'name':16s} {'vr':>3s} {'causality':11s} {'variability':11s} {'type':8s} "
          f"{'unit':10s} {'start':>12s}  description")
    for v in md.modelVariables:
        start = "" if v.start is None else str(v.start)
        print(f"{v.name:16s} {v.valueReference:3d} {v.causality or '':11s} "
              f"{v.variability or '':11s} {v.type:8s} {v.unit or '':10s} {start:>12s}  "
              f"{v.description or ''}")
    return 0
