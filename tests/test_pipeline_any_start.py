"""The main job on a rig that rests inside regime 1 (``phi0 = 0.0``, crank angle 0) with no
truth file, and a plan with no headroom (issue 20): both regimes planned from the nearest
extreme position and validated, the index carries the warning."""

from __future__ import annotations

import json
import shutil

import pytest

from controllers.pipeline import run_pipeline
from dsd_fmu import kinematics as kin

from conftest import DATA


@pytest.mark.slow
def test_pipeline_from_a_rest_inside_regime_1(tmp_path):
    rig = tmp_path / "rig"
    (rig / "logs").mkdir(parents=True)
    for name in ("run1_current.csv", "run2_nocurrent.csv"):
        shutil.copy(DATA / "logs" / name, rig / "logs" / name)
    text = (DATA / "rig.toml").read_text()
    assert 'phi0 = "extreme"' in text and "u_max = 10.8" in text
    text = text.replace('phi0 = "extreme"', "phi0 = 0.0").replace("u_max = 10.8", "u_max = 12.0")
    (rig / "rig.toml").write_text(text)
    res = run_pipeline(rig, tmp_path / "out", monte_carlo=2)
    m = res.params
    assert m.phi0 == 0.0 and sorted(res.plans) == [1, 2]
    for regime, tr in res.plans.items():
        start = tr.meta["phi0"]
        assert tr.meta["phi_rest"] == 0.0
        assert abs(kin.g(start / m.geometry.K_G, m.geometry.lam)) < 1e-9  # an extreme
        rr = res.validation.regime(regime)
        assert rr.results["backstepping"].phi[0] == start
    met = json.loads((tmp_path / "out" / "validation" / "metrics.json").read_text())
    assert set(met["regimes"]) == {"1", "2"} and met["unplanned"] == {}
    assert len(met["warnings"]) == 2 and all("no voltage is left" in w for w in met["warnings"])
    index = (tmp_path / "out" / "index.html").read_text()
    assert index.count("class='warning'") == 2 and "--headroom 10" in index
