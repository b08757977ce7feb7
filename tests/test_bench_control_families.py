"""benchmarks/bench_control_families.py runs on the public controller interface: a small
family, its table and its CSV (the bench must keep working when the law is replaced)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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
