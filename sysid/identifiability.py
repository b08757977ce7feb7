"""Which parameters a data set can tell apart.

Two questions, answered separately:

* **Combinations** (structural): columns of the regressor that are (nearly) linearly
  dependent, e.g. on a fixed-ratio drive ``g`` is constant, so ``J_M`` and ``J_1`` both
  multiply ``domega/dt`` and the motor and link viscous terms both multiply ``omega``.  Found
  from the singular value decomposition of the column-normalised regressor: a singular value
  below ``tol`` times the largest gives a null vector whose non-zero entries are the
  parameters seen only together (:func:`combinations`).
* **Weak** parameters (practical): identifiable in principle but with an effect below the
  noise of the logs, e.g. the link's viscous friction seen through ``(K_G K_D)^2``: the RMS of
  its first-order effect on the fitted angle (Jacobian column times value) is smaller than
  the RMS residual, or its 95 % interval is wider than half the estimate on each side
  (:func:`status_of`).  Its estimate and interval are still reported (and still cover the
  truth when the noise model is right); the status says not to trust it alone.

>>> import numpy as np
>>> x = np.linspace(1, 2, 50)
>>> combinations(np.column_stack([x, 3 * x, x ** 2]), ["a", "b", "c"])
[['a', 'b']]
"""

from __future__ import annotations

import numpy as np

__all__ = ["combinations", "status_of", "condition_number", "WEAK_REL_HALFWIDTH"]

#: A 95 % interval wider than this fraction of the estimate on each side means the
#: parameter's effect is not clearly above the noise ("weak").
WEAK_REL_HALFWIDTH = 0.5


def _normalised(Phi):
    """The column-normalised regressor's triangular factor ``R`` (``X = Q R``: the same
    singular values and right singular vectors as ``X``, a fraction of the SVD's cost on a
    tall regressor) and the column norms."""
    n = np.linalg.norm(Phi, axis=0)
    X = Phi / np.where(n > 0, n, 1.0)
    return (np.linalg.qr(X, mode="r") if X.shape[0] > X.shape[1] else X), n


def condition_number(Phi) -> float:
    """Condition number of the column-normalised regressor (independent of units)."""
    X, n = _normalised(np.asarray(Phi, float))
    if np.any(n == 0):
        return float("inf")
    s = np.linalg.svd(X, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def combinations(Phi, names, tol=1e-6, member_tol=1e-3) -> list[list[str]]:
    """Groups of parameters whose columns are linearly dependent (seen only together).

    The null space's basis from the SVD is arbitrary when it has several dimensions, its
    projector ``N N'`` is not: two parameters belong to one group when their entry in the
    projector is non-zero (connected components).
    """
    X, _ = _normalised(np.asarray(Phi, float))
    _, s, Vt = np.linalg.svd(X, full_matrices=False)
    N = Vt[s < tol * s[0]].T
    if N.size == 0:
        return []
    Pn = N @ N.T
    p = len(names)
    seen, groups = set(), []
    for j in range(p):
        if j in seen or Pn[j, j] < member_tol:
            continue
        stack, comp = [j], []
        while stack:
            a = stack.pop()
            if a in seen:
                continue
            seen.add(a)
            comp.append(a)
            stack.extend(b for b in range(p) if b not in seen and abs(Pn[a, b]) > member_tol)
        groups.append([names[k] for k in sorted(comp)])
    return groups


def status_of(estimate: float, std: float, effect_to_noise: float = np.inf) -> str:
    """``"identified"``, or ``"weak"`` when the effect is below the noise
    (``effect_to_noise < 1``) or the 95 % half-width exceeds :data:`WEAK_REL_HALFWIDTH` of
    the estimate.

    >>> status_of(1.0, 0.1), status_of(1.0, 0.4), status_of(1.0, 0.01, effect_to_noise=0.3)
    ('identified', 'weak', 'weak')
    """
    if (
        not np.isfinite(std)
        or 1.96 * std > WEAK_REL_HALFWIDTH * abs(estimate)
        or effect_to_noise < 1.0
    ):
        return "weak"
    return "identified"
