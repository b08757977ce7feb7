"""``dsd identify``: identify the drive's parameters from CSV logs.

    dsd identify LOG.csv [LOG2.csv ...] --rig RIG.toml -o identified.toml
                 [--report DIR] [--validate LOG] [--offset] [--quiet]

Writes a complete parameter file (``load_params`` reads it; ``dsd fmu build --params``,
``dsd plan --params`` and ``dsd validate --params`` take it as it is) whose
``[identification]`` table holds each estimate with standard error, 95 % interval and status.
Bad input: ``dsd: error: ...`` naming file, row and column, exit code 2, no output written.
"""

from __future__ import annotations

import sys
from pathlib import Path

from dsd_fmu.io import UserError
from dsd_fmu.params import save_params

__all__ = ["register", "run"]


def register(sub) -> None:
    p = sub.add_parser(
        "identify",
        help="identify parameters from CSV logs (Kalman, inverse LS, output error)",
        description="Identify J_M, the link inertias and frictions and the motor constants of "
        "a drive from CSV logs (columns time, voltage, encoder, optional current) "
        "and a rig file saying what is known. Writes a parameter file with an "
        "[identification] table of estimates, standard errors, 95%% intervals and "
        "status (identified, fixed, weak, combination).",
    )
    p.add_argument("logs", nargs="+", metavar="LOG.csv", help="one or more logs (experiments)")
    p.add_argument("--rig", required=True, metavar="RIG.toml", help="rig file (see docs/sysid.md)")
    p.add_argument(
        "-o", "--output", required=True, metavar="identified.toml", help="parameter file to write"
    )
    p.add_argument("--report", metavar="DIR", help="write an HTML report with plots to DIR")
    p.add_argument(
        "--validate",
        action="append",
        default=[],
        metavar="LOG",
        help="held-out log: simulate the identified model on it, report fit percent (repeatable)",
    )
    p.add_argument(
        "--offset",
        action="store_true",
        help="also estimate a constant offset torque (default: the rig file's "
        "options.offset, false)",
    )
    p.add_argument(
        "--starts", type=int, default=3, help="output-error starts against local minima (default 3)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run, renders=lambda a: a.report is not None)


def run(args) -> int:
    from sysid.identification import identify
    from sysid.rig import load_rig

    def say(line):
        if not args.quiet:
            print(line, file=sys.stderr, flush=True)

    if args.starts < 1:
        raise UserError(f"--starts must be >= 1, got {args.starts}")
    out = Path(args.output)
    if out.exists() and out.is_dir():
        raise UserError(f"{out}: is a directory; -o needs a file name")
    rig = load_rig(args.rig)
    res = identify(
        args.logs,
        rig,
        offset=True if args.offset else None,
        validate_paths=args.validate,
        starts=args.starts,
        progress=say,
    )
    if args.report:
        from sysid.report import write_report

        write_report(res, args.report)
        say(f"wrote report {args.report}/index.html")
    save_params(
        res.params,
        out,
        header=f"Identified by dsd identify from {', '.join(Path(x).name for x in args.logs)}",
    )
    say(f"wrote {out}")
    if not args.quiet:
        say(_table(res.to_pandas()))
        say("stage times: " + ", ".join(f"{k} {v:.2f} s" for k, v in res.timing.items()))
    return 0


def _table(df) -> str:
    """The parameter table for the terminal: estimates in engineering notation with units."""
    from dsd_fmu.params import field_of
    from dsd_fmu.plotstyle import eng

    def unit(name):
        try:
            return field_of(name).unit
        except Exception:
            return ""

    t = df[["name", "estimate", "std_error", "status"]].copy()
    t.insert(2, "unit", [unit(n) for n in t["name"]])
    t["estimate"] = [eng(v, 5) for v in t["estimate"]]
    t["std_error"] = [eng(v, 3) for v in t["std_error"]]
    return t.to_string(index=False)
