"""Which estimate to report: the one that predicts held-out data best.

The identification has several estimates of the same per-volt parameters: the inverse-LS
one (:mod:`sysid.inverse`), its output-error refinement (:mod:`sysid.output_error`) and, when
the rig file declares the controller that ran, the closed-loop output-error one
(:mod:`sysid.closed_loop`).  A refinement is not better because it fits its own criterion
better: with dynamics the model lacks it trades parameters to fit the segments it saw.  So
each candidate is scored by **cross-validation over segments and logs**:

* the folds are contiguous parts of the logs (each log cut into :data:`PARTS` halves, on
  segment boundaries), so a fold is a stretch of experiment the fit did not see;
* for each fold, the candidate's parameters are re-estimated without it: exactly for the
  inverse LS (the downdate of its normal equations), by the one-step (Gauss-Newton) leave-out
  update ``x + (J'J - J_f'J_f)^-1 J_f' r_f`` for the output error (its Jacobian at the
  optimum; exact to first order);
* the fold is then simulated segment-wise (each segment from its smoothed start, as the
  output error fits) with those parameters: the held-out prediction error.

The score is the RMS of all folds' prediction errors (encoder counts).  The reported estimate
is the lowest score's, with the scores and the reason in ``[identification.choice]``; a
refinement that predicts worse than the inverse estimate is never the answer.

>>> c = choose({"inverse": 3.0, "output_error": 2.0})
>>> c.method, c.reason
('output_error', 'output error predicts the held-out folds best (RMS 2 against 3 for inverse LS)')
>>> choose({"inverse": 3.0, "output_error": 3.5}).method
'inverse'
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Choice",
    "choose",
    "folds_of",
    "fold_rows",
    "leave_out_steps",
    "held_out_rms",
    "PARTS",
    "LABEL",
]

#: Contiguous parts per log: the folds of the cross-validation.
PARTS = 2
#: Human names of the candidates.
LABEL = {
    "inverse": "inverse LS",
    "output_error": "output error",
    "didim": "closed-loop output error (DIDIM)",
}


@dataclass
class Choice:
    """The reported method, the held-out scores of every candidate and why."""

    method: str
    scores: dict
    reason: str
    criterion: str = "held-out segment-wise simulation error (RMS counts)"
    unit: str = "counts"
    detail: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = {
            "method": self.method,
            "reason": self.reason,
            "criterion": self.criterion,
            "held_out_rms": {k: float(v) for k, v in self.scores.items()},
        }
        for k, v in self.detail.items():
            d[k] = {m: float(x) for m, x in v.items()} if isinstance(v, dict) else v
        return d


def choose(scores: dict, criterion: str | None = None, unit: str = "") -> Choice:
    """The candidate with the lowest held-out score; ties and non-finite scores go to the
    inverse estimate (the refinement must earn its place)."""
    finite = {k: v for k, v in scores.items() if np.isfinite(v)}
    if not finite:
        return Choice("inverse", scores, "no held-out score: the inverse estimate is reported")
    best = min(finite, key=lambda k: (finite[k], k != "inverse"))
    others = ", ".join(f"{finite[k]:.4g} for {LABEL.get(k, k)}" for k in finite if k != best)
    u = f" {unit}" if unit else ""
    reason = (
        f"{LABEL.get(best, best)} predicts the held-out folds best (RMS "
        f"{finite[best]:.4g}{u} against {others})"
        if others
        else f"{LABEL.get(best, best)}: the only candidate"
    )
    c = Choice(best, scores, reason)
    if criterion:
        c.criterion = criterion
    return c


def folds_of(res, parts: int = PARTS) -> list[np.ndarray]:
    """Folds as arrays of segment indices (into ``res.rows``): each log's segments cut into
    ``parts`` contiguous parts."""
    folds, off = [], 0
    for a in res.seg_starts:
        n = len(a)
        cuts = np.linspace(0, n, min(parts, n) + 1).round().astype(int)
        folds += [np.arange(off + cuts[j], off + cuts[j + 1]) for j in range(len(cuts) - 1)]
        off += n
    return [f for f in folds if f.size]


def fold_rows(res, fold) -> np.ndarray:
    """Rows of the stacked residual of the segments ``fold``."""
    return np.concatenate([np.arange(*res.rows[j]) for j in fold])


def leave_out_steps(res, x, J, r, folds) -> list[np.ndarray]:
    """The output-error estimate without each fold: ``x + (H - H_f)^-1 J_f' r_f`` (one
    Gauss-Newton step from the optimum ``x``; ``H = J'J``), within the bounds."""
    H = J.T @ J
    out = []
    for f in folds:
        rows = fold_rows(res, f)
        Jf = J[rows]
        try:
            d = np.linalg.solve(H - Jf.T @ Jf, Jf.T @ r[rows])
        except np.linalg.LinAlgError:
            d = np.linalg.pinv(H - Jf.T @ Jf) @ (Jf.T @ r[rows])
        out.append(np.clip(x + d, res.lb, res.ub))
    return out


def held_out_rms(res, xs, folds) -> float:
    """RMS (counts) of each fold's residual simulated with its own parameters ``xs[f]``."""
    ss, n = 0.0, 0
    for x, f in zip(xs, folds):
        r = res.segments(x, f)
        if not np.all(np.isfinite(r)):
            return float("inf")
        ss += float(r @ r)
        n += r.size
    return math.sqrt(ss / max(n, 1)) / math.sqrt(12.0)
