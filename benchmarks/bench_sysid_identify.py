"""Wall time of ``dsd identify`` for two 20 s logs at 1 kHz, with the share of each stage, and
the estimates against a baseline revision's (issue 22: <= 3 s warm, estimates unchanged to
1e-9 relative).

Uses the shipped sample logs ``data/logs/run1_current.csv`` and ``run2_nocurrent.csv`` with
``data/rig.toml``.  The first run of each tree also compiles or loads the numba kernels, so
the command runs once to warm the caches and the figure is the best of ``--repeat`` further
runs, each a fresh ``dsd`` process (interpreter start, imports, numba cache loads, the fit);
the stage split comes from a library call of the same pipeline in a fresh process.

``--baseline REF`` (default ``main``; ``none`` to skip) runs the same on the code of git
revision REF (``git archive`` into a temporary folder, first on ``PYTHONPATH``) in this
invocation: its wall time is the peer of the ratio, and its estimates (the ``[identification]``
table it writes) are the reference this tree's must equal to ``--rtol`` (1e-9) relative,
checked here: the script exits 1 when one differs more.

    .venv/bin/python benchmarks/bench_sysid_identify.py [--baseline main] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from baseline import archive  # benchmarks/ is on sys.path when a script runs

ROOT = Path(__file__).resolve().parents[1]
LOGS = [str(ROOT / "data" / "logs" / f) for f in ("run1_current.csv", "run2_nocurrent.csv")]
RIG = str(ROOT / "data" / "rig.toml")
GOAL = 3.0

_STAGES = """
import json, sys
from sysid.identification import identify
from sysid.rig import load_rig
res = identify(sys.argv[1:3], load_rig(sys.argv[3]), starts=int(sys.argv[4]))
print(json.dumps(res.timing))
"""


def _env(tree: Path, cache: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    env["NUMBA_CACHE_DIR"] = str(cache)
    return env


def _identify(env, out: Path, starts: int) -> tuple[float, float]:
    """Wall and CPU time (the child's ``getrusage``: on shared cores wall time measures the
    load as much as the command) of one ``dsd identify``."""
    cmd = [sys.executable, "-m", "dsd_cli", "identify", *LOGS, "--rig", RIG, "-o", str(out)]
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([*cmd, "--quiet", "--starts", str(starts)], check=True, env=env, cwd=out.parent)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def _estimates(path: Path) -> dict:
    """Every number of a written parameter file by its dotted path (the parameters, and the
    ``[identification]`` table's estimates, standard errors and intervals of each method)."""
    with open(path, "rb") as f:
        doc = tomllib.load(f)
    out = {}

    def walk(prefix, v):
        if isinstance(v, dict):
            for k, x in v.items():
                walk(f"{prefix}.{k}" if prefix else k, x)
        elif isinstance(v, list):
            for i, x in enumerate(v):
                walk(f"{prefix}[{i}]", x)
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[prefix] = float(v)

    walk("", doc)
    return out


def _tree(label, tree: Path, work: Path, starts: int, repeat: int) -> dict:
    work.mkdir(parents=True)
    env = _env(tree, work / "numba_cache")
    _identify(env, work / "warm.toml", starts)  # compile / load the numba caches
    walls = [_identify(env, work / f"id{i}.toml", starts) for i in range(repeat)]
    timing = json.loads(
        subprocess.run(
            [sys.executable, "-c", _STAGES, *LOGS, RIG, str(starts)],
            check=True,
            env=env,
            cwd=work,  # not the repository's root: "-c" puts the working folder first on sys.path
            capture_output=True,
            text=True,
        ).stdout.splitlines()[-1]
    )
    best, cpu = min(walls)
    print(f"{label}: dsd identify wall {best:.2f} s, CPU {cpu:.2f} s (best of {repeat}: "
          f"{', '.join(f'{w:.2f}' for w, _ in walls)} s)")  # fmt: skip
    total = sum(timing.values())
    print(f"  stages (library call, {total:.2f} s in all):")
    for k, v in timing.items():
        print(f"    {k:14s} {v:7.2f} s  {100 * v / total:5.1f} %")
    return {"wall": best, "cpu": cpu, "estimates": _estimates(work / "id0.toml"), "timing": timing}


def main_() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--starts", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--baseline", default="main", metavar="REF", help="'none': no baseline")
    ap.add_argument("--rtol", type=float, default=1e-9)
    a = ap.parse_args()
    print(f"dsd identify, 2 logs x 20 s at 1 kHz, {a.starts} output-error starts; load "
          f"average {os.getloadavg()[0]:.2f}")  # fmt: skip
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        this = _tree("this tree", ROOT, d / "this", a.starts, a.repeat)
        print(f"  goal <= {GOAL:g} s warm (wall): {'met' if this['wall'] <= GOAL else 'NOT met'}")
        if a.baseline.lower() == "none":
            return 0
        base = _tree(
            f"baseline {a.baseline}", archive(a.baseline, d / "base"), d / "b", a.starts, a.repeat
        )
    print(f"this tree / baseline {a.baseline}: wall {this['wall']:.2f} / {base['wall']:.2f} s = "
          f"{this['wall'] / base['wall']:.2f}; CPU {this['cpu']:.2f} / {base['cpu']:.2f} s = "
          f"{this['cpu'] / base['cpu']:.2f}")  # fmt: skip
    for k in this["timing"]:
        if base["timing"].get(k):
            print(f"  {k:14s} {this['timing'][k]:6.2f} / {base['timing'][k]:6.2f} s = "
                  f"{this['timing'][k] / base['timing'][k]:.2f}")  # fmt: skip
    ea, eb = this["estimates"], base["estimates"]
    if set(ea) != set(eb) or not ea:
        print(f"estimates: different parameters {sorted(set(ea) ^ set(eb))}")
        return 1
    rel = {k: abs(ea[k] - eb[k]) / max(abs(eb[k]), 1e-300) if ea[k] != eb[k] else 0.0 for k in ea}
    worst = max(rel, key=rel.get)
    ok = rel[worst] <= a.rtol
    print(
        f"estimates: {len(ea)} numbers of the written file, largest relative difference {rel[worst]:.2e} "
        f"({worst}); tolerance {a.rtol:g}: {'the same' if ok else 'DIFFERENT'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main_())
