"""What a closed-loop validation computed: :class:`ValidationResult` and its parts.

Plain data, ready to render (:mod:`controllers.report`), serialise (:meth:`ValidationResult.to_json`,
``metrics.json``) or analyse (:meth:`ValidationResult.to_pandas`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

__all__ = ["RegimeRuns", "ValidationResult"]


@dataclass
class RegimeRuns:
    """The nominal runs of one regime: results and metrics per controller, the PD tuning."""
    regime: int
    trajectory: object
    results: dict            # controller name -> ClosedLoopResult
    metrics: dict            # controller name -> Metrics
    pd_tuning: object = None


@dataclass
class ValidationResult:
    """Everything :func:`controllers.validate` computed, ready to render or serialise."""
    title: str
    model: str
    plant: str
    backend: str
    regimes: list                               # of RegimeRuns
    robustness: pd.DataFrame | None = None      # one row per (regime, case, controller)
    monte_carlo: pd.DataFrame | None = None     # one row per (regime, sample, controller)
    mc_seed: int | None = None
    notes: list = field(default_factory=list)
    links: dict = field(default_factory=dict)   # label -> relative href

    def regime(self, regime: int) -> RegimeRuns:
        """The nominal runs of one regime."""
        for rr in self.regimes:
            if rr.regime == regime:
                return rr
        raise KeyError(f"no regime {regime} in this validation")

    def to_pandas(self) -> pd.DataFrame:
        """The nominal metrics: one row per regime and controller."""
        return pd.DataFrame([{"regime": rr.regime, "controller": name, **m.to_dict()}
                             for rr in self.regimes for name, m in rr.metrics.items()])

    def to_json(self) -> dict:
        """The numbers (``metrics.json``): nominal metrics and checks per regime, the
        robustness rows, the Monte-Carlo summary; JSON types only (non-finite -> None)."""
        d = {"model": self.model, "plant": self.plant, "backend": self.backend,
             "regimes": {str(rr.regime): _regime_json(rr) for rr in self.regimes}}
        if self.robustness is not None:
            d["robustness"] = self.robustness.to_dict(orient="records")
        if self.monte_carlo is not None:
            d["monte_carlo"] = {"seed": self.mc_seed,
                                "n": int(self.monte_carlo["sample"].nunique()),
                                "summary": _mc_summary(self.monte_carlo)}
        return _jsonable(d)


def _regime_json(rr: RegimeRuns) -> dict:
    meta = {k: rr.trajectory.meta.get(k) for k in
            ("regime", "u_max", "sequence", "t_switch", "t_final", "phi0", "phi_final")}
    bs = rr.metrics.get("backstepping")
    return {"trajectory": meta,
            "controllers": {k: m.to_dict() for k, m in rr.metrics.items()},
            "pd_tuning": rr.pd_tuning.to_dict() if rr.pd_tuning is not None else None,
            "checks": None if bs is None else {
                "final_within_one_count": bool(abs(bs.final_counts) < 1.0),
                "beta_rms_below_0.5_deg": bool(bs.rms_beta_deg < 0.5)}}


def _mc_summary(mc: pd.DataFrame) -> dict:
    summ = {}
    for (regime, c), g in mc.groupby(["regime", "controller"], sort=False):
        fe = np.abs(g["final_counts"].to_numpy())
        summ.setdefault(str(regime), {})[c] = {
            "n": int(len(g)), "final_counts_abs_median": float(np.median(fe)),
            "final_counts_abs_p95": float(np.percentile(fe, 95)),
            "final_counts_abs_max": float(fe.max()),
            "fraction_within_one_count": float(np.mean(fe < 1.0)),
            "rms_phi_median": float(np.median(g["rms_phi"])),
            "rms_phi_p95": float(np.percentile(g["rms_phi"], 95)),
            "rms_beta_deg_median": float(np.median(g["rms_beta_deg"]))}
    return summ


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x
