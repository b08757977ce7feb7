"""``dsd validate`` (closed-loop validation against the plant FMU) and ``dsd pipeline``.

``dsd validate`` plans the paper's time-optimal moves on the controller's model, co-simulates
each controller (backstepping, PD + feed-forward, open loop) against the plant FMU through
FMPy's slave API at the control rate, and writes ``DIR/report.html``, ``DIR/metrics.json`` and
the logs as CSV (``DIR/logs/``), all into a directory that appears complete or not at all.

:func:`run_validation` is the same as a function (used by the tests and the pipeline).

The robustness and Monte-Carlo runs are independent: they run on a
:class:`controllers.campaign.Campaign` (a local Dask cluster of 2 worker processes by
default, ``--scheduler ADDRESS`` for a distributed one, ``--serial`` in-process), each with
its own seed, so every option gives the same numbers.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from dsd_fmu.io import UserError, atomic_dir
from dsd_fmu.params import NOMINAL_PATH, ParamError, load_params

from .backstepping import Backstepping
from .campaign import Campaign, add_arguments, from_args, spawn_seeds, worker_cached, worker_file
from .closed_loop import FmuImage, FmuPlant, OpenLoop, PythonPlant, run_closed_loop
from .metrics import compute_metrics
from .pid import PDFeedForward, tune_pd
from .report import RegimeRuns, Validation, write_report

__all__ = ["register", "run_validation", "CONTROLLERS", "PARAM_GROUPS", "robustness_cases",
           "monte_carlo_plants", "params_from_fmu", "campaign_tasks", "campaign_context",
           "campaign_run"]

CONTROLLERS = ("backstepping", "pd_ff", "open_loop")

#: Parameter groups of the robustness runs (dotted keys of DriveParams).
PARAM_GROUPS = {
    "inertia": ("motor.J_M", "link.regime1.J", "link.regime2.J"),
    "friction": ("motor.b_M", "link.regime1.b", "link.regime2.b", "link.regime1.M_FR",
                 "link.regime2.M_FR"),
    "motor constant": ("motor.k_m", "motor.k_E"),
}
#: Encoder noise of the robustness case (counts, standard deviation) and of the Monte-Carlo.
NOISE_COUNTS = 2.0
MC_NOISE_COUNTS = 1.0
#: Load torque step on the link (N m), opposing the link's motion, from half the move on:
#: twice the regime-1 dry friction, about 1 V at the motor in mid regime 2 (within the 1.2 V
#: headroom between u_max and the supply).
LOAD_STEP = 1.0

_FMU_TO_KEY = {"J_M": "motor.J_M", "k_m": "motor.k_m", "k_E": "motor.k_E", "R_M": "motor.R_M",
               "b_M": "motor.b_M", "J_1": "link.regime1.J", "b_1": "link.regime1.b",
               "M_FR_1": "link.regime1.M_FR", "J_2": "link.regime2.J", "b_2": "link.regime2.b",
               "M_FR_2": "link.regime2.M_FR", "K_G": "geometry.K_G", "lam": "geometry.lam"}


def params_from_fmu(image: FmuImage, template):
    """The plant parameters an FMU carries (its start values), on top of ``template``."""
    vals = {}
    for v in image.md.modelVariables:
        if v.name in _FMU_TO_KEY and v.start is not None:
            vals[_FMU_TO_KEY[v.name]] = float(v.start)
    if "lam" not in {v.name for v in image.md.modelVariables}:
        vals.pop("geometry.lam", None)
    return template.with_values(vals)


def robustness_cases(plant):
    """``[(case name, plant params, kwargs of run_closed_loop)]`` of the robustness section."""
    cases = []
    for group, keys in PARAM_GROUPS.items():
        for k in (0.8, 1.2):
            pv = plant.with_values({key: plant.get(key) * k for key in keys
                                    if _defined(plant, key)})
            cases.append((f"{group} {'+' if k > 1 else '-'}20%", pv, {}))
    cases.append((f"encoder noise {NOISE_COUNTS:g} counts", plant,
                  {"encoder_noise": NOISE_COUNTS}))
    cases.append((f"load step {LOAD_STEP:g} N m", plant, {"load_step": LOAD_STEP}))
    return cases


def _defined(p, key):
    try:
        return p.get(key) is not None
    except ParamError:
        return False


def monte_carlo_plants(plant, n, rng):
    """``n`` plants with every parameter of :data:`PARAM_GROUPS` scaled by U(0.8, 1.2)
    independently (``k_m`` and ``k_E`` by one factor: the same constant in SI units)."""
    out = []
    for _ in range(n):
        vals = {}
        for group, keys in PARAM_GROUPS.items():
            if group == "motor constant":
                f = rng.uniform(0.8, 1.2)
                vals.update({k: plant.get(k) * f for k in keys})
            else:
                vals.update({k: plant.get(k) * rng.uniform(0.8, 1.2) for k in keys
                             if _defined(plant, k)})
        out.append(plant.with_values(vals))
    return out


def _make_controller(name, model, traj, tuning):
    if name == "backstepping":
        return Backstepping(model, traj)
    if name == "pd_ff":
        return PDFeedForward(model, traj, tuning=tuning)
    if name == "open_loop":
        return OpenLoop(traj, 1.0 / model.experiment.sample_rate)
    raise ValueError(f"unknown controller {name!r}")


class _Plants:
    """Plant factory for one back-end: ``make(params)`` -> a fresh plant at the start."""

    def __init__(self, backend, image=None):
        self.backend = backend
        self.image = image

    def make(self, params):
        if self.backend == "fmu":
            return FmuPlant(self.image, params)
        return PythonPlant(params)

    def close(self):
        if self.image is not None:
            self.image.close()


def _one_run(plants, name, model, plant_params, traj, tuning, rng=None, encoder_noise=0.0,
             load_step=0.0):
    c = _make_controller(name, model, traj, tuning)
    pl = plants.make(plant_params)
    m_ext = None
    if load_step:
        t_on = 0.5 * traj.t_final
        m_ext = (lambda t, L=load_step: -L if t >= t_on else 0.0)
    try:
        r = run_closed_loop(c, pl, traj, model, m_ext=m_ext, encoder_noise=encoder_noise,
                            rng=rng)
    finally:
        pl.close()
    return r


def campaign_context(backend, fmu, model, trajs, tunings) -> dict:
    """What every campaign run shares, sent to each Dask worker once: the FMU travels as
    bytes (53 kB), so workers need not see the client's file system."""
    ctx = {"backend": backend, "model": model, "trajs": trajs, "tunings": tunings}
    if backend == "fmu":
        ctx.update(fmu_name=Path(fmu).name, fmu_bytes=Path(fmu).read_bytes())
    return ctx


def _context_plants(ctx) -> "_Plants":
    """The plant factory of a campaign context in this process (an FMU extracted once per
    worker process and FMU content, released by ``Campaign.close``)."""
    if ctx["backend"] != "fmu":
        return _Plants("python")
    path = worker_file(ctx["fmu_name"], ctx["fmu_bytes"])
    return worker_cached(("plants", str(path)),
                         lambda: _Plants("fmu", FmuImage(path, tmpdir=path.parent)))


def campaign_run(ctx, task):
    """One robustness or Monte-Carlo run on a worker: its metrics as a dict."""
    (kind, regime, key), name, pv, kw, seedseq = task
    r = _one_run(_context_plants(ctx), name, ctx["model"], pv, ctx["trajs"][regime],
                 ctx["tunings"][regime], rng=np.random.default_rng(seedseq), **kw)
    return compute_metrics(r).to_dict()


def _label(task):
    (kind, regime, key), name = task[0], task[1]
    what = f"robustness {key}" if kind == "rob" else f"Monte-Carlo {key + 1}"
    return f"regime {regime}: {what}: {name}"


def campaign_tasks(plant, regimes, *, robustness=True, monte_carlo=0, seed=0) -> list:
    """The robustness and Monte-Carlo runs of :func:`run_validation`, in report order.

    Each task is ``((kind, regime, key), controller, plant params, run kwargs, SeedSequence)``.
    The three controllers of one case or sample share its plant and its seed (the same
    encoder noise: a fair comparison); seeds are ``SeedSequence([seed, regime]).spawn(8)``
    per robustness case and ``SeedSequence([seed, 2000 + regime]).spawn(N)`` per Monte-Carlo
    plant, so a sample's numbers do not depend on the other options or on the scheduling.
    """
    tasks = []
    if robustness:
        for regime in regimes:
            cases = robustness_cases(plant)
            for (case, pv, kw), ss in zip(cases, spawn_seeds([seed, regime], len(cases))):
                for name in CONTROLLERS:
                    tasks.append((("rob", regime, case), name, pv, kw, ss))
    if monte_carlo:
        for regime in regimes:
            rng = np.random.default_rng([seed, 1000 + regime])
            plants = monte_carlo_plants(plant, monte_carlo, rng)
            for i, (pv, ss) in enumerate(zip(plants, spawn_seeds([seed, 2000 + regime],
                                                                 monte_carlo))):
                for name in CONTROLLERS:
                    tasks.append((("mc", regime, i), name, pv,
                                  {"encoder_noise": MC_NOISE_COUNTS}, ss))
    return tasks


def run_validation(model, plant=None, *, fmu=None, regimes=(1, 2), backend="fmu",
                   monte_carlo=0, seed=0, robustness=True, progress=None, model_label=None,
                   plant_label=None, workdir=None, campaign=None) -> Validation:
    """Plan, co-simulate every controller, compute metrics; return a :class:`Validation`.

    Parameters
    ----------
    model : DriveParams of the controllers (and the planner).
    plant : DriveParams of the true rig (default: ``model``; with ``fmu`` and no ``plant``,
        the FMU's own parameter values).
    fmu : path of a plant FMU; default: built from ``plant`` with ``dsd_fmu.fmu.build_fmu``.
    backend : ``"fmu"`` (FMPy slave API) or ``"python"`` (compiled ZOH stepper, no FMU).
    progress : callable ``progress(message)`` per run, or None.
    campaign : :class:`controllers.campaign.Campaign` running the robustness and
        Monte-Carlo runs (a local Dask cluster, a scheduler, or serial); default: serial in
        this process.  The caller closes it.
    """
    from .planner import PlanningError, plan
    say = progress or (lambda msg: None)
    plant_given = plant is not None
    fmu_given = fmu is not None
    image = None
    own_campaign = campaign is None
    campaign = Campaign(serial=True) if own_campaign else campaign
    tmp = tempfile.TemporaryDirectory(prefix="dsd_validate_", dir=workdir)
    try:
        if backend == "fmu":
            if fmu is None:
                from dsd_fmu.fmu import build_fmu
                base = plant if plant is not None else model
                say("building the plant FMU")
                try:
                    fmu = build_fmu(base, Path(tmp.name) / "plant.fmu", fmi_version=2)
                except Exception as e:      # no compiler, failed build: say what and where
                    raise UserError(f"cannot build the plant FMU: {e}") from None
            try:
                image = FmuImage(fmu, tmpdir=tmp.name)
            except (FileNotFoundError, ValueError) as e:
                raise UserError(str(e)) from None
            except Exception as e:
                raise UserError(f"{fmu}: not a readable FMU: {e}") from None
            if plant is None:
                plant = params_from_fmu(image, model)
        elif backend != "python":
            raise UserError(f"backend must be 'fmu' or 'python', got {backend!r}")
        plant = plant if plant is not None else model
        plants = _Plants(backend, image)

        out_regimes, rob_rows, mc_rows = [], [], []
        trajs, tunings = {}, {}
        for regime in regimes:
            try:
                trajs[regime] = plan(model, regime)
            except PlanningError as e:
                raise UserError(f"planning regime {regime} on {model.source}: {e}") from None
            tunings[regime] = tune_pd(model, regime)
        for regime in regimes:
            traj, tuning = trajs[regime], tunings[regime]
            results, metrics = {}, {}
            for name in CONTROLLERS:
                say(f"regime {regime}: {name}")
                r = _one_run(plants, name, model, plant, traj, tuning)
                results[name] = r
                metrics[name] = compute_metrics(r)
            out_regimes.append(RegimeRuns(regime, traj, results, metrics, tuning))
        # robustness and Monte-Carlo runs: independent tasks on the campaign (seeds fixed per
        # task, so the result does not depend on the order or the number of workers)
        tasks = campaign_tasks(plant, regimes, robustness=robustness, monte_carlo=monte_carlo,
                               seed=seed)
        if tasks:
            ctx = campaign_context(backend, fmu, model, trajs, tunings)
            results = campaign.map(campaign_run, tasks, context=ctx, progress=say,
                                   labels=[_label(t) for t in tasks])
            for t, m in zip(tasks, results):
                kind, regime, key = t[0]
                if kind == "rob":
                    rob_rows.append({"regime": regime, "case": key, **m})
                else:
                    mc_rows.append({"regime": regime, "sample": key, **m})
        v = Validation(
            title="Dual Smart Drive: closed-loop validation",
            model=model_label or str(model.source),
            plant=plant_label or _plant_label(backend, fmu, fmu_given, plant, plant_given),
            backend=("FMU via FMPy FMI 2 slave API" if backend == "fmu"
                     else "Python ZOH stepper"),
            regimes=out_regimes,
            robustness=pd.DataFrame(rob_rows) if rob_rows else None,
            monte_carlo=pd.DataFrame(mc_rows) if mc_rows else None,
            mc_seed=seed,
            notes=[
                "Controllers: backstepping (eq. 21 on the finite form, Kalman speed estimate, "
                "one-sample delay compensated by a model prediction, friction sign smoothed as "
                "tanh(omega/omega_eps)), PD + feed-forward (planned voltage plus PD on the same "
                "estimate), and the open-loop time-optimal voltage. All read the FMU's encoder "
                "counts at 1 kHz; the voltage is clipped to the supply.",
                "Saturation: the plan uses u_max, the feedback has the headroom up to the supply; "
                "the law is clipped (no integrator to wind up) and eq. 22 (V2 decreasing) is "
                "only claimed where nothing saturates. V2 is evaluated on the true state; below "
                "the quantisation floor (one count of position, one count per sample of speed) "
                "its sample-to-sample changes are encoder noise, so the non-increasing fraction "
                "counts only the steps above it."]
            + ([f"Robustness and Monte-Carlo runs: {campaign.where}."] if tasks else []))
        return v
    finally:
        if own_campaign:
            campaign.close()
        if image is not None:
            image.close()
        tmp.cleanup()


def _plant_label(backend, fmu, fmu_given, plant, plant_given):
    if backend != "fmu":
        return str(plant.source)
    if fmu_given and plant_given:
        return f"{fmu} with the parameters of {plant.source} (set by name)"
    if fmu_given:
        return f"{fmu} (its own parameter values)"
    return f"FMU built from {plant.source}"


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def validation_json(v: Validation) -> dict:
    """The numbers of a :class:`Validation` (``metrics.json``)."""
    d = {"model": v.model, "plant": v.plant, "backend": v.backend, "regimes": {}}
    for rr in v.regimes:
        meta = {k: rr.trajectory.meta.get(k) for k in
                ("regime", "u_max", "sequence", "t_switch", "t_final", "phi0", "phi_final")}
        bs = rr.metrics.get("backstepping")
        d["regimes"][str(rr.regime)] = {
            "trajectory": meta,
            "controllers": {k: m.to_dict() for k, m in rr.metrics.items()},
            "pd_tuning": rr.pd_tuning.to_dict() if rr.pd_tuning is not None else None,
            "checks": None if bs is None else {
                "final_within_one_count": bool(abs(bs.final_counts) < 1.0),
                "beta_rms_below_0.5_deg": bool(bs.rms_beta_deg < 0.5)},
        }
    if v.robustness is not None:
        d["robustness"] = v.robustness.to_dict(orient="records")
    if v.monte_carlo is not None:
        mc = v.monte_carlo
        summ = {}
        for (regime, c), g in mc.groupby(["regime", "controller"], sort=False):
            fe = np.abs(g["final_counts"].to_numpy())
            summ.setdefault(str(regime), {})[c] = {
                "n": int(len(g)), "final_counts_abs_median": float(np.median(fe)),
                "final_counts_abs_p95": float(np.percentile(fe, 95)),
                "final_counts_abs_max": float(fe.max()),
                "fraction_within_one_count": float(np.mean(fe < 1.0)),
                "rms_phi_median": float(np.median(g["rms_phi"])),
                "rms_phi_p95": float(np.percentile(g["rms_phi"], 95)),
                "rms_beta_deg_median": float(np.median(g["rms_beta_deg"]))}
        d["monte_carlo"] = {"seed": v.mc_seed, "n": int(mc["sample"].nunique()),
                            "summary": summ}
    return _jsonable(d)


def write_validation(v: Validation, out_dir) -> None:
    """``report.html``, ``metrics.json`` and ``logs/*.csv`` into a new directory, atomically."""
    with atomic_dir(out_dir) as tmp:
        tmp = Path(tmp)
        logs = tmp / "logs"
        logs.mkdir()
        for rr in v.regimes:
            rr.trajectory.save(logs / f"regime{rr.regime}_reference.csv")
            for name, r in rr.results.items():
                r.to_pandas().to_csv(logs / f"regime{rr.regime}_{name}.csv", index=False,
                                     float_format="%.10g")
        if v.robustness is not None:
            v.robustness.to_csv(logs / "robustness.csv", index=False, float_format="%.8g")
        if v.monte_carlo is not None:
            v.monte_carlo.to_csv(logs / "monte_carlo.csv", index=False, float_format="%.8g")
        (tmp / "metrics.json").write_text(json.dumps(validation_json(v), indent=2))
        write_report(tmp / "report.html", v)


# ---- command line ---------------------------------------------------------------------------
def register(sub) -> None:
    p = sub.add_parser(
        "validate", help="co-simulate the controllers against the plant FMU, write a report",
        description="Plan the paper's time-optimal moves on the controller model, co-simulate "
                    "backstepping, PD + feed-forward and the open-loop bang-bang against the "
                    "plant FMU (FMPy slave API, 1 kHz, encoder counts), and write "
                    "DIR/report.html, DIR/metrics.json and DIR/logs/*.csv.")
    p.add_argument("--params", metavar="MODEL", default=str(NOMINAL_PATH),
                   help="controller/planner model (default: the nominal set)")
    p.add_argument("--plant", metavar="PLANT",
                   help="true plant parameters (default: MODEL, or the FMU's own with --fmu)")
    p.add_argument("--fmu", metavar="FILE", help="plant FMU to use instead of building one")
    p.add_argument("--regime", choices=("1", "2", "both"), default="both")
    p.add_argument("--monte-carlo", metavar="N", type=int, default=20,
                   help="number of random plants (parameters U(0.8, 1.2) x plant; default 20, "
                        "0 = none)")
    p.add_argument("--seed", metavar="S", type=int, default=0, help="Monte-Carlo / noise seed")
    p.add_argument("--backend", choices=("fmu", "python"), default="fmu",
                   help="plant back-end: the FMU (default) or the Python stepper")
    p.add_argument("--no-robustness", action="store_true", help="skip the robustness runs")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    add_arguments(p)
    p.add_argument("-o", "--output", metavar="DIR", required=True, help="output directory")
    p.set_defaults(func=_validate)

    from . import pipeline
    pipeline.register(sub)


def _progress(quiet, total=None, prefix="validate"):
    if quiet:
        return None, None
    from tqdm import tqdm
    bar = tqdm(total=total, file=sys.stderr, desc=prefix, unit="run", leave=False,
               mininterval=0.5)

    def say(msg):
        bar.set_postfix_str(msg[:60], refresh=False)
        bar.update(1)
    return say, bar


def n_runs(n_regimes, robustness, monte_carlo):
    """Number of progress ticks of :func:`run_validation` (runs plus the FMU build)."""
    per = len(CONTROLLERS)
    n = n_regimes * per * (1 + (8 if robustness else 0) + monte_carlo)
    return n + 1


def _validate(args) -> int:
    if args.monte_carlo < 0:
        raise UserError(f"--monte-carlo must be >= 0, got {args.monte_carlo}")
    model = load_params(args.params)
    plant = load_params(args.plant) if args.plant else None
    if args.fmu and not Path(args.fmu).is_file():
        raise UserError(f"--fmu {args.fmu}: no such file")
    if args.fmu and args.backend == "python":
        raise UserError("--fmu needs --backend fmu")
    regimes = (1, 2) if args.regime == "both" else (int(args.regime),)
    if model.fixed_ratio and 2 in regimes:
        if args.regime == "2":
            raise UserError(f"{args.params}: a fixed-ratio drive has only regime 1")
        regimes = (1,)
    say, bar = _progress(args.quiet, n_runs(len(regimes), not args.no_robustness,
                                            args.monte_carlo))
    status = None if bar is None else (lambda line: bar.write(line, file=sys.stderr))
    try:
        # one campaign (a local cluster starts on its first runs) for the whole command
        with from_args(args, say=status) as campaign:
            v = run_validation(model, plant, fmu=args.fmu, regimes=regimes,
                               backend=args.backend, monte_carlo=args.monte_carlo,
                               seed=args.seed, robustness=not args.no_robustness,
                               progress=say, campaign=campaign)
        write_validation(v, args.output)
    finally:
        if bar is not None:
            bar.close()
    if not args.quiet:
        for rr in v.regimes:
            m = rr.metrics["backstepping"]
            print(f"regime {rr.regime}: backstepping final error {m.final_counts:+.3f} counts, "
                  f"beta RMS {m.rms_beta_deg:.3g} deg; open loop final error "
                  f"{rr.metrics['open_loop'].final_counts:+.3f} counts", file=sys.stderr)
        print(f"wrote {args.output}/report.html, metrics.json, logs/", file=sys.stderr)
    return 0
