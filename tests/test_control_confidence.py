"""What a number of Monte-Carlo draws shows of a probability (controllers.confidence), against
the binomial distribution itself."""

from __future__ import annotations

import pytest
from scipy.stats import binom

from controllers.confidence import CONFIDENCE, MC_PLANTS, P_WITHIN_OK, lower_bound, plants_to_show


@pytest.mark.parametrize("k,n", [(1, 10), (9, 10), (10, 10), (37, 40), (59, 59), (57, 59)])
def test_lower_bound_leaves_the_seen_count_a_tail_of_one_minus_the_confidence(k, n):
    """At the bound ``p``, ``k`` or more successes in ``n`` have probability ``1 - confidence``
    (the defining property, here through the binomial's own tail), and any larger ``p``
    makes them likelier: the bound is the smallest such ``p``."""
    p = lower_bound(k, n)
    assert binom.sf(k - 1, n, p) == pytest.approx(1.0 - CONFIDENCE, rel=1e-9)
    assert binom.sf(k - 1, n, min(1.0, p + 1e-6)) > 1.0 - CONFIDENCE
    assert 0.0 < p < k / n


def test_all_successes_have_the_closed_form_bound():
    for n in (1, 10, 20, 59):
        assert lower_bound(n, n) == pytest.approx((1.0 - CONFIDENCE) ** (1.0 / n), rel=1e-12)


def test_the_pipeline_draws_are_the_fewest_that_can_show_the_index_probability():
    n = plants_to_show(P_WITHIN_OK)
    assert MC_PLANTS == n == 59
    assert lower_bound(n, n) >= P_WITHIN_OK > lower_bound(n - 1, n - 1)
    assert lower_bound(n - 1, n) < P_WITHIN_OK  # one miss in 59 shows less


def test_lower_bound_rejects_impossible_counts():
    for k, n in ((11, 10), (-1, 10), (0, 0)):
        with pytest.raises(ValueError, match="0 <= k <= n"):
            lower_bound(k, n)
