"""The toolkit's main job as a library call: logs -> identified model -> FMU -> plans ->
closed-loop validation -> one index page.

:func:`run_pipeline` composes the library functions themselves (no command line in between):

1. :func:`sysid.identify` on every ``DATA_DIR/logs/*.csv`` with ``DATA_DIR/rig.toml`` (logs
   whose name contains ``validate`` are held out and simulated whole);
2. :func:`dsd_fmu.build_fmu` of the identified model (kept in the cache directory by content:
   :func:`controllers.compiled_loop.plant_fmu`);
3. :func:`controllers.plan` of each regime on the identified model, once;
4. :func:`controllers.validate` of those plans: the controllers use the identified model, the
   FMU gets the true rig's parameters by name (``DATA_DIR/rig_true.toml``, the "real" plant);
5. ``OUT/index.html`` linking both reports, with the identified-vs-true table and the checks.

Everything is written into a temporary directory renamed to ``OUT`` at the end: a failure at
any stage leaves no partial output.  Links and labels inside the pages are relative to ``OUT``
or name the data files as given, so nothing has to be rewritten after the rename.
"""

from __future__ import annotations

import html
import json
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from dsd_fmu.io import UserError, atomic_dir, atomic_write_text
from dsd_fmu.params import FIELDS, DriveParams, load_params, save_params
from sysid import Identification, identify, load_rig
from sysid.report import write_report as write_identification_report

from .compiled_loop import plant_fmu
from .confidence import MC_PLANTS
from .planner import PlanningError, plan_moves
from .trajectory import Trajectory
from .validation import MonteCarloPlants, ValidationResult, validate, write_validation

__all__ = [
    "run_pipeline",
    "PipelineResult",
    "PipelineInputs",
    "find_data_dir",
    "find_inputs",
    "STAGES",
]

STAGES = ("identify", "fmu", "plan", "validate", "index")

#: The repository's sample data (used when DATA_DIR is not given and ./data does not exist).
_REPO_DATA = Path(__file__).resolve().parents[1] / "data"


@dataclass
class PipelineInputs:
    """What the pipeline reads from a data directory."""

    data: Path
    rig: Path
    truth: Path | None  # rig_true.toml of a simulated rig; a real rig has none
    fit: list[Path]
    held_out: list[Path]


@dataclass
class PipelineResult:
    """What :func:`run_pipeline` found and where it wrote it (paths inside ``out``)."""

    identification: Identification
    fmu: Path
    plans: dict[int, Trajectory]
    validation: ValidationResult
    times: dict[str, float]
    out: Path
    inputs: PipelineInputs = field(repr=False, default=None)

    @property
    def params(self) -> DriveParams:
        """The identified parameter set."""
        return self.identification.params


def find_data_dir(arg=None) -> Path:
    """DATA_DIR as given, else ``./data``, else the repository's ``data/``."""
    if arg is not None:
        d = Path(arg)
        if not d.is_dir():
            raise UserError(f"{d}: no such data directory")
        return d
    for d in (Path("data"), _REPO_DATA):
        if (d / "rig.toml").is_file():
            return d
    raise UserError("no data directory: give DATA_DIR (with rig.toml, rig_true.toml, logs/*.csv)")


def find_inputs(data_dir=None, validate=()) -> PipelineInputs:
    """The rig file, the logs and, for a simulated rig, the truth file of a data directory
    (errors name the file).  Logs named ``*validate*`` and those of ``validate`` (paths) are
    held out: simulated with the identified model, never fitted."""
    data = find_data_dir(data_dir)
    rig, truth = data / "rig.toml", data / "rig_true.toml"
    if not rig.is_file():
        raise UserError(f"{rig}: missing (the rig file: what is known about the rig)")
    logs = sorted((data / "logs").glob("*.csv")) if (data / "logs").is_dir() else []
    extra = [Path(v) for v in validate]
    for v in extra:
        if not v.is_file():
            raise UserError(f"--validate {v}: no such log file")
    held = [x for x in logs if "validate" in x.name] + extra
    fit = [
        x
        for x in logs
        if "validate" not in x.name and x.resolve() not in {v.resolve() for v in extra}
    ]
    if not fit:
        raise UserError(f"{data / 'logs'}: no identification logs (*.csv)")
    return PipelineInputs(data, rig, truth if truth.is_file() else None, fit, held)


class _Stages:
    """Times each stage and says ``[k/n] what`` as it starts."""

    def __init__(self, say):
        self.say, self.times, self._t0 = say, {}, time.perf_counter()

    def __call__(self, name, message):
        k = STAGES.index(name) + 1
        self.say(f"[{k}/{len(STAGES)}] {message}")
        self.times[name] = -time.perf_counter()
        return self

    def done(self, name):
        self.times[name] += time.perf_counter()

    def finished(self) -> dict[str, float]:
        """The stages done so far and the total until now (s)."""
        done = {k: v for k, v in self.times.items() if v >= 0}
        return {**done, "total": time.perf_counter() - self._t0}

    def total(self) -> dict[str, float]:
        self.times["total"] = time.perf_counter() - self._t0
        return self.times


def run_pipeline(
    data_dir,
    out,
    *,
    monte_carlo: int = MC_PLANTS,
    seed: int = 0,
    campaign=None,
    progress=None,
    starts: int = 3,
    validate_logs=(),
) -> PipelineResult:
    """Run the whole chain into the directory ``out`` (all or nothing).

    Parameters
    ----------
    data_dir : directory with ``rig.toml`` and ``logs/*.csv``, and ``rig_true.toml`` where the
        rig is simulated (None: ``./data``, else the repository's sample data).  Without a
        truth file the closed loop runs on the identified model's FMU.
    out : output directory (must not exist, or is replaced only when everything succeeded).
    monte_carlo : Monte-Carlo plants per regime in the validation (default
        :data:`controllers.confidence.MC_PLANTS`, 59: the fewest that can show the index's 95 %).
    campaign : where the validation's robustness and Monte-Carlo runs execute (a
        :class:`controllers.campaign.Campaign`; default: serial in this process).
    progress : callable ``progress(line)`` for stage lines and per-run progress, or None.
    validate_logs : more held-out logs (paths), beside those named ``*validate*``.

    Returns
    -------
    PipelineResult
    """
    if monte_carlo < 0:
        raise UserError(f"monte_carlo must be >= 0, got {monte_carlo}")
    say = progress or (lambda line: None)
    inp = find_inputs(data_dir, validate_logs)
    rig = load_rig(inp.rig)
    truth = load_params(inp.truth) if inp.truth else None  # fail early on a bad truth file
    out = Path(out)
    stage = _Stages(say)
    with atomic_dir(out) as tmp:
        tmp = Path(tmp)
        stage(
            "identify",
            f"identify from {len(inp.fit)} log(s) "
            f"({', '.join(x.name for x in inp.fit)})"
            + (f", held out: {', '.join(x.name for x in inp.held_out)}" if inp.held_out else ""),
        )
        ident = identify(inp.fit, rig, validate_paths=inp.held_out, starts=starts)
        model = ident.params
        save_params(
            model,
            tmp / "identified.toml",
            header="Identified by dsd pipeline from " + ", ".join(x.name for x in inp.fit),
        )
        write_identification_report(ident, tmp / "identification")
        mc = _draws(ident, monte_carlo, seed, tmp, say)
        stage.done("identify")

        stage("fmu", "build the FMU of the identified model")
        shutil.copyfile(plant_fmu(model), tmp / "identified.fmu")  # built once per model
        stage.done("fmu")

        regimes = (1,) if model.fixed_ratio else (1, 2)
        stage(
            "plan",
            f"plan regime{'s' if len(regimes) > 1 else ''} "
            f"{', '.join(map(str, regimes))} on the identified model",
        )
        plans, unplanned = plan_moves(model, regimes)
        for r, why in unplanned.items():
            say(f"warning: regime {r} is not validated: it cannot be planned: {why}")
        if not plans:
            raise PlanningError(
                f"no regime can be planned on the identified model ({inp.rig}): "
                + "; ".join(f"regime {r}: {why}" for r, why in unplanned.items())
            )
        (tmp / "plans").mkdir()
        for r, traj in plans.items():
            traj.save(tmp / "plans" / f"regime{r}.csv")
        stage.done("plan")

        against = (
            f"the true rig ({inp.truth.name})"
            if inp.truth
            else "the identified model (no truth file)"
        )
        stage("validate", f"validate against {against} through the FMU")
        val = validate(
            model,
            truth,
            fmu=tmp / "identified.fmu",
            trajectories=plans,
            regimes=tuple(plans),
            monte_carlo=mc if mc is not None else 0,
            seed=seed,
            campaign=campaign,
            model_label="identified.toml",
            plant_label=(
                f"identified.fmu with the parameters of {inp.truth.name} (set by name)"
                if inp.truth
                else "identified.fmu (the identified model itself)"
            ),
        )
        val.warnings += [
            f"regime {r} is not validated: it cannot be planned: {why}"
            for r, why in unplanned.items()
        ]
        val.unplanned.update(unplanned)
        for w in val.warnings:
            say(f"warning: {w}")
        write_validation(val, tmp / "validation")
        stage.done("validate")

        stage("index", "index")
        # the page shows the stages before it and the total so far (its own time is tiny)
        write_index(tmp / "index.html", model, truth, val, stage.finished(), inp, ident)
        stage.done("index")
        times = stage.total()
        (tmp / "timing.json").write_text(json.dumps(times, indent=2))  # the index's time too
    say(f"done in {times['total']:.1f} s: {out}/index.html")
    return PipelineResult(ident, out / "identified.fmu", plans, val, times, out, inp)


def _draws(ident: Identification, n: int, seed: int, out: Path, say) -> MonteCarloPlants | None:
    """``n`` plants drawn from the identification's covariance
    (:func:`sysid.uncertainty.draw_plants`), written to ``out/monte_carlo_plants.csv``; None
    for ``n = 0``."""
    if n == 0:
        say("--monte-carlo 0: no Monte-Carlo plants drawn (the closed loop runs nominal only)")
        return None
    d = ident.draw_plants(n, rng=[seed, 7])
    d.to_pandas().to_csv(out / "monte_carlo_plants.csv", index_label="sample", float_format="%.10g")
    weak = f", weak values clipped at 0 in {sum(d.clipped.values())}" if d.clipped else ""
    label = {"inverse": "inverse LS", "output_error": "output-error", "didim": "DIDIM"}
    about = (
        f"{n} plants drawn from the {label.get(d.method, d.method)} estimate and its "
        "covariance (correlated draws in the identified parameters, the electrical fit's too; "
        f"fixed values held, combinations kept; {d.rejected} draws with a negative "
        f"identified value rejected{weak})"
    )
    say(f"drew {about}")
    return MonteCarloPlants(d.plants, about=about[0].upper() + about[1:])


def _status(p: DriveParams, path: str) -> str:
    info = p.identification  # nested tables: identification.motor.R_M
    for part in path.split("."):
        info = info.get(part) if isinstance(info, dict) else None
    return str(info.get("status", "")) if isinstance(info, dict) else ""


def _param_table(pi: DriveParams, pt: DriveParams) -> str:
    """Identified against true values, per parameter with its unit; weak or combined rows
    marked."""
    from dsd_fmu.plotstyle import Html, Marked, eng, html_table, unit_html

    rows, marks = [], []
    vi, vt = dict(pi.items()), dict(pt.items())
    for f in FIELDS:
        if f.section not in ("motor", "link.regime1", "link.regime2"):
            continue
        a, b = vi.get(f.path), vt.get(f.path)
        if a is None or b is None:
            continue
        rel = (a - b) / b if b else math.nan
        st = _status(pi, f.path)
        split = st in ("weak", "combination")
        rows.append(
            {
                "name": Html(f"<code>{html.escape(f.path)}</code>"),
                "unit": Marked(Html(unit_html(f.unit) or "-"), "u"),
                "identified": Html(eng(a, 5)),
                "true": Html(eng(b, 5)),
                "error": Html(f"{100 * rel:+.2f}" if math.isfinite(rel) else "-"),
                "status": Marked(st, "weak" if split else None),
            }
        )
        marks.append("weak" if split else None)
    cols = [
        ("name", "parameter", ""),
        ("unit", "unit", ""),
        ("identified", "identified", ""),
        ("true", "true", ""),
        ("error", "error", "%"),
        ("status", "status", ""),
    ]
    return html_table(rows, cols, marks=marks)


def _closed_loop_table(val: ValidationResult) -> str:
    from dsd_fmu.plotstyle import Marked, html_table

    from .report import bands, label

    rows = []
    for rr in val.regimes:
        band = bands(rr)
        for name, m in rr.metrics.items():
            fb = name != "open_loop"
            cls = "bad" if fb else "weak"
            rows.append(
                {
                    "regime": rr.regime,
                    "controller": label(name),
                    "final": Marked(
                        m.final_counts,
                        cls if not abs(m.final_counts) < band["final_counts"] else None,
                    ),
                    "rms_phi": Marked(m.rms_phi, cls if not m.rms_phi < band["rms_phi"] else None),
                    "rms_beta": Marked(
                        m.rms_beta_deg, cls if not m.rms_beta_deg < band["rms_beta_deg"] else None
                    ),
                    "sat": m.t_saturated,
                }
            )
    cols = [
        ("regime", "regime", ""),
        ("controller", "controller", ""),
        ("final", "final error", "counts"),
        ("rms_phi", "RMS φ error", "rad"),
        ("rms_beta", "RMS β error", "deg"),
        ("sat", "time saturated", "s"),
    ]
    return html_table(rows, cols)


def _identification_summary(path: Path) -> dict | None:
    """``identification/summary.json`` beside the index (written by the identification
    report), or None."""
    f = Path(path).parent / "identification" / "summary.json"
    try:
        return json.loads(f.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _answer(s: dict | None, val: ValidationResult, outlook=()) -> list[tuple[str, str]]:
    """The answers in a few lines: the identification's (held-out fit, weak or combined
    parameters, residual), then ``outlook`` (how the closed loop will do on this rig), then
    the validation's (nominal runs of the feedback controllers, the Monte-Carlo summary, the
    stress test's with every flagged run)."""
    from sysid.report import verdict

    from .report import checks

    items = []
    if s is not None:
        for kind, text in verdict(s):
            if text.startswith("Residual of"):  # one short line for all the logs
                continue
            items.append((kind, "Identification: " + text))
        bad = [w for w in s["residual"] if not w["white"]]
        if bad:
            ms = ", ".join(
                f"{w['t_inside_ms']:.0f} ms"
                if w["t_inside_ms"]
                else f"&gt; {w['max_lag_ms']:.0f} ms"
                for w in bad
            )
            items.append(
                (
                    "weak",
                    f"Identification: the residual is not white in {len(bad)} of "
                    f"{len(s['residual'])} logs (correlated over about {ms}; see "
                    '<a href="identification/index.html">the report</a>)',
                )
            )
        elif s["residual"]:
            items.append(("ok", "Identification: the residual is white in every log"))
    else:
        items.append(("weak", "Identification: no summary.json beside the index"))
    items += list(outlook)
    # what the plans leave out or cannot do (no headroom, a regime out of reach): first seen
    items += [("weak", "Plan: " + html.escape(w)) for w in val.warnings]
    ol = []
    for kind, text in checks(val):
        if kind == "weak":  # the open loop, outside its bands as expected
            ol.append(text)
            continue
        if text.startswith("Robustness, regime"):  # each flagged case: in the report
            continue
        stress = text.startswith('<a href="#robustness')
        text = text.replace('href="#', 'href="validation/report.html#')
        items.append(
            (
                kind,
                ("Stress test (±20 %, not this rig's uncertainty): " if stress else "Validation: ")
                + text,
            )
        )
    if ol:
        items.append(
            (
                "weak",
                "Validation: the open loop (no feedback, for comparison) is "
                "outside the bands nominally and in robustness and Monte-Carlo "
                'runs, as expected (<a href="validation/report.html">report</a>)',
            )
        )
    return items


def _heldout_figures(s: dict | None, out: Path) -> list[str]:
    from dsd_fmu.plotstyle import png_size

    figs = []
    for v in (s or {}).get("held_out", []):
        src = Path("identification") / v["figure"]
        try:
            w, h = png_size((out / src).read_bytes())
        except (OSError, ValueError):
            continue
        cap = html.escape(
            f"Held-out log {v['name']}: measured against simulated with the "
            f"identified model (fit {v['fit_percent_position']:.3f} % of the "
            "angle), their difference in encoder counts, speed"
        )
        figs.append(
            f'<figure><img alt="{cap}" src="{src.as_posix()}" width="{w // 2}" '
            f'height="{h // 2}"><figcaption>{cap}</figcaption></figure>'
        )
    return figs


def write_index(
    path,
    model: DriveParams,
    truth: DriveParams | None,
    val: ValidationResult,
    times: dict,
    inputs: PipelineInputs,
    ident: Identification | None = None,
) -> None:
    """``index.html`` of a pipeline output directory (links relative to it).

    It opens with both answers (the identification's summary, read from
    ``identification/summary.json`` beside it, and the validation's checks), then the key
    figures: the held-out log measured against simulated, the tracking in every regime, the
    Monte-Carlo distribution; the tables, the stage times and links to everything written.
    It also puts the link back to it into the two reports.
    """
    from dsd_fmu.plotstyle import link_index, page, verdict_html

    from .outlook import outlook_items, outlook_table, uncertain_item, uncertain_parameters
    from .report import figure_monte_carlo, figure_tracking

    path = Path(path)
    out = path.parent
    s = _identification_summary(path)
    plans = ", ".join(
        f'<a href="plans/regime{rr.regime}.csv">regime {rr.regime}</a>' for rr in val.regimes
    )
    # a stage still running while this page is written (the index itself) has no time yet
    t = "".join(f"<li>{k}: {v:.2f} s</li>" for k, v in times.items() if v >= 0)
    nav = [
        ("identification report", "identification/index.html"),
        ("validation report", "validation/report.html"),
        ("metrics.json", "validation/metrics.json"),
        ("logs/", "validation/logs/"),
        ("identified.toml", "identified.toml"),
        ("identified.fmu", "identified.fmu"),
    ]
    body = [
        "<h1>Dual Smart Drive: identification and closed-loop validation</h1>",
        verdict_html(
            "Answer",
            _answer(
                s,
                val,
                ([uncertain_item(ident.table)] if ident is not None else [])
                + outlook_items(val, truth is not None),
            ),
        ),
        f"<p>Data: <code>{html.escape(str(inputs.data))}</code>. The drive identified from "
        f"{', '.join(html.escape(x.name) for x in inputs.fit)}"
        + (
            f" (held out: {', '.join(html.escape(x.name) for x in inputs.held_out)})"
            if inputs.held_out
            else ""
        )
        + ': <a href="identified.toml">identified.toml</a>, its FMU <a href="identified.fmu">'
        f"identified.fmu</a>, the time-optimal plans on it: {plans}. The controllers use the "
        + (
            "identified model; the plant is the FMU with the true rig's parameters "
            f"(<code>{html.escape(inputs.truth.name)}</code>).</p>"
            if inputs.truth
            else "identified model, and so does the plant (the identified model's FMU): there "
            "is no truth file (<code>rig_true.toml</code>) for this rig, so the closed loop "
            "shows how the controllers do on the model, and the Monte-Carlo plants how they "
            "do when the rig differs from it.</p>"
        ),
        "<ul><li><a href='identification/index.html'>Identification report</a> "
        "(<a href='identification/parameters.csv'>parameters.csv</a>, "
        "<a href='identification/summary.json'>summary.json</a>)</li>"
        "<li><a href='validation/report.html'>Validation report</a> "
        "(<a href='validation/metrics.json'>metrics.json</a>, every run in "
        "<a href='validation/logs/'>logs/</a>)</li></ul>",
        "<h2 id='figures'>Key figures</h2>",
    ]
    body += _heldout_figures(s, out)
    body += [figure_tracking(rr) for rr in val.regimes]
    if val.monte_carlo is not None and len(val.monte_carlo):
        body.append(figure_monte_carlo(val.monte_carlo, val))
    body += [
        "<h2 id='outlook'>How the closed loop will do on this rig</h2>",
        outlook_table(val),
        *(
            [
                "<h2 id='uncertain'>Where the model is uncertain</h2>",
                uncertain_parameters(ident.table),
            ]
            if ident is not None
            else []
        ),
        *(
            [
                "<h2 id='parameters'>Identified against true parameters</h2>",
                _param_table(model, truth),
            ]
            if truth is not None
            else []
        ),
        "<h2 id='closed-loop'>Closed loop of the controllers on the identified model"
        + (" against the true rig" if truth is not None else "")
        + "</h2>",
        _closed_loop_table(val),
        f"<h2 id='times'>Stage times</h2><ul>{t}</ul>",
    ]
    atomic_write_text(path, page("Dual Smart Drive pipeline", body, nav=nav, index_slot=False))
    for report in (out / "identification" / "index.html", out / "validation" / "report.html"):
        if report.is_file():
            link_index(report, "../index.html")
