"""Plants drawn from the identified covariance (``sysid.uncertainty``, issue 12).

Checked against independent computations: the draws' spread against the table's standard
errors (the delta method, a linearisation: the draws go through the exact nonlinear map),
their correlation against the fit's covariance, the truth of a simulated rig against the
draws, and the structure (fixed values held, a combination's member 0 in every draw, nothing
negative)."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from dsd_fmu.params import POSITIVE_FLOOR, load_params
from sysid import IdentificationError, identify, load_rig
from sysid.uncertainty import _admissible, mvn_draws

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"
INTECO = ROOT / "data" / "inteco"


@pytest.fixture(scope="module")
def sample():
    logs = [p for p in sorted((DATA / "logs").glob("*.csv")) if "validate" not in p.name]
    return identify(logs, load_rig(DATA / "rig.toml"), starts=1)


@pytest.fixture(scope="module")
def inteco():
    fit = ("identification_tacho.csv", "friction_ident.csv", "experiment1_closedloop.csv")
    logs = [INTECO / "logs" / f for f in fit]
    return identify(logs, load_rig(INTECO / "rig.toml"), starts=1)


def test_draws_spread_as_the_table_says(sample):
    d = sample.draw_plants(600, rng=1)
    df = d.to_pandas()
    assert len(d.plants) == 600 and d.method == sample.choice.method
    rows = {r["name"]: r for r in sample.table if r["status"] == "identified"}
    assert len(rows) >= 8
    for name, r in rows.items():
        x = df[name].to_numpy()
        # 600 draws: the sample std is within ~6 % of the true one (3 sigma), the mean
        # within 3 standard errors of the mean
        assert x.std(ddof=1) == pytest.approx(r["std_error"], rel=0.12), name
        assert abs(x.mean() - r["estimate"]) < 3 * r["std_error"] / np.sqrt(len(x)) + 1e-12, name


def test_draws_are_correlated_as_the_fit(sample):
    """Per-volt inertias of one regime trade against each other in the fit: the draws
    carry the same correlation (through the physical map, which is linear per group)."""
    d = sample.draw_plants(800, rng=2)
    df = d.to_pandas()
    fit = sample.oe if sample.choice.method == "output_error" else sample.inverse
    names = list(sample.plan.free)
    C = np.asarray(fit.cov).reshape(len(names), len(names))
    i, j = names.index("a_J1"), names.index("c_F1")
    rho_fit = C[i, j] / np.sqrt(C[i, i] * C[j, j])
    rho = np.corrcoef(df["link.regime1.J"], df["link.regime1.M_FR"])[0, 1]
    # the scale K_Mb (electrical fit) multiplies both: a little extra positive correlation
    assert rho == pytest.approx(rho_fit, abs=0.12)


def test_truth_of_the_sample_rig_lies_within_the_draws(sample):
    """The sample data's true rig: every identified value inside the draws' 99.9 % range
    (the covariance is honest: not too small)."""
    truth = load_params(DATA / "rig_true.toml")
    df = sample.draw_plants(1000, rng=3).to_pandas()
    for r in sample.table:
        if r["status"] != "identified":
            continue
        x = df[r["name"]].to_numpy()
        lo, hi = np.quantile(x, [0.0005, 0.9995])
        assert lo <= truth.get(r["name"]) <= hi, r["name"]


def test_fixed_held_and_combinations_kept(inteco):
    """Fixed-ratio drive with R and k fixed: R_M, k_m the same in every draw; the link's
    inertia and viscous friction only in the motor's sums (0 in every draw, J at its
    admissible floor), the carriers positive and spread."""
    d = inteco.draw_plants(300, rng=4)
    df = d.to_pandas()
    assert np.all(df["motor.R_M"] == 2.71) and np.all(df["motor.k_m"] == 0.053)
    assert np.all(df["link.regime1.J"] == POSITIVE_FLOOR) and np.all(df["link.regime1.b"] == 0.0)
    for name in ("motor.J_M", "motor.b_M", "link.regime1.M_FR"):
        assert np.all(df[name] > 0) and df[name].std() > 0, name
    for p in d.plants[:3]:
        assert p.fixed_ratio


def test_negative_draws_rejected_weak_ones_clipped():
    status = {"link.regime1.b": "weak", "link.regime1.M_FR": "identified"}
    clipped = {}
    vals, bad = _admissible({"link.regime1.M_FR": 0.4, "link.regime1.b": -1e-3}, status, clipped)
    assert bad is None and vals["link.regime1.b"] == 0.0 and clipped == {"link.regime1.b": 1}
    _, bad = _admissible({"link.regime1.M_FR": -0.1, "link.regime1.b": 0.0}, status, clipped)
    assert bad == "link.regime1.M_FR"
    vals, bad = _admissible({"link.regime1.J": 0.0, "offset.M_0": -1.0}, {}, {})
    assert bad is None and vals == {
        "link.regime1.J": POSITIVE_FLOOR
    }  # structural 0, offset not a plant value


def test_a_covariance_wider_than_the_estimate_is_refused(sample):
    """1e6 times the covariance: most draws negative; the error names a parameter."""
    fit = sample.oe if sample.choice.method == "output_error" else sample.inverse
    wide = dataclasses.replace(fit, cov=np.asarray(fit.cov) * 1e6)
    bad = dataclasses.replace(
        sample, **({"oe": wide} if sample.choice.method == "output_error" else {"inverse": wide})
    )
    with pytest.raises(
        IdentificationError, match=r"draws from the identified covariance give a negative"
    ):
        bad.draw_plants(20, rng=5)


def test_mvn_draws_singular_covariance():
    """A held value (zero variance) stays put; the free one has the given spread; a
    rank-deficient covariance (a perfect correlation) is drawn on its line."""
    rng = np.random.default_rng(0)
    C = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    x = mvn_draws([0.0, 0.0, 5.0], C, 5000, rng)
    assert np.allclose(x[:, 0], x[:, 1]) and np.all(x[:, 2] == 5.0)
    assert x[:, 0].std() == pytest.approx(1.0, rel=0.05)
