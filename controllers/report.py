"""Self-contained HTML validation report (figures embedded as PNG at 2x, no external files).

:func:`write_report` renders a :class:`~controllers.results.ValidationResult` (what
:func:`controllers.validate` computes).  The page opens with its answer, :func:`checks`: each
nominal run against its :func:`bands` (final error within one count and RMS link angle error
below 0.5 deg, the paper's claims; RMS rotor angle error below 1 % of the move), then every
robustness case and Monte-Carlo plant outside them, in words and in colour.  For each regime
follow the paper's figures 8-11 (rotor angle, with each controller's error on its own scale;
speed; the mobile link's phase plane; the control voltage), the link angle ``beta(t)``, ``V2``
along the run, the metrics table and the PD tuning with its margins; then the robustness runs
(parameters off by +-20 %, encoder noise, link loads: :mod:`controllers.loads`) and the Monte-Carlo distribution of final
and RMS errors.  Figures, tables and numbers take their style from :mod:`dsd_fmu.plotstyle`.

Examples
--------
>>> fig, ax = new_figure()
>>> _ = ax.plot([0, 1], [0, 1])
>>> uri = fig_to_data_uri(fig)
>>> from dsd_fmu.plotstyle import png_size
>>> uri.startswith("data:image/png;base64,") and png_size(base64.b64decode(uri[22:]))[0] >= 1000
True
>>> label("pd_ff"), metric_header("rms_phi"), metric_header("V2_max")
('PD + feed-forward', 'RMS φ error (rad)', 'max V2')
"""

from __future__ import annotations

import base64
import html
import math

import numpy as np
import pandas as pd

from dsd_fmu import render
from dsd_fmu.io import atomic_write_text
from dsd_fmu.plotstyle import (
    COLORS,
    HALF,
    Html,
    Marked,
    eng,
    figure_html,
    figure_png,
    html_table,
    new_figure,
    page,
    unit_html,
    verdict_html,
)

from .metrics import metrics_table
from .results import RegimeRuns, ValidationResult

__all__ = [
    "write_report",
    "render_html",
    "fig_to_data_uri",
    "bands",
    "checks",
    "label",
    "metric_header",
    "figure_tracking",
    "figure_monte_carlo",
    "METRICS",
]

_COLORS = {"backstepping": COLORS[0], "pd_ff": COLORS[1], "open_loop": COLORS[2]}
_LABELS = {
    "backstepping": "backstepping",
    "pd_ff": "PD + feed-forward",
    "open_loop": "open loop (eq. 23)",
}
_SHORT = {"backstepping": "backstepping", "pd_ff": "PD + FF", "open_loop": "open loop"}
#: Box-plot labels: a word a line, so five controllers fit under an axis a third wide.
_BOX_LABELS = {
    "backstepping": "back-\nstepping",
    "backstepping_clip": "back-\nstepping\nclip",
    "pd_ff": "PD + FF",
    "pd_ff_gov": "PD + FF\ngov",
    "open_loop": "open\nloop",
}
_REF = COLORS[5]  # the paper draws the desired values red and dotted
_FEEDBACK = ("backstepping", "pd_ff")


def _log_y(ax):
    """A log y axis with its decades only: the minor ticks of a log axis cost about half a
    figure's drawing (an artist each) and say nothing the gridded decades do not."""
    from matplotlib.ticker import NullLocator

    ax.set_yscale("log")
    ax.yaxis.set_minor_locator(NullLocator())


#: Every metric a table shows: key -> (header, unit).
METRICS = {
    "final_counts": ("final error", "counts"),
    "rms_phi": ("RMS φ error", "rad"),
    "max_phi": ("max φ error", "rad"),
    "rms_beta_deg": ("RMS β error", "deg"),
    "max_beta_deg": ("max β error", "deg"),
    "final_beta_deg": ("final β error", "deg"),
    "t_within_count": ("within one count from", "s"),
    "u_peak": ("peak |u|", "V"),
    "u_rms": ("RMS u", "V"),
    "t_saturated": ("time saturated", "s"),
    "V2_max": ("max V2", ""),
    "V2_final": ("final V2", ""),
    "V2_monotone": ("V2 non-increasing (unsaturated steps above the floor)", "%"),
}


def label(name: str) -> str:
    """The readable name of a controller (``pd_ff`` -> ``PD + feed-forward``)."""
    return _LABELS.get(name, name)


def metric_header(key: str) -> str:
    """``header (unit)`` of a metric key (``rms_phi`` -> ``RMS φ error (rad)``)."""
    h, u = METRICS.get(key, (key, ""))
    return f"{h} ({u})" if u else h


def fig_to_data_uri(fig) -> str:
    """PNG of a matplotlib figure (at :data:`dsd_fmu.plotstyle.DPI`) as a ``data:`` URI; the
    figure is closed."""
    return "data:image/png;base64," + base64.b64encode(figure_png(fig)).decode("ascii")


def _img(fig, caption):
    return figure_html(fig, caption)


def _ref_line(ax, t, y, label="reference"):
    ax.plot(t, y, ":", color=_REF, lw=2.2, label=label)


# ---- bands: what a run must meet ------------------------------------------------------------
def bands(rr: RegimeRuns) -> dict:
    """The limits every run of regime ``rr`` is checked against (key -> largest allowed
    absolute value): final error 1 count and RMS link angle error 0.5 deg (the paper's
    claims), RMS rotor angle error 1 % of the planned move."""
    meta = rr.trajectory.meta
    move = abs(float(meta.get("phi_final", math.nan)) - float(meta.get("phi0", math.nan)))
    return {
        "final_counts": 1.0,
        "rms_beta_deg": 0.5,
        "rms_phi": 0.01 * move if math.isfinite(move) and move > 0 else math.inf,
    }


def _outside(row, band) -> list[str]:
    """The metric keys of ``row`` (a mapping) outside ``band``."""
    out = []
    for k, lim in band.items():
        v = row.get(k)
        if v is None or not math.isfinite(float(v)) or abs(float(v)) >= lim:
            out.append(k)
    return out


def _band_text(k, band) -> str:
    h, u = METRICS[k]
    h = "|final error|" if k == "final_counts" else h
    extra = " (1 % of the move)" if k == "rms_phi" else ""
    return f"{h} &lt; {eng(band[k], 3)} {u}{extra}"


def _describe(row, band, keys=None) -> str:
    """``final error -1.64 counts (band 1 counts), ...; saturated 1.29 s``."""
    keys = list(band) if keys is None else keys
    parts = []
    for k in keys:
        h, u = METRICS[k]
        parts.append(f"{h} {eng(row.get(k), 3)} {u} (band {eng(band[k], 3)} {u})")
    ts = row.get("t_saturated")
    if ts is not None and math.isfinite(ts) and ts >= 0.05:
        parts.append(f"saturated for {eng(ts, 3)} s")
    return ", ".join(parts)


def _counts(r) -> float:
    return r.counts_per_rev / (2.0 * math.pi)


def _time_axes(axes, tf=None):
    for a in axes:
        a.tick_params(labelbottom=True)
        a.set_xlabel("t (s)")
        if tf is not None:
            a.axvline(tf, color="0.55", lw=0.8, ls="--")


def _error_panels(axes, t, res, err, ylabel, band=None):
    """One panel per controller, each on its own scale (the open loop's error would hide the
    others' on a shared one)."""
    for ax, (name, r) in zip(axes, res.items()):
        e = err(r)
        ax.plot(r.t, e, color=_COLORS.get(name), lw=1.1)
        if band is not None:
            ax.axhspan(-band, band, color="0.88", lw=0, zorder=0)
        ax.set_ylabel(ylabel)
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 4), useMathText=True)
        ax.text(
            0.005,
            0.96,
            label(name),
            transform=ax.transAxes,
            va="top",
            ha="left",
            fontsize=9.5,
            color=_COLORS.get(name),
            fontweight="bold",
            bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8, "pad": 1.5},
        )


def _once(owner, key, build) -> str:
    """``build()``, made once per ``owner`` and ``key``: the pipeline's index shows figures of
    the report without drawing them again, and :func:`regime_figures` can start a regime's
    figures as soon as its runs are done (a figure costs 0.15-0.6 s; the results are not
    changed once reported).  Made in a :func:`dsd_fmu.plotstyle.rendering` block, the HTML
    holds that block's markers: it is reused only inside the same block."""
    token = getattr(render.active(), "token", None)
    memo = owner.__dict__.setdefault("_figures", {})
    if key not in memo or memo[key][0] != token:
        memo[key] = (token, build())
    return memo[key][1]


def regime_figures(rr: RegimeRuns) -> list[str]:
    """The figures of one regime's nominal runs as HTML (Figs. 8-11, beta(t), V2): made once
    (:func:`_once`); :func:`controllers.validate` starts them right after the nominal runs
    when workers draw them, so they render while the campaign runs."""
    return _once(rr, ("regime",), lambda: _figures(rr))


def figure_tracking(rr: RegimeRuns, caption: str | None = None) -> str:
    """Fig. 8 of one regime as HTML: the rotor angle against the reference, then each
    controller's error in encoder counts on its own scale (grey: one count)."""
    return _once(rr, ("tracking", caption), lambda: _figure_tracking(rr, caption))


def _figure_tracking(rr: RegimeRuns, caption: str | None) -> str:
    res = rr.results
    any_r = next(iter(res.values()))
    t = any_r.t
    n = len(res)
    fig, axes = new_figure(
        1 + n,
        1,
        size=(9.5, 2.9 + 1.75 * n),
        sharex=True,
        gridspec_kw={"height_ratios": [1.9] + [1] * n},
    )
    a0 = axes[0]
    _ref_line(a0, t, any_r.phi_d)
    for name, r in res.items():
        a0.plot(r.t, r.phi, color=_COLORS.get(name), lw=1.1, label=label(name))
    a0.set_ylabel("φ (rad)")
    a0.legend(loc="best")
    a0.set_title(f"Fig. 8 (regime {rr.regime}): rotor angle and tracking error per controller")
    _error_panels(
        axes[1:], t, res, lambda r: (r.phi - r.phi_d) * _counts(r), "φ − φ_d (counts)", band=1.0
    )
    _time_axes(axes, any_r.t_final)
    cap = caption or (
        f"Fig. 8, regime {rr.regime}: rotor angle φ against the time-optimal "
        "reference (dotted), then each controller's error φ − φ_d in encoder "
        "counts on its own scale (grey band: one count; dashed: end of the move)"
    )
    return figure_html(fig, cap)


def _figures(rr: RegimeRuns) -> list[str]:
    out = [figure_tracking(rr)]
    res = rr.results
    any_r = next(iter(res.values()))
    t = any_r.t
    tf = any_r.t_final

    # Fig. 9: rotor speed
    fig, ax = new_figure()
    _ref_line(ax, t, any_r.omega_d)
    for name, r in res.items():
        ax.plot(r.t, r.omega, color=_COLORS.get(name), lw=1.1, label=label(name))
    ax.set_ylabel("ω (rad/s)")
    ax.set_title(f"Fig. 9 (regime {rr.regime}): rotor speed")
    ax.legend(loc="best")
    _time_axes([ax], tf)
    out.append(
        _img(fig, f"Fig. 9, regime {rr.regime}: rotor speed ω against the reference (dotted)")
    )

    # Fig. 10: mobile link phase plane
    fig, ax = new_figure(size=HALF)
    ax.plot(any_r.beta_d, any_r.beta_dot_d, ":", color=_REF, lw=2.2, label="reference")
    for name, r in res.items():
        ax.plot(r.beta, r.beta_dot, color=_COLORS.get(name), lw=1.1, label=label(name))
    ax.set_xlabel("β (rad)")
    ax.set_ylabel("dβ/dt (rad/s)")
    ax.set_title(f"Fig. 10 (regime {rr.regime}): mobile link phase plane")
    ax.legend(loc="best")
    out.append(
        _img(fig, f"Fig. 10, regime {rr.regime}: the mobile link in the phase plane (β, dβ/dt)")
    )

    # Fig. 11: control voltage
    fig, ax = new_figure()
    for name, r in res.items():
        ax.step(r.t, r.u, where="post", color=_COLORS.get(name), lw=1.1, label=label(name))
    us = any_r.u_supply
    ax.axhline(us, color="k", lw=0.8, ls="--")
    ax.axhline(-us, color="k", lw=0.8, ls="--", label=f"supply ±{us:g} V")
    ax.set_ylabel("u (V)")
    ax.set_title(f"Fig. 11 (regime {rr.regime}): control voltage")
    ax.legend(loc="best")
    _time_axes([ax])
    out.append(_img(fig, f"Fig. 11, regime {rr.regime}: control voltage u (dashed: the supply)"))

    # beta(t) and each controller's error on its own scale
    n = len(res)
    fig, axes = new_figure(
        1 + n,
        1,
        size=(9.5, 2.9 + 1.75 * n),
        sharex=True,
        gridspec_kw={"height_ratios": [1.9] + [1] * n},
    )
    _ref_line(axes[0], t, any_r.beta_d)
    for name, r in res.items():
        axes[0].plot(r.t, r.beta, color=_COLORS.get(name), lw=1.1, label=label(name))
    axes[0].set_ylabel("β (rad)")
    axes[0].set_title(f"Regime {rr.regime}: link angle β and its error per controller")
    axes[0].legend(loc="best")
    _error_panels(axes[1:], t, res, lambda r: np.degrees(r.beta - r.beta_d), "β − β_d (deg)")
    _time_axes(axes, tf)
    out.append(
        _img(
            fig,
            f"Regime {rr.regime}: link angle β(t) against the reference, then each "
            "controller's error β − β_d in degrees on its own scale",
        )
    )

    # V2 along the run (true state), on the range where it measures tracking
    m = next(iter(rr.metrics.values()))
    floor = m.V2_floor
    fig, ax = new_figure()
    top = max(float(np.nanmax(r.V2)) for r in res.values())
    lo = floor * 1e-3
    for name, r in res.items():
        ax.semilogy(
            r.t, np.clip(r.V2, lo, None), color=_COLORS.get(name), lw=1.0, label=label(name)
        )
        if r.saturated.any():
            ax.semilogy(
                r.t[r.saturated],
                np.clip(r.V2[r.saturated], lo, None),
                "x",
                color=_COLORS.get(name),
                ms=4,
            )
    ax.axhspan(lo, floor, color="0.9", lw=0, zorder=0)
    ax.axhline(floor, color="0.35", ls="--", lw=0.9, label=f"quantisation floor {eng(floor, 3)}")
    ax.set_ylim(lo, max(top, floor) * 3)
    _log_y(ax)
    ax.set_ylabel("V2 (log scale)")
    ax.set_title(f"Regime {rr.regime}: Lyapunov function V2 on the true state (x: saturated)")
    ax.legend(loc="upper right", ncols=2)
    _time_axes([ax], tf)
    out.append(
        _img(
            fig,
            f"Regime {rr.regime}: V2 = e1²/2 + κ z2²/2 on the true state. Below "
            "the dashed quantisation floor (grey) V2 measures one count of angle "
            "and one count per sample of speed, not tracking: its ripple there, "
            "after the move too, is encoder noise. Values below 1/1000 of the "
            "floor are drawn at the bottom edge.",
        )
    )
    return out


def _mark(name, keys_out, key) -> str | None:
    """The cell class of metric ``key``: outside its band -> ``bad`` (feedback controllers) or
    ``weak`` (the open loop, which has no feedback to hold a band)."""
    if key not in keys_out:
        return None
    return "bad" if name in _FEEDBACK else "weak"


def _metrics_table(rr: RegimeRuns) -> str:
    """The nominal metrics of one regime: a row per metric (with its unit), a column per
    controller; values outside their band marked."""
    band = bands(rr)
    tab = metrics_table(rr.metrics.values())
    ctrls = list(tab.index)
    out = {c: _outside(tab.loc[c].to_dict(), band) for c in ctrls}
    rows = []
    for key, (head, unit) in METRICS.items():
        if key not in tab.columns:
            continue
        row = {"metric": head, "unit": Marked(Html(unit_html(unit) or "-"), "u")}
        for c in ctrls:
            v = tab.loc[c, key]
            if key == "V2_monotone" and v is not None and math.isfinite(v):
                v = 100.0 * v
            row[c] = Marked(v, _mark(c, out[c], key))
        if key in band:
            row["metric"] = Html(
                f"{html.escape(head)} <span class='small'>(band &plusmn;{eng(band[key], 3)})</span>"
            )
        rows.append(row)
    cols = [("metric", "metric", ""), ("unit", "unit", "")] + [(c, label(c), "") for c in ctrls]
    return html_table(rows, cols)


_ROB_METRICS = ("final_counts", "rms_phi", "rms_beta_deg", "t_saturated")


def _grouped_table(d: pd.DataFrame, index: str, ctrls, metrics, band) -> str:
    """Rows ``index`` (case or sample), a column group per metric (header with unit) and in it
    a column per controller; cells outside the band marked."""
    head1 = f'<th rowspan="2">{html.escape(index)}</th>' + "".join(
        f'<th colspan="{len(ctrls)}">{html.escape(METRICS[k][0])} ({unit_html(METRICS[k][1])})</th>'
        for k in metrics
    )
    head2 = "".join(f"<th>{html.escape(_SHORT.get(c, c))}</th>" for _ in metrics for c in ctrls)
    body = []
    for key, g in d.groupby(index, sort=False):
        by = {r["controller"]: r for r in g.to_dict(orient="records")}
        cells = [f"<td>{html.escape(str(key))}</td>"]
        for k in metrics:
            for c in ctrls:
                r = by.get(c)
                if r is None:
                    cells.append("<td>-</td>")
                    continue
                cls = _mark(c, _outside(r, band), k) if k in band else None
                cells.append((f'<td class="{cls}">' if cls else "<td>") + eng(r[k], 3) + "</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return (
        f'<table class="tbl"><thead><tr>{head1}</tr><tr>{head2}</tr></thead>'
        f"<tbody>{''.join(body)}</tbody></table>"
    )


def _regime_band(v: ValidationResult | None, regime) -> dict:
    """:func:`bands` of a regime of ``v``; without it, no band on the rotor angle."""
    try:
        return bands(v.regime(int(regime)))
    except (AttributeError, KeyError):
        return {"final_counts": 1.0, "rms_beta_deg": 0.5, "rms_phi": math.inf}


def _robustness_section(rob: pd.DataFrame, v: ValidationResult | None = None) -> str:
    parts = [
        "<h2 id='robustness'>Robustness: stress test</h2>",
        "<p>A stress test, not a statement about this rig: the same moves with the plant "
        "changed and the controllers' model unchanged: "
        "parameter groups off by &plusmn;20 % (inertias J_M, J_1, J_2; friction b_M, b_i, "
        "M_FR_i; motor constant k_m = k_E), noise on the encoder counts the controller "
        "reads, and loads on the link (a constant torque from the start, a step at half the "
        "move, a leg's weight m g l sin(beta); each sized by its holding voltage, the largest "
        "voltage that holds it at rest along the move, or in N m; their runs last 0.6 s or 60 "
        "samples, whichever is longer, past the end of the reference). Red: a feedback controller outside "
        "its band; amber: the open loop outside it (it has no feedback to hold one).</p>",
    ]
    for regime, d in rob.groupby("regime"):
        band = _regime_band(v, regime)
        ctrls = list(dict.fromkeys(d["controller"]))
        parts.append(f"<h3>Regime {regime}</h3>")
        parts.append(f"<p class='small'>Bands: {', '.join(_band_text(k, band) for k in band)}.</p>")
        parts.append(_grouped_table(d, "case", ctrls, _ROB_METRICS, band))
        fig, ax = new_figure(size=(9.5, 4.2))
        cases = list(dict.fromkeys(d["case"]))
        w = 0.8 / max(len(ctrls), 1)
        for j, c in enumerate(ctrls):
            vals = [
                float(np.abs(d[(d.case == cs) & (d.controller == c)]["final_counts"]).max())
                for cs in cases
            ]
            ax.bar(
                np.arange(len(cases)) + j * w,
                np.maximum(vals, 1e-3),
                w,
                color=_COLORS.get(c),
                label=label(c),
            )
        _log_y(ax)
        ax.axhline(1.0, color="k", lw=0.9, ls="--", label="band: one count")
        ax.set_xticks(np.arange(len(cases)) + 0.4 - w / 2)
        ax.set_xticklabels(cases, rotation=20, ha="right")
        ax.set_xlabel("robustness case")
        ax.set_ylabel("|final error| (counts)")
        ax.set_title(f"Regime {regime}: final error per robustness case")
        ax.legend(loc="upper left", ncols=2)
        parts.append(
            _img(
                fig,
                f"Regime {regime}: |final error| per robustness case and "
                "controller, log scale (dashed: the one-count band)",
            )
        )
    return "\n".join(parts)


_MC_METRICS = (("final_counts", True), ("rms_phi", False), ("rms_beta_deg", False))


def _mc_rows(mc: pd.DataFrame, v: ValidationResult | None):
    """Per (regime, controller): the summary row, the band and the plants outside it."""
    out = []
    for (regime, c), d in mc.groupby(["regime", "controller"], sort=False):
        band = _regime_band(v, regime)
        recs = d.to_dict(orient="records")
        bad = [r for r in recs if _outside(r, band)]
        fe = np.abs(d["final_counts"].to_numpy())
        row = {
            "regime": int(regime),
            "controller": _SHORT.get(c, c),
            "n": len(d),
            "fe_med": np.median(fe),
            "fe_p95": np.percentile(fe, 95),
            "fe_max": fe.max(),
            "within": 100.0 * float(np.mean(fe < 1.0)),
            "outside": f"{len(bad)} of {len(d)}",
        }
        for k in ("rms_phi", "rms_beta_deg"):
            x = d[k].to_numpy()
            row[k + "_med"], row[k + "_p95"] = np.median(x), np.percentile(x, 95)
        up = np.abs(d["u_peak"].to_numpy()) if "u_peak" in d else np.array([np.nan])
        row["u_med"], row["u_max"] = np.median(up), np.max(up)
        cls = "bad" if c in _FEEDBACK else "weak"
        for key, lim in (
            ("fe_p95", band["final_counts"]),
            ("fe_max", band["final_counts"]),
            ("rms_phi_p95", band["rms_phi"]),
            ("rms_beta_deg_p95", band["rms_beta_deg"]),
        ):
            row[key] = Marked(row[key], cls if not row[key] < lim else None)
        row["outside"] = Marked(row["outside"], cls if bad else None)
        us = v.u_supply(regime) if v is not None else math.inf
        row["u_max"] = Marked(row["u_max"], cls if row["u_max"] > us + 1e-9 else None)
        out.append((regime, c, row, band, bad))
    return out


def figure_monte_carlo(
    mc: pd.DataFrame, v: ValidationResult | None = None, caption: str | None = None
) -> str:
    """The Monte-Carlo distribution as HTML: per regime the |final error|, the RMS rotor and
    link angle errors of every plant per controller (box and points, log scale), with the
    bands dashed."""
    if v is None:
        return _figure_monte_carlo(mc, v, caption)
    return _once(v, ("monte_carlo", id(mc), caption), lambda: _figure_monte_carlo(mc, v, caption))


def _figure_monte_carlo(mc: pd.DataFrame, v: ValidationResult | None, caption) -> str:
    regimes = sorted(mc["regime"].unique())
    fig, axes = new_figure(len(regimes), 3, size=(9.5, 3.5 * len(regimes)), squeeze=False)
    rng = np.random.default_rng(0)  # jitter of the points only
    for i, regime in enumerate(regimes):
        d = mc[mc.regime == regime]
        band = _regime_band(v, regime)
        ctrls = list(dict.fromkeys(d["controller"]))
        for j, (col, _) in enumerate(_MC_METRICS):
            ax = axes[i, j]
            data = [np.maximum(np.abs(d[d.controller == c][col].to_numpy()), 1e-5) for c in ctrls]
            bp = ax.boxplot(data, patch_artist=True, widths=0.55, showfliers=False)
            for patch, c in zip(bp["boxes"], ctrls):
                patch.set_facecolor(_COLORS.get(c, "0.7"))
                patch.set_alpha(0.45)
            for k, (x, c) in enumerate(zip(data, ctrls)):
                ax.plot(
                    k + 1 + rng.uniform(-0.12, 0.12, len(x)),
                    x,
                    "o",
                    ms=3.5,
                    color=_COLORS.get(c),
                    alpha=0.9,
                )
            ax.set_xticks(range(1, len(ctrls) + 1))
            ax.set_xticklabels([_BOX_LABELS.get(c, c) for c in ctrls], fontsize=8)
            _log_y(ax)
            if math.isfinite(band[col]):
                ax.axhline(band[col], color="k", ls="--", lw=0.9)
            h, u = METRICS[col]
            ax.set_ylabel(f"{'|' + h + '|' if col == 'final_counts' else h} ({u})")
            ax.set_xlabel("controller")
            ax.set_title(f"regime {regime}")
    n = int(mc["sample"].nunique())
    cap = caption or (
        f"Monte-Carlo, {n} plants per regime: every plant's |final error|, RMS "
        "rotor angle error and RMS link angle error per controller (points; box: "
        "quartiles), log scale; dashed: the band"
    )
    return figure_html(fig, cap)


def _mc_section(mc: pd.DataFrame, seed, v: ValidationResult | None = None) -> str:
    n = int(mc["sample"].nunique())
    parts = [
        f"<h2 id='monte-carlo'>{html.escape(v.mc_case if v else 'Monte-Carlo')} "
        f"({n} plants, seed {seed})</h2>",
        f"<p>{html.escape(v.mc_about if v else '')}; every run adds encoder noise (1 count "
        "standard deviation); the controllers keep their model. "
        "Red: a feedback controller outside its band; amber: the open loop.</p>",
    ]
    cols = [
        ("regime", "regime", ""),
        ("controller", "controller", ""),
        ("fe_med", "|final| median", "counts"),
        ("fe_p95", "|final| p95", "counts"),
        ("fe_max", "|final| max", "counts"),
        ("within", "within one count", "%"),
        ("rms_phi_med", "RMS φ median", "rad"),
        ("rms_phi_p95", "RMS φ p95", "rad"),
        ("rms_beta_deg_med", "RMS β median", "deg"),
        ("rms_beta_deg_p95", "RMS β p95", "deg"),
        ("u_med", "peak |u| median", "V"),
        ("u_max", "peak |u| max", "V"),
        ("outside", "plants outside", ""),
    ]
    parts.append(html_table([row for _, _, row, _, _ in _mc_rows(mc, v)], cols))
    parts.append(figure_monte_carlo(mc, v))
    return "\n".join(parts)


# ---- the verdict ----------------------------------------------------------------------------
def checks(v: ValidationResult) -> list[tuple[str, str]]:
    """The page's answer as ``[(kind, html)]`` (kind ``ok``, ``bad`` or ``weak``): each nominal
    run against its bands, then every robustness case and Monte-Carlo plant outside them."""
    items = []
    for rr in v.regimes:
        band = bands(rr)
        for name, m in rr.metrics.items():
            row = m.to_dict()
            out = _outside(row, band)
            kind = "ok" if not out else ("bad" if name in _FEEDBACK else "weak")
            txt = (
                f"Regime {rr.regime}, {html.escape(label(name))}: final error "
                f"{eng(m.final_counts, 3)} counts, RMS β error {eng(m.rms_beta_deg, 3)} deg, "
                f"RMS φ error {eng(m.rms_phi, 3)} rad"
            )
            if out:
                txt += f" &mdash; <b>outside</b>: {_describe(row, band, out)}"
                if name not in _FEEDBACK:
                    txt += " (no feedback: expected)"
            else:
                txt += " &mdash; within the bands"
            if name == "backstepping" and m.V2_monotone is not None:
                if m.V2_monotone != m.V2_monotone:  # nan: no step counts
                    txt += (
                        f"; V2 below the quantisation floor ({eng(m.V2_floor, 3)}) or "
                        "saturated throughout"
                    )
                else:
                    txt += (
                        f"; V2 non-increasing on {100 * m.V2_monotone:.1f} % of the "
                        f"unsaturated steps above the quantisation floor ({eng(m.V2_floor, 3)})"
                    )
            items.append((kind, txt))
    if v.robustness is not None and len(v.robustness):
        items += _flag_runs(v, v.robustness, "case", "Robustness")
    if v.monte_carlo is not None and len(v.monte_carlo):
        items += _flag_runs(v, v.monte_carlo, "sample", "Monte-Carlo")
    return items


def _flag_runs(v: ValidationResult, d: pd.DataFrame, key: str, what: str):
    """Verdict lines of robustness cases or Monte-Carlo plants: one ``bad`` line per feedback
    run outside its band (Monte-Carlo: per regime and controller), a summary otherwise; the open
    loop in one ``weak`` line."""
    items, fb_total, fb_bad, ol_total, ol_bad = [], 0, 0, 0, 0
    href = "#robustness" if key == "case" else "#monte-carlo"
    for (regime, c), g in d.groupby(["regime", "controller"], sort=False):
        band = _regime_band(v, regime)
        recs = g.to_dict(orient="records")
        bad = [(r, _outside(r, band)) for r in recs]
        bad = [(r, o) for r, o in bad if o]
        if c not in _FEEDBACK:
            ol_total += len(recs)
            ol_bad += len(bad)
            continue
        fb_total += len(recs)
        fb_bad += len(bad)
        if key == "case":
            for r, o in bad:
                items.append(
                    (
                        "bad",
                        f"{what}, regime {regime}, {html.escape(r['case'])}: "
                        f"{html.escape(label(c))} <b>outside</b>: "
                        f"{_describe(r, band, o)}",
                    )
                )
        elif bad:
            worst = {k: max(abs(float(r[k])) for r, _ in bad) for k in band}
            keys = [k for k in band if any(k in o for _, o in bad)]
            items.append(
                (
                    "bad",
                    f"{what}, regime {regime}, {html.escape(label(c))}: "
                    f"<b>{len(bad)} of {len(recs)} plants outside</b>; worst "
                    + ", ".join(
                        f"{METRICS[k][0]} {eng(worst[k], 3)} "
                        f"{METRICS[k][1]} (band {eng(band[k], 3)} "
                        f"{METRICS[k][1]})"
                        for k in keys
                    ),
                )
            )
    runs = "cases" if key == "case" else "plants"
    kind = "ok" if fb_bad == 0 else "bad"
    items.insert(
        0,
        (
            kind,
            f'<a href="{href}">{what}</a>: backstepping and PD + feed-forward '
            f"within the bands in {fb_total - fb_bad} of {fb_total} {runs} "
            "(all regimes)",
        ),
    )
    if ol_total:
        items.append(
            (
                "weak",
                f"{what}: the open loop (no feedback, for comparison) is outside "
                f"the bands in {ol_bad} of {ol_total} {runs}",
            )
        )
    return items


def _data_links(v: ValidationResult) -> str:
    """Links to the files :func:`controllers.validation.write_validation` writes beside the
    report."""
    links = ['<a href="metrics.json">metrics.json</a> (every number of this page)']
    for rr in v.regimes:
        names = ["reference"] + list(rr.results)
        links.append(
            f"regime {rr.regime}: "
            + ", ".join(
                f'<a href="logs/regime{rr.regime}_{n}.csv">{html.escape(_SHORT.get(n, n))}</a>'
                for n in names
            )
        )
    if v.robustness is not None:
        links.append('<a href="logs/robustness.csv">robustness.csv</a>')
    if v.monte_carlo is not None:
        links.append('<a href="logs/monte_carlo.csv">monte_carlo.csv</a>')
    return (
        "<h2 id='files'>Files</h2><p>Every run sample by sample in <a href='logs/'>logs/</a>"
        " (time, angles, voltage, estimates; SI units):</p><ul>"
        + "".join(f"<li>{x}</li>" for x in links)
        + "</ul>"
    )


def _comparison_section(v: ValidationResult) -> str:
    """Issue 13's comparison (:meth:`ValidationResult.comparison`, ``advantages``): per regime
    one table, a row per case (nominal, each robustness case, the Monte-Carlo), a column per
    controller (with and without the reference governor) with |final error|, overshoot and the
    time lost against the plan, and per case where backstepping stands and what the governor
    did; then the planned headroom and its cost in move time."""
    from .results import FINAL_BAND, OVERSHOOT_BAND

    comp = v.comparison()
    if comp.empty:
        return ""
    adv = v.advantages()
    names = {
        "backstepping": "backstepping (governor)",
        "backstepping_clip": "backstepping, clip only",
        "pd_ff": "PD + FF",
        "pd_ff_gov": "PD + FF (governor)",
        "open_loop": "open loop",
    }
    ctrls = [c for c in names if c in set(comp["controller"])]
    parts = [
        "<h2 id='comparison'>Comparison: with and without the reference governor</h2>",
        f"<p>Each cell: |final error| / overshoot past the target (counts) / time lost "
        f"against the plan (ms: within one count that long after the planned end; "
        f"&infin;: never). Bands of the governed tracking: |final| &le; {FINAL_BAND:g} "
        f"count, overshoot &le; {OVERSHOOT_BAND:g} count, |u| &le; the supply; red: a "
        f"feedback controller outside them in a run, amber: the open loop. The "
        f"{html.escape(v.mc_case)} row is the worst over its plants. Governor: idle = "
        "the demand never exceeded the supply (the same voltages as without it).</p>",
    ]
    for regime, d in comp.groupby("regime", sort=False):
        a = adv[adv.regime == regime].set_index("case") if len(adv) else None
        rows = []
        for case, g in d.groupby("case", sort=False):
            by = {r["controller"]: r for r in g.to_dict(orient="records")}
            row = {"case": case if case != v.mc_case else f"{case} ({int(g['n'].max())} plants)"}
            for c in ctrls:
                r = by.get(c)
                if r is None:
                    row[c] = None
                    continue
                late = "&infin;" if not math.isfinite(r["t_late"]) else eng(1e3 * r["t_late"], 3)
                txt = f"{eng(r['final_abs'], 2)} / {eng(r['overshoot_counts'], 2)} / {late}"
                if r["n"] > 1 and r["within_bands"] < 1.0:
                    txt += f" <span class='small'>({100 * r['within_bands']:.0f} % in)</span>"
                bad = r["within_bands"] < 1.0
                row[c] = Marked(
                    Html(txt), None if not bad else ("weak" if c == "open_loop" else "bad")
                )
            if a is not None and case in a.index:
                row["adv"] = a.loc[case, "advantage"]
                lag = by["backstepping"]["governor_lag"] if "backstepping" in by else 0.0
                row["gov"] = Html(
                    f"{html.escape(a.loc[case, 'governor'])}"
                    + (f" <span class='small'>({eng(1e3 * lag, 2)} ms)</span>" if lag > 0 else "")
                )
            rows.append(row)
        cols = (
            [("case", "case", "")]
            + [(c, names[c], "") for c in ctrls]
            + [("adv", "advantage", ""), ("gov", "governor (time given up)", "")]
        )
        parts.append(f"<h3>Regime {regime}</h3>")
        parts.append(html_table(rows, cols))
        if a is not None and len(a):
            parts.append(
                "<ul class='small'>"
                + "".join(
                    f"<li>{html.escape(c)}: advantage {html.escape(a.loc[c, 'advantage'])} "
                    f"({html.escape(a.loc[c, 'reason'])}); governor "
                    f"{html.escape(a.loc[c, 'governor'])} "
                    f"({html.escape(a.loc[c, 'governor_reason'])})</li>"
                    for c in a.index
                )
                + "</ul>"
            )
            none = [c for c in a.index if a.loc[c, "advantage"] != "backstepping"]
            if none:
                parts.append(
                    "<p>Backstepping has <b>no advantage</b> over PD + feed-forward in "
                    f"{len(none)} of {len(a)} cases of regime {regime}: "
                    + html.escape(", ".join(none))
                    + ".</p>"
                )
            else:
                parts.append(
                    f"<p>Backstepping has an advantage in every case of regime {regime}.</p>"
                )
    for rr in v.regimes:
        m = rr.trajectory.meta
        us, umax, tf = m.get("u_supply"), m.get("u_max"), m.get("t_final")
        t0 = m.get("t_final_no_headroom")
        if us and umax and tf and t0:
            parts.append(
                f"<p>Planned headroom, regime {rr.regime}: u_max = {eng(umax, 4)} V of "
                f"the {eng(us, 4)} V supply ({100 * (1 - umax / us):.1f} %); the move "
                f"takes {eng(tf, 5)} s against {eng(t0, 5)} s at u_max = u_supply: "
                f"the headroom costs {eng(1e3 * (tf - t0), 3)} ms "
                f"({100 * (tf / t0 - 1):.1f} %) and leaves the feedback "
                f"{eng(us - umax, 3)} V.</p>"
            )
    return "\n".join(parts)


def render_html(v: ValidationResult) -> str:
    """The report as one HTML string (its links point at ``metrics.json`` and ``logs/`` beside
    it, as :func:`controllers.validation.write_validation` writes them)."""
    nav = [("metrics.json", "metrics.json"), ("logs/", "logs/")] + list(v.links.items())
    h = [
        f"<h1>{html.escape(v.title)}</h1>",
        verdict_html("Checks", checks(v)),
        "<p>Controller model: <code>"
        + html.escape(v.model)
        + "</code><br>Plant: <code>"
        + html.escape(v.plant)
        + f"</code> (back-end: {html.escape(v.backend)})</p>",
    ]
    for w in v.warnings:
        h.append(f"<p class='warning'><b>Warning:</b> {html.escape(w)}</p>")
    for note in v.notes:
        h.append(f"<p>{note}</p>")
    for rr in v.regimes:
        meta = rr.trajectory.meta
        h.append(f"<h2 id='regime{rr.regime}'>Regime {rr.regime}</h2>")
        nan = float("nan")
        h.append(
            f"<p>Time-optimal reference: sequence {meta.get('sequence')} V, switch at "
            f"{meta.get('t_switch', nan):.4f} s, end at {meta.get('t_final', nan):.4f} s, "
            f"from {meta.get('phi0', nan):.5g} to {meta.get('phi_final', nan):.5g} rad.</p>"
        )
        h.append(_metrics_table(rr))
        if rr.pd_tuning is not None:
            t = rr.pd_tuning
            h.append(
                f"<p>PD + feed-forward, tuned with python-control on the model linearised "
                f"at the middle of regime {rr.regime} (M = {t.M:.4g} kg m&sup2;, "
                f"c = {t.c:.4g} N m s/rad): Kp = {t.Kp:.4g} V/rad, Kd = {t.Kd:.4g} V s/rad; "
                f"sampled loop (ZOH, one-sample delay, Kalman filter): gain margin "
                f"{t.gain_margin_db:.3g} dB at {t.w_phase_crossover:.4g} rad/s, phase "
                f"margin {t.phase_margin_deg:.3g} deg at {t.w_gain_crossover:.4g} rad/s.</p>"
            )
        h.extend(regime_figures(rr))
    if v.robustness is not None and len(v.robustness):
        h.append(_robustness_section(v.robustness, v))
    if v.monte_carlo is not None and len(v.monte_carlo):
        h.append(_mc_section(v.monte_carlo, v.mc_seed, v))
    h.append(_comparison_section(v))
    h.append(_data_links(v))
    return page(v.title, h, nav=nav)


def write_report(path, v: ValidationResult) -> None:
    """Write ``report.html`` atomically."""
    atomic_write_text(path, render_html(v))
