"""``dsd pipeline [DATA_DIR] -o OUT``: the main job (:func:`controllers.run_pipeline`)."""

from __future__ import annotations

import sys

from controllers.confidence import CONFIDENCE, MC_PLANTS, P_WITHIN_OK

from ._common import add_arguments, check_positive, from_args

__all__ = ["register"]


def register(sub) -> None:
    p = sub.add_parser(
        "pipeline",
        help="identify from logs, build the FMU, plan, validate: one report",
        description="The main job: identify the drive from DATA_DIR/logs/*.csv with "
        "DATA_DIR/rig.toml (as dsd identify; logs named *validate* and --validate LOG are "
        "held out), build the FMU of the identified model, plan its moves, validate the "
        "controllers on the identified model through the FMU (as dsd validate): against "
        "the true rig DATA_DIR/rig_true.toml where the rig is simulated and has one, on "
        "the identified model itself where it has none (a real rig), then on N plants "
        "drawn from the identification's covariance (how the closed loop will do on this "
        "rig), and write OUT/index.html answering both and linking both reports.",
    )
    p.add_argument(
        "data",
        nargs="?",
        metavar="DATA_DIR",
        help="directory with rig.toml and logs/*.csv, and rig_true.toml for a simulated "
        "rig (default ./data, else the repository's data/)",
    )
    p.add_argument(
        "--validate",
        action="append",
        default=[],
        metavar="LOG",
        help="a held-out log: simulated with the identified model, not fitted (repeatable; "
        "beside the logs named *validate*)",
    )
    p.add_argument("-o", "--output", metavar="OUT", required=True, help="output directory")
    p.add_argument(
        "--monte-carlo",
        metavar="N",
        type=int,
        default=MC_PLANTS,
        help="plants drawn from the identified estimate and its covariance, run in every "
        f"regime (default {MC_PLANTS}: the fewest that, all ending within one count, show a "
        f"probability of {100 * P_WITHIN_OK:.0f} %% at {100 * CONFIDENCE:.0f} %% confidence; "
        "0: none)",
    )
    p.add_argument("--seed", type=int, default=0, help="Monte-Carlo / noise seed")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    add_arguments(p)
    p.set_defaults(func=_pipeline, renders=True)


def _pipeline(args) -> int:
    from controllers.pipeline import run_pipeline  # here: keeps `dsd --help` light

    check_positive(args.monte_carlo, "--monte-carlo", minimum=0)
    say = (
        None
        if args.quiet
        else (lambda line: print(f"pipeline: {line}", file=sys.stderr, flush=True))
    )
    with from_args(args, say=say, preload=("controllers.validation",)) as campaign:
        res = run_pipeline(
            args.data,
            args.output,
            monte_carlo=args.monte_carlo,
            seed=args.seed,
            campaign=campaign,
            progress=say,
            validate_logs=args.validate,
        )
    if not args.quiet:
        for rr in res.validation.regimes:
            m = rr.metrics["backstepping"]
            print(
                f"regime {rr.regime}: backstepping final error {m.final_counts:+.3f} counts",
                file=sys.stderr,
            )
    return 0
