"""``dsd validate``: closed-loop validation against the plant FMU, written as a report.

The work is :func:`controllers.validate`; this module parses the options, shows a progress bar
and writes the result (:func:`controllers.validation.write_validation`).
"""

from __future__ import annotations

import sys
from pathlib import Path

from controllers.loads import DEFAULT_LOADS, KIND_HELP, SYNTAX, parse
from dsd_fmu.io import UserError
from dsd_fmu.params import NOMINAL_PATH, load_params

from ._common import add_arguments, from_args

__all__ = ["register"]


def register(sub) -> None:
    p = sub.add_parser(
        "validate",
        help="co-simulate the controllers against the plant FMU, write a report",
        description="Plan the paper's time-optimal moves on the controller model, co-simulate "
        "backstepping, PD + feed-forward and the open-loop bang-bang against the "
        "plant FMU (1 kHz, encoder counts; each controller as the controller FMU, "
        "the open loop as its voltage table, stepped with the plant FMU by a compiled "
        "master), and write DIR/report.html, "
        "DIR/metrics.json, DIR/logs/*.csv and DIR/timing.json.",
    )
    p.add_argument(
        "--params",
        metavar="MODEL",
        default=str(NOMINAL_PATH),
        help="controller/planner model (default: the nominal set)",
    )
    p.add_argument(
        "--plant",
        metavar="PLANT",
        help="true plant parameters (default: MODEL, or the FMU's own with --fmu)",
    )
    p.add_argument("--fmu", metavar="FILE", help="plant FMU to use instead of building one")
    p.add_argument("--regime", choices=("1", "2", "both"), default="both")
    p.add_argument(
        "--monte-carlo",
        metavar="N",
        type=int,
        default=20,
        help="number of random plants (parameters U(0.8, 1.2) x plant; default 20, 0 = none)",
    )
    p.add_argument("--seed", metavar="S", type=int, default=0, help="Monte-Carlo / noise seed")
    p.add_argument(
        "--backend",
        choices=("fmu", "python"),
        default="fmu",
        help="plant back-end: the FMU (default) or the Python stepper",
    )
    p.add_argument("--no-robustness", action="store_true", help="skip the robustness runs")
    p.add_argument(
        "--load",
        metavar="SPEC",
        action="append",
        help="a link load of the robustness section, repeatable (default: "
        + ", ".join(DEFAULT_LOADS)
        + "). SPEC is "
        + SYNTAX.replace("%", "%%")
        + ". "
        + KIND_HELP.replace("%", "%%"),
    )
    p.add_argument(
        "--headroom",
        metavar="PCT",
        type=float,
        default=None,
        help="planned headroom: plan with u_max = (1 - PCT/100) u_supply instead of "
        "MODEL's experiment.u_max (the paper's 10.8 V of 12 V is 10); the "
        "report gives its cost in move time",
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    add_arguments(p)
    p.add_argument("-o", "--output", metavar="DIR", required=True, help="output directory")
    p.set_defaults(func=_validate, renders=True)


def _progress(quiet, total=None, prefix="validate"):
    if quiet:
        return None, None
    from tqdm import tqdm

    bar = tqdm(total=total, file=sys.stderr, desc=prefix, unit="run", leave=False, mininterval=0.5)

    def say(msg):
        bar.set_postfix_str(msg[:60], refresh=False)
        bar.update(1)

    return say, bar


def _validate(args) -> int:
    # here, not at import: `dsd --help` must not load scipy, numba, pandas or fmpy
    from controllers.validation import n_runs, validate, write_validation

    if args.monte_carlo < 0:
        raise UserError(f"--monte-carlo must be >= 0, got {args.monte_carlo}")
    model = load_params(args.params)
    plant = load_params(args.plant) if args.plant else None
    if args.fmu and not Path(args.fmu).is_file():
        raise UserError(f"--fmu {args.fmu}: no such file")
    if args.fmu and args.backend == "python":
        raise UserError("--fmu needs --backend fmu")
    if args.headroom is not None and not 0.0 <= args.headroom < 100.0:
        raise UserError(f"--headroom must be a percentage in [0, 100), got {args.headroom:g}")
    headroom = None if args.headroom is None else args.headroom / 100.0
    if args.load and args.no_robustness:
        raise UserError("--load adds rows to the robustness section: drop --no-robustness")
    loads = tuple(parse(s) for s in args.load) if args.load else DEFAULT_LOADS
    regimes = (1, 2) if args.regime == "both" else (int(args.regime),)
    if model.fixed_ratio and 2 in regimes:
        if args.regime == "2":
            raise UserError(f"{args.params}: a fixed-ratio drive has only regime 1")
        regimes = (1,)
    say, bar = _progress(
        args.quiet, n_runs(len(regimes), not args.no_robustness, args.monte_carlo, len(loads))
    )
    status = None if bar is None else (lambda line: bar.write(line, file=sys.stderr))
    try:
        # one campaign (a local cluster starts on its first runs) for the whole command
        with from_args(args, say=status, preload=("controllers.validation",)) as campaign:
            v = validate(
                model,
                plant,
                fmu=args.fmu,
                regimes=regimes,
                backend=args.backend,
                monte_carlo=args.monte_carlo,
                seed=args.seed,
                robustness=not args.no_robustness,
                progress=say,
                campaign=campaign,
                headroom=headroom,
                loads=loads,
            )
        write_validation(v, args.output)
    finally:
        if bar is not None:
            bar.close()
    for w in v.warnings:  # even with --quiet
        print(f"dsd validate: warning: {w}", file=sys.stderr)
    if not args.quiet:
        for rr in v.regimes:
            m = rr.metrics["backstepping"]
            print(
                f"regime {rr.regime}: backstepping final error {m.final_counts:+.3f} counts, "
                f"beta RMS {m.rms_beta_deg:.3g} deg; open loop final error "
                f"{rr.metrics['open_loop'].final_counts:+.3f} counts",
                file=sys.stderr,
            )
        for line in _robustness_lines(v):
            print(line, file=sys.stderr)
        print(f"wrote {args.output}/report.html, metrics.json, logs/", file=sys.stderr)
    return 0


def _robustness_lines(v) -> list[str]:
    """Per regime: the governed backstepping runs outside the bands, and the time the
    governor gave up per case where it acted."""
    from controllers.results import FINAL_BAND, OVERSHOOT_BAND

    c = v.comparison()
    if c.empty:
        return []
    bs = c[(c.controller == "backstepping") & (c.source == "robustness")]
    out = []
    for regime, g in bs.groupby("regime"):
        bad = g[g.within_bands < 1.0]
        out.append(
            f"regime {regime}: governed backstepping within |final| <= {FINAL_BAND:g}, "
            f"overshoot <= {OVERSHOOT_BAND:g} count, |u| <= supply in "
            f"{len(g) - len(bad)} of {len(g)} robustness cases"
            + (
                ""
                if bad.empty
                else "; outside: "
                + ", ".join(
                    f"{r.case} ({r.final_counts:+.2f} / {r.overshoot_counts:.3g} counts)"
                    for r in bad.itertuples()
                )
            )
        )
        lag = g[g.governor_lag > 0]
        if not lag.empty:
            out.append(
                f"regime {regime}: the governor gave up "
                + ", ".join(f"{1e3 * r.governor_lag:.3g} ms ({r.case})" for r in lag.itertuples())
            )
    return out
