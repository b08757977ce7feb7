"""Wall time of ``dsd identify`` for two 20 s logs at 1 kHz, with the share of each stage.

Goal: under 5 s warm on a 2-core machine (issue 11).  Run: ``.venv/bin/python benchmarks/bench_sysid_identify.py``
(uses the shipped sample logs ``data/logs/run1_current.csv`` and ``run2_nocurrent.csv``; the
first run also compiles the numba kernels, so the script runs the command once to warm the
caches and reports the second run, a fresh ``dsd`` process; the stage split comes from a library
call of the same pipeline).
"""

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sysid.identification import identify  # noqa: E402
from sysid.rig import load_rig  # noqa: E402


def run_once(out, starts):
    logs = [str(ROOT / "data" / "logs" / f) for f in ("run1_current.csv", "run2_nocurrent.csv")]
    dsd = Path(sys.executable).with_name("dsd")
    t0 = time.perf_counter()
    # the real command in a fresh process: interpreter start, imports, numba cache loads
    subprocess.run(
        [
            str(dsd),
            "identify",
            *logs,
            "--rig",
            str(ROOT / "data" / "rig.toml"),
            "-o",
            str(out),
            "--quiet",
            "--starts",
            str(starts),
        ],
        check=True,
    )
    wall = time.perf_counter() - t0
    # the stage split, from the library call (same code path as the command)
    res = identify(logs, load_rig(ROOT / "data" / "rig.toml"), starts=starts)
    return wall, res.timing


def main_():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--starts", type=int, default=3)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        run_once(Path(d) / "warm.toml", 1)  # compile / load numba caches
        wall, timing = run_once(Path(d) / "id.toml", a.starts)
    total = sum(timing.values())
    print(f"dsd identify, 2 logs x 20 s at 1 kHz, {a.starts} output-error starts")
    print(
        f"wall time of the dsd process: {wall:.2f} s   goal <= 5 s   "
        f"{'OK' if wall <= 5 else 'OVER'}"
    )
    print(f"stages (library call, {total:.2f} s in all):")
    for k, v in timing.items():
        print(f"  {k:14s} {v:7.2f} s  {100 * v / total:5.1f} %")


if __name__ == "__main__":
    main_()
