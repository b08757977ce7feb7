"""200 closed-loop runs (``dsd validate``'s Monte-Carlo runs) serially and on a local Dask
cluster with 2 worker processes: wall times, the speed-up and whether the metrics are equal.

The runs are the Monte-Carlo runs of ``dsd validate`` (random plants U(0.8, 1.2) x nominal,
1 count of encoder noise, backstepping / PD + FF / open loop), on the short regime-2 move,
through the plant FMU (``--backend fmu``, default) or the Python stepper. Both sides run the
same task function on the same tasks; the Dask wall time is given without and with the
cluster's start and close (the cluster is started once per command in ``dsd validate``).

    .venv/bin/python benchmarks/bench_dask_sweep.py [--runs 200] [--backend fmu|python]
                                                     [--workers 2] [--repeat 1]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path


def _equal(a, b) -> bool:
    """Metric dicts equal, NaN equal to NaN (bitwise identity of the numbers)."""
    if a.keys() != b.keys():
        return False
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
            continue
        if x != y:
            return False
    return True


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--backend", choices=("fmu", "python"), default="fmu")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from controllers.campaign import Campaign
    from controllers.validation import campaign_context, campaign_run, campaign_tasks
    from controllers.pid import tune_pd
    from controllers.planner import plan
    from dsd_fmu.params import nominal

    p = nominal()
    regime = 2
    n_plants = math.ceil(args.runs / 3)  # three controllers per random plant
    tasks = campaign_tasks(p, (regime,), robustness=False, monte_carlo=n_plants, seed=args.seed)[
        : args.runs
    ]
    trajs, tunings = {regime: plan(p, regime)}, {regime: tune_pd(p, regime)}
    with tempfile.TemporaryDirectory(prefix="bench_dask_") as d:
        fmu = None
        if args.backend == "fmu":
            from dsd_fmu.fmu import build_fmu

            fmu = build_fmu(p, Path(d) / "plant.fmu", fmi_version=2)
        ctx = campaign_context(args.backend, fmu, p, trajs, tunings)
        print(
            f"{len(tasks)} closed-loop runs, regime {regime} ({trajs[regime].t_final:.3f} s "
            f"move + 0.3 s), backend {args.backend}, {os.cpu_count()} CPUs, load average "
            f"{os.getloadavg()[0]:.2f}"
        )
        best = {}
        for rep in range(args.repeat):
            with Campaign(serial=True) as c:
                t0 = time.perf_counter()
                ref = c.map(campaign_run, tasks, context=ctx)
                t_serial = time.perf_counter() - t0
            t0 = time.perf_counter()
            with Campaign(n_workers=args.workers) as c:
                _ = c.client  # start the cluster
                t_start = time.perf_counter() - t0
                t1 = time.perf_counter()
                par = c.map(campaign_run, tasks, context=ctx)
                t_map = time.perf_counter() - t1
                t2 = time.perf_counter()
            t_close = time.perf_counter() - t2
            t_total = time.perf_counter() - t0
            same = len(ref) == len(par) and all(_equal(a, b) for a, b in zip(ref, par))
            print(
                f"repeat {rep + 1}: serial {t_serial:.2f} s; Dask {args.workers} workers "
                f"{t_map:.2f} s for the runs (cluster start {t_start:.2f} s, close "
                f"{t_close:.2f} s, all {t_total:.2f} s); metrics identical: {same}",
                flush=True,
            )
            for k, v in (("serial", t_serial), ("map", t_map), ("total", t_total)):
                best[k] = min(best.get(k, math.inf), v)
            if not same:
                print("MISMATCH between serial and Dask metrics", file=sys.stderr)
                sys.exit(1)
    print(
        f"best serial {best['serial']:.2f} s ({1e3 * best['serial'] / len(tasks):.1f} ms/run), "
        f"best Dask {best['map']:.2f} s ({1e3 * best['map'] / len(tasks):.1f} ms/run), "
        f"speed-up {best['serial'] / best['map']:.2f}x on the runs, "
        f"{best['serial'] / best['total']:.2f}x with the cluster's start and close"
    )


if __name__ == "__main__":
    main()
