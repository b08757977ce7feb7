"""benchmarks/bench_control_families.py runs on the public controller interface: a small
family, its table and its CSV (the bench must keep working when the law is replaced)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_control_families.py"


@pytest.mark.slow
def test_a_small_family_gives_its_table_and_csv(tmp_path):
    out = tmp_path / "f.csv"
    argv = [sys.executable, str(BENCH), "--n", "3", "--models", "rig", "--csv", str(out)]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=600, check=True)
    assert "ran 6 plant-regimes x 2 runs on serial" in r.stdout
    assert "| every band |" in r.stdout and "step cost" in r.stdout and "worst cases" in r.stdout
    d = pd.read_csv(out)
    assert len(d) == 6 and set(d.regime) == {1, 2}
    assert d.inertia.between(0.65, 1.35).all() and d["R_M"].between(1.0, 1.3).all()
    assert d.load_V.abs().le(1.0).all() and d.noise.between(0.0, 3.0, inclusive="right").all()
    # a plant's factors are drawn once, shared by its regimes; each regime has its own torque
    assert d.groupby("plant").inertia.nunique().eq(1).all()
    assert (d.clean_u_peak <= 12.0 + 1e-9).all()


def _bench():
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_control_families", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("regime", [1, 2])
def test_the_model_braking_at_the_plans_voltage_stops_at_the_plans_target(regime):
    """An independent check of ``stop_past_counts`` against the planner's shooting: the
    model itself, braking from the plan's switch state at the plan's own voltage, stops on
    the target (the planner solved for exactly that); at the full supply it stops short, and
    loads of either sign move the stop to either side of the unloaded one."""
    from controllers.planner import default_move
    from dsd_fmu.params import nominal

    bench = _bench()
    p = nominal()
    traj = default_move(p, regime, on_grid=False)  # the shooting's own switch state
    on_plan = bench.stop_past_counts(p, traj, 0.0, u_brake=traj.meta["u_max"])
    assert abs(on_plan) < 0.05  # counts: RK4 at 0.1 ms against DOP853 at rtol 1e-10
    at_supply = bench.stop_past_counts(p, traj, 0.0)
    assert at_supply < -1.0
    a, b = (bench.stop_past_counts(p, traj, m) for m in (2.0, -2.0))
    assert min(a, b) < at_supply < max(a, b)


def test_a_twin_of_a_fixed_ratio_model_is_indistinguishable_until_the_switch(servo):
    """docs/control.md, issue 19: on a fixed-ratio drive the plant with the motor constant
    x0.92, the viscous friction raised by (1 - 0.92^2) k^2 / R and a link load along the move
    of 0.08 k u_max / R at the motor accelerates exactly like the model under u_max (the same
    trajectory to the switch, by an independent integrator), yet braking at the full supply
    from the plan's switch state it stops past the target where the model stops short."""
    from controllers.planner import default_move
    from dsd_fmu.dynamics import terms_nb
    from dsd_fmu.simulate import simulate

    model = servo.with_values({"experiment.u_max": 10.8})
    traj = default_move(model, 1)
    s, k, R, b = 0.92, model.motor.k_m, model.motor.R_M, model.motor.b_M
    twin = model.with_values(
        {"motor.k_m": s * k, "motor.k_E": s * k, "motor.b_M": b + (1 - s * s) * k * k / R}
    )
    P = twin.vector()
    per_nm = terms_nb(0.0, 0.0, 0.0, 1.0, P)[1] - terms_nb(0.0, 0.0, 0.0, 0.0, P)[1]
    direction, u_max = traj.meta["direction"], traj.meta["u_max"]
    load = direction * (1 - s) * k * u_max / R / per_nm  # N m at the link
    assert abs(load * per_nm) / (s * k / R) <= 1.0  # its holding voltage within 1 V
    assert 0.5 <= twin.motor.b_M / b <= 2.0  # inside the bench's viscous range
    t = np.linspace(0.0, traj.meta["t_switch"], 2001)
    a = simulate(model, t, direction * u_max)
    w = simulate(twin, t, direction * u_max, load)
    assert np.max(np.abs(a.phi - w.phi)) < 1e-9  # rad: the readings cannot tell them apart
    bench = _bench()
    assert bench.stop_past_counts(model, traj, 0.0) < -1.0
    assert bench.stop_past_counts(twin, traj, load) > 1.0
