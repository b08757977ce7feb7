"""The toolkit's main job as a library call: logs -> identified model -> FMU -> plans ->
closed-loop validation -> one index page.

:func:`run_pipeline` composes the library functions themselves (no command line in between):

1. :func:`sysid.identify` on every ``DATA_DIR/logs/*.csv`` with ``DATA_DIR/rig.toml`` (logs
   whose name contains ``validate`` are held out and simulated whole);
2. :func:`dsd_fmu.build_fmu` of the identified model;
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
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

from dsd_fmu.fmu import build_fmu
from dsd_fmu.io import UserError, atomic_dir, atomic_write_text
from dsd_fmu.params import FIELDS, DriveParams, load_params, save_params
from sysid import Identification, identify, load_rig
from sysid.report import write_report as write_identification_report

from .planner import plan
from .trajectory import Trajectory
from .validation import ValidationResult, validate, write_validation

__all__ = ["run_pipeline", "PipelineResult", "PipelineInputs", "find_data_dir", "find_inputs",
           "STAGES"]

STAGES = ("identify", "fmu", "plan", "validate", "index")

#: The repository's sample data (used when DATA_DIR is not given and ./data does not exist).
_REPO_DATA = Path(__file__).resolve().parents[1] / "data"


@dataclass
class PipelineInputs:
    """What the pipeline reads from a data directory."""
    data: Path
    rig: Path
    truth: Path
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


def find_inputs(data_dir=None) -> PipelineInputs:
    """The rig file, the truth file and the logs of a data directory (errors name the file)."""
    data = find_data_dir(data_dir)
    rig, truth = data / "rig.toml", data / "rig_true.toml"
    logs = sorted((data / "logs").glob("*.csv")) if (data / "logs").is_dir() else []
    for f, what in ((rig, "the rig file"), (truth, "the rig's true parameters")):
        if not f.is_file():
            raise UserError(f"{f}: missing ({what})")
    fit = [x for x in logs if "validate" not in x.name]
    held = [x for x in logs if "validate" in x.name]
    if not fit:
        raise UserError(f"{data / 'logs'}: no identification logs (*.csv)")
    return PipelineInputs(data, rig, truth, fit, held)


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

    def total(self):
        self.times["total"] = time.perf_counter() - self._t0
        return self.times


def run_pipeline(data_dir, out, *, monte_carlo: int = 10, seed: int = 0, campaign=None,
                 progress=None, starts: int = 3) -> PipelineResult:
    """Run the whole chain into the directory ``out`` (all or nothing).

    Parameters
    ----------
    data_dir : directory with ``rig.toml``, ``rig_true.toml`` and ``logs/*.csv`` (None:
        ``./data``, else the repository's sample data).
    out : output directory (must not exist, or is replaced only when everything succeeded).
    monte_carlo : Monte-Carlo plants per regime in the validation.
    campaign : where the validation's robustness and Monte-Carlo runs execute (a
        :class:`controllers.campaign.Campaign`; default: serial in this process).
    progress : callable ``progress(line)`` for stage lines and per-run progress, or None.

    Returns
    -------
    PipelineResult
    """
    if monte_carlo < 0:
        raise UserError(f"monte_carlo must be >= 0, got {monte_carlo}")
    say = progress or (lambda line: None)
    inp = find_inputs(data_dir)
    rig = load_rig(inp.rig)
    truth = load_params(inp.truth)              # fail early on a bad truth file
    out = Path(out)
    stage = _Stages(say)
    with atomic_dir(out) as tmp:
        tmp = Path(tmp)
        stage("identify", f"identify from {len(inp.fit)} log(s) "
                          f"({', '.join(x.name for x in inp.fit)})"
              + (f", held out: {', '.join(x.name for x in inp.held_out)}" if inp.held_out
                 else ""))
        ident = identify(inp.fit, rig, validate_paths=inp.held_out, starts=starts)
        model = ident.params
        save_params(model, tmp / "identified.toml", header="Identified by dsd pipeline from "
                    + ", ".join(x.name for x in inp.fit))
        write_identification_report(ident, tmp / "identification")
        stage.done("identify")

        stage("fmu", "build the FMU of the identified model")
        build_fmu(model, tmp / "identified.fmu", fmi_version=2)
        stage.done("fmu")

        regimes = (1,) if model.fixed_ratio else (1, 2)
        stage("plan", f"plan regime{'s' if len(regimes) > 1 else ''} "
                      f"{', '.join(map(str, regimes))} on the identified model")
        plans = {r: plan(model, r) for r in regimes}
        (tmp / "plans").mkdir()
        for r, traj in plans.items():
            traj.save(tmp / "plans" / f"regime{r}.csv")
        stage.done("plan")

        stage("validate", f"validate against the true rig ({inp.truth.name}) through the FMU")
        val = validate(model, truth, fmu=tmp / "identified.fmu", trajectories=plans,
                       monte_carlo=monte_carlo, seed=seed, campaign=campaign,
                       model_label="identified.toml",
                       plant_label=f"identified.fmu with the parameters of {inp.truth.name} "
                                   "(set by name)")
        write_validation(val, tmp / "validation")
        stage.done("validate")

        stage("index", "index")
        times = stage.total()
        write_index(tmp / "index.html", model, truth, val, times, inp)
        stage.done("index")
    say(f"done in {times['total']:.1f} s: {out}/index.html")
    return PipelineResult(ident, out / "identified.fmu", plans, val, times, out, inp)


def _status(p: DriveParams, path: str) -> str:
    info = p.identification               # nested tables: identification.motor.R_M
    for part in path.split("."):
        info = info.get(part) if isinstance(info, dict) else None
    return str(info.get("status", "")) if isinstance(info, dict) else ""


def _param_rows(pi: DriveParams, pt: DriveParams) -> str:
    rows = []
    for f in FIELDS:
        if f.section not in ("motor", "link.regime1", "link.regime2"):
            continue
        a, b = dict(pi.items()).get(f.path), dict(pt.items()).get(f.path)
        if a is None or b is None:
            continue
        rel = (a - b) / b if b else math.nan
        rows.append(f"<tr><td>{f.path}</td><td>{a:.5g}</td><td>{b:.5g}</td>"
                    f"<td>{100 * rel:+.2f} %</td><td>{html.escape(_status(pi, f.path))}</td>"
                    f"<td>{f.unit}</td></tr>")
    return "".join(rows)


def _check_rows(val: ValidationResult) -> str:
    rows = []
    for rr in val.regimes:
        for name, m in rr.metrics.items():
            fc = m.final_counts
            ok = fc is not None and abs(fc) < 1.0
            rows.append(f"<tr><td>{rr.regime}</td><td>{name}</td><td>{fc:+.3f}</td>"
                        f"<td class='{'ok' if ok else 'bad'}'>{'yes' if ok else 'no'}</td>"
                        f"<td>{m.rms_phi:.4g}</td><td>{m.rms_beta_deg:.4g}</td>"
                        f"<td>{m.t_saturated:.3g}</td></tr>")
    return "".join(rows)


def write_index(path, model: DriveParams, truth: DriveParams, val: ValidationResult,
                times: dict, inputs: PipelineInputs) -> None:
    """``index.html`` of a pipeline output directory (links relative to it)."""
    plans = ", ".join(f'<a href="plans/regime{rr.regime}.csv">regime {rr.regime}</a>'
                      for rr in val.regimes)
    t = "".join(f"<li>{k}: {v:.2f} s</li>" for k, v in times.items())
    page = f"""<!DOCTYPE html><html><head><meta charset="utf-8">
<title>Dual Smart Drive pipeline</title><style>
body{{font-family:sans-serif;max-width:1000px;margin:1em auto;padding:0 1em}}
table{{border-collapse:collapse;font-size:0.9em}} td,th{{border:1px solid #ddd;padding:2px 8px}}
.ok{{color:#070}} .bad{{color:#a00}}</style></head><body>
<h1>Dual Smart Drive: identification and closed-loop validation</h1>
<p>Data: <code>{html.escape(str(inputs.data))}</code>. Identified model:
<a href="identified.toml">identified.toml</a>, its FMU: <a href="identified.fmu">identified.fmu</a>,
plans: {plans}.</p>
<ul><li><a href="identification/index.html">Identification report</a></li>
<li><a href="validation/report.html">Validation report</a> (controllers on the identified model,
the FMU with the true rig's parameters, <a href="validation/metrics.json">metrics.json</a>)</li></ul>
<h2>Identified against true parameters</h2>
<table><tr><th>parameter</th><th>identified</th><th>true</th><th>error</th><th>status</th>
<th>unit</th></tr>{_param_rows(model, truth)}</table>
<h2>Closed loop on the identified model against the true rig</h2>
<table><tr><th>regime</th><th>controller</th><th>final error (counts)</th><th>within one count</th>
<th>RMS phi err (rad)</th><th>RMS beta err (deg)</th><th>time saturated (s)</th></tr>
{_check_rows(val)}</table>
<h2>Stage times</h2><ul>{t}</ul>
</body></html>"""
    atomic_write_text(path, page)
