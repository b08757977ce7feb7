"""Wall time of ``dsd pipeline`` end to end (goal: under 60 s on 2 cores).

Runs the command in a fresh interpreter (imports, numba cache loading and the C build
included) on the shipped ``data/``, then prints the wall time, the stage times the pipeline
records in ``OUT/index.html``, each stage's share, and the machine's load average (the two
cores are shared: a loaded machine stretches wall time, not CPU time).

``--real-rig`` runs it as a real rig has it (issue 12): a folder with ``rig.toml`` and the
logs only (no ``rig_true.toml``; ``run3_validate.csv`` held out by its name), 50 plants drawn
from the identified covariance by default, and the same folder with ``--monte-carlo 0`` as
the peer: the ratio is what the draws cost.

    .venv/bin/python benchmarks/bench_pipeline.py [--monte-carlo N] [--repeat R] [--real-rig]
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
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
    ap.add_argument(
        "--real-rig",
        action="store_true",
        help="rig.toml and logs only (no truth file), 50 draws by default, peer: 0 draws",
    )
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as work:
        data = DATA
        if args.real_rig:
            data = Path(work) / "rig"
            (data / "logs").mkdir(parents=True)
            shutil.copy(DATA / "rig.toml", data)
            for f in (DATA / "logs").glob("*.csv"):
                shutil.copy(f, data / "logs")
            n = 50 if args.monte_carlo is None else args.monte_carlo
            peer = _runs(data, 0, args.repeat, "peer, --monte-carlo 0")
            best = _runs(data, n, args.repeat, f"--monte-carlo {n}")
            print(
                f"{n} draws: {best:.1f} s against {peer:.1f} s without them "
                f"(ratio {best / peer:.2f}; {(best - peer) / max(n, 1) * 1e3:.0f} ms per draw)"
            )
        else:
            best = _runs(data, args.monte_carlo, args.repeat, "")
    print(
        f"best wall {best:.1f} s: goal 60 s {'met' if best < 60 else 'NOT met'} "
        f"({best / 60:.2f} of the goal)"
    )


def _runs(data, monte_carlo, repeat, what) -> float:
    """Best wall time of ``repeat`` runs of the pipeline on ``data``."""
    walls = []
    for i in range(repeat):
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "out"
            cmd = [
                sys.executable,
                "-m",
                "dsd_cli",
                "pipeline",
                str(data),
                "-o",
                str(out),
                "--quiet",
            ]
            if monte_carlo is not None:
                cmd += ["--monte-carlo", str(monte_carlo)]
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
                f"run {i + 1}{' (' + what + ')' if what else ''}: wall {wall:.1f} s, CPU "
                f"{cpu:.1f} s, load average {load0:.2f} at start"
            )
            tot = float(stages.get("total", wall))
            for k, v in stages.items():
                if k != "total":
                    print(f"  {k:10s} {float(v):7.2f} s  {100 * float(v) / tot:5.1f} %")
            print(f"  in-process total {tot:.2f} s; start-up and imports {wall - tot:.2f} s")
    return min(walls)


if __name__ == "__main__":
    main()
