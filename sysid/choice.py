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

**Closed-loop records** (the rig file declares the ``[controller]`` that ran): an open-loop
simulation of a record whose loop held the axis drifts with whatever the loop rejected, so
there the same candidates are scored by simulating the loop over each held-out fold with the
declared controller (:func:`sysid.closed_loop.closed_loop_rms`): the controller's voltage
against the logged one decides, the simulated encoder and the open-loop segment-wise error
are shown beside it (:class:`Criterion`, every method's score on every criterion).

**Within the noise.**  A criterion tells two candidates apart when their fold-by-fold score
difference (relative: the log of the ratio) is at least :data:`SEPARATION` standard errors of
its fold-to-fold spread (:meth:`Criterion.separated`, a paired comparison over the folds).  Where it cannot, the
Choice says so, and :func:`prefer` picks among the tied ones by what the data are: DIDIM on a
closed-loop record (the one method that models the loop), the lowest score (the rule above)
on an open-loop one.

>>> c = choose({"inverse": 3.0, "output_error": 2.0})
>>> c.method, c.reason
('output_error', 'output error predicts the held-out folds best (RMS 2 against 3 for inverse LS)')
>>> choose({"inverse": 3.0, "output_error": 3.5}).method
'inverse'
>>> crit = Criterion("v", "held-out closed-loop voltage (RMS V)", "V",
...                  {"inverse": [0.071, 0.069, 0.072], "didim": [0.070, 0.070, 0.071]})
>>> c = decide(crit, closed_loop=True)
>>> c.method, c.distinguishable
('didim', False)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Choice",
    "Criterion",
    "choose",
    "decide",
    "prefer",
    "SEPARATION",
    "SIGN_FOLDS",
    "held_out_folds",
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
#: Standard errors (of the fold-to-fold spread of a paired score difference) below which a
#: criterion cannot tell two candidates apart.
SEPARATION = 2.0
#: Folds from which one candidate better on every fold is told apart whatever the spread.
SIGN_FOLDS = 6


@dataclass
class Criterion:
    """One held-out criterion: per candidate its score on each fold (an RMS in ``unit``)
    and the folds' sample counts (the weights of the pooled score).

    ``key`` names it in ``[identification.choice.criteria]``, ``label`` in words."""

    key: str
    label: str
    unit: str
    folds: dict
    sizes: np.ndarray | None = None

    def __post_init__(self):
        self.folds = {m: np.asarray(v, float) for m, v in self.folds.items()}
        lens = {v.size for v in self.folds.values()}
        if len(lens) > 1:
            raise ValueError(f"criterion {self.key!r}: every candidate needs the same folds")
        n = lens.pop() if lens else 0
        self.sizes = np.ones(n) if self.sizes is None else np.asarray(self.sizes, float)
        if self.sizes.shape != (n,):
            raise ValueError(f"criterion {self.key!r}: {n} folds but {self.sizes.size} sizes")

    @property
    def scores(self) -> dict:
        """Per candidate the pooled RMS over the folds (inf where a fold diverged)."""
        w = self.sizes / max(float(self.sizes.sum()), 1e-300)
        return {
            m: float(math.sqrt(np.sum(w * v**2))) if np.all(np.isfinite(v)) else math.inf
            for m, v in self.folds.items()
        }

    @property
    def std_errors(self) -> dict:
        """Per candidate the standard error of its score from the fold-to-fold spread
        (``std(folds)/sqrt(n_folds)``; nan with fewer than two folds)."""
        return {m: _se(v) for m, v in self.folds.items()}

    def separated(self, a: str, b: str) -> bool:
        """Whether the criterion tells ``a`` from ``b``: their fold-by-fold difference is at
        least :data:`SEPARATION` standard errors of its spread from 0 (a paired
        comparison), or one diverged on a fold where the other did not, or every one of at
        least :data:`SIGN_FOLDS` folds favours the same one (a sign test: by chance at most
        ``2^(1 - n)``, 1/32).

        The difference is relative, ``log(a_f/b_f)`` (absolute where a score is 0): folds
        differ in how hard they are to predict (a fast move, a simulation that diverges to
        1e67 counts on one fold and 1e3 on the next), and a ratio weighs each fold alike."""
        fa, fb = self.folds[a], self.folds[b]
        if not (np.all(np.isfinite(fa)) and np.all(np.isfinite(fb))):
            return bool(np.all(np.isfinite(fa)) != np.all(np.isfinite(fb)))
        d = np.log(fa / fb) if np.all(fa > 0) and np.all(fb > 0) else fa - fb
        if d.size >= SIGN_FOLDS and (np.all(d > 0) or np.all(d < 0)):
            return True
        se = _se(d)
        if not np.isfinite(se):
            return False
        return bool(abs(float(np.mean(d))) >= SEPARATION * se and np.any(d != 0))

    def to_dict(self) -> dict:
        return {
            "label": self.label,
            "unit": self.unit,
            "scores": {m: float(v) for m, v in self.scores.items()},
            "std_error": {m: float(v) for m, v in self.std_errors.items()},
        }


def _se(v) -> float:
    v = np.asarray(v, float)
    if v.size < 2 or not np.all(np.isfinite(v)):
        return math.nan
    return float(np.std(v, ddof=1) / math.sqrt(v.size))


@dataclass
class Choice:
    """The reported method, the held-out scores of every candidate and why."""

    method: str
    scores: dict
    reason: str
    criterion: str = "held-out segment-wise simulation error (RMS counts)"
    unit: str = "counts"
    detail: dict = field(default_factory=dict)
    #: every criterion computed (the deciding one first), each with every candidate's score
    criteria: list = field(default_factory=list)
    #: the key of the criterion that decided (None: none was computed)
    decided_by: str | None = None
    #: whether the deciding criterion told the reported method from every other candidate
    distinguishable: bool = True
    #: the data's kind the tie rule went by (:func:`prefer`)
    closed_loop: bool = False

    def to_dict(self) -> dict:
        d = {
            "method": self.method,
            "reason": self.reason,
            "criterion": self.criterion,
            "held_out_rms": {k: float(v) for k, v in self.scores.items()},
        }
        if self.criteria:
            d["decided_by"] = self.decided_by
            d["distinguishable"] = bool(self.distinguishable)
            d["record"] = "closed loop" if self.closed_loop else "open loop"
            d["criteria"] = {c.key: c.to_dict() for c in self.criteria}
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


def prefer(best: str, tied: list[str], closed_loop: bool) -> str:
    """The method reported when the deciding criterion cannot tell ``best`` (its lowest
    score) from the ``tied`` candidates: the one whose assumptions match the data.

    On a closed-loop record DIDIM, the one method that models the loop the record came
    from (the others take the logged command as an open-loop input), where it is among
    them; otherwise, and on an open-loop record, ``best`` (the lowest score, ties to the
    inverse estimate: :func:`choose`).

    >>> prefer("inverse", ["didim"], closed_loop=True)
    'didim'
    >>> prefer("inverse", ["output_error"], closed_loop=True), prefer("inverse", ["didim"], False)
    ('inverse', 'inverse')
    """
    if closed_loop and "didim" in (best, *tied):
        return "didim"
    return best


def decide(crit: Criterion, closed_loop: bool, others=()) -> Choice:
    """The reported method by ``crit`` (lowest score, :func:`choose`), then :func:`prefer`
    among the candidates it cannot tell from the lowest (:meth:`Criterion.separated`); the
    Choice says which it could not tell apart.  ``others``: further criteria, shown (the
    report, ``[identification.choice.criteria]``), not deciding."""
    scores = crit.scores
    base = choose(scores, criterion=crit.label, unit=crit.unit)
    best = base.method
    u = f" {crit.unit}" if crit.unit else ""
    tied = [m for m in scores if m != best and np.isfinite(scores[m])]
    tied = [m for m in tied if not crit.separated(best, m)]
    method = prefer(best, tied, closed_loop) if best in scores else best
    se = crit.std_errors
    if not tied:
        reason = base.reason
    else:
        names = ", ".join(
            f"{LABEL.get(m, m)} {scores[m]:.4g} +- {se[m]:.2g}{u}" for m in (best, *tied)
        )
        noise = (
            f"the held-out folds cannot tell {names} apart (paired relative differences within "
            f"{SEPARATION:g} standard errors of their fold-to-fold spread)"
        )
        loop = f"{LABEL[method]}, which models the loop the record came from, is reported"
        if method != best:
            reason = f"{noise}: {loop}"
        elif closed_loop and method == "didim":
            reason = f"{base.reason}; but {noise}: {loop}"
        else:
            reason = f"{base.reason}; but {noise}, and the lowest is reported"
    return Choice(
        method,
        scores,
        reason,
        criterion=crit.label,
        unit=crit.unit,
        criteria=[crit, *others],
        decided_by=crit.key,
        distinguishable=not tied,
        closed_loop=closed_loop,
    )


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


def held_out_folds(res, xs, folds) -> tuple[np.ndarray, np.ndarray]:
    """Per fold the RMS (counts) of its residual simulated with its own parameters
    ``xs[f]`` (inf where the simulation diverged), and its number of samples."""
    rms, n = np.empty(len(folds)), np.empty(len(folds))
    for j, (x, f) in enumerate(zip(xs, folds)):
        r = res.segments(x, f)
        n[j] = r.size
        rms[j] = (
            math.sqrt(float(r @ r) / max(r.size, 1)) / math.sqrt(12.0)
            if np.all(np.isfinite(r))
            else math.inf
        )
    return rms, n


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
