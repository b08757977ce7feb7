"""Subcommand ``dsd plan``: the time-optimal reference of a rest-to-rest move.

Examples
--------
>>> from dsd_cli.main import main
>>> main(["plan", "--regime", "2", "--quiet"])   # doctest: +ELLIPSIS
regime 2: sequence [-10.8, 10.8] V, switch 0.507994 s, end 0.518932 s, ...
0
"""

from __future__ import annotations

import json
import math
import sys

from dsd_fmu.io import UserError, atomic_path
from dsd_fmu.params import NOMINAL_PATH, load_params

__all__ = ["register"]

_JSON_KEYS = (
    "regime",
    "regimes",
    "u_max",
    "u_supply",
    "headroom",
    "sequence",
    "t_switch",
    "t_final",
    "phi0",
    "phi_target",
    "phi_final",
    "switch_state",
    "direction",
    "t_optimal",
    "slowdown",
)


def register(sub) -> None:
    p = sub.add_parser(
        "plan",
        help="time-optimal bang-bang reference of a rest-to-rest move",
        description="Plan the time-optimal rest-to-rest move of the drive (bang-bang with one "
        "switch, switch time by shooting with event location). Defaults: the "
        "paper's experiment, from rest at the extreme position to the far extreme "
        "through --regime, u_max from the parameter file.",
    )
    p.add_argument("--params", default=str(NOMINAL_PATH), help="parameter file (default nominal)")
    p.add_argument(
        "--regime",
        type=int,
        choices=(1, 2),
        default=1,
        help="regime the move goes through (default 1: forward through Gamma_1; "
        "2: backwards through Gamma_2)",
    )
    p.add_argument(
        "--from",
        dest="phi0",
        type=float,
        default=None,
        metavar="PHI0",
        help="start rotor angle, rad, at rest (default experiment.phi0)",
    )
    p.add_argument(
        "--to",
        dest="phi1",
        type=float,
        default=None,
        metavar="PHI1",
        help="target rotor angle, rad (default: the far extreme position)",
    )
    p.add_argument(
        "--cross",
        action="store_true",
        help="allow the move to cross extreme positions (--regime is then ignored; needs --to)",
    )
    p.add_argument(
        "--u-max",
        type=float,
        default=None,
        metavar="V",
        help="voltage bound, V (default experiment.u_max; at most experiment.u_supply)",
    )
    p.add_argument(
        "--headroom",
        type=float,
        default=None,
        metavar="PCT",
        help="planned headroom instead of --u-max: the percentage of "
        "experiment.u_supply left to the feedback (u_max = (1 - PCT/100) "
        "u_supply; the paper's 10.8 V of 12 V is 10). The move time it costs "
        "against u_max = u_supply is printed",
    )
    p.add_argument(
        "--dt-out",
        type=float,
        default=1e-4,
        metavar="S",
        help="time step of the trajectory table, s (default 1e-4)",
    )
    p.add_argument(
        "-o",
        "--output",
        metavar="CSV",
        help="write the trajectory (time, phi_d, omega_d, domega_d, u_d, beta_d, "
        "beta_dot_d) to CSV, with its description in CSV.json; '-' writes the "
        "CSV to standard output",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object describing the plan on standard output",
    )
    p.add_argument("--plot", metavar="PNG", help="save the phase-plane figure (PNG)")
    p.add_argument(
        "--feedback",
        action="store_true",
        help="also run the eq. (10) state-feedback law on the switching curve, "
        "sampled at experiment.sample_rate, and report when it arrives",
    )
    p.add_argument(
        "--on-grid",
        action="store_true",
        help="slow the move uniformly to end on the sample grid of experiment.sample_rate, "
        "as the moves dsd validate and the pipeline run (a sampled controller cannot stop "
        "between two samples); default: the continuous optimum",
    )
    p.add_argument("--quiet", action="store_true", help="no messages on standard error")
    p.set_defaults(func=_plan)


def _plan(args) -> int:
    from controllers.planner import PlanningError, headroom_warning, plan, plan_move

    params = load_params(args.params)
    for name in ("phi0", "phi1", "u_max", "dt_out", "headroom"):
        v = getattr(args, name)
        if v is not None and not math.isfinite(v):
            opt = {
                "phi0": "--from",
                "phi1": "--to",
                "u_max": "--u-max",
                "dt_out": "--dt-out",
                "headroom": "--headroom",
            }[name]
            raise UserError(f"{opt} must be a finite number, got {v}")
    if args.headroom is not None and args.u_max is not None:
        raise UserError("--u-max and --headroom both set the voltage bound: choose one")
    if args.headroom is not None and not 0.0 <= args.headroom < 100.0:
        raise UserError(f"--headroom must be a percentage in [0, 100), got {args.headroom:g}")
    headroom = None if args.headroom is None else args.headroom / 100.0
    if args.output == "-" and args.json:
        raise UserError("-o - and --json both write to standard output: choose one")
    if args.plot and not args.plot.lower().endswith(".png"):
        raise UserError(f"--plot {args.plot}: the figure is written as PNG; use a .png name")
    try:
        if args.cross:
            if args.phi1 is None:
                raise UserError("--cross needs --to PHI1")
            phi0 = params.phi0 if args.phi0 is None else args.phi0
            tr = plan_move(
                params, phi0, args.phi1, args.u_max, dt_out=args.dt_out, headroom=headroom,
                on_grid=args.on_grid,
            )  # fmt: skip
        else:
            tr = plan(
                params,
                regime=args.regime,
                phi0=args.phi0,
                phi1=args.phi1,
                u_max=args.u_max,
                dt_out=args.dt_out,
                headroom=headroom,
                on_grid=args.on_grid,
            )
    except PlanningError as e:
        raise UserError(f"{args.params}: cannot plan this move: {e}") from None
    m = tr.meta
    cost = _cost_of_headroom(params, m, args.dt_out, args.on_grid)
    warning = headroom_warning(params, tr)
    if warning:  # on standard error, even with --quiet: the plan leaves the feedback nothing
        print(f"dsd plan: warning: {warning}", file=sys.stderr)
    fb = None
    if args.feedback:
        from controllers.switching import BangBangLaw, simulate_feedback, switching_curve

        lo, hi = sorted((m["phi0"], m["phi_target"]))
        pad = 0.1 * (hi - lo) + 1.0
        curve = switching_curve(params, m["phi_target"], m["u_max"], phi_range=(lo - pad, hi + pad))
        r = simulate_feedback(params, BangBangLaw(curve), phi0=m["phi0"])
        fb = {
            "sample_rate": params.experiment.sample_rate,
            "t_arrival": r.t_arrival,
            "late": r.t_arrival - m["t_final"],
            "phi_arrival": r.phi_arrival,
            "miss": r.miss,
            "n_switches": r.n_switches,
        }
    fig = None
    if args.plot:
        from controllers.phase_plot import phase_plane_figure

        fig = phase_plane_figure(params, trajectory=tr)
    # every result computed: now write the outputs (each atomically)
    to_stdout = args.output == "-"
    if to_stdout:
        tr.to_pandas().to_csv(sys.stdout, index=False, float_format="%.12g")
    elif args.output:
        tr.save(args.output)
        _say(args, f"wrote {args.output}: {len(tr.t)} rows, t = 0 .. {tr.t_final:.6f} s")
    if fig is not None:
        with atomic_path(args.plot) as tmp:
            fig.savefig(tmp, format="png", dpi=120)
        _say(args, f"wrote {args.plot}")
    if args.json:
        print(json.dumps(_json_summary(m, cost, fb, warning)))
    else:
        # the CSV owns standard output with -o -: the summary goes to standard error then
        _text_summary((lambda msg: _say(args, msg)) if to_stdout else print, params, tr, cost, fb)
    return 0


def _json_summary(m, cost, fb, warning) -> dict:
    """The plan's description for ``--json``."""
    out = {k: m[k] for k in _JSON_KEYS if k in m}
    if cost is not None:
        out["t_final_no_headroom"] = cost
        out["headroom_cost"] = m["t_final"] - cost
    if fb is not None:
        out["feedback"] = fb
    if warning:
        out["warning"] = warning
    return out


def _text_summary(say, params, tr, cost, fb) -> None:
    """The plan's description in lines, through ``say``."""
    m = tr.meta
    say(
        f"regime {m['regime']}: sequence {m['sequence']} V, switch {m['t_switch']:.6f} s, "
        f"end {m['t_final']:.6f} s, phi {m['phi0']:.6f} -> {m['phi_final']:.6f} rad"
    )
    if "slowdown" in m:
        say(
            f"on the {params.experiment.sample_rate:g} Hz sample grid: slowed by "
            f"{1e6 * (m['t_final'] - m['t_optimal'] - tr.t[0]):.1f} us "
            f"(x{m['slowdown']:.6f}) from the optimum"
        )
    if cost is not None:
        say(
            f"headroom {100 * m['headroom']:.1f} % (u_max {m['u_max']:g} V of the "
            f"{m['u_supply']:g} V supply): costs {1e3 * (m['t_final'] - cost):.3f} ms "
            f"({100 * (m['t_final'] / cost - 1):+.2f} %) against u_max = u_supply "
            f"(end {cost:.6f} s)"
        )
    if fb is not None:
        say(
            f"eq. (10) feedback at {fb['sample_rate']:g} Hz: arrives {fb['t_arrival']:.6f} s "
            f"({1e3 * fb['late']:+.3f} ms), {fb['miss']:+.4g} rad from the target, "
            f"{fb['n_switches']} switch(es)"
        )


def _cost_of_headroom(params, m, dt_out, on_grid):
    """End time of the same move planned at ``u_max = u_supply``, on the grid if the plan is
    (None if it cannot be planned)."""
    from controllers.planner import PlanningError, plan_move

    if m["headroom"] == 0.0:
        return m["t_final"]
    try:
        return plan_move(
            params, m["phi0"], m["phi_target"], params.experiment.u_supply, dt_out=dt_out,
            on_grid=on_grid,
        ).t_final  # fmt: skip
    except PlanningError:
        return None


def _say(args, msg):
    if not args.quiet:
        print(msg, file=sys.stderr)
