"""Wall time of ``dsd pipeline`` end to end (goal: under 60 s on 2 cores).

Runs the command in a fresh interpreter (imports, numba cache loading and the C build
included) on the shipped ``data/``, then prints the wall time, the stage times the pipeline
records in ``OUT/index.html``, each stage's share, and the machine's load average (the two
cores are shared: a loaded machine stretches wall time, not CPU time).

    .venv/bin/python benchmarks/bench_pipeline.py [--monte-carlo N] [--repeat R]
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DATA = Path(__file__).resolve().parents[1] / "data"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--monte-carlo",
        type=int,
        default=None,
        help="passed to dsd pipeline (default: its own default)",
    )
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    walls = []
    for i in range(args.repeat):
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "out"
            cmd = [
                sys.executable,
                "-m",
                "dsd_cli",
                "pipeline",
                str(DATA),
                "-o",
                str(out),
                "--quiet",
            ]
            if args.monte_carlo is not None:
                cmd += ["--monte-carlo", str(args.monte_carlo)]
            load0 = os.getloadavg()[0]
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True)
            wall = time.perf_counter() - t0
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
            walls.append(wall)
            stages = dict(
                re.findall(r"<li>(\w+): ([0-9.]+) s</li>", (out / "index.html").read_text())
            )
            print(
                f"run {i + 1}: wall {wall:.1f} s, CPU {cpu:.1f} s, load average "
                f"{load0:.2f} at start"
            )
            tot = float(stages.get("total", wall))
            for k, v in stages.items():
                if k != "total":
                    print(f"  {k:10s} {float(v):7.2f} s  {100 * float(v) / tot:5.1f} %")
            print(f"  in-process total {tot:.2f} s; start-up and imports {wall - tot:.2f} s")
    best = min(walls)
    print(
        f"best wall {best:.1f} s: goal 60 s {'met' if best < 60 else 'NOT met'} "
        f"({best / 60:.2f} of the goal)"
    )


if __name__ == "__main__":
    main()
