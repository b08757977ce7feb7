"""Wall and CPU time of the light commands and of ``dsd validate``'s default campaign, this
tree against a baseline revision in the same invocation (issue 22: ``dsd --help`` <= 0.3 s,
``dsd validate`` <= 8 s, 2 cores).

Each command runs in a fresh interpreter; the light ones (``--help``, ``params check``,
``fmu info``) are the best of ``--repeat``, ``dsd validate -o DIR`` (robustness and 20
Monte-Carlo plants per regime, its own default path: local cluster or serial as it chooses)
runs once to warm the caches and is then timed ``--repeat-validate`` times.  CPU time is the
children's (``getrusage``): on the shared cores wall time measures the load as much as the
command.  ``--baseline REF`` (default ``main``; ``none`` to skip): the same on the code of git
revision REF (``git archive``, first on ``PYTHONPATH``), then the ratios.

    .venv/bin/python benchmarks/bench_commands.py [--baseline main] [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from baseline import archive  # benchmarks/ is on sys.path when a script runs

ROOT = Path(__file__).resolve().parents[1]
GOALS = {"--help": 0.3, "validate": 8.0}


def _time(cmd, env, cwd) -> tuple[float, float]:
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, cwd=cwd, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def _tree(label, tree: Path, work: Path, repeat: int, repeat_validate: int) -> dict:
    work.mkdir(parents=True)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    env["NUMBA_CACHE_DIR"] = str(work / "numba_cache")
    env["DSD_CACHE_DIR"] = str(work / "dsd_cache")
    dsd = [sys.executable, "-m", "dsd_cli"]
    fmu = work / "plant.fmu"
    subprocess.run([*dsd, "fmu", "build", "-o", str(fmu)], check=True, env=env, cwd=work)
    light = {
        "--help": ["--help"],
        "params check": ["params", "check", str(ROOT / "data" / "rig_true.toml")],
        "fmu info": ["fmu", "info", str(fmu)],
    }
    out = {}
    print(f"{label}:")
    for name, args in light.items():
        runs = [_time([*dsd, *args], env, work) for _ in range(repeat)]
        out[name] = min(runs)
        print(f"  dsd {name:13s} wall {out[name][0]:6.2f} s, CPU {out[name][1]:6.2f} s "
              f"(best of {repeat})")  # fmt: skip
    val = [*dsd, "validate", "--quiet"]
    w = _time([*val, "-o", str(work / "warm")], env, work)
    print(f"  dsd validate  (first run, cold caches) wall {w[0]:6.2f} s, CPU {w[1]:6.2f} s")
    runs = [_time([*val, "-o", str(work / f"v{i}")], env, work) for i in range(repeat_validate)]
    out["validate"] = min(runs)
    print(f"  dsd validate  wall {out['validate'][0]:6.2f} s, CPU {out['validate'][1]:6.2f} s "
          f"(warm, best of {repeat_validate})")  # fmt: skip
    timing = work / "v0" / "timing.json"
    if timing.is_file():
        print(f"  its timing.json: {timing.read_text()}")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
    ap.add_argument("--repeat", type=int, default=5, help="runs of each light command (best)")
    ap.add_argument(
        "--repeat-validate",
        type=int,
        default=1,
        help="timed runs of dsd validate (after one warm-up)",
    )
    ap.add_argument(
        "--baseline",
        default="main",
        metavar="REF",
        help="git revision to compare; 'none': no baseline",
    )
    a = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} at start")
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        this = _tree("this tree", ROOT, d / "this", a.repeat, a.repeat_validate)
        for k, goal in GOALS.items():
            print(f"  goal dsd {k} <= {goal:g} s: {'met' if this[k][0] <= goal else 'NOT met'}")
        if a.baseline.lower() == "none":
            return
        base = _tree(
            f"baseline {a.baseline}",
            archive(a.baseline, d / "base"),
            d / "b",
            a.repeat,
            a.repeat_validate,
        )
    print(f"this tree / baseline {a.baseline}:")
    for k in this:
        (wa, ca), (wb, cb) = this[k], base[k]
        print(f"  dsd {k:13s} wall {wa:6.2f} / {wb:6.2f} s = {wa / wb:.2f}; "
              f"CPU {ca:6.2f} / {cb:6.2f} s = {ca / cb:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
