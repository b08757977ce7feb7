"""Plants drawn from what identification knows: the reported estimate and its covariance.

:func:`draw_plants` samples the reported method's per-volt estimate (the free values of its
:class:`~sysid.physical.Plan`, with the fit's cluster-robust covariance) jointly with the
electrical fit's ``(R_M, k_E)`` (its own covariance, independent of the mechanical fit, as
in the parameter table), and maps every sample through :func:`sysid.physical.resolve`, the
same map that gives the table.  So:

* the draws are **correlated** as the estimates are (a mass traded against a friction
  moves both in every draw);
* **fixed** values stay fixed, and **combinations** stay combinations: a value only seen in a
  sum is 0 in every draw and its representative carries the drawn sum;
* **nothing negative**: a draw in which a value the logs see (identified, derived, a
  combination's carrier) comes out negative is rejected and drawn again (a truncated
  normal); ``weak`` values (their effect is below the noise of the logs) are clipped to
  their admissible range instead, as the parameter file does, since rejecting on them
  would bias the values that are seen.
  Cost: the truncation moves a value's mean by ``phi(z)/Phi(z)`` standard deviations for
  an estimate ``z`` of them from zero: 0.44 % at ``z = 3``, 1.8 % at ``z = 2.5``.

Examples
--------
>>> import numpy as np
>>> from sysid.uncertainty import mvn_draws
>>> x = mvn_draws(np.array([1.0, 2.0]), np.diag([0.01, 0.0]), 4000,
...               np.random.default_rng(0))
>>> x.shape, bool(np.all(x[:, 1] == 2.0)), round(float(x[:, 0].std()), 2)
((4000, 2), True, 0.1)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dsd_fmu.params import POSITIVE_FLOOR, DriveParams, field_of

from .errors import IdentificationError
from .physical import resolve

__all__ = ["draw_plants", "PlantDraws", "mvn_draws", "reported_fit"]

#: Draws tried per plant wanted before giving up (a reject rate above 95 % means the
#: estimate is not a usable centre: the message names the parameter).
MAX_TRIES_PER_DRAW = 20
#: Values a draw may never clip (a motor without resistance, constant or rotor is no motor).
_ALWAYS_SEEN = ("motor.R_M", "motor.k_E", "motor.k_m", "motor.J_M")


@dataclass
class PlantDraws:
    """``plants`` (DriveParams, one per draw), ``values`` (their physical values, one dict
    per draw), ``method`` (the reported estimate drawn around), ``rejected`` (draws thrown
    away for a negative identified value) and ``clipped`` (weak values clipped, per name:
    how many draws)."""

    plants: list
    values: list
    method: str
    rejected: int
    clipped: dict

    def to_pandas(self):
        """One row per draw, one column per physical value."""
        import pandas as pd

        return pd.DataFrame(self.values)


def reported_fit(ident):
    """The fit of the reported method (``theta`` and ``cov`` over the plan's free values)."""
    method = ident.choice.method if ident.choice is not None else "output_error"
    if method == "inverse":
        return method, ident.inverse
    if method == "didim":
        return method, ident.closed_loop.fit
    return method, ident.oe


def mvn_draws(mean, cov, n, rng) -> np.ndarray:
    """``n`` draws of N(mean, cov) for a positive semi-definite ``cov`` (zero rows: held
    values), by its eigen-decomposition (a Cholesky factor needs it definite)."""
    mean = np.asarray(mean, float)
    cov = np.asarray(cov, float).reshape(len(mean), len(mean))
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    A = V * np.sqrt(np.clip(w, 0.0, None))
    return mean + rng.standard_normal((n, len(mean))) @ A.T


def _status(ident) -> dict[str, str]:
    return {r["name"]: r.get("status", "") for r in ident.table}


def draw_plants(ident, n: int, rng=None) -> PlantDraws:
    """``n`` plants drawn from the identification ``ident`` (an
    :class:`~sysid.identification.Identification`); see the module docstring.

    Raises
    ------
    IdentificationError
        The identification has no plan (made by an older version), or more than 95 % of
        the draws give a negative identified value (naming it).
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    rng = np.random.default_rng(rng)
    plan = getattr(ident, "plan", None)
    if plan is None:
        raise IdentificationError("this identification carries no plan: run identify again")
    method, fit = reported_fit(ident)
    free = list(plan.free)
    x0 = np.array([fit.theta[k] for k in free], float)
    C = np.zeros((len(free) + 2, len(free) + 2))
    if free:
        C[: len(free), : len(free)] = np.asarray(fit.cov, float).reshape(len(free), len(free))
    el = ident.electrical
    e0 = [el.R_M, el.k_E] if el is not None else [0.0, 0.0]
    if el is not None:
        C[len(free) :, len(free) :] = np.asarray(el.cov, float)
    mean = np.concatenate([x0, e0])
    status = _status(ident)
    rig = ident.rig
    plants, values, clipped = [], [], {}
    rejected, tries, worst = 0, 0, {}
    while len(plants) < n:
        batch = mvn_draws(mean, C, max(8, 2 * (n - len(plants))), rng)
        for v in batch:
            tries += 1
            th = plan.expand(dict(zip(free, v[: len(free)])))
            r = resolve(
                plan,
                rig,
                th,
                v[len(free)] if el is not None else None,
                v[len(free) + 1] if el is not None else None,
            )
            vals, bad = _admissible(r.values, status, clipped)
            if bad:
                rejected += 1
                worst[bad] = worst.get(bad, 0) + 1
            else:
                plants.append(rig.params_with(vals))
                values.append(vals)
            if len(plants) == n:
                break
        if tries > MAX_TRIES_PER_DRAW * max(n, 1) and len(plants) < n:
            name = max(worst, key=worst.get)
            raise IdentificationError(
                f"{rig.source}: {rejected} of {tries} draws from the identified covariance "
                f"give a negative {name}: its estimate is within noise of zero; fix it in "
                "the rig file or give logs that excite it"
            )
    return PlantDraws(plants, values, method, rejected, clipped)


def _admissible(values: dict, status: dict, clipped: dict) -> tuple[dict, str | None]:
    """The plant values of one draw (the offset torque and encoder zeros are the logs',
    not the plant's), or the name of the identified value that came out negative."""
    out = {}
    for path, v in values.items():
        if path == "offset.M_0":
            continue
        pos = field_of(path).rule == "pos"
        if v == 0.0:  # a value only seen in a sum: 0, its carrier holds the sum
            v = POSITIVE_FLOOR if pos else 0.0
        elif v < 0.0:
            if status.get(path) != "weak" or path in _ALWAYS_SEEN:
                return out, path
            clipped[path] = clipped.get(path, 0) + 1
            v = POSITIVE_FLOOR if pos else 0.0
        out[path] = float(v)
    return out, None


def draws_summary(d: PlantDraws, nominal: DriveParams) -> list[dict]:
    """Per physical value: the nominal (reported) value, the draws' mean, standard deviation
    and 2.5 / 97.5 % quantiles (a table for the report)."""
    df = d.to_pandas()
    rows = []
    for path in df.columns:
        x = df[path].to_numpy(float)
        if np.ptp(x) == 0.0:
            continue
        rows.append(
            {
                "name": path,
                "reported": float(nominal.get(path)),
                "mean": float(x.mean()),
                "std": float(x.std(ddof=1)) if len(x) > 1 else float("nan"),
                "p2_5": float(np.quantile(x, 0.025)),
                "p97_5": float(np.quantile(x, 0.975)),
            }
        )
    return rows
