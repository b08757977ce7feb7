"""``dsd pipeline [DATA_DIR] -o OUT``: logs -> identified model -> FMU -> plans -> validation.

The toolkit's main job, composed from the other commands run in-process through
:func:`dsd_fmu.cli.main` (so it does exactly what a user typing them would):

1. ``dsd identify LOGS --rig DATA_DIR/rig.toml -o OUT/identified.toml --report
   OUT/identification`` on every ``DATA_DIR/logs/*.csv`` (logs whose name contains
   ``validate`` are held out with ``--validate``);
2. ``dsd fmu build --params OUT/identified.toml -o OUT/identified.fmu``;
3. ``dsd plan --params OUT/identified.toml --regime 1|2 -o OUT/plans/regimeN.csv``;
4. ``dsd validate --params OUT/identified.toml --plant DATA_DIR/rig_true.toml --fmu
   OUT/identified.fmu -o OUT/validation``: the controllers run on the identified model, the
   FMU gets the true rig's parameters by name (the "real" plant); its robustness and
   Monte-Carlo runs on a local Dask cluster (``--scheduler``/``--serial`` passed on);
5. ``OUT/index.html`` linking both reports, with the identified-vs-true table and the checks.

Everything is written into a temporary directory renamed to ``OUT`` at the end: a failure at
any stage leaves no partial output.
"""
from __future__ import annotations

import html
import json
import math
import sys
import time
from pathlib import Path

from dsd_fmu.io import UserError, atomic_dir, atomic_write_text
from dsd_fmu.params import FIELDS, load_params

from .campaign import add_arguments, from_args

__all__ = ["register", "run_pipeline", "find_data_dir", "STAGES"]

STAGES = ("identify", "fmu", "plan", "validate", "index")

#: The repository's sample data (used when DATA_DIR is not given and ./data does not exist).
_REPO_DATA = Path(__file__).resolve().parents[1] / "data"


def find_data_dir(arg) -> Path:
    """DATA_DIR from the command line, else ``./data``, else the repository's ``data/``."""
    if arg is not None:
        d = Path(arg)
        if not d.is_dir():
            raise UserError(f"{d}: no such data directory")
        return d
    for d in (Path("data"), _REPO_DATA):
        if (d / "rig.toml").is_file():
            return d
    raise UserError("no data directory: give DATA_DIR (with rig.toml, rig_true.toml, logs/*.csv)")


def _inputs(data: Path):
    rig = data / "rig.toml"
    true = data / "rig_true.toml"
    logs = sorted((data / "logs").glob("*.csv")) if (data / "logs").is_dir() else []
    for f, what in ((rig, "the rig file"), (true, "the rig's true parameters")):
        if not f.is_file():
            raise UserError(f"{f}: missing ({what})")
    fit = [x for x in logs if "validate" not in x.name]
    held = [x for x in logs if "validate" in x.name]
    if not fit:
        raise UserError(f"{data / 'logs'}: no identification logs (*.csv)")
    return rig, true, fit, held


def _call(argv, stage, quiet=False):
    """Run ``dsd ARGV`` in-process; its standard output goes to stderr (discarded if quiet):
    the pipeline's own standard output stays empty."""
    import contextlib
    import io
    from dsd_fmu.cli import main
    sink = io.StringIO() if quiet else sys.stderr
    with contextlib.redirect_stdout(sink):
        rc = main([str(a) for a in argv])
    if rc != 0:
        raise UserError(f"pipeline stage '{stage}' failed (dsd {' '.join(map(str, argv[:1]))} "
                        f"exit code {rc}); nothing written")


def run_pipeline(data_dir, out, *, monte_carlo=10, seed=0, quiet=False,
                 campaign_argv=()) -> dict:
    """Run the whole chain into ``out`` (atomically); return the stage times (s).

    ``campaign_argv``: where the validation's robustness and Monte-Carlo runs execute, as
    ``dsd validate`` options (``["--scheduler", ADDRESS]``, ``["--serial"]``; default: a
    local Dask cluster started for that stage).
    """
    data = find_data_dir(data_dir)
    rig, true, fit, held = _inputs(data)
    load_params(true)                       # fail early on a bad truth file
    times = {}
    q = ["--quiet"] if quiet else []

    def say(msg):
        if not quiet:
            print(f"pipeline: {msg}", file=sys.stderr, flush=True)

    t_all = time.perf_counter()
    with atomic_dir(out) as tmp:
        tmp = Path(tmp)
        ident = tmp / "identified.toml"
        t0 = time.perf_counter()
        say(f"[1/5] identify from {len(fit)} log(s) ({', '.join(x.name for x in fit)})"
            + (f", held out: {', '.join(x.name for x in held)}" if held else ""))
        argv = ["identify", *fit, "--rig", rig, "-o", ident, "--report", tmp / "identification"]
        for h in held:
            argv += ["--validate", h]
        _call(argv + q, "identify", quiet)
        times["identify"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        say("[2/5] build the FMU from the identified model")
        fmu = tmp / "identified.fmu"
        _call(["fmu", "build", "--params", ident, "-o", fmu] + q, "fmu", quiet)
        times["fmu"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        say("[3/5] plan both regimes on the identified model")
        (tmp / "plans").mkdir()
        for regime in (1, 2):
            _call(["plan", "--params", ident, "--regime", regime, "-o",
                   tmp / "plans" / f"regime{regime}.csv", "--quiet"], "plan", quiet)
        times["plan"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        say(f"[4/5] validate against the true rig ({true.name}) through the FMU")
        _call(["validate", "--params", ident, "--plant", true, "--fmu", fmu,
               "--monte-carlo", monte_carlo, "--seed", seed, "-o", tmp / "validation",
               *campaign_argv] + q, "validate", quiet)
        times["validate"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        say("[5/5] index")
        times["total"] = time.perf_counter() - t_all
        _write_index(tmp, ident, true, times, data)
        _relocate(tmp, Path(out))
        times["index"] = time.perf_counter() - t0
    say(f"done in {time.perf_counter() - t_all:.1f} s: {out}/index.html")
    return times


def _relocate(tmp: Path, out: Path) -> None:
    """Point the paths the sub-commands recorded (inside the temporary directory that is about
    to be renamed to OUT) at OUT, in the reports and tables (not the bulky CSV logs)."""
    old, new = str(tmp), str(out)
    for f in tmp.rglob("*"):
        if f.is_file() and f.suffix in (".html", ".json", ".toml", ".txt"):
            text = f.read_text(encoding="utf-8")
            if old in text:
                f.write_text(text.replace(old, new), encoding="utf-8")


def _write_index(out: Path, ident: Path, true: Path, times: dict, data: Path) -> None:
    pi, pt = load_params(ident), load_params(true)
    rows = []
    for f in FIELDS:
        if f.section not in ("motor", "link.regime1", "link.regime2"):
            continue
        try:
            a, b = pi.get(f.path), pt.get(f.path)
        except Exception:
            continue
        if a is None or b is None:
            continue
        rel = (a - b) / b if b else math.nan
        info = pi.identification           # nested tables: identification.motor.R_M
        for part in f.path.split("."):
            info = info.get(part) if isinstance(info, dict) else None
        status = str(info.get("status", "")) if isinstance(info, dict) else ""
        rows.append(f"<tr><td>{f.path}</td><td>{a:.5g}</td><td>{b:.5g}</td>"
                    f"<td>{100 * rel:+.2f} %</td><td>{html.escape(status)}</td>"
                    f"<td>{f.unit}</td></tr>")
    met = json.loads((out / "validation" / "metrics.json").read_text())
    checks = []
    for regime, d in met["regimes"].items():
        for name, m in d["controllers"].items():
            fc = m["final_counts"]
            ok = fc is not None and abs(fc) < 1.0
            checks.append(f"<tr><td>{regime}</td><td>{name}</td><td>{fc:+.3f}</td>"
                          f"<td class='{'ok' if ok else 'bad'}'>{'yes' if ok else 'no'}</td>"
                          f"<td>{m['rms_phi']:.4g}</td><td>{m['rms_beta_deg']:.4g}</td>"
                          f"<td>{m['t_saturated']:.3g}</td></tr>")
    ident_index = "identification/index.html"
    t = "".join(f"<li>{k}: {v:.2f} s</li>" for k, v in times.items())
    page = f"""<!DOCTYPE html><html><head><meta charset="utf-8">
<title>Dual Smart Drive pipeline</title><style>
body{{font-family:sans-serif;max-width:1000px;margin:1em auto;padding:0 1em}}
table{{border-collapse:collapse;font-size:0.9em}} td,th{{border:1px solid #ddd;padding:2px 8px}}
.ok{{color:#070}} .bad{{color:#a00}}</style></head><body>
<h1>Dual Smart Drive: identification and closed-loop validation</h1>
<p>Data: <code>{html.escape(str(data))}</code>. Identified model:
<a href="identified.toml">identified.toml</a>, its FMU: <a href="identified.fmu">identified.fmu</a>,
plans: <a href="plans/regime1.csv">regime 1</a>, <a href="plans/regime2.csv">regime 2</a>.</p>
<ul><li><a href="{ident_index}">Identification report</a></li>
<li><a href="validation/report.html">Validation report</a> (controllers on the identified model,
the FMU with the true rig's parameters, <a href="validation/metrics.json">metrics.json</a>)</li></ul>
<h2>Identified against true parameters</h2>
<table><tr><th>parameter</th><th>identified</th><th>true</th><th>error</th><th>status</th>
<th>unit</th></tr>{''.join(rows)}</table>
<h2>Closed loop on the identified model against the true rig</h2>
<table><tr><th>regime</th><th>controller</th><th>final error (counts)</th><th>within one count</th>
<th>RMS phi err (rad)</th><th>RMS beta err (deg)</th><th>time saturated (s)</th></tr>
{''.join(checks)}</table>
<h2>Stage times</h2><ul>{t}</ul>
</body></html>"""
    atomic_write_text(out / "index.html", page)


# ---- command line ---------------------------------------------------------------------------
def register(sub) -> None:
    p = sub.add_parser(
        "pipeline", help="identify from logs, build the FMU, plan, validate: one report",
        description="The main job: identify the drive from DATA_DIR/logs/*.csv with "
                    "DATA_DIR/rig.toml (dsd identify), build the FMU of the identified model, "
                    "plan both regimes, validate the controllers on the identified model "
                    "against the true rig DATA_DIR/rig_true.toml through the FMU (dsd "
                    "validate), and write OUT/index.html linking both reports.")
    p.add_argument("data", nargs="?", metavar="DATA_DIR",
                   help="directory with rig.toml, rig_true.toml and logs/*.csv (default ./data, "
                        "else the repository's data/)")
    p.add_argument("-o", "--output", metavar="OUT", required=True, help="output directory")
    p.add_argument("--monte-carlo", metavar="N", type=int, default=10,
                   help="Monte-Carlo plants per regime in the validation (default 10: keeps "
                        "the whole pipeline under a minute on 2 cores)")
    p.add_argument("--seed", type=int, default=0, help="Monte-Carlo / noise seed")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    add_arguments(p)
    p.set_defaults(func=_pipeline)


def _pipeline(args) -> int:
    if args.monte_carlo < 0:
        raise UserError(f"--monte-carlo must be >= 0, got {args.monte_carlo}")
    from_args(args)                         # reject contradicting options before any work
    camp = ["--workers", args.workers]
    if args.serial:
        camp.append("--serial")
    if args.scheduler:
        camp += ["--scheduler", args.scheduler]
    run_pipeline(args.data, args.output, monte_carlo=args.monte_carlo, seed=args.seed,
                 quiet=args.quiet, campaign_argv=camp)
    return 0
