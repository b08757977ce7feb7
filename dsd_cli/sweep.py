"""``dsd sweep identify``: identify each of many logs separately, on Dask, one table.

    dsd sweep identify LOG.csv [LOG2.csv ...] --rig RIG.toml -o DIR
                       [--starts N] [--offset] [--scheduler ADDRESS | --serial] [--quiet]

The work is :func:`sysid.sweep.sweep_identify`, one run per log on a
:class:`controllers.campaign.Campaign` (a local Dask cluster by default).
"""

from __future__ import annotations

import sys

from dsd_fmu.io import UserError

from ._common import add_arguments, from_args, progress_bar

__all__ = ["register"]


def register(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="campaigns over many inputs on Dask (identify many logs)",
        description="Campaigns of independent runs on Dask (a local cluster by "
        "default, --scheduler ADDRESS, or --serial).",
    )
    ss = p.add_subparsers(dest="sweep", metavar="SWEEP", required=True)
    q = ss.add_parser(
        "identify",
        help="identify each log separately, one table of estimates",
        description="Identify each LOG separately with RIG.toml (as dsd identify "
        "LOG --rig RIG would), one Dask run per log, and write "
        "DIR/estimates.csv, DIR/estimates_wide.csv, DIR/index.html "
        "and DIR/params/STEM.toml.",
    )
    q.add_argument("logs", nargs="+", metavar="LOG.csv", help="the logs (one run each)")
    q.add_argument("--rig", required=True, metavar="RIG.toml", help="rig file (docs/sysid.md)")
    q.add_argument("-o", "--output", required=True, metavar="DIR", help="output directory")
    q.add_argument("--starts", type=int, default=3, help="output-error starts per log (default 3)")
    q.add_argument(
        "--offset",
        action="store_true",
        help="also estimate a constant offset torque (default: the rig's option)",
    )
    q.add_argument("--quiet", action="store_true", help="no progress on stderr")
    add_arguments(q)
    q.set_defaults(func=_sweep_identify, renders=True)


def _sweep_identify(args) -> int:
    from sysid.sweep import sweep_identify, write_sweep  # here: keeps `dsd --help` light

    if args.starts < 1:
        raise UserError(f"--starts must be >= 1, got {args.starts}")
    tick, close = progress_bar(len(args.logs), "identify", args.quiet)
    say = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    try:
        with from_args(args, say=say, preload=("sysid.sweep",)) as campaign:
            res = sweep_identify(
                args.logs,
                args.rig,
                campaign=campaign,
                starts=args.starts,
                offset=True if args.offset else None,
                progress=tick,
            )
        write_sweep(res, args.output, args.rig)
    finally:
        close()
    if not args.quiet:
        print(_spread_text(res), file=sys.stderr)
        print(
            f"wrote {args.output}/index.html, estimates.csv, estimates_wide.csv, params/",
            file=sys.stderr,
        )
    return 0


def _spread_text(res) -> str:
    """The spread over the logs for the terminal (weak, combined and fixed values left out),
    numbers in engineering notation."""
    from dsd_fmu.plotstyle import eng
    from sysid.sweep import spread_table

    sp = spread_table(res)
    t = sp[["name", "n", "mean", "std", "rel_std", "min", "max", "excluded"]].copy()
    for c in ("mean", "std", "min", "max"):
        t[c] = [eng(v, 4) for v in t[c]]
    t["rel_std"] = [eng(100 * v, 2) + " %" if v == v else "-" for v in t["rel_std"]]
    t["excluded"] = [e or "-" for e in t["excluded"]]
    return t.rename(columns={"n": "logs", "rel_std": "rel. std", "excluded": "left out"}).to_string(
        index=False
    )
