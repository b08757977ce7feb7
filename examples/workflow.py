"""The whole job from a script, with the library API (no command line, no files in between).

    python examples/workflow.py [DATA_DIR] [OUT_DIR]

identify -> build_fmu -> plan -> validate on the sample data (``data/``), then the same chain
in one call, :func:`controllers.run_pipeline`.  Prints what each step found.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import controllers
import dsd_fmu
import sysid

ROOT = Path(__file__).resolve().parents[1]


def main(data: Path, out: Path) -> controllers.PipelineResult:
    # 1. identification from the logs and what the rig file says is known
    rig = sysid.load_rig(data / "rig.toml")
    logs = sorted(p for p in (data / "logs").glob("*.csv") if "validate" not in p.name)
    ident = sysid.identify(logs, rig, validate_paths=sorted((data / "logs").glob("*validate*")))
    model = ident.params  # a DriveParams
    print(ident.to_pandas()[["name", "estimate", "std_error", "status"]].to_string(index=False))

    # 2. the identified model as a native FMU
    fmu = dsd_fmu.build_fmu(model, out / "identified.fmu", fmi_version=2)

    # 3. the time-optimal moves, planned once on the identified model
    plans = {r: controllers.plan(model, regime=r) for r in (1, 2)}
    for r, traj in plans.items():
        print(f"regime {r}: switch at {traj.meta['t_switch']:.4f} s, end {traj.t_final:.4f} s")

    # 4. the controllers (on the identified model) against the true rig through the FMU
    truth = dsd_fmu.load_params(data / "rig_true.toml")
    val = controllers.validate(
        model, truth, fmu=fmu, trajectories=plans, monte_carlo=2, robustness=False
    )
    print(
        val.to_pandas()[["regime", "controller", "final_counts", "rms_phi"]].to_string(index=False)
    )

    # 5. all of it in one call, written as reports
    res = controllers.run_pipeline(data, out / "pipeline", monte_carlo=2)
    print(
        f"pipeline: {res.out / 'index.html'} "
        f"({', '.join(f'{k} {v:.1f} s' for k, v in res.times.items())})"
    )
    return res


if __name__ == "__main__":
    data = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "data"
    out = Path(sys.argv[2]) if len(sys.argv) > 2 else Path(tempfile.mkdtemp(prefix="dsd_"))
    main(data, out)
