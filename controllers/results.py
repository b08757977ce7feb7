"""What a closed-loop validation computed: :class:`ValidationResult` and its parts.

Plain data, ready to render (:mod:`controllers.report`), serialise
(:meth:`ValidationResult.to_json`, ``metrics.json``) or analyse
(:meth:`ValidationResult.to_pandas`, :meth:`ValidationResult.comparison`).

The page's controllers (``backstepping`` with its reference governor, ``pd_ff``, ``open_loop``)
fill ``RegimeRuns.results``/``metrics`` and the ``robustness`` and ``monte_carlo`` tables; the
variants run only for the comparison (``backstepping_clip``: the same law without the
governor, ``pd_ff_gov``: PD + feed-forward with it) fill ``variant_results``/``variant_metrics``
and ``robustness_variants``/``monte_carlo_variants``.  :meth:`ValidationResult.comparison`
puts them all side by side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from .confidence import lower_bound

__all__ = [
    "RegimeRuns",
    "ValidationResult",
    "COMPARED",
    "MC_CASE",
    "MC_SOURCE",
    "MC_COV_CASE",
    "MC_COV_SOURCE",
    "FINAL_BAND",
    "OVERSHOOT_BAND",
    "BAND_SETTLE",
    "BAND_SETTLE_SAMPLES",
    "band_settle",
]

#: The controllers of :meth:`ValidationResult.comparison`, in its order.
COMPARED = ("backstepping", "backstepping_clip", "pd_ff", "pd_ff_gov", "open_loop")
#: The comparison's Monte-Carlo row without an identification (``dsd validate``): every
#: parameter U(0.8, 1.2) around the plant.  The pipeline's plants drawn from the identified
#: covariance come under :data:`MC_COV_CASE`; the ``source`` column says which one a row is.
MC_CASE = "Monte-Carlo U(0.8, 1.2)"
MC_SOURCE = "monte_carlo_uniform_20pct"
MC_ABOUT = (
    "Each sample multiplies every plant parameter (J_M, J_1, J_2, b_M, b_i, M_FR_i, and "
    "k_m = k_E together) by an independent factor uniform in [0.8, 1.2]"
)
MC_COV_CASE = "Monte-Carlo over the identified uncertainty"
MC_COV_SOURCE = "monte_carlo_identified_covariance"
#: The governed tracking's bands (issue 13): |final error| and overshoot, in counts.
FINAL_BAND = 0.5
OVERSHOOT_BAND = 1.0
#: Where the load rows (and ``benchmarks/bench_control_families.py``) judge the bands (issue
#: 19): the plan's end plus the longer of ``BAND_SETTLE`` s and ``BAND_SETTLE_SAMPLES``
#: samples (:func:`band_settle`), the same for a 1 kHz and a 100 Hz drive.
BAND_SETTLE = 0.6
BAND_SETTLE_SAMPLES = 60


def band_settle(sample_rate: float) -> float:
    """The time (s) after the plan's end at which the bands are judged.

    >>> band_settle(1000.0), band_settle(50.0)
    (0.6, 1.2)
    """
    return max(BAND_SETTLE, BAND_SETTLE_SAMPLES / float(sample_rate))


@dataclass
class RegimeRuns:
    """The nominal runs of one regime: results and metrics per controller, the PD tuning."""

    regime: int
    trajectory: object
    results: dict  # controller name -> ClosedLoopResult
    metrics: dict  # controller name -> Metrics
    pd_tuning: object = None
    variant_results: dict = field(default_factory=dict)  # the comparison's variants
    variant_metrics: dict = field(default_factory=dict)


@dataclass
class ValidationResult:
    """Everything :func:`controllers.validate` computed, ready to render or serialise."""

    title: str
    model: str
    plant: str
    backend: str
    regimes: list  # of RegimeRuns
    robustness: pd.DataFrame | None = None  # one row per (regime, case, controller)
    monte_carlo: pd.DataFrame | None = None  # one row per (regime, sample, controller)
    mc_seed: int | None = None
    notes: list = field(default_factory=list)
    links: dict = field(default_factory=dict)  # label -> relative href
    robustness_variants: pd.DataFrame | None = None  # the same rows, comparison's variants
    monte_carlo_variants: pd.DataFrame | None = None
    mc_case: str = MC_CASE  # the Monte-Carlo's label and source (uniform or covariance)
    mc_source: str = MC_SOURCE
    mc_about: str = MC_ABOUT  # how its plants were made, in words
    #: Where the time went (``timing.json``, not ``metrics.json``: it differs run to run):
    #: seconds per part, runs, samples and FMU steps, and the campaign's path and why.
    timing: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)  # what a user must see (thin headroom, ...)
    unplanned: dict = field(default_factory=dict)  # regime -> why it could not be planned

    def regime(self, regime: int) -> RegimeRuns:
        """The nominal runs of one regime."""
        for rr in self.regimes:
            if rr.regime == regime:
                return rr
        raise KeyError(f"no regime {regime} in this validation")

    def to_pandas(self) -> pd.DataFrame:
        """The nominal metrics: one row per regime and controller."""
        return pd.DataFrame(
            [
                {"regime": rr.regime, "controller": name, **m.to_dict()}
                for rr in self.regimes
                for name, m in rr.metrics.items()
            ]
        )

    def all_robustness(self) -> pd.DataFrame | None:
        """The robustness rows of every controller (the page's and the variants')."""
        return _concat(self.robustness, self.robustness_variants)

    def all_monte_carlo(self) -> pd.DataFrame | None:
        """The Monte-Carlo rows of every controller (the page's and the variants')."""
        return _concat(self.monte_carlo, self.monte_carlo_variants)

    def comparison(self) -> pd.DataFrame:
        """Every controller side by side: one row per (regime, case, controller).

        Cases: ``nominal``, each robustness case, and :data:`MC_CASE` (the Monte-Carlo
        plants summarised; ``source`` :data:`MC_SOURCE`).  Columns: ``n`` runs,
        ``final_counts`` (signed; the Monte-Carlo's largest in magnitude), ``final_abs``,
        ``settled_abs`` (|mean error| over the run's last 50 ms), ``overshoot_counts``,
        ``u_peak``, ``rms_phi`` (against the plan), ``rms_phi_tracked`` (against the
        reference tracked: the governed one), ``t_late`` (time lost against the plan: within
        one count that long after the plan's end; nan: never), ``governor_lag`` (time the
        governor gave up) -- the worst over the Monte-Carlo plants -- and ``within_bands``,
        the fraction of runs with |final| <= :data:`FINAL_BAND`, overshoot <=
        :data:`OVERSHOOT_BAND` counts and ``|u| <= u_supply``.
        """
        rows = []
        for rr in self.regimes:
            us = _u_supply(rr)
            for name, m in {**rr.metrics, **rr.variant_metrics}.items():
                rows.append(_cmp_row(rr.regime, "nominal", "nominal", name, [m.to_dict()], us))
        rob = self.all_robustness()
        if rob is not None and len(rob):
            for (regime, case, c), g in rob.groupby(["regime", "case", "controller"], sort=False):
                rows.append(
                    _cmp_row(
                        regime,
                        case,
                        "robustness",
                        c,
                        g.to_dict(orient="records"),
                        self.u_supply(regime),
                    )
                )
        mc = self.all_monte_carlo()
        if mc is not None and len(mc):
            for (regime, c), g in mc.groupby(["regime", "controller"], sort=False):
                rows.append(
                    _cmp_row(
                        regime,
                        self.mc_case,
                        self.mc_source,
                        c,
                        g.to_dict(orient="records"),
                        self.u_supply(regime),
                    )
                )
        if not rows:
            return pd.DataFrame()
        d = pd.DataFrame(rows)
        cases = list(dict.fromkeys(d["case"]))
        order = {c: i for i, c in enumerate(COMPARED)}
        d["_c"] = d["case"].map({c: i for i, c in enumerate(cases)})
        d["_k"] = d["controller"].map(lambda c: order.get(c, len(order)))
        return (
            d.sort_values(["regime", "_c", "_k"], kind="stable")
            .drop(columns=["_c", "_k"])
            .reset_index(drop=True)
        )

    def advantages(self) -> pd.DataFrame:
        """Per (regime, case) of :meth:`comparison`: where backstepping (governed) stands
        against the better PD + feed-forward (with or without the governor), and what the
        governor did to backstepping.

        ``advantage`` is ``backstepping`` or ``PD + FF`` when only that one keeps the bands
        in every run, or, both in (or both out of) the bands, when its RMS tracking error is
        at least 20 % smaller; otherwise ``none``.  ``governor`` is ``idle`` (voltages never
        governed: the same run as without it), ``helps`` (into the bands, or a smaller final
        error and overshoot), ``hurts`` or ``mixed``; ``reason`` says it in words.
        """
        c = self.comparison()
        if c.empty:
            return pd.DataFrame()
        out = []
        for (regime, case), g in c.groupby(["regime", "case"], sort=False):
            by = {r["controller"]: r for r in g.to_dict(orient="records")}
            bs = by.get("backstepping")
            pds = [by[k] for k in ("pd_ff", "pd_ff_gov") if k in by]
            if bs is None:
                continue
            adv, why = "none", "no PD + feed-forward run"
            if pds:
                pd_ = min(pds, key=lambda r: (-r["within_bands"], r["rms_phi_tracked"]))
                adv, why = _advantage(bs, pd_)
            gov, gwhy = _governor_effect(bs, by.get("backstepping_clip"))
            out.append(
                {
                    "regime": regime,
                    "case": case,
                    "advantage": adv,
                    "reason": why,
                    "governor": gov,
                    "governor_reason": gwhy,
                }
            )
        return pd.DataFrame(out)

    def u_supply(self, regime) -> float:
        """The supply voltage of a regime's runs (inf without them)."""
        try:
            return _u_supply(self.regime(int(regime)))
        except KeyError:
            return math.inf

    def monte_carlo_summary(self) -> pd.DataFrame:
        """Per regime and controller over the Monte-Carlo plants: ``n``, the median, p95 and
        largest |final error| (counts), the fraction within one count, the RMS errors'
        median and p95, the largest peak |u| (V) and the signed final error's 2.5 / 97.5 %
        quantiles (the draws' 95 % band); empty without Monte-Carlo runs."""
        mc = self.all_monte_carlo()
        if mc is None or not len(mc):
            return pd.DataFrame()
        return pd.DataFrame(
            [
                {"regime": int(r), "controller": c, **x}
                for r, d in _mc_summary(mc).items()
                for c, x in d.items()
            ]
        )

    def to_json(self) -> dict:
        """The numbers (``metrics.json``): nominal metrics and checks per regime, the
        robustness rows (every controller), the Monte-Carlo summary, the comparison and its
        verdicts; JSON types only (non-finite -> None)."""
        d = {
            "model": self.model,
            "plant": self.plant,
            "backend": self.backend,
            "regimes": {str(rr.regime): _regime_json(rr) for rr in self.regimes},
            "warnings": list(self.warnings),
            "unplanned": {str(r): why for r, why in self.unplanned.items()},
        }
        rob, mc = self.all_robustness(), self.all_monte_carlo()
        if rob is not None:
            d["robustness"] = rob.to_dict(orient="records")
        if mc is not None:
            d["monte_carlo"] = {
                "source": self.mc_source,
                "about": self.mc_about,
                "seed": self.mc_seed,
                "n": int(mc["sample"].nunique()),
                "summary": _mc_summary(mc),
            }
        comp = self.comparison()
        if not comp.empty:
            d["comparison"] = {
                "mc_source": self.mc_source,
                "bands": {"final_counts": FINAL_BAND, "overshoot_counts": OVERSHOOT_BAND},
                "rows": comp.to_dict(orient="records"),
                "advantages": self.advantages().to_dict(orient="records"),
            }
        return _jsonable(d)


def _concat(a, b):
    parts = [x for x in (a, b) if x is not None and len(x)]
    if not parts:
        return a
    return pd.concat(parts, ignore_index=True) if len(parts) > 1 else parts[0]


def _u_supply(rr: RegimeRuns) -> float:
    for r in (*rr.results.values(), *rr.variant_results.values()):
        return float(r.u_supply)
    return math.inf


def _num(x) -> float:
    return math.nan if x is None else float(x)


def _cmp_row(regime, case, source, controller, recs, u_supply) -> dict:
    """One comparison row from the metric dicts of its runs (the worst over several)."""
    fin = np.array([_num(r["final_counts"]) for r in recs])
    ok = [
        abs(_num(r["final_counts"])) <= FINAL_BAND
        and _num(r.get("overshoot_counts", 0.0)) <= OVERSHOOT_BAND
        and _num(r["u_peak"]) <= u_supply + 1e-9
        for r in recs
    ]
    late = np.array([_num(r.get("t_late")) for r in recs])

    def worst(key, default=math.nan):
        v = np.array([_num(r.get(key, default)) for r in recs])
        return float(np.max(np.abs(v))) if v.size else math.nan

    return {
        "regime": int(regime),
        "case": case,
        "source": source,
        "controller": controller,
        "n": len(recs),
        "final_counts": float(fin[np.argmax(np.abs(fin))]),
        "final_abs": float(np.max(np.abs(fin))),
        "settled_abs": worst("settled_counts"),
        "overshoot_counts": worst("overshoot_counts", 0.0),
        "u_peak": worst("u_peak"),
        "rms_phi": worst("rms_phi"),
        "rms_phi_tracked": worst("rms_phi_tracked"),
        "t_late": math.nan if np.isnan(late).any() else float(np.max(late)),
        "governor_lag": worst("governor_lag", 0.0),
        "within_bands": float(np.mean(ok)),
    }


def _advantage(bs, pd_) -> tuple[str, str]:
    """``(advantage, reason)`` of backstepping against one PD + FF row."""
    name = "PD + FF" + (" with the governor" if pd_["controller"] == "pd_ff_gov" else "")
    if bs["within_bands"] == 1.0 and pd_["within_bands"] < 1.0:
        return "backstepping", f"only backstepping keeps the bands ({name} does not)"
    if pd_["within_bands"] == 1.0 and bs["within_bands"] < 1.0:
        return "PD + FF", f"only {name} keeps the bands"
    a, b = bs["rms_phi_tracked"], pd_["rms_phi_tracked"]
    if a <= 0.8 * b:
        return "backstepping", (f"RMS tracking error {100 * (1 - a / b):.0f} % below {name}'s")
    if b <= 0.8 * a:
        return "PD + FF", f"{name}'s RMS tracking error {100 * (1 - b / a):.0f} % below"
    both = "both keep" if bs["within_bands"] == 1.0 else "neither keeps"
    return "none", f"{both} the bands, RMS tracking errors within 20 % ({name})"


def _governor_effect(bs, clip) -> tuple[str, str]:
    """``(effect, reason)`` of the governor: backstepping against backstepping_clip.  Changes
    below 0.05 count of final error, 0.5 count of overshoot (or 5 % of the larger value) and
    20 % of RMS tracking error count as none (``neutral``)."""
    if clip is None:
        return "-", "no run without the governor"
    if (
        bs["governor_lag"] == 0.0
        and bs["final_counts"] == clip["final_counts"]
        and bs["u_peak"] == clip["u_peak"]
    ):
        return "idle", "the demand never exceeded the supply: the same run"

    def change(key, tol):
        x, y = clip[key], bs[key]
        return x - y if abs(x - y) > max(tol, 0.05 * max(abs(x), abs(y))) else 0.0

    gain = {
        "bands": bs["within_bands"] - clip["within_bands"],
        "final": change("final_abs", 0.05),
        "overshoot": change("overshoot_counts", 0.5),
        "rms": 0.0,
    }
    a, b = bs["rms_phi_tracked"], clip["rms_phi_tracked"]
    if a <= 0.8 * b or b <= 0.8 * a:
        gain["rms"] = b - a
    better = any(v > 0 for v in gain.values())
    worse = any(v < 0 for v in gain.values())
    lost = f"{1e3 * bs['governor_lag']:.1f} ms given up"
    what = (
        f"|final| {bs['final_abs']:.3g} against {clip['final_abs']:.3g} counts, overshoot "
        f"{bs['overshoot_counts']:.3g} against {clip['overshoot_counts']:.3g} counts, RMS "
        f"tracking error {a:.3g} against {b:.3g} rad; {lost}"
    )
    if better and not worse:
        return "helps", what
    if worse and not better:
        return "hurts", what
    return ("mixed" if better else "neutral"), what


def _regime_json(rr: RegimeRuns) -> dict:
    meta = {
        k: rr.trajectory.meta.get(k)
        for k in (
            "regime",
            "u_max",
            "u_supply",
            "headroom",
            "sequence",
            "t_switch",
            "t_final",
            "t_final_no_headroom",
            "phi0",
            "phi_final",
        )
    }
    bs = rr.metrics.get("backstepping")
    return {
        "trajectory": meta,
        "controllers": {k: m.to_dict() for k, m in rr.metrics.items()},
        "pd_tuning": rr.pd_tuning.to_dict() if rr.pd_tuning is not None else None,
        "checks": None
        if bs is None
        else {
            "final_within_one_count": bool(abs(bs.final_counts) < 1.0),
            "beta_rms_below_0.5_deg": bool(bs.rms_beta_deg < 0.5),
        },
    }


def _mc_summary(mc: pd.DataFrame) -> dict:
    summ = {}
    for (regime, c), g in mc.groupby(["regime", "controller"], sort=False):
        fe = np.abs(g["final_counts"].to_numpy())
        summ.setdefault(str(regime), {})[c] = {
            "n": int(len(g)),
            "final_counts_abs_median": float(np.median(fe)),
            "final_counts_abs_p95": float(np.percentile(fe, 95)),
            "final_counts_abs_max": float(fe.max()),
            "fraction_within_one_count": float(np.mean(fe < 1.0)),
            # the probability shown at CONFIDENCE by these draws (ten show at most 74 %)
            "within_one_count_lower": lower_bound(int(np.sum(fe < 1.0)), len(fe)),
            "rms_phi_median": float(np.median(g["rms_phi"])),
            "rms_phi_p95": float(np.percentile(g["rms_phi"], 95)),
            "rms_beta_deg_median": float(np.median(g["rms_beta_deg"])),
            "u_peak_max": float(np.max(np.abs(g["u_peak"]))) if "u_peak" in g else math.nan,
            "final_counts_p2_5": float(np.percentile(g["final_counts"], 2.5)),
            "final_counts_p97_5": float(np.percentile(g["final_counts"], 97.5)),
        }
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
