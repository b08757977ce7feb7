"""Subcommands of the plant: ``dsd params show|check`` and ``dsd simulate``."""

from __future__ import annotations

import math
import sys

import numpy as np

from dsd_fmu.io import UserError, atomic_path
from dsd_fmu.params import FIELDS, NOMINAL_PATH, load_params
from dsd_fmu.plotstyle import eng

__all__ = ["register", "read_voltage_profile", "parse_steps"]


def register(sub) -> None:
    p = sub.add_parser(
        "params",
        help="show or check a parameter file",
        description="Show or check a Dual Smart Drive parameter file (TOML).",
    )
    psub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    s = psub.add_parser("show", help="print every parameter with its unit and derived values")
    s.add_argument(
        "file",
        nargs="?",
        default=str(NOMINAL_PATH),
        help="parameter file (default: the shipped nominal set)",
    )
    s.set_defaults(func=_show)
    c = psub.add_parser("check", help="validate a parameter file; exit 0 if valid, 2 if not")
    c.add_argument("file", help="parameter file")
    c.set_defaults(func=_check)

    m = sub.add_parser(
        "simulate",
        help="simulate the plant for a voltage profile, write a CSV",
        description="Simulate the drive for a voltage profile and write time, phi, omega, "
        "alpha, beta, beta_dot, regime, current, voltage, M_ext, encoder to CSV. "
        "Without --input or --steps, the paper's bang-bang of eq. (23) for "
        "--paper-regime (default 1).",
    )
    m.add_argument("--params", default=str(NOMINAL_PATH), help="parameter file (default nominal)")
    src = m.add_mutually_exclusive_group()
    src.add_argument(
        "--input",
        metavar="CSV",
        help="CSV with columns time (s), voltage (V) and optionally M_ext (N m); "
        "each value is held until the next time",
    )
    src.add_argument(
        "--steps", metavar="T:V,...", help='piecewise-constant voltage, e.g. "0:10.8,1.165:-10.8"'
    )
    src.add_argument(
        "--paper-regime",
        type=int,
        choices=(1, 2),
        default=None,
        help="the paper's eq. (23) bang-bang for this regime (default 1)",
    )
    m.add_argument("--t-end", type=float, help="end time in s (default: end of the profile)")
    m.add_argument(
        "--dt",
        type=float,
        default=None,
        help="output step in s (default 1/sample_rate of the parameter file)",
    )
    m.add_argument("--phi0", type=float, default=None, help="initial rotor angle, rad")
    m.add_argument("--omega0", type=float, default=0.0, help="initial rotor speed, rad/s")
    m.add_argument("--m-ext", type=float, default=0.0, help="constant link torque, N m")
    m.add_argument(
        "--method",
        choices=("rk4", "reference"),
        default="rk4",
        help="rk4: compiled fixed step (fast); reference: solve_ivp with events",
    )
    m.add_argument("-o", "--output", default="-", help="output CSV (default: standard output)")
    m.set_defaults(func=_simulate)


def _show(args) -> int:
    p = load_params(args.file)
    print(f"# {args.file}")
    for f in FIELDS:
        try:
            v = p.get(f.path)
        except Exception:
            continue
        if v is None:
            continue
        txt = eng(v, 6) if isinstance(v, float) else str(v)
        print(f"{f.path:24s} {txt:>12}  {f.unit:10s} {f.description}")
    print("# derived")
    print(f"{'phi0':24s} {p.phi0:12.6g}  {'rad':10s} start rotor angle")
    if not p.fixed_ratio:
        lam = p.geometry.lam
        print(
            f"{'alpha*':24s} {p.alpha_extreme:12.6g}  {'rad':10s} extreme crank angle acos(-1/lam)"
        )
        print(f"{'beta_0':24s} {math.asin(1 / lam):12.6g}  {'rad':10s} largest link angle")
        print(f"{'K_D min regime 1':24s} {1 + lam:12.6g}  {'1':10s} 1 + lam")
        print(f"{'|K_D| min regime 2':24s} {lam - 1:12.6g}  {'1':10s} lam - 1")
    print(
        f"{'counts/rev':24s} {p.encoder.counts_per_rev:12d}  {'1':10s} encoder counts per "
        "motor revolution"
    )
    return 0


def _rig_sections(path) -> list[str]:
    """The sections of ``path`` that only a rig file has (``[fixed]``, ``[options]``), or a
    file without ``[motor]``; [] when it reads as a parameter file or not as TOML at all."""
    import tomllib

    try:
        with open(path, "rb") as f:
            d = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError):
        return []  # load_params says what is wrong with it
    rig = [f"[{k}]" for k in ("fixed", "options") if k in d]
    if not rig and "motor" not in d and "geometry" in d:
        rig = ["no [motor]"]
    return rig


def _check(args) -> int:
    rig = _rig_sections(args.file)
    if rig:
        from sysid.rig import load_rig

        load_rig(args.file)
        print(
            f"{args.file}: ok, a rig file ({', '.join(rig)}): what is known about a rig, "
            "for dsd identify --rig and dsd sweep identify --rig (dsd identify writes the "
            "parameter file)"
        )
        return 0
    load_params(args.file)
    print(f"{args.file}: ok")
    return 0


def _warn_supply(p, t, u, where: str) -> None:
    """Say so on stderr when the profile asks for more than the drive's supply."""
    peak = float(np.max(np.abs(u(t)))) if len(t) else 0.0
    us = p.experiment.u_supply
    if peak > us:
        print(
            f"dsd: warning: {where} asks for up to {peak:g} V, above the drive's supply "
            f"experiment.u_supply = {us:g} V; simulating it as given (a real drive would "
            "saturate)",
            file=sys.stderr,
        )


def parse_steps(text: str):
    """``"0:10.8,1.165:-10.8"`` -> [(0.0, 10.8), (1.165, -10.8)], validated."""
    steps = []
    for i, item in enumerate(text.split(",")):
        try:
            ts, vs = item.split(":")
            steps.append((float(ts), float(vs)))
        except ValueError:
            raise UserError(f"--steps item {i + 1} '{item}': expected TIME:VOLTAGE") from None
    if not all(math.isfinite(a) and math.isfinite(b) for a, b in steps):
        raise UserError("--steps: times and voltages must be finite")
    if any(b[0] <= a[0] for a, b in zip(steps, steps[1:])):
        raise UserError("--steps: times must be strictly increasing")
    return steps


def read_voltage_profile(path: str):
    """Read a CSV voltage profile (time, voltage[, M_ext]), naming file/row/column on errors."""
    import pandas as pd  # here, not at import: keeps `dsd --help` fast

    try:
        df = pd.read_csv(path)
    except FileNotFoundError:
        raise UserError(f"{path}: no such file") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: not a readable CSV: {e}") from None
    df.columns = [str(c).strip() for c in df.columns]
    for col in ("time", "voltage"):
        if col not in df.columns:
            raise UserError(f"{path}: missing column '{col}' (have: {', '.join(df.columns)})")
    cols = ["time", "voltage"] + (["M_ext"] if "M_ext" in df.columns else [])
    for col in cols:
        vals = pd.to_numeric(df[col], errors="coerce")
        bad = np.flatnonzero(~np.isfinite(vals.to_numpy(dtype=float)))
        if bad.size:
            r = bad[0]
            raise UserError(
                f"{path}: row {r + 2}, column '{col}': expected a finite number, "
                f"got {df[col].iloc[r]!r}"
            )
        df[col] = vals.astype(float)
    if len(df) < 1:
        raise UserError(f"{path}: no data rows")
    dt = np.diff(df["time"].to_numpy())
    if np.any(dt <= 0):
        r = int(np.flatnonzero(dt <= 0)[0]) + 1
        raise UserError(f"{path}: row {r + 2}, column 'time': times must be strictly increasing")
    return df[cols]


def _simulate(args) -> int:
    from dsd_fmu.simulate import paper_bang_bang, simulate, step_profile

    p = load_params(args.params)
    dt = args.dt if args.dt is not None else 1.0 / p.experiment.sample_rate
    if not (math.isfinite(dt) and dt > 0):
        raise UserError(f"--dt must be a positive number of seconds, got {args.dt}")
    m_ext = args.m_ext
    if args.input:
        df = read_voltage_profile(args.input)
        u = step_profile(list(zip(df["time"], df["voltage"])))
        if "M_ext" in df:
            m_ext = step_profile(list(zip(df["time"], df["M_ext"])))
        t0, t_end = float(df["time"].iloc[0]), float(df["time"].iloc[-1])
    elif args.steps:
        steps = parse_steps(args.steps)
        u = step_profile(steps)
        t0, t_end = steps[0][0], steps[-1][0]
    else:
        u, t_end = paper_bang_bang(args.paper_regime or 1)
        t0 = 0.0
    if args.t_end is not None:
        t_end = args.t_end
    if not (math.isfinite(t_end) and t_end > t0):
        raise UserError(
            f"--t-end must be after the profile's start {t0} s (got {t_end}); "
            "give --t-end for a single step"
        )
    n = int(round((t_end - t0) / dt))
    t = t0 + dt * np.arange(n + 1)
    _warn_supply(
        p, t, u, "--input" if args.input else "--steps" if args.steps else "the paper's profile"
    )
    r = simulate(p, t, u, m_ext, phi0=args.phi0, omega0=args.omega0, method=args.method)
    df = r.to_pandas()
    df["encoder"] = r.encoder
    if args.output == "-":
        df.to_csv(sys.stdout, index=False, float_format="%.10g")
    else:
        with atomic_path(args.output) as tmp:
            df.to_csv(tmp, index=False, float_format="%.10g")
        print(
            f"wrote {args.output}: {len(df)} rows, t = {t0:g} .. {t[-1]:g} s, "
            f"phi_end = {r.phi[-1]:.6g} rad, omega_end = {r.omega[-1]:.6g} rad/s",
            file=sys.stderr,
        )
    return 0
