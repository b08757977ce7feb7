"""What a number of Monte-Carlo draws can show of a probability (light: no numpy at import).

The pipeline's index answers "how likely does the closed loop end within one count on this
rig" from plants drawn from the identified uncertainty.  Ten draws that all end within one
count show only that the probability is at least 74 % (one-sided Clopper-Pearson bound at
:data:`CONFIDENCE`); :data:`MC_PLANTS` draws are the fewest that can show the index's
:data:`P_WITHIN_OK`.
"""

from __future__ import annotations

import math

__all__ = ["CONFIDENCE", "P_WITHIN_OK", "MC_PLANTS", "lower_bound", "plants_to_show"]

#: Confidence of the lower bound on the probability of ending within one count.
CONFIDENCE = 0.95
#: Probability of ending within one count below which the index's answer is a warning.
P_WITHIN_OK = 0.95


def lower_bound(k: int, n: int, confidence: float = CONFIDENCE) -> float:
    """The one-sided Clopper-Pearson lower bound on a probability seen ``k`` times in ``n``
    draws: the smallest ``p`` under which ``k`` or more successes still have probability
    ``1 - confidence`` (a beta quantile).

    >>> round(lower_bound(10, 10), 3), round(lower_bound(59, 59), 4), lower_bound(0, 10)
    (0.741, 0.9505, 0.0)
    """
    from scipy.stats import beta

    if not 0 <= k <= n or n < 1:
        raise ValueError(f"need 0 <= k <= n and n >= 1, got k = {k}, n = {n}")
    return 0.0 if k == 0 else float(beta.ppf(1.0 - confidence, k, n - k + 1))


def plants_to_show(p: float, confidence: float = CONFIDENCE) -> int:
    """The fewest draws that, all succeeding, show a probability of at least ``p``
    (:func:`lower_bound` of ``n`` in ``n`` is ``(1 - confidence)^(1/n)``).

    >>> plants_to_show(0.95), plants_to_show(0.9)
    (59, 29)
    """
    return int(math.ceil(math.log(1.0 - confidence) / math.log(p)))


#: The pipeline's Monte-Carlo plants: the fewest that, all ending within one count, show
#: :data:`P_WITHIN_OK` at :data:`CONFIDENCE` (59).
MC_PLANTS = plants_to_show(P_WITHIN_OK)
