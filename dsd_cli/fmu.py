"""Subcommands of the native FMUs: ``dsd fmu build``, ``build-controller``, ``build-system``,
``run-system`` and ``info``."""

from __future__ import annotations

import sys
import zipfile
from pathlib import Path

from dsd_fmu.io import UserError
from dsd_fmu.params import NOMINAL_PATH, load_params

__all__ = ["register"]


def _platform_option(parser) -> None:
    parser.add_argument(
        "--platform",
        action="append",
        metavar="NAME",
        help="a platform whose binary the FMU carries, repeatable: FMI 2.0 linux64, win64; "
        "FMI 3.0 x86_64-linux, x86_64-windows, aarch64-linux; 'all' = every platform this "
        "machine can build (default: this machine's)",
    )


def register(sub) -> None:
    p = sub.add_parser(
        "fmu",
        help="build the plant and controller FMUs and the SSP package, run or inspect them",
        description="Build the plant as a native C FMU (FMI 2.0 / 3.0, model "
        "exchange and co-simulation), the backstepping controller "
        "FMU and the SSP package of the closed loop; run a package; "
        "list the variables of an FMU.",
    )
    fsub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    b = fsub.add_parser(
        "build",
        help="compile the FMU with the machine's C compiler",
        description="Compile the Dual Smart Drive FMU (C, no Python needed "
        "by the importer). Parameters become the FMU's start "
        "values; the output appears only if the build succeeds.",
    )
    b.add_argument(
        "--params",
        default=str(NOMINAL_PATH),
        help="parameter file (default: the shipped nominal set)",
    )
    b.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version (default 2)")
    b.add_argument(
        "--cc", default=None, help="C compiler of this machine's platform (default: $CC, cc, gcc)"
    )
    b.add_argument(
        "-o",
        "--output",
        default="DualSmartDrive.fmu",
        help="output file (default DualSmartDrive.fmu)",
    )
    _platform_option(b)
    b.add_argument("--quiet", action="store_true", help="no progress message on stderr")
    b.set_defaults(func=_build)
    c = fsub.add_parser(
        "build-controller",
        help="compile the backstepping controller FMU",
        description="Compile the backstepping controller (Kalman speed "
        "estimate, delay compensation, the planned time-optimal "
        "reference of the paper's move built in) as a native FMI "
        "2.0 or 3.0 co-simulation FMU: input 'encoder' (counts), "
        "output 'u' (V) and diagnostics; any master step (the "
        "samples inside a step hold the input of its start).",
    )
    c.add_argument(
        "--params",
        metavar="FILE",
        default=str(NOMINAL_PATH),
        help="controller model, gains and experiment (default: the nominal set)",
    )
    c.add_argument(
        "--regime",
        type=int,
        choices=(1, 2),
        default=1,
        help="the paper's move in regime 1 (default) or 2",
    )
    c.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version (default 2)")
    c.add_argument(
        "--cc", default=None, help="C compiler of this machine's platform (default: $CC, cc, gcc)"
    )
    c.add_argument(
        "-o", "--output", default="Controller.fmu", help="output file (default Controller.fmu)"
    )
    _platform_option(c)
    c.add_argument("--quiet", action="store_true", help="no progress message on stderr")
    c.set_defaults(func=_build_controller)
    s = fsub.add_parser(
        "build-system",
        help="write the closed loop as an SSP 1.0 package",
        description="Build the plant and controller FMUs and write a System "
        "Structure and Parameterization package (SSP 1.0) that "
        "connects them (plant.encoder -> controller.encoder, "
        "controller.u -> plant.u), for FMPy, libcosim, "
        "OMSimulator and other SSP tools (the default experiment "
        "and each tool's master-algorithm annotation included).",
    )
    s.add_argument(
        "--params",
        metavar="MODEL",
        default=str(NOMINAL_PATH),
        help="controller/planner model (default: the nominal set)",
    )
    s.add_argument(
        "--plant",
        metavar="PLANT",
        help="plant parameters (default: MODEL), as 'dsd validate --plant'",
    )
    s.add_argument(
        "--regime",
        type=int,
        choices=(1, 2),
        default=1,
        help="the paper's move in regime 1 (default) or 2",
    )
    s.add_argument(
        "--fmi",
        type=int,
        choices=(2, 3),
        default=2,
        help="FMI version of both FMUs (default 2; libcosim runs 2 only)",
    )
    s.add_argument(
        "-o",
        "--output",
        default="DualSmartDrive.ssp",
        help="output file (default DualSmartDrive.ssp)",
    )
    _platform_option(s)
    s.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    s.set_defaults(func=_build_system)
    r = fsub.add_parser(
        "run-system",
        help="run an SSP package with FMPy or libcosim",
        description="Run a package written by 'dsd fmu build-system' as it "
        "is, with FMPy (its SSP runner; FMPy's slave classes in "
        "the same loop for FMI 3.0) or libcosim, print the "
        "tracking metrics of 'dsd validate' and optionally write "
        "the samples as CSV.",
    )
    r.add_argument("file", help="an .ssp file")
    r.add_argument(
        "--tool",
        choices=("fmpy", "libcosim"),
        default="fmpy",
        help="co-simulation tool (default fmpy)",
    )
    r.add_argument("-o", "--output", metavar="CSV", help="write the closed-loop samples here")
    r.add_argument("--quiet", action="store_true", help="print nothing on stderr")
    r.set_defaults(func=_run_system)
    i = fsub.add_parser(
        "info",
        help="list the variables of an FMU",
        description="Print the FMI version, capabilities and variables "
        "(value reference, causality, variability, type, unit, "
        "start, description) of an FMU.",
    )
    i.add_argument("file", help="an .fmu file")
    i.set_defaults(func=_info)


def _wrote(out) -> str:
    """``wrote FILE (N bytes; binaries: linux64, win64)``: the platform folders in the FMU."""
    with zipfile.ZipFile(out) as zf:
        folders = sorted({n.split("/")[1] for n in zf.namelist() if n.startswith("binaries/")})
    return f"wrote {out} ({Path(out).stat().st_size} bytes; binaries: {', '.join(folders)})"


def _build(args) -> int:
    from dsd_fmu.fmu import build_fmu

    params = load_params(args.params)
    if not args.output.endswith(".fmu"):
        raise UserError(f"-o {args.output}: the output file must end in .fmu")
    if not args.quiet:
        print(f"building FMI {args.fmi}.0 FMU from {args.params} ...", file=sys.stderr)
    out = build_fmu(params, args.output, fmi_version=args.fmi, cc=args.cc, platforms=args.platform)
    if not args.quiet:
        print(_wrote(out), file=sys.stderr)
    return 0


def _build_controller(args) -> int:
    from controllers.fmu import build_controller

    params = load_params(args.params)
    if not args.output.endswith(".fmu"):
        raise UserError(f"-o {args.output}: the output file must end in .fmu")
    if not args.quiet:
        print(
            f"planning regime {args.regime} and building the FMI {args.fmi}.0 controller "
            f"FMU from {args.params} ...",
            file=sys.stderr,
        )
    out = build_controller(
        params,
        args.output,
        args.regime,
        fmi_version=args.fmi,
        cc=args.cc,
        platforms=args.platform,
    )
    if not args.quiet:
        print(_wrote(out), file=sys.stderr)
    return 0


def _build_system(args) -> int:
    from controllers.ssp import build_system

    model = load_params(args.params)
    plant = load_params(args.plant) if args.plant else None
    if not args.output.endswith(".ssp"):
        raise UserError(f"-o {args.output}: the output file must end in .ssp")
    if args.regime == 2 and model.fixed_ratio:
        raise UserError(f"{args.params}: a fixed-ratio drive has only regime 1")
    say = None if args.quiet else (lambda m: print(m + " ...", file=sys.stderr))
    out = build_system(
        model,
        args.output,
        plant=plant,
        regime=args.regime,
        fmi_version=args.fmi,
        progress=say,
        platforms=args.platform,
    )
    if not args.quiet:
        from controllers.ssp import read_system

        info = read_system(out)
        print(
            f"wrote {out} ({Path(out).stat().st_size} bytes): default experiment "
            f"{0.0:g} .. {info.stop_time:g} s, step {info.step_size:g} s",
            file=sys.stderr,
        )
    return 0


def _run_system(args) -> int:
    from controllers.metrics import compute_metrics
    from controllers.ssp import run_fmpy, run_libcosim
    from dsd_fmu.io import atomic_path

    if args.output and not args.output.endswith(".csv"):
        raise UserError(f"-o {args.output}: the output file must end in .csv")
    run = (run_fmpy if args.tool == "fmpy" else run_libcosim)(args.file)
    r = run.closed_loop()
    m = compute_metrics(r)
    if args.output:
        with atomic_path(args.output) as tmp:
            r.to_pandas().to_csv(tmp, index=False)
    if not args.quiet:
        print(
            f"{args.file} ({run.tool}): final error {m.final_counts:+.3f} counts, RMS phi "
            f"error {m.rms_phi:.4g} rad, RMS beta error {m.rms_beta_deg:.3g} deg, peak "
            f"voltage {m.u_peak:.3g} V",
            file=sys.stderr,
        )
        if args.output:
            print(f"wrote {args.output}", file=sys.stderr)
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
    except Exception as e:  # fmpy raises plain Exceptions for broken descriptions
        raise UserError(f"{path}: cannot read modelDescription.xml: {e}") from None
    kinds = [
        k
        for k, x in (("model exchange", md.modelExchange), ("co-simulation", md.coSimulation))
        if x is not None
    ]
    print(f"{path}: FMI {md.fmiVersion}, {md.modelName}, {', '.join(kinds)}")
    print(
        f"{'name':16s} {'vr':>3s} {'causality':11s} {'variability':11s} {'type':8s} "
        f"{'unit':10s} {'start':>12s}  description"
    )
    for v in md.modelVariables:
        start = "" if v.start is None else str(v.start)
        print(
            f"{v.name:16s} {v.valueReference:3d} {v.causality or '':11s} "
            f"{v.variability or '':11s} {v.type:8s} {v.unit or '':10s} {start:>12s}  "
            f"{v.description or ''}"
        )
    return 0
