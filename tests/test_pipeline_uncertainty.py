"""The pipeline's closed loop over the identified uncertainty (issue 12): Monte-Carlo plants
drawn from the identification's covariance, the true rig against their band, the index's
answers.  Reads the shared pipeline run (``conftest.pipeline_out``: the sample data, which
has a truth file)."""

import json

import numpy as np
import pandas as pd
import pytest

from controllers.confidence import lower_bound

from conftest import PIPELINE_DRAWS
from dsd_fmu.params import load_params

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def met(pipeline_out):
    return json.loads((pipeline_out / "validation" / "metrics.json").read_text())


def test_plants_drawn_from_the_identified_covariance(pipeline_out, met):
    mc = met["monte_carlo"]
    assert mc["source"] == "monte_carlo_identified_covariance" and mc["n"] == PIPELINE_DRAWS
    assert "covariance" in mc["about"]
    assert met["comparison"]["mc_source"] == mc["source"]
    plants = pd.read_csv(pipeline_out / "monte_carlo_plants.csv", index_col="sample")
    assert len(plants) == PIPELINE_DRAWS
    assert (plants.to_numpy() > 0).all()
    # the draws spread as the identification's standard errors say (a few percent at most
    # here), nothing like the stress test's +-20 %
    ident = load_params(pipeline_out / "identified.toml")
    for name in ("link.regime1.J", "link.regime2.J", "motor.J_M"):
        x = plants[name].to_numpy()
        assert 0 < x.std() < 0.02 * ident.get(name), name
        assert abs(x.mean() / ident.get(name) - 1) < 0.01, name


def test_true_rig_inside_the_draws_band(pipeline_out, met):
    """The sample data's true rig: its closed-loop final error (the nominal run, plant =
    rig_true.toml) lies inside the 95 % band of the draws' final errors, per regime, for
    both feedback controllers (the band from the per-run rows, not the summary)."""
    runs = pd.read_csv(pipeline_out / "validation" / "logs" / "monte_carlo.csv")
    assert "rig_true.toml" in met["plant"]
    for r in ("1", "2"):
        for c in ("backstepping", "pd_ff"):
            x = runs[(runs.regime == int(r)) & (runs.controller == c)]["final_counts"]
            assert len(x) == PIPELINE_DRAWS
            lo, hi = np.percentile(x, [2.5, 97.5])
            fe = met["regimes"][r]["controllers"][c]["final_counts"]
            assert lo <= fe <= hi, (r, c, fe, lo, hi)
            # not a band wide enough to hold anything: the draws' final errors stay within a
            # count (their spread is the encoder noise and the identified uncertainty; that
            # the covariance itself covers the truth is tests/test_sysid_uncertainty.py's)
            assert hi - lo < 1.0, (r, c, lo, hi)


def test_index_answers_at_a_glance(pipeline_out, met):
    index = (pipeline_out / "index.html").read_text()
    answer = index[: index.index("Key figures")]
    s = met["monte_carlo"]["summary"]
    for r in ("1", "2"):
        b = s[r]["backstepping"]
        assert (
            f"regime {r} ({PIPELINE_DRAWS} plants drawn from the identified uncertainty)" in answer
        )
        assert f"median {b['final_counts_abs_median']:.2f}" in answer
        assert f"p95 {b['final_counts_abs_p95']:.2f}" in answer
        assert f"worst peak voltage {b['u_peak_max']:.2f} V" in answer
        # what the draws show: the one-sided bound of the plants that ended within a count
        k = round(b["fraction_within_one_count"] * b["n"])
        assert b["within_one_count_lower"] == pytest.approx(lower_bound(k, b["n"]), abs=1e-12)
        assert f"at least {100 * b['within_one_count_lower']:.0f} % with 95 % confidence" in answer
        assert f"Truth, regime {r}: the true rig's final error" in answer
    assert "least certain values" in answer and "Stress test" in answer
    for anchor in ("outlook", "uncertain"):
        assert f"id='{anchor}'" in index and f'href="#{anchor}"' in index
