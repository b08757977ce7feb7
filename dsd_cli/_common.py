"""What the command modules share: the campaign options and the progress bar."""

from __future__ import annotations

import sys

from controllers.campaign import LOCAL_WORKERS, SERIAL_NAMES, Campaign
from dsd_fmu.io import UserError

__all__ = ["add_arguments", "from_args", "progress_bar", "check_positive"]


def add_arguments(p) -> None:
    """``--scheduler ADDRESS``, ``--serial`` and ``--workers N`` of a campaign command."""
    g = p.add_argument_group("where the runs execute (Dask)")
    g.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="address of a Dask distributed scheduler (tcp://host:8786); default: "
        "a local cluster started for this command; 'none' = --serial",
    )
    g.add_argument(
        "--serial",
        action="store_true",
        help="run everything in this process without Dask (debugging, reference)",
    )
    g.add_argument(
        "--workers",
        metavar="N",
        type=int,
        default=None,
        help=f"worker processes of the local cluster (default {LOCAL_WORKERS}; given, the "
        "cluster is used even where serial would be faster)",
    )


def from_args(args, say=None, preload=()) -> Campaign:
    """The :class:`Campaign` of parsed :func:`add_arguments` options."""
    if args.serial and args.scheduler and args.scheduler.lower() not in SERIAL_NAMES:
        raise UserError("--serial and --scheduler exclude each other")
    return Campaign(
        args.scheduler,
        serial=args.serial,
        n_workers=LOCAL_WORKERS if args.workers is None else args.workers,
        say=say,
        preload=preload,
        auto=args.workers is None,
    )


def progress_bar(total, desc, quiet):
    """``(tick, close)``: a tqdm bar on stderr ticked with a label per run (no-ops if quiet)."""
    if quiet:
        return None, (lambda: None)
    from tqdm import tqdm

    bar = tqdm(total=total, file=sys.stderr, desc=desc, unit="run", leave=False, mininterval=0.5)

    def tick(label):
        bar.set_postfix_str(str(label)[:60], refresh=False)
        bar.update(1)

    return tick, bar.close


def check_positive(value, option, minimum=1):
    """Reject ``option`` values below ``minimum`` with an error naming the option."""
    if value < minimum:
        raise UserError(f"{option} must be >= {minimum}, got {value}")
