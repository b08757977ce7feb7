"""Wall time of ``dsd pipeline`` end to end, where it goes, and its floor (issue 22: second
run <= 15 s, first run with cold caches <= 30 s, on 2 cores).

Runs the command in a fresh interpreter (imports, numba cache loading and the C builds
included) on the shipped ``data/``: a first run with cold caches (a new, empty
``NUMBA_CACHE_DIR`` and ``DSD_CACHE_DIR``: what a fresh clone sees), then ``--repeat`` warm
runs on the same caches.  Per run it prints the wall and CPU time, the stage times the
pipeline records in ``OUT/index.html`` (identify, fmu, plan, validate, index) and the
validation's own parts (``OUT/validation/timing.json``: planning and PD tuning, controller
FMU builds, nominal runs, the campaign, the report; wall and CPU) with its number of runs,
samples and plant FMU steps, and the load average (the 2 cores are shared: a loaded machine
stretches wall time, not CPU time).

The floor: the plant FMU's ``doStep`` and the controller FMU's ``doStep`` are timed here, in
this run, in C (:func:`controllers.compiled_loop.step_costs`, the paper's move at 1 kHz);
``floor = samples x (doStep + controller step)`` is what the validation's runs cost at the
least, and each part's ratio to it is printed.

``--baseline REF`` runs the same on the code of git revision REF (``git archive`` into a
temporary folder, put first on ``PYTHONPATH``) in the same invocation, and prints this tree's
time over the baseline's per stage.  ``--real-rig``: a folder with ``rig.toml`` and the logs
only (no truth file), 50 draws by default, and the same folder with ``--monte-carlo 0`` as the
peer (what the draws cost).

    .venv/bin/python benchmarks/bench_pipeline.py [--baseline main] [--repeat R]
                                                  [--monte-carlo N] [--real-rig]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from baseline import archive  # benchmarks/ is on sys.path when a script runs

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"
GOAL_WARM, GOAL_COLD = 15.0, 30.0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--monte-carlo", type=int, default=None, help="passed to dsd pipeline")
    ap.add_argument("--repeat", type=int, default=1, help="warm runs after the cold one")
    ap.add_argument("--baseline", metavar="REF", help="also run git revision REF (e.g. main)")
    ap.add_argument(
        "--real-rig",
        action="store_true",
        help="rig.toml and logs only (no truth file), 50 draws by default, peer: 0 draws",
    )
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        data = DATA
        if args.real_rig:
            data = work / "rig"
            (data / "logs").mkdir(parents=True)
            shutil.copy(DATA / "rig.toml", data)
            for f in (DATA / "logs").glob("*.csv"):
                shutil.copy(f, data / "logs")
        mc = (50 if args.monte_carlo is None else args.monte_carlo) if args.real_rig else None
        mc = args.monte_carlo if mc is None else mc
        trees = {"this tree": ROOT}
        if args.baseline:
            trees[f"baseline {args.baseline}"] = archive(args.baseline, work / "baseline")
        results = {}
        for label, tree in trees.items():
            print(f"== {label} ({tree if tree != ROOT else 'the working tree'})")
            results[label] = _series(tree, data, mc, args.repeat, work / label.replace(" ", "_"))
            if args.real_rig:
                peer = _series(tree, data, 0, 0, work / (label.replace(" ", "_") + "_peer"))
                w, p = results[label]["warm"] or results[label]["cold"], peer["cold"]
                print(
                    f"  {mc} draws: {w['wall']:.1f} s against {p['wall']:.1f} s without them "
                    f"(ratio {w['wall'] / p['wall']:.2f})"
                )
        this = results["this tree"]
        _floor(this)
        print("== goals (this tree)")
        cold, warm = this["cold"], this["warm"] or this["cold"]
        print(
            f"  first run (cold caches) {cold['wall']:.1f} s: goal {GOAL_COLD:g} s "
            f"{'met' if cold['wall'] <= GOAL_COLD else 'NOT met'}; second run "
            f"{warm['wall']:.1f} s: goal {GOAL_WARM:g} s "
            f"{'met' if warm['wall'] <= GOAL_WARM else 'NOT met'}"
        )
        for label, res in results.items():
            if label == "this tree":
                continue
            print(f"== this tree / {label} (same machine, this invocation)")
            for which in ("cold", "warm"):
                a, b = this[which], res[which]
                if not a or not b:
                    continue
                print(
                    f"  {which}: wall {a['wall']:.1f} / {b['wall']:.1f} s = "
                    f"{a['wall'] / b['wall']:.2f}; CPU {a['cpu']:.1f} / {b['cpu']:.1f} s = "
                    f"{a['cpu'] / b['cpu']:.2f}"
                )
                for k in a["stages"]:
                    if k in b["stages"] and b["stages"][k] > 0:
                        print(
                            f"    {k:10s} {a['stages'][k]:7.2f} / {b['stages'][k]:7.2f} s = "
                            f"{a['stages'][k] / b['stages'][k]:.2f}"
                        )


def _series(tree: Path, data: Path, mc, repeat: int, work: Path) -> dict:
    """A cold run (fresh caches) and ``repeat`` warm ones of the pipeline of ``tree``."""
    work.mkdir(parents=True)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    env["NUMBA_CACHE_DIR"] = str(work / "numba_cache")
    env["DSD_CACHE_DIR"] = str(work / "dsd_cache")
    cold = _run(tree, data, mc, env, "first run, cold caches")
    warm = [_run(tree, data, mc, env, f"run {i + 2}, warm caches") for i in range(repeat)]
    return {"cold": cold, "warm": min(warm, key=lambda r: r["wall"]) if warm else None}


def _run(tree: Path, data: Path, mc, env, what) -> dict:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "out"
        cmd = [sys.executable, "-m", "dsd_cli", "pipeline", str(data), "-o", str(out), "--quiet"]
        if mc is not None:
            cmd += ["--monte-carlo", str(mc)]
        load0 = os.getloadavg()[0]
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, env=env, cwd=d)
        wall = time.perf_counter() - t0
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
        st = out / "timing.json"  # every stage, the index's own included (older trees: none)
        stages = (
            json.loads(st.read_text())
            if st.is_file()
            else {
                k: float(v)
                for k, v in re.findall(
                    r"<li>(\w+): ([0-9.]+) s</li>", (out / "index.html").read_text()
                )
            }
        )
        tf = out / "validation" / "timing.json"
        timing = json.loads(tf.read_text()) if tf.is_file() else {}
    print(f"  {what}: wall {wall:.1f} s, CPU {cpu:.1f} s, load average {load0:.2f} at start")
    tot = stages.get("total", wall)
    for k, v in stages.items():
        if k != "total":
            print(f"    {k:10s} {v:7.2f} s  {100 * v / tot:5.1f} %")
    print(f"    in-process total {tot:.2f} s; start-up and imports {wall - tot:.2f} s")
    parts = [k[:-2] for k in timing if k.endswith("_s") and not k.endswith("_cpu_s")]
    if parts:
        print(
            "    validate: "
            + ", ".join(
                f"{k} {timing[k + '_s']:.2f} s (CPU {timing.get(k + '_cpu_s', float('nan')):.2f})"
                for k in parts
            )
        )
        print(
            f"    validate: {timing['runs']} runs, {timing['samples']} samples, "
            f"{timing['fmu_steps']} plant FMU steps; campaign: {timing['campaign']}"
        )
    return {"wall": wall, "cpu": cpu, "stages": stages, "timing": timing}


def _floor(res) -> None:
    """Time the two FMUs' doStep here, print the floor and each part's ratio to it."""
    from controllers.closed_loop import FmuImage
    from controllers.compiled_loop import ControllerImage, step_costs
    from controllers.fmu import build_controller
    from controllers.planner import default_move
    from dsd_fmu.fmu import build_fmu
    from dsd_fmu.params import nominal

    p = nominal()
    with tempfile.TemporaryDirectory() as d:
        traj = default_move(p, 1)
        plant = FmuImage(build_fmu(p, Path(d) / "plant.fmu"), tmpdir=d)
        ctl = ControllerImage(build_controller(p, Path(d) / "c.fmu", trajectory=traj), tmpdir=d)
        best = step_costs(plant, p, ctl, traj)
        plant.close()
        ctl.close()
    step = sum(best)
    print(
        f"== floor: plant doStep {best[0] * 1e6:.2f} us + controller step "
        f"{best[1] * 1e6:.2f} us = {step * 1e6:.2f} us a sample (the C master's loop on the "
        "paper's regime-1 move, best of 5, this run)"
    )
    for which in ("cold", "warm"):
        r = res[which]
        if not r or not r["timing"]:
            continue
        t = r["timing"]
        floor = t["samples"] * step
        line = f"  {which}: {t['samples']} samples x {step * 1e6:.2f} us = floor {floor:.2f} s; "
        line += f"validate stage {r['stages'].get('validate', float('nan')) / floor:.1f} x floor"
        runs = t.get("nominal_s", 0.0) + t.get("campaign_s", 0.0)
        runs_cpu = t.get("nominal_cpu_s", 0.0) + t.get("campaign_cpu_s", 0.0)
        line += f"; its runs (nominal + campaign) {runs:.2f} s = {runs / floor:.1f} x floor"
        line += f" (CPU of this process {runs_cpu:.2f} s = {runs_cpu / floor:.1f} x)"
        print(line)


if __name__ == "__main__":
    main()
