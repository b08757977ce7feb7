"""Families of plants (issue 19): the backstepping controller against random plants around
two models, the fraction within the bands, and its step cost.

Models: the sample rig's nominal model (``data/nominal.toml``: 1 kHz crank drive, both
regimes, what ``dsd validate`` runs by default) and the Inteco servo as ``dsd identify`` gets it
from ``data/inteco`` (100 Hz, fixed ratio: ``sysid.identify`` on the folder's logs with its
``rig.toml``, as ``dsd pipeline`` calls it).  The controller and the planner keep the model;
each plant draws every factor at once (one factor per group, uniform):

* inertia x[0.65, 1.35] (J_M, J_1, J_2), motor constant x[0.8, 1.2] (k_m = k_E),
  dry friction x[0.4, 1.6] (M_FR_i), viscous x[0.5, 2] (b_M, b_i), R_M x[1, 1.3];
* a constant link load from the start whose holding voltage is up to 1 V, random sign
  (``controllers.loads``: ``constant:VV`` bound to the drawn plant and the plan);
* for the noisy run, encoder noise of standard deviation U(0, 3] counts.

Each plant runs each regime's planned move (``controllers.planner.default_move``) twice on
the Python plant, without and with the noise, until the plan's end plus max(0.6 s, 60
samples) (``controllers.results.band_settle``).  Bands: without noise |final| <= 0.5 count
and overshoot <= 1 count; with noise |final| <= 1 count and overshoot <= 3 counts; |u| <= the
supply in both.  The controller is built as ``dsd validate`` builds it (the public
``Backstepping(model, trajectory)`` and its ``step(t, counts)``), so the bench runs unchanged
on a new law.  The step cost is the best of 5 passes of a fresh controller stepped through
the encoder readings of a nominal closed loop (at least 20 000 steps per pass).

Two diagnostics per model say where the failures come from:

* how many plant-regimes could stop within a count of the target braking at the supply
  from the plan's switch state (:func:`stop_past_counts`), and the pass fraction among them
  and among the others: a plant that cannot must be slowed before the switch, on an
  estimate of its braking made before it brakes;
* how well the controller's adaptation (where it has one, ``adapt_state``) estimated the
  torque-per-inertia scale ``alpha = s_k / (s_J s_R)``, and how its error correlates with the
  load: where the voltage and a constant torque enter alike (a fixed ratio at a saturated
  voltage), the two cannot be told apart until the voltage changes.

    .venv/bin/python benchmarks/bench_control_families.py [--n 200] [--seed 0] [--csv OUT]
        [--models rig,inteco] [--workers N]

Runs on a :class:`controllers.campaign.Campaign`: serial in this process (default), or a
local Dask cluster of ``--workers N`` processes; it prints which and the wall time.  Serial
is the default because it is faster here: a plant-regime takes about 0.15 s, and the
cluster's start and its workers' warm-up cost more than the second core gains (measured with
50 plants per model on the 2 shared cores: 21 s serial, 56 s on 2 workers).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

import numpy as np

from controllers import Backstepping
from controllers.campaign import Campaign, spawn_seeds
from controllers.adaptation import ADAPT_STATE
from controllers.closed_loop import PythonPlant, run_closed_loop
from controllers.loads import LoadSpec
from controllers.metrics import compute_metrics
from controllers.planner import default_move
from controllers.results import band_settle
from dsd_fmu.errors import ParamError
from dsd_fmu.params import POSITIVE_FLOOR, nominal

DATA = Path(__file__).resolve().parents[1] / "data"
#: The factors a plant draws: name -> (dotted keys, low, high).
FACTORS = {
    "inertia": (("motor.J_M", "link.regime1.J", "link.regime2.J"), 0.65, 1.35),
    "motor constant": (("motor.k_m", "motor.k_E"), 0.8, 1.2),
    "dry friction": (("link.regime1.M_FR", "link.regime2.M_FR"), 0.4, 1.6),
    "viscous": (("motor.b_M", "link.regime1.b", "link.regime2.b"), 0.5, 2.0),
    "R_M": (("motor.R_M",), 1.0, 1.3),
}
LOAD_VOLTS = 1.0  # largest |holding voltage| of the constant load
NOISE_MAX = 3.0  # largest encoder noise (counts, standard deviation)
#: Bands per run: (|final| counts, overshoot counts).
BANDS = {"clean": (0.5, 1.0), "noisy": (1.0, 3.0)}
COST_GOAL_US = 20.0
#: The adaptation's estimates put in the CSV (controllers.adaptation.ADAPT_STATE).
ESTIMATES = ("alpha", "beta", "gamma", "lam")


def rig_model():
    """The sample rig's nominal model (``data/nominal.toml``)."""
    return nominal()


def inteco_model(say):
    """The Inteco servo identified from ``data/inteco`` as ``dsd pipeline``/``identify`` do."""
    from controllers.pipeline import find_inputs
    from sysid import identify, load_rig

    inp = find_inputs(DATA / "inteco")
    say(f"identifying the Inteco servo from {len(inp.fit)} logs of data/inteco")
    return identify(inp.fit, load_rig(inp.rig), validate_paths=inp.held_out, starts=3).params


def _own_keys(p, keys):
    """The keys of a group that hold a value of their own on drive ``p`` (defined, not the
    placeholder of a fixed-ratio drive's link inertia)."""
    out = []
    for k in keys:
        try:
            v = p.get(k)
        except ParamError:
            continue
        if v is not None and v != POSITIVE_FLOOR:
            out.append(k)
    return out


def draw(model, rng) -> dict:
    """One plant's factors, its load's holding voltage (V) and its noise (counts)."""
    d = {name: float(rng.uniform(lo, hi)) for name, (_, lo, hi) in FACTORS.items()}
    d["load_V"] = float(rng.choice((-1.0, 1.0)) * rng.uniform(0.0, LOAD_VOLTS))
    d["noise"] = float(NOISE_MAX * (1.0 - rng.uniform()))  # (0, 3]
    return d


def plant_of(model, f):
    """The plant of drawn factors ``f`` around ``model``."""
    vals = {}
    for name, (keys, _, _) in FACTORS.items():
        vals.update({k: model.get(k) * f[name] for k in _own_keys(model, keys)})
    return model.with_values(vals)


def stop_past_counts(plant, traj, load_nm, h=1e-4, u_brake=None) -> float:
    """Where ``plant`` stops, in counts past the plan's target (negative: short of it), when it
    brakes at ``u_brake`` (default the full supply) from the plan's switch state with its load
    (link torque, N m): RK4 steps of ``h``
    (s), the dry friction against the motion, until the speed turns (the last step cut
    linearly).  Positive: a controller still on the plan at its switch overshoots at least
    that much, so it must leave the plan earlier, on an estimate of the plant's braking made
    before the plant brakes.  ``h`` = 0.1 ms costs under 0.01 count."""
    from dsd_fmu.dynamics import terms_nb

    meta = traj.meta
    d = float(meta["direction"])
    phi, om = (float(v) for v in meta["switch_state"])
    u = -d * (plant.experiment.u_supply if u_brake is None else u_brake)
    P = plant.vector()

    def acc(p, o):
        M, A, F = terms_nb(p, o, u, load_nm, P)
        return (A - F * d) / M

    for _ in range(1_000_000):
        k1p, k1o = om, acc(phi, om)
        k2p, k2o = om + 0.5 * h * k1o, acc(phi + 0.5 * h * k1p, om + 0.5 * h * k1o)
        k3p, k3o = om + 0.5 * h * k2o, acc(phi + 0.5 * h * k2p, om + 0.5 * h * k2o)
        k4p, k4o = om + h * k3o, acc(phi + h * k3p, om + h * k3o)
        p1 = phi + h / 6.0 * (k1p + 2 * k2p + 2 * k3p + k4p)
        o1 = om + h / 6.0 * (k1o + 2 * k2o + 2 * k3o + k4o)
        if d * o1 <= 0.0:
            phi += (p1 - phi) * om / (om - o1)
            break
        phi, om = p1, o1
    target = float(meta["phi_final"])
    return d * (phi - target) * plant.encoder.counts_per_rev / (2.0 * math.pi)


def run_one(ctx, task) -> dict:
    """Both runs (clean, noisy) of one plant and regime: the row of the table."""
    label, i, regime, f, seed = task
    model, traj = ctx["models"][label], ctx["trajs"][(label, regime)]
    plant = plant_of(model, f)
    load = LoadSpec("constant", f["load_V"], "V").bind(plant, traj)
    t_end = traj.t_final + band_settle(model.experiment.sample_rate)
    row = {"model": label, "plant": i, "regime": regime, **f, "load_Nm": load.torque_nm}
    row["stop_past"] = stop_past_counts(plant, traj, load.torque_nm)
    # the scales the controller's adaptation estimates: torque / inertia, back-EMF / inertia
    s_k, s_j, s_r = f["motor constant"], f["inertia"], f["R_M"]
    row.update(alpha=s_k / (s_j * s_r), beta=s_k * s_k / (s_j * s_r))
    us = model.experiment.u_supply
    for kind, noise in (("clean", 0.0), ("noisy", f["noise"])):
        ctl = Backstepping(model, traj)
        r = run_closed_loop(
            ctl,
            PythonPlant(plant),
            traj,
            model,
            t_end=t_end,
            m_ext=load,
            encoder_noise=noise,
            rng=np.random.default_rng(seed),
        )
        m = compute_metrics(r)
        est = getattr(ctl, "adapt_state", None)
        if kind == "clean" and est is not None:  # the adapted scales (controllers.adaptation)
            row.update({f"{k}_hat": float(est[ADAPT_STATE.index(k)]) for k in ESTIMATES})
        fb, ob = BANDS[kind]
        ok_f = bool(abs(m.final_counts) <= fb)
        ok_o = bool(m.overshoot_counts <= ob)
        ok_u = bool(m.u_peak <= us + 1e-9)
        row.update(
            {
                f"{kind}_final": m.final_counts,
                f"{kind}_overshoot": m.overshoot_counts,
                f"{kind}_u_peak": m.u_peak,
                f"{kind}_final_ok": ok_f,
                f"{kind}_overshoot_ok": ok_o,
                f"{kind}_u_ok": ok_u,
                f"{kind}_badness": max(
                    abs(m.final_counts) / fb, m.overshoot_counts / ob, m.u_peak / us
                ),
            }
        )
    row["all_ok"] = all(row[f"{k}_{b}_ok"] for k in BANDS for b in ("final", "overshoot", "u"))
    return row


def step_cost(model, traj, min_steps=20000, passes=5) -> float:
    """Best microseconds per ``step`` of a fresh controller over the readings of a nominal run."""
    r = run_closed_loop(Backstepping(model, traj), PythonPlant(model), traj, model)
    counts = r.encoder[:-1].tolist()
    dt = 1.0 / model.experiment.sample_rate
    times = [k * dt for k in range(len(counts))]
    reps = max(1, math.ceil(min_steps / len(counts)))
    best = math.inf
    for _ in range(passes):
        ctls = [Backstepping(model, traj) for _ in range(reps)]
        t0 = time.perf_counter()
        for c in ctls:
            step = c.step
            for t, n in zip(times, counts):
                step(t, n)
        best = min(best, (time.perf_counter() - t0) / (reps * len(counts)) * 1e6)
    return best


def tasks_of(label, model, regimes, n, seed, index):
    rng = np.random.default_rng([seed, index])
    draws = [draw(model, rng) for _ in range(n)]
    seeds = spawn_seeds([seed, index, 1], n)
    return [(label, i, r, draws[i], seeds[i]) for i in range(n) for r in regimes]


def _pct(x) -> str:
    return f"{100.0 * float(np.mean(x)):.1f} %"


def table(label, rows, regimes, cost, say=print):
    """The printed table of one model: pass fractions per band and regime, the worst cases."""
    n = len({r["plant"] for r in rows})
    say(f"\n## {label}: {n} plants, {len(rows)} plant-regimes, 2 runs each")
    head = ["band"] + [f"regime {g}" for g in regimes] + ["all"]
    lines = [
        ("clean |final| <= 0.5 count", "clean_final_ok"),
        ("clean overshoot <= 1 count", "clean_overshoot_ok"),
        ("noisy |final| <= 1 count", "noisy_final_ok"),
        ("noisy overshoot <= 3 counts", "noisy_overshoot_ok"),
        ("|u| <= supply", None),
        ("every band", "all_ok"),
    ]
    say("| " + " | ".join(head) + " |")
    say("|" + "---|" * len(head))
    for name, key in lines:

        def ok(r, key=key):
            return r[key] if key else r["clean_u_ok"] and r["noisy_u_ok"]

        cells = [_pct([ok(r) for r in rows if r["regime"] == g]) for g in regimes]
        say(f"| {name} | " + " | ".join(cells) + f" | {_pct([ok(r) for r in rows])} |")
    say(f"| step cost | {cost:.1f} us (goal <= {COST_GOAL_US:g} us) |")
    can = [r for r in rows if r["stop_past"] <= BANDS["clean"][1]]
    say(
        f"\nplants that can stop within a count of the target braking at the supply from the "
        f"plan's switch state: {len(can)} of {len(rows)} plant-regimes; every band among "
        f"them {_pct([r['all_ok'] for r in can]) if can else 'n/a'}, among the others "
        f"{_pct([r['all_ok'] for r in rows if r not in can]) if len(can) < len(rows) else 'n/a'}"
    )
    est = [r for r in rows if "alpha_hat" in r]
    if len(est) > 2:
        err = np.array([r["alpha_hat"] / r["alpha"] - 1.0 for r in est])
        load = np.array([r["load_V"] for r in est])
        say(
            f"torque/inertia estimate alpha_hat/alpha - 1: median |.| {np.median(abs(err)):.1%},"
            f" p95 {np.percentile(abs(err), 95):.1%}; correlation with the load's holding "
            f"voltage {np.corrcoef(err, load)[0, 1]:+.2f}"
        )
    worst = sorted(rows, key=lambda r: -max(r["clean_badness"], r["noisy_badness"]))[:5]
    say("\nworst cases (final / overshoot counts, peak V; clean | noisy):")
    for r in worst:
        fac = ", ".join(f"{k} x{r[k]:.2f}" for k in FACTORS)
        say(
            f"  plant {r['plant']} regime {r['regime']}: clean {r['clean_final']:+.2f} / "
            f"{r['clean_overshoot']:.2f} / {r['clean_u_peak']:.2f} V | noisy "
            f"{r['noisy_final']:+.2f} / {r['noisy_overshoot']:.2f} / {r['noisy_u_peak']:.2f} V "
            f"(noise {r['noise']:.2f} counts); {fac}, load {r['load_V']:+.2f} V "
            f"({r['load_Nm']:+.3g} N m)"
        )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200, help="plants per model (default 200)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--csv", metavar="OUT", help="write one row per plant and regime")
    ap.add_argument("--models", default="rig,inteco", help="comma-separated: rig, inteco")
    ap.add_argument(
        "--workers",
        type=int,
        default=0,
        help="local Dask workers (default 0: serial, in this process: faster on 2 shared cores)",
    )
    args = ap.parse_args(argv)
    if args.n < 1:
        ap.error(f"--n must be >= 1, got {args.n}")
    names = [m.strip() for m in args.models.split(",") if m.strip()]
    bad = [m for m in names if m not in ("rig", "inteco")]
    if bad or not names:
        ap.error(f"--models: unknown {bad} (known: rig, inteco)")

    def say(msg):
        print(msg, file=sys.stderr)

    models = {}
    if "rig" in names:
        models["sample rig (nominal, 1 kHz crank)"] = rig_model()
    if "inteco" in names:
        models["Inteco servo (identified, 100 Hz fixed ratio)"] = inteco_model(say)
    regimes = {k: (1,) if m.fixed_ratio else (1, 2) for k, m in models.items()}
    trajs = {(k, r): default_move(m, r) for k, m in models.items() for r in regimes[k]}
    tasks = []
    for index, (k, m) in enumerate(models.items()):
        tasks += tasks_of(k, m, regimes[k], args.n, args.seed, index)
    rows = _run(tasks, {"models": models, "trajs": trajs}, args, say)
    for k, m in models.items():
        cost = step_cost(m, trajs[(k, regimes[k][0])])
        table(k, [r for r in rows if r["model"] == k], regimes[k], cost)
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        say(f"wrote {args.csv} ({len(rows)} rows)")


def _run(tasks, ctx, args, say):
    """The rows of every task on the campaign, with a progress bar on stderr."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    bar = tqdm(total=len(tasks), file=sys.stderr, desc="plants", unit="plant-regime")
    serial = args.workers == 0
    with Campaign(serial=serial, n_workers=max(args.workers, 1), say=say) as c:
        rows = c.map(run_one, tasks, context=ctx, progress=lambda msg: bar.update(1))
        where = c.where
    bar.close()
    print(f"ran {len(tasks)} plant-regimes x 2 runs on {where} in {time.perf_counter() - t0:.1f} s")
    return rows


if __name__ == "__main__":
    main()
