"""examples/workflow.py, the library API end to end, runs and finds what the CLI finds."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_workflow_example_runs_the_whole_job(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("workflow", ROOT / "examples" / "workflow.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.main(ROOT / "data", tmp_path)
    out = capsys.readouterr().out
    assert "regime 1: switch at" in out and "pipeline:" in out
    # the script's own steps and the one-call pipeline identify the same model
    assert (tmp_path / "identified.fmu").is_file()
    assert res.identification.params == res.params
    assert set(res.plans) == {1, 2} and res.fmu == tmp_path / "pipeline" / "identified.fmu"
    assert res.fmu.is_file() and (res.out / "index.html").is_file()
    for rr in res.validation.regimes:
        assert abs(rr.metrics["backstepping"].final_counts) < 1.0
    assert set(res.times) >= {"identify", "fmu", "plan", "validate", "index", "total"}
