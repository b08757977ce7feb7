"""How the closed loop will do on this rig: the pipeline index's answers from the
Monte-Carlo over the identified uncertainty, and where the model is uncertain.

The answers read :meth:`controllers.results.ValidationResult.monte_carlo_summary` (median and
p95 |final error|, the probability of ending within one count, the worst peak voltage) and,
where a truth file gave the nominal plant, whether its final error lies in the draws' 95 %
band; the uncertain parameters come from the identification's table (relative standard
error, weak and combined values).
"""

from __future__ import annotations

import html
import math

from .confidence import CONFIDENCE, MC_PLANTS, P_WITHIN_OK
from .results import ValidationResult

__all__ = [
    "outlook_items",
    "outlook_table",
    "uncertain_item",
    "uncertain_parameters",
    "truth_in_band",
]

#: The feedback controllers the answers speak for (the page's names).
ANSWERED = {"backstepping": "backstepping", "pd_ff": "PD + feed-forward"}


def truth_in_band(val: ValidationResult, regime: int, controller: str = "backstepping"):
    """``(final, low, high, inside)``: the nominal run's final error (counts) against the
    Monte-Carlo draws' 2.5-97.5 % band of the same controller; None without draws."""
    s = val.monte_carlo_summary()
    if s.empty:
        return None
    row = s[(s.regime == regime) & (s.controller == controller)]
    if not len(row):
        return None
    lo, hi = float(row["final_counts_p2_5"].iloc[0]), float(row["final_counts_p97_5"].iloc[0])
    fe = float(val.regime(regime).metrics[controller].final_counts)
    return fe, lo, hi, lo <= fe <= hi


def outlook_items(val: ValidationResult, truth: bool) -> list[tuple[str, str]]:
    """Verdict lines ``(kind, html)``: per regime how governed backstepping ends over the
    Monte-Carlo plants, and (``truth``: the nominal plant is the true rig) whether the true
    rig's final error lies in the draws' band; one line saying so without draws."""
    s = val.monte_carlo_summary()
    if s.empty:
        return [("weak", "Closed loop on this rig: no Monte-Carlo plants (--monte-carlo 0)")]
    items = []
    for regime, d in s.groupby("regime", sort=True):
        row = d[d.controller == "backstepping"]
        if not len(row):
            continue
        x = row.iloc[0]
        us = val.u_supply(regime)
        ok = x["fraction_within_one_count"] >= P_WITHIN_OK and x["u_peak_max"] <= us + 1e-9
        items.append(
            (
                "ok" if ok else "bad",
                f"Closed loop on this rig, regime {regime} ({int(x['n'])} plants drawn from the "
                f"identified uncertainty): backstepping ends within one count with probability "
                f"{100 * x['fraction_within_one_count']:.0f} % ({_shown(x)}), |final error| "
                f"median {x['final_counts_abs_median']:.2f}, p95 "
                f"{x['final_counts_abs_p95']:.2f} counts, worst peak voltage "
                f"{x['u_peak_max']:.2f} V of {us:g} V "
                '(<a href="#outlook">table</a>)',
            )
        )
        if truth:
            b = truth_in_band(val, int(regime))
            if b is not None:
                fe, lo, hi, inside = b
                items.append(
                    (
                        "ok" if inside else "bad",
                        f"Truth, regime {regime}: the true rig's final error {fe:+.2f} counts "
                        f"is {'inside' if inside else 'outside'} the draws' 95 % band "
                        f"[{lo:+.2f}, {hi:+.2f}]"
                        + ("" if inside else ": the identified uncertainty is too small"),
                    )
                )
    return items


def _shown(x) -> str:
    """What the draws show of the probability: its lower bound at :data:`CONFIDENCE` and,
    where fewer than :data:`MC_PLANTS` draws leave it below :data:`P_WITHIN_OK`, that they are
    too few."""
    lo = x.get("within_one_count_lower", math.nan)
    if not math.isfinite(lo):
        return "no lower bound"
    text = f"at least {100 * lo:.0f} % with {100 * CONFIDENCE:.0f} % confidence"
    if lo < P_WITHIN_OK and int(x["n"]) < MC_PLANTS:
        text += (
            f"; too few plants to show {100 * P_WITHIN_OK:.0f} %: "
            f"<code>--monte-carlo {MC_PLANTS}</code>"
        )
    return text


def outlook_table(val: ValidationResult) -> str:
    """The Monte-Carlo answers per regime and feedback controller (HTML table)."""
    from dsd_fmu.plotstyle import Html, html_table

    s = val.monte_carlo_summary()
    if s.empty:
        return "<p>No Monte-Carlo plants were drawn (<code>--monte-carlo 0</code>).</p>"
    rows = []
    for x in s.to_dict(orient="records"):
        if x["controller"] not in ANSWERED and x["controller"] != "open_loop":
            continue
        rows.append(
            {
                "regime": x["regime"],
                "controller": ANSWERED.get(x["controller"], "open loop"),
                "n": x["n"],
                "med": x["final_counts_abs_median"],
                "p95": x["final_counts_abs_p95"],
                "within": Html(f"{100 * x['fraction_within_one_count']:.0f}"),
                "lower": Html(f"{100 * x.get('within_one_count_lower', math.nan):.0f}"),
                "band": Html(f"[{x['final_counts_p2_5']:+.2f}, {x['final_counts_p97_5']:+.2f}]"),
                "u": x["u_peak_max"],
            }
        )
    cols = [
        ("regime", "regime", ""),
        ("controller", "controller", ""),
        ("n", "plants", ""),
        ("med", "|final error| median", "counts"),
        ("p95", "|final error| p95", "counts"),
        ("within", "within one count", "%"),
        ("lower", f"at least, {100 * CONFIDENCE:.0f} % confidence", "%"),
        ("band", "final error 95 % band", "counts"),
        ("u", "worst peak |u|", "V"),
    ]
    return (
        f"<p>{html.escape(val.mc_about)}; each plant runs the same plan with the "
        "controllers on the identified model and 1 count of encoder noise.</p>"
        + html_table(rows, cols)
    )


def _rel(r: dict) -> float:
    est, sd = r["estimate"], r["std_error"]
    return abs(sd / est) if est and math.isfinite(sd) else math.nan


def _least_certain(table: list[dict]) -> list[dict]:
    """Values the logs see (identified, derived, a combination's carrier) with a standard
    error of their own (a value derived from fixed ones has none: relative 1e-9 or less),
    the least certain first."""
    seen = [r for r in table if r.get("status") in ("identified", "derived", "combination")]
    seen = [r for r in seen if _rel(r) > 1e-9]
    return sorted(seen, key=lambda r: -_rel(r))


def uncertain_item(table: list[dict], n: int = 3) -> tuple[str, str]:
    """One verdict line: the ``n`` least certain identified values (relative standard
    error), linking to the table."""
    worst = _least_certain(table)[:n]
    if not worst:
        return ("weak", "Identification: no identified value with a standard error")
    return (
        "ok",
        "Identification: least certain values "
        + ", ".join(
            f"<code>{html.escape(r['name'])}</code> &plusmn;{100 * _rel(r):.2g} %" for r in worst
        )
        + ' (one standard error; <a href="#uncertain">table</a>)',
    )


def uncertain_parameters(table: list[dict], n: int = 5) -> str:
    """Where the model is uncertain: the ``n`` values the logs see with the largest relative
    standard error, then every other weak and combined one (HTML)."""
    from dsd_fmu.params import ParamError, field_of
    from dsd_fmu.plotstyle import Html, eng, html_table, unit_html

    def unit(name):
        try:
            return Html(unit_html(field_of(name).unit) or "-")
        except (ParamError, KeyError):  # encoder zeros and offsets are not parameters
            return "-"

    seen = _least_certain(table)[:n]
    rest = [r for r in table if r.get("status") in ("weak", "combination") and r not in seen]
    rows = [
        {
            "name": Html(f"<code>{html.escape(r['name'])}</code>"),
            "unit": unit(r["name"]),
            "estimate": Html(eng(r["estimate"], 4)),
            "rel": Html(f"{100 * _rel(r):.2g}" if math.isfinite(_rel(r)) else "-"),
            "status": r["status"],
        }
        for r in seen + rest
    ]
    cols = [
        ("name", "parameter", ""),
        ("unit", "unit", ""),
        ("estimate", "estimate", ""),
        ("rel", "standard error", "%"),
        ("status", "status", ""),
    ]
    return html_table(rows, cols)
