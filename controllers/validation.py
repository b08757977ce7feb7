"""Closed-loop validation: the controllers against the plant FMU, in three parts.

* **tasks**: :func:`plan_regimes` (the plans, given or planned once), :func:`robustness_cases`,
  :func:`monte_carlo_plants` and :func:`campaign_tasks` (one task per run, each with its seed);
* **run**: :func:`validate` co-simulates each controller (backstepping, PD + feed-forward,
  open loop) against the plant FMU at the control rate (the controller FMU and the plant FMU
  stepped by the compiled master, or FMPy's slave API with the Python controllers), nominal runs
  here and the robustness and Monte-Carlo runs on a :class:`controllers.campaign.Campaign` (a
  local Dask cluster, a distributed one, or serial: every option gives the same numbers);
* **write**: :func:`write_validation` writes ``DIR/report.html``, ``DIR/metrics.json`` and the
  logs as CSV (``DIR/logs/``), a directory that appears complete or not at all.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from dsd_fmu.errors import BuildError, ParamError, UserError
from dsd_fmu import render
from dsd_fmu.fmu.variables import params_from_values
from dsd_fmu.io import atomic_dir
from dsd_fmu.params import POSITIVE_FLOOR, DriveParams

from .backstepping import Backstepping
from .campaign import Campaign, spawn_seeds, worker_cached, worker_file
from .compiled_loop import plant_fmu
from .closed_loop import FmuImage, FmuPlant, OpenLoop, PythonPlant, run_closed_loop
from .loads import DEFAULT_LOADS
from .loads import parse as parse_load
from .metrics import compute_metrics
from .pid import PDFeedForward, tune_pd
from .planner import PlanningError, headroom_warning, plan, plan_moves
from .report import regime_figures, write_report
from .results import MC_COV_CASE, MC_COV_SOURCE, RegimeRuns, ValidationResult, band_settle
from .trajectory import Trajectory

__all__ = [
    "validate",
    "ValidationResult",
    "write_validation",
    "CONTROLLERS",
    "VARIANTS",
    "PARAM_GROUPS",
    "robustness_cases",
    "monte_carlo_plants",
    "MonteCarloPlants",
    "params_from_fmu",
    "plan_regimes",
    "as_trajectories",
    "headroom_warnings",
    "nominal_runs",
    "campaign_tasks",
    "campaign_context",
    "campaign_run",
    "campaign_rows",
    "n_runs",
]

#: The report's controllers: backstepping with the reference governor
#: (:mod:`controllers.governor`), PD + feed-forward and the open-loop time-optimal voltage.
CONTROLLERS = ("backstepping", "pd_ff", "open_loop")
#: Run beside them for the comparison (:meth:`ValidationResult.comparison`): the backstepping
#: law only clipped at the supply (no governor: the controller before issue 13) and PD +
#: feed-forward with the governor.
VARIANTS = ("backstepping_clip", "pd_ff_gov")
#: Time simulated after the end of the reference (s): the plan's end, plus the time a governor
#: gave up (see :func:`_one_run`).
SETTLE = 0.3

#: Parameter groups of the robustness runs (dotted keys of DriveParams).
PARAM_GROUPS = {
    "inertia": ("motor.J_M", "link.regime1.J", "link.regime2.J"),
    "friction": (
        "motor.b_M",
        "link.regime1.b",
        "link.regime2.b",
        "link.regime1.M_FR",
        "link.regime2.M_FR",
    ),
    "motor constant": ("motor.k_m", "motor.k_E"),
}
#: Encoder noise of the robustness case (counts, standard deviation) and of the Monte-Carlo.
NOISE_COUNTS = 2.0
MC_NOISE_COUNTS = 1.0


def params_from_fmu(image: FmuImage, template):
    """The plant parameters an FMU carries (its start values), on top of ``template``."""
    return params_from_values(
        {
            v.name: float(v.start)
            for v in image.md.modelVariables
            if v.start is not None and v.causality == "parameter"
        },
        template,
    )


def robustness_cases(plant, loads=DEFAULT_LOADS):
    """``[(case name, plant params, kwargs of _one_run)]`` of the robustness section: the
    parameter groups off by +-20 %, encoder noise (these judged :data:`SETTLE` after the plan,
    as the Monte-Carlo plants), and one row per load of ``loads`` (specs of
    :mod:`controllers.loads`, default one of each kind), judged at the plan's end plus
    :func:`~controllers.results.band_settle`."""
    cases = []
    for group, keys in PARAM_GROUPS.items():
        for k in (0.8, 1.2):
            pv = plant.with_values({key: plant.get(key) * k for key in _scaled(plant, keys)})
            cases.append((f"{group} {'+' if k > 1 else '-'}20%", pv, {}))
    cases.append((f"encoder noise {NOISE_COUNTS:g} counts", plant, {"encoder_noise": NOISE_COUNTS}))
    settle = band_settle(plant.experiment.sample_rate)
    for spec in map(parse_load, loads):
        cases.append((spec.label, plant, {"load": spec, "settle": settle}))
    return cases


def _scaled(p, keys):
    """The keys of a +-20 % group that hold a value of their own: defined, and not the
    placeholder of a value only seen in a sum (:data:`~dsd_fmu.params.POSITIVE_FLOOR`)."""
    return [k for k in keys if _defined(p, k) and p.get(k) != POSITIVE_FLOOR]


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
                vals.update({k: plant.get(k) * rng.uniform(0.8, 1.2) for k in _scaled(plant, keys)})
        out.append(plant.with_values(vals))
    return out


def _make_controller(name, model, traj, tuning):
    if name == "backstepping":
        return Backstepping(model, traj)
    if name == "backstepping_clip":
        return Backstepping(model, traj, governor=False)
    if name == "pd_ff":
        return PDFeedForward(model, traj, tuning=tuning)
    if name == "pd_ff_gov":
        return PDFeedForward(model, traj, tuning=tuning, governor=True)
    if name == "open_loop":
        return OpenLoop(traj, 1.0 / model.experiment.sample_rate)
    raise ValueError(f"unknown controller {name!r}")


class _Plants:
    """Plant factory for one back-end: ``make(params)`` -> a fresh plant at the start.

    With ``controllers`` (``{regime: ControllerImage}``, the controller FMU of each regime's
    plan) the runs of :data:`~controllers.compiled_loop.COMPILED_CONTROLLERS` go through the
    compiled loop (:mod:`controllers.compiled_loop`: both FMUs stepped in C), the others
    through the Python loop against the same plant FMU."""

    def __init__(self, backend, image=None, controllers=None):
        self.backend = backend
        self.image = image
        self.controllers = controllers or {}

    def compiled(self, name, regime) -> bool:
        from .compiled_loop import COMPILED_CONTROLLERS

        return self.backend == "fmu" and name in COMPILED_CONTROLLERS and regime in self.controllers

    def make(self, params, phi0=None):
        """A plant at rest at ``phi0`` (the plan's start; None: ``params.phi0``)."""
        if self.backend == "fmu":
            return FmuPlant(self.image, params, phi0=phi0)
        return PythonPlant(params, phi0=phi0)

    def close(self):
        for im in (self.image, *self.controllers.values()):
            if im is not None:
                im.close()


class _LagLog:
    """A governed controller, forwarded, with its governor's lag logged after every step."""

    def __init__(self, controller):
        self.controller = controller
        self.lags = []

    def step(self, t, counts):
        u = self.controller.step(t, counts)
        self.lags.append(self.controller.lag)
        return u

    def __getattr__(self, name):
        return getattr(self.controller, name)


def _one_run(
    plants,
    name,
    model,
    plant_params,
    traj,
    tuning,
    rng=None,
    encoder_noise=0.0,
    load=None,
    settle=SETTLE,
    regime=None,
):
    """One closed loop of controller ``name``, ``settle`` s past the end of the reference,
    under the link load ``load`` (a :class:`controllers.loads.LoadSpec`, bound to the plant
    and the plan; None: no load).

    A governed controller that gave up time (``lag`` > 0 at the end) tracked a reference that
    ended ``lag`` later than the plan: the run is repeated (same plant, same noise: ``rng``
    is re-seeded from a copy of its state) over ``t_final + lag + settle``, so every
    controller gets the same settle time after the end of the reference it tracked.  The
    result's ``meta`` carries ``governor_lag`` and ``phi_tracked`` (the governed reference).
    """
    if plants.compiled(name, regime):
        return _compiled_run(
            plants, name, model, plant_params, traj, tuning, rng, encoder_noise, load, settle,
            regime,
        )  # fmt: skip
    state = None if rng is None else rng.bit_generator.state
    lag = 0.0
    for _ in range(2):
        c = _make_controller(name, model, traj, tuning)
        governed = getattr(c, "governor", False)
        ctl = _LagLog(c) if governed else c
        if state is not None:
            rng.bit_generator.state = state
        r = _run(
            plants,
            ctl,
            model,
            plant_params,
            traj,
            rng,
            encoder_noise,
            load,
            t_end=traj.t_final + settle + lag,
        )
        if not governed or c.lag == 0.0 or lag > 0.0:
            break
        lag = c.lag
    if governed:
        lags = np.asarray(ctl.lags + ctl.lags[-1:], float)
        r.meta["governor_lag"] = float(c.lag)
        r.meta["phi_tracked"] = np.asarray(traj.at(r.t - lags)[0], float)
    return r


def _compiled_start(name, model, regime, tuning) -> dict:
    """The controller FMU's start values that make it controller ``name``: backstepping by
    default, ``governor = 0`` without the governor, ``law = 1`` and the tuned gains for PD +
    feed-forward (tuned here when ``tuning`` is None, as :class:`PDFeedForward` does)."""
    if name.startswith("backstepping"):
        return {} if name == "backstepping" else {"governor": 0}
    if tuning is None:
        tuning = tune_pd(model, regime, 1.0 / model.experiment.sample_rate)
    return {"law": 1, "Kp": tuning.Kp, "Kd": tuning.Kd, "governor": int(name == "pd_ff_gov")}


def _compiled_run(
    plants, name, model, plant_params, traj, tuning, rng, encoder_noise, load, settle, regime
):
    """:func:`_one_run` through the compiled loop: the controller FMU of ``regime`` set to
    controller ``name`` (:func:`_compiled_start`) or the open-loop voltage table, the same
    noise draws, load and repeat of a governed run that gave up time."""
    from .compiled_loop import link_load, run_compiled

    dt = 1.0 / model.experiment.sample_rate
    m_ext = None if load is None else link_load(load.bind(plant_params, traj))
    if name == "open_loop":
        kw = {"u_table": OpenLoop(traj, dt).table}
    else:
        kw = {
            "controller": plants.controllers[regime],
            "controller_start": _compiled_start(name, model, regime, tuning),
        }
    governed = name in ("backstepping", "pd_ff_gov")
    state = None if rng is None else rng.bit_generator.state
    lag = 0.0
    for _ in range(2):
        if state is not None:
            rng.bit_generator.state = state
        r = run_compiled(
            plants.image,
            plant_params,
            traj,
            model,
            m_ext=m_ext,
            phi0=traj.meta.get("phi0"),
            encoder_noise=encoder_noise,
            rng=rng,
            t_end=traj.t_final + settle + lag,
            name=name,
            **kw,
        )
        lags = r.meta.pop("lags")
        r.meta.pop("c_seconds")
        if not governed or lags[-1] == 0.0 or lag > 0.0:
            break
        lag = float(lags[-1])
    if governed:
        r.meta["governor_lag"] = float(lags[-1])
        r.meta["phi_tracked"] = np.asarray(traj.at(r.t - lags)[0], float)
    return r


def _run(plants, c, model, plant_params, traj, rng, encoder_noise, load, t_end):
    pl = plants.make(plant_params, traj.meta.get("phi0"))
    m_ext = None if load is None else load.bind(plant_params, traj)
    try:
        return run_closed_loop(
            c, pl, traj, model, m_ext=m_ext, encoder_noise=encoder_noise, rng=rng, t_end=t_end
        )
    finally:
        pl.close()


def campaign_context(backend, fmu, model, trajs, tunings, controllers=None) -> dict:
    """What every campaign run shares, sent to each Dask worker once: the FMUs travel as
    bytes (53 kB the plant's), so workers need not see the client's file system.
    ``controllers``: ``{regime: controller FMU path}`` for the compiled loop."""
    ctx = {"backend": backend, "model": model, "trajs": trajs, "tunings": tunings}
    if backend == "fmu":
        ctx.update(fmu_name=Path(fmu).name, fmu_bytes=Path(fmu).read_bytes())
        ctx["controllers"] = {
            r: (Path(f).name, Path(f).read_bytes()) for r, f in (controllers or {}).items()
        }
    return ctx


def _context_plants(ctx) -> "_Plants":
    """The plant factory of a campaign context in this process (an FMU extracted once per
    worker process and FMU content, released by ``Campaign.close``)."""
    if ctx["backend"] != "fmu":
        return _Plants("python")
    from .compiled_loop import ControllerImage

    path = worker_file(ctx["fmu_name"], ctx["fmu_bytes"])
    ctls = {r: worker_file(name, data) for r, (name, data) in ctx.get("controllers", {}).items()}
    return worker_cached(
        ("plants", str(path), *sorted(map(str, ctls.values()))),
        lambda: _Plants(
            "fmu",
            FmuImage(path, tmpdir=path.parent),
            {r: ControllerImage(f, tmpdir=f.parent) for r, f in ctls.items()},
        ),
    )


def campaign_run(ctx, task):
    """One robustness or Monte-Carlo run on a worker: its metrics as a dict."""
    (kind, regime, key), name, pv, kw, seedseq = task
    r = _one_run(
        _context_plants(ctx),
        name,
        ctx["model"],
        pv,
        ctx["trajs"][regime],
        ctx["tunings"][regime],
        rng=np.random.default_rng(seedseq),
        regime=regime,
        **kw,
    )
    return compute_metrics(r).to_dict()


def _label(task):
    (kind, regime, key), name = task[0], task[1]
    what = f"robustness {key}" if kind == "rob" else f"Monte-Carlo {key + 1}"
    return f"regime {regime}: {what}: {name}"


@dataclass
class MonteCarloPlants:
    """Given Monte-Carlo plants (the same in every regime) and how they were made: what
    :func:`validate` runs instead of its U(0.8, 1.2) plants (the pipeline's draws from the
    identified covariance, :func:`sysid.uncertainty.draw_plants`)."""

    plants: list
    case: str = MC_COV_CASE
    source: str = MC_COV_SOURCE
    about: str = "Plants drawn from the identification's estimate and covariance"

    def __len__(self):
        return len(self.plants)


def campaign_tasks(
    plant, regimes, *, robustness=True, monte_carlo=0, seed=0, loads=DEFAULT_LOADS
) -> list:
    """The robustness and Monte-Carlo runs of :func:`validate`, in report order.

    Each task is ``((kind, regime, key), controller, plant params, run kwargs, SeedSequence)``.
    The controllers (:data:`CONTROLLERS` and :data:`VARIANTS`) of one case or sample share its
    plant and its seed (the same encoder noise: a fair comparison); seeds are
    ``SeedSequence([seed, regime]).spawn(n)`` per robustness case (child ``i`` does not
    depend on ``n``) and
    ``SeedSequence([seed, 2000 + regime]).spawn(N)`` per Monte-Carlo plant, so a sample's
    numbers do not depend on the other options or on the scheduling.  ``monte_carlo`` is a
    count (U(0.8, 1.2) plants around ``plant``) or :class:`MonteCarloPlants`; ``loads`` the
    load specs of the robustness rows (:func:`robustness_cases`).
    """
    tasks = []
    if robustness:
        for regime in regimes:
            cases = robustness_cases(plant, loads)
            for (case, pv, kw), ss in zip(cases, spawn_seeds([seed, regime], len(cases))):
                for name in CONTROLLERS + VARIANTS:
                    tasks.append((("rob", regime, case), name, pv, kw, ss))
    if monte_carlo:
        for regime in regimes:
            if isinstance(monte_carlo, MonteCarloPlants):
                plants = monte_carlo.plants
            else:
                rng = np.random.default_rng([seed, 1000 + regime])
                plants = monte_carlo_plants(plant, monte_carlo, rng)
            for i, (pv, ss) in enumerate(
                zip(plants, spawn_seeds([seed, 2000 + regime], len(plants)))
            ):
                for name in CONTROLLERS + VARIANTS:
                    tasks.append(
                        (("mc", regime, i), name, pv, {"encoder_noise": MC_NOISE_COUNTS}, ss)
                    )
    return tasks


def _open_fmu(fmu, base, tmpdir, say) -> tuple[Path, FmuImage]:
    """The plant FMU (built from ``base`` when ``fmu`` is None) extracted into ``tmpdir``."""
    if fmu is None:
        say("the plant FMU (built once per parameter set, then from the cache)")
        try:
            fmu = plant_fmu(base)  # built once per parameter set, then from the cache
        except Exception as e:  # no compiler, failed build: say what and where
            raise BuildError(f"cannot build the plant FMU: {e}") from None
    try:
        return Path(fmu), FmuImage(fmu, tmpdir=tmpdir)
    except (FileNotFoundError, ValueError) as e:
        raise UserError(str(e)) from None
    except Exception as e:
        raise UserError(f"{fmu}: not a readable FMU: {e}") from None


def plan_regimes(model, regimes, trajectories=None, headroom=None) -> tuple[dict, dict, dict]:
    """``(trajectories, PD tunings, unplanned)`` per regime: the given plans, or planned on
    ``model`` (:func:`controllers.planner.plan_moves`: from the nearest extreme position when
    the rig rests inside a regime; with ``headroom``, a fraction of the supply, instead of
    ``experiment.u_max``).  ``unplanned`` maps each regime that cannot be planned to the
    reason; the others go on.  Each plan's ``meta`` gains ``t_final_no_headroom``, the end of
    the same move planned at ``u_max = u_supply``: what the headroom costs in move time."""
    given = {r: t for r, t in (trajectories or {}).items() if r in regimes}
    planned, unplanned = plan_moves(
        model, [r for r in regimes if r not in given], headroom=headroom
    )
    trajs = {r: given[r] if r in given else planned[r] for r in regimes if r not in unplanned}
    tunings = {}
    for regime, traj in trajs.items():
        _cost_of_headroom(model, regime, traj)
        tunings[regime] = tune_pd(model, regime)
    return trajs, tunings, unplanned


def as_trajectories(trajectories) -> dict | None:
    """``{regime: Trajectory}`` of what a caller passed: a dict, a list (or tuple) of
    :class:`Trajectory` (each one's regime from its ``meta["regime"]``), one Trajectory, or
    None."""
    if trajectories is None or isinstance(trajectories, dict):
        items = (trajectories or {}).items()
    elif isinstance(trajectories, Trajectory):
        items = [(trajectories.meta.get("regime"), trajectories)]
    elif isinstance(trajectories, (list, tuple)):
        items = [(getattr(t, "meta", {}).get("regime"), t) for t in trajectories]
    else:
        raise UserError(
            "trajectories must be a dict {regime: Trajectory} or a list of Trajectory, got "
            f"{type(trajectories).__name__}"
        )
    out = {}
    for regime, t in items:
        if not isinstance(t, Trajectory):
            raise UserError(f"trajectories: expected a Trajectory, got {type(t).__name__}")
        if regime not in (1, 2):
            raise UserError(
                f"trajectories: a plan for regime {regime!r}; each needs regime 1 or 2 "
                "(as a dict key, or in its meta['regime'])"
            )
        if regime in out:
            raise UserError(f"trajectories: two plans for regime {regime}")
        out[int(regime)] = t
    return out if trajectories is not None else None


def headroom_warnings(model, trajs) -> list[str]:
    """:func:`controllers.planner.headroom_warning` of each plan that has one."""
    out = [headroom_warning(model, traj) for traj in trajs.values()]
    return [w for w in out if w]


def _cost_of_headroom(model, regime, traj) -> None:
    """``meta["t_final_no_headroom"]``: the move of ``traj`` planned at the supply voltage."""
    m = traj.meta
    if "t_final_no_headroom" in m or "phi0" not in m or "phi_target" not in m:
        return
    try:
        full = plan(
            model, regime, phi0=m["phi0"], phi1=m["phi_target"], u_max=model.experiment.u_supply,
            on_grid="slowdown" in m,
        )  # fmt: skip
    except PlanningError:
        return
    m["t_final_no_headroom"] = full.t_final
    m.setdefault("u_supply", float(model.experiment.u_supply))


def nominal_runs(plants, model, plant, trajs, tunings, say) -> list[RegimeRuns]:
    """Every controller (and variant) once per regime on the nominal plant."""
    out = []
    for regime, traj in trajs.items():
        rr = RegimeRuns(regime, traj, {}, {}, tunings[regime])
        for name in CONTROLLERS + VARIANTS:
            say(f"regime {regime}: {name}")
            r = _one_run(plants, name, model, plant, traj, tunings[regime], regime=regime)
            results, metrics = (
                (rr.results, rr.metrics)
                if name in CONTROLLERS
                else (rr.variant_results, rr.variant_metrics)
            )
            results[name], metrics[name] = r, compute_metrics(r)
        out.append(rr)
    return out


def campaign_rows(tasks, results, names=None) -> tuple[pd.DataFrame | None, pd.DataFrame | None]:
    """The robustness and Monte-Carlo tables of the campaign's results (in task order), of
    the controllers ``names`` (default: all)."""
    rob, mc = [], []
    for t, m in zip(tasks, results):
        kind, regime, key = t[0]
        if names is not None and t[1] not in names:
            continue
        if kind == "rob":
            rob.append({"regime": regime, "case": key, **m})
        else:
            mc.append({"regime": regime, "sample": key, **m})
    return (pd.DataFrame(rob) if rob else None), (pd.DataFrame(mc) if mc else None)


_NOTES = [
    "Controllers: backstepping (eq. 21 on the finite form, its speed from a Kalman filter "
    "that predicts with the adapted model under the applied voltage, one-sample delay "
    "compensated by a model prediction, friction sign smoothed as tanh(omega/omega_eps), the "
    "plant's scales and load estimated over the move and the load integrated at rest by its "
    "Lyapunov tuning function, and a reference governor), PD + feed-forward (planned voltage "
    "plus PD on a white-jerk Kalman estimate), and the open-loop time-optimal voltage. All "
    "read the FMU's encoder counts at 1 kHz; the voltage is clipped to the supply.",
    "Saturation: the plan uses u_max, the feedback has the headroom up to the supply. When "
    "backstepping's demand would exceed the supply, its reference governor slows the "
    "reference along the planned path (time scaling: the path speed is the largest whose "
    "demand, with the controller's model, fits the supply) instead of clipping: the time it "
    "gives up is lost, the move ends later, and every run is simulated 0.3 s past the end "
    "of the reference its controller tracked (the plan's end plus that lag). Idle, the "
    "governor leaves the voltages bit-identical. The comparison below runs the law without "
    "the governor (only clipped, no integrator to wind up) and PD + feed-forward with it. "
    "Eq. 22 (V2 decreasing) is only claimed where nothing saturates. V2 is evaluated on the "
    "true state; below the quantisation floor (one count of position, one count per sample "
    "of speed) its sample-to-sample changes are encoder noise, so the non-increasing "
    "fraction counts only the steps above it.",
]


def validate(
    model: DriveParams,
    plant: DriveParams | None = None,
    *,
    fmu=None,
    trajectories: dict | None = None,
    regimes=None,
    monte_carlo: int = 10,
    robustness: bool = True,
    seed: int = 0,
    backend: str = "fmu",
    campaign=None,
    progress=None,
    model_label: str | None = None,
    plant_label: str | None = None,
    workdir=None,
    headroom: float | None = None,
    loop: str = "compiled",
    loads=DEFAULT_LOADS,
) -> ValidationResult:
    """Co-simulate every controller against the plant, compute the metrics.

    Parameters
    ----------
    model : DriveParams of the controllers (and the planner).
    plant : DriveParams of the true rig (default: ``model``; with ``fmu`` and no ``plant``,
        the FMU's own parameter values).
    fmu : path of a plant FMU; default: built from ``plant`` with :func:`dsd_fmu.build_fmu`
        (kept in the cache directory by content: :func:`controllers.compiled_loop.plant_fmu`).
    trajectories : ``{regime: Trajectory}`` or a list of :class:`Trajectory` (each one's
        regime from its ``meta["regime"]``) to track (default: planned on ``model``, each
        regime's paper move from the nearest extreme position; a regime that cannot be
        planned is listed in ``unplanned`` and the warnings, the others are validated).
    regimes : the regimes to run (default: those of ``trajectories``, else 1 and 2, or 1 for
        a fixed-ratio drive).
    monte_carlo : random plants per regime, U(0.8, 1.2) around ``plant`` (0: none), or
        :class:`MonteCarloPlants` (given plants, e.g. drawn from an identification);
        robustness: the +-20 % cases (a stress test).
    backend : ``"fmu"`` (FMPy slave API) or ``"python"`` (compiled ZOH stepper, no FMU).
    campaign : :class:`controllers.campaign.Campaign` running the robustness and
        Monte-Carlo runs (a local Dask cluster, a scheduler, or serial); default: serial in
        this process.  The caller closes it.
    progress : callable ``progress(message)`` per run, or None.
    headroom : planned headroom, the fraction of the supply left to the feedback (default:
        ``experiment.u_max`` of ``model``; ignored for given ``trajectories``).
    loop : ``"compiled"`` (default): with the FMU back-end, backstepping and PD +
        feed-forward (each with and without its governor) and the open loop run as the
        controller FMU of each regime's plan
        (built here) against the plant FMU, both stepped in C
        (:mod:`controllers.compiled_loop`); ``"fmpy"``: every run stepped from Python
        through FMPy (the reference: the same numbers).
    loads : the load rows of the robustness section: specs of :mod:`controllers.loads`
        (``"constant:0.8V"`` or :class:`~controllers.loads.LoadSpec`; default one of each
        kind at its default magnitude).

    Returns
    -------
    ValidationResult
    """
    if backend not in ("fmu", "python"):
        raise UserError(f"backend must be 'fmu' or 'python', got {backend!r}")
    if loop not in ("compiled", "fmpy"):
        raise UserError(f"loop must be 'compiled' or 'fmpy', got {loop!r}")
    if not isinstance(monte_carlo, MonteCarloPlants) and monte_carlo < 0:
        raise UserError(f"monte_carlo must be >= 0, got {monte_carlo}")
    trajectories = as_trajectories(trajectories)
    loads = tuple(map(parse_load, loads))  # a bad spec fails before any run
    if regimes is None:
        regimes = (
            tuple(sorted(trajectories)) if trajectories else (1,) if model.fixed_ratio else (1, 2)
        )
    say = progress or (lambda msg: None)
    plant_given, fmu_given = plant is not None, fmu is not None
    image = None
    controllers = {}
    campaign = campaign if campaign is not None else Campaign(serial=True)
    with tempfile.TemporaryDirectory(prefix="dsd_validate_", dir=workdir) as tmp:
        try:
            if backend == "fmu":
                fmu, image = _open_fmu(fmu, plant if plant_given else model, tmp, say)
                if plant is None:
                    plant = params_from_fmu(image, model)
            plant = plant if plant is not None else model
            timing = {}
            clock = _Stopwatch(timing)
            trajs, tunings, unplanned = plan_regimes(model, regimes, trajectories, headroom)
            if not trajs:
                raise PlanningError(
                    "no regime can be planned on "
                    f"{model.source}: "
                    + "; ".join(f"regime {r}: {why}" for r, why in unplanned.items())
                )
            for r, why in unplanned.items():
                say(f"regime {r} is not validated: it cannot be planned: {why}")
            clock.lap("plan_and_tune")
            ctl_fmus = {}
            if backend == "fmu" and loop == "compiled":
                ctl_fmus = _controller_fmus(model, trajs, tmp, say)
                controllers = {r: _open_controller(f, tmp) for r, f in ctl_fmus.items()}
                clock.lap("controller_fmus")
            plants = _Plants(backend, image, controllers)
            runs = nominal_runs(plants, model, plant, trajs, tunings, say)
            clock.lap("nominal")
            if render.active() is not None:  # workers draw the nominal figures meanwhile
                for rr in runs:
                    regime_figures(rr)
                clock.lap("figures")
            # robustness and Monte-Carlo runs: independent tasks on the campaign (seeds fixed
            # per task: the result does not depend on the order or the number of workers)
            tasks = campaign_tasks(
                plant,
                tuple(trajs),
                robustness=robustness,
                monte_carlo=monte_carlo,
                seed=seed,
                loads=loads,
            )
            results = (
                campaign.map(
                    campaign_run,
                    tasks,
                    context=campaign_context(backend, fmu, model, trajs, tunings, ctl_fmus),
                    progress=say,
                    labels=[_label(t) for t in tasks],
                    # the nominal runs' mean CPU time per run (the same controllers; wall
                    # time on the shared cores says more of the load than of them): where the
                    # local cluster pays its start-up or not
                    cost=timing["nominal_cpu_s"] / max(1, _n_nominal(runs)) * len(tasks),
                )
                if tasks
                else []
            )
            clock.lap("campaign")
        finally:
            for im in (image, *controllers.values()):
                if im is not None:
                    im.close()
    rob, mc = campaign_rows(tasks, results, CONTROLLERS)
    rob_v, mc_v = campaign_rows(tasks, results, VARIANTS)
    return ValidationResult(
        title="Dual Smart Drive: closed-loop validation",
        model=model_label or str(model.source),
        plant=plant_label or _plant_label(backend, fmu, fmu_given, plant, plant_given),
        backend=(
            "Python ZOH stepper"
            if backend != "fmu"
            else "FMU via FMPy FMI 2 slave API"
            if loop == "fmpy"
            else "FMU (FMI 2): every controller as the controller FMU (backstepping, PD + "
            "feed-forward with law = 1) or the open loop's table, with the plant FMU "
            "stepped by the compiled master"
        ),
        regimes=runs,
        robustness=rob,
        monte_carlo=mc,
        mc_seed=seed,
        robustness_variants=rob_v,
        monte_carlo_variants=mc_v,
        **(
            {
                "mc_case": monte_carlo.case,
                "mc_source": monte_carlo.source,
                "mc_about": monte_carlo.about,
            }
            if isinstance(monte_carlo, MonteCarloPlants)
            else {}
        ),
        notes=_NOTES + ([f"Robustness and Monte-Carlo runs: {campaign.where}."] if tasks else []),
        timing={
            **timing,
            **_run_counts(runs, trajs, tasks, results, model),
            "campaign": campaign.where,
        },
        warnings=headroom_warnings(model, trajs)
        + [
            f"regime {r} is not validated: it cannot be planned: {why}"
            for r, why in unplanned.items()
        ],
        unplanned=unplanned,
    )


def _n_nominal(runs) -> int:
    return sum(len(rr.results) + len(rr.variant_results) for rr in runs)


class _Stopwatch:
    """``lap(name)`` records ``name_s`` (wall) and ``name_cpu_s`` (this process's CPU; the
    2 cores are shared, so wall time alone says little) since the last lap into ``into``."""

    def __init__(self, into: dict):
        self.into = into
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def lap(self, name: str) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        self.into[f"{name}_s"] = wall - self.wall
        self.into[f"{name}_cpu_s"] = cpu - self.cpu
        self.wall, self.cpu = wall, cpu


def _run_counts(runs, trajs, tasks, results, model) -> dict:
    """Runs, samples and plant FMU steps of a validation: each run has one sample per
    ``dt`` over ``t_final + settle`` (plus the first), the FMU one step fewer; a governed run
    that gave up time ran twice, the second time ``governor_lag`` longer."""
    dt = 1.0 / model.experiment.sample_rate
    samples = steps = n = 0
    for rr in runs:
        for r in {**rr.results, **rr.variant_results}.values():
            lag = float(r.meta.get("governor_lag", 0.0))
            for t_end in (trajs[rr.regime].t_final + SETTLE,) + ((r.t[-1],) if lag > 0 else ()):
                k = int(round(t_end / dt))
                n, samples, steps = n + 1, samples + k + 1, steps + k
    for task, m in zip(tasks, results):
        lag = float(m.get("governor_lag") or 0.0)
        t_final = trajs[task[0][1]].t_final
        settle = task[3].get("settle", SETTLE)
        for t_end in (t_final + settle,) + ((t_final + settle + lag,) if lag > 0 else ()):
            k = int(round(t_end / dt))
            n, samples, steps = n + 1, samples + k + 1, steps + k
    return {"runs": n, "samples": samples, "fmu_steps": steps, "dt": dt}


def _controller_fmus(model, trajs, tmpdir, say) -> dict:
    """The controller FMU of each regime's plan (``{regime: path}``): from the cache of
    :func:`controllers.compiled_loop.controller_fmu`, or built side by side (each build is
    a C compile)."""
    from concurrent.futures import ThreadPoolExecutor

    from .compiled_loop import controller_fmu

    say("building the controller FMUs")

    def build(regime):
        try:
            return controller_fmu(model, trajs[regime])
        except UserError:
            raise
        except Exception as e:  # no compiler, failed build: say what and where
            raise BuildError(f"cannot build the controller FMU of regime {regime}: {e}") from None

    with ThreadPoolExecutor(max(1, len(trajs))) as ex:
        return dict(zip(trajs, ex.map(build, trajs)))


def _open_controller(path, tmpdir):
    from .compiled_loop import ControllerImage

    return ControllerImage(path, tmpdir=tmpdir)


def _plant_label(backend, fmu, fmu_given, plant, plant_given):
    if backend != "fmu":
        return str(plant.source)
    if fmu_given and plant_given:
        return f"{fmu} with the parameters of {plant.source} (set by name)"
    if fmu_given:
        return f"{fmu} (its own parameter values)"
    return f"FMU built from {plant.source}"


def write_validation(v: ValidationResult, out_dir) -> None:
    """``report.html``, ``metrics.json``, ``logs/*.csv`` and ``timing.json`` (where the time
    went: :attr:`ValidationResult.timing` and the report) into a new directory, atomically."""
    with atomic_dir(out_dir) as tmp:
        tmp = Path(tmp)
        logs = tmp / "logs"
        logs.mkdir()
        for rr in v.regimes:
            rr.trajectory.save(logs / f"regime{rr.regime}_reference.csv")
            for name, r in {**rr.results, **rr.variant_results}.items():
                r.to_pandas().to_csv(
                    logs / f"regime{rr.regime}_{name}.csv", index=False, float_format="%.10g"
                )
        rob, mc = v.all_robustness(), v.all_monte_carlo()
        if rob is not None:
            rob.to_csv(logs / "robustness.csv", index=False, float_format="%.8g")
        if mc is not None:
            mc.to_csv(logs / "monte_carlo.csv", index=False, float_format="%.8g")
        (tmp / "metrics.json").write_text(json.dumps(v.to_json(), indent=2))
        clock = _Stopwatch(v.timing)
        write_report(tmp / "report.html", v)
        clock.lap("report")
        (tmp / "timing.json").write_text(json.dumps(v.timing, indent=2))


def n_runs(n_regimes, robustness, monte_carlo, n_loads=None):
    """Number of progress ticks of :func:`validate` (runs plus the FMU build), with
    ``n_loads`` load rows in the robustness section (default: one of each kind)."""
    n_loads = len(DEFAULT_LOADS) if n_loads is None else n_loads
    per = len(CONTROLLERS) + len(VARIANTS)
    n_rob = 2 * len(PARAM_GROUPS) + 1 + n_loads
    n = n_regimes * per * (1 + (n_rob if robustness else 0) + monte_carlo)
    return n + 1
