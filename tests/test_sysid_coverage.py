"""Several seeds with known truth: accuracy bounds hold for each, 95 % intervals cover the truth
in about 95 % of cases (slow: 12 identifications)."""

import pytest

from sysid.identification import identify
from sysid.rig import load_rig
from sysid.synth import RIG_TOML, TRUE_VALUES, true_params, write_logs

SEEDS = range(12)


@pytest.mark.slow
def test_accuracy_and_interval_coverage_over_seeds(tmp_path):
    (tmp_path / "rig.toml").write_text(RIG_TOML)
    rig = load_rig(tmp_path / "rig.toml")
    p = true_params()
    hits, n = 0, 0
    for s in SEEDS:
        d = tmp_path / f"s{s}"
        d.mkdir()
        res = identify(
            write_logs(d, p, seeds=(1000 + 2 * s, 1001 + 2 * s), duration=10.0), rig, starts=1
        )
        for row in res.table:
            k = row["name"]
            if k not in TRUE_VALUES:
                continue
            tv = TRUE_VALUES[k]
            rel = abs(row["estimate"] / tv - 1)
            if k.endswith(("J_M", ".J", "k_m", "k_E", "R_M")):
                assert rel < 0.03, (s, k, rel)
            elif k.endswith("M_FR"):
                assert rel < 0.05, (s, k, rel)
            hits += row["ci95_low"] <= tv <= row["ci95_high"]
            n += 1
    coverage = hits / n
    # 11 parameters x 12 seeds; a binomial(132, 0.95) is above 0.89 with 99 % probability
    assert 0.87 <= coverage <= 1.0, coverage
