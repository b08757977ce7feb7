"""Self-contained HTML validation report (plots embedded as base64 PNG, no external files).

:func:`write_report` renders a :class:`~controllers.results.ValidationResult` (what
:func:`controllers.validate` computes): for each
regime the paper's figures 8-11 (rotor angle and speed against the reference, the mobile
link's phase plane, the control voltage), the link angle ``beta(t)``, ``V2`` along the run,
the metrics table per controller and the PD tuning with its margins; then the robustness
runs (parameters off by +-20 %, encoder noise, load step) and the Monte-Carlo distribution of
final and RMS errors per controller.

Examples
--------
>>> fig, ax = plt.subplots()
>>> _ = ax.plot([0, 1], [0, 1])
>>> uri = fig_to_data_uri(fig)
>>> uri.startswith("data:image/png;base64,") and base64.b64decode(uri[22:])[1:4] == b"PNG"
True
"""
from __future__ import annotations

import base64
import html
import io
import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from dsd_fmu.io import atomic_write_text  # noqa: E402

from .metrics import metrics_table  # noqa: E402
from .results import RegimeRuns, ValidationResult  # noqa: E402

__all__ = ["write_report", "render_html", "fig_to_data_uri"]

_COLORS = {"backstepping": "tab:blue", "pd_ff": "tab:green", "open_loop": "tab:orange"}
_LABELS = {"backstepping": "backstepping", "pd_ff": "PD + feed-forward",
           "open_loop": "open loop (eq. 23)"}
_SHORT = {"backstepping": "backstepping", "pd_ff": "PD + FF", "open_loop": "open loop"}


def fig_to_data_uri(fig) -> str:
    """PNG of a matplotlib figure as a ``data:`` URI (the figure is closed)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _img(fig, caption):
    c = html.escape(caption)
    return (f'<figure><img alt="{c}" src="{fig_to_data_uri(fig)}">'
            f"<figcaption>{c}</figcaption></figure>")


def _ref_line(ax, t, y, label="reference"):
    ax.plot(t, y, "r:", lw=2.0, label=label)     # the paper: red dotted desired values


def _figures(rr: RegimeRuns) -> list[str]:
    out = []
    res = rr.results
    any_r = next(iter(res.values()))
    t = any_r.t
    tf = any_r.t_final

    # Fig. 8: rotor angle (and its error, which is what differs between controllers)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True,
                                 gridspec_kw={"height_ratios": [2, 1]})
    _ref_line(a1, t, any_r.phi_d)
    for name, r in res.items():
        a1.plot(t, r.phi, color=_COLORS.get(name), lw=1, label=_LABELS.get(name, name))
        a2.plot(t, r.phi - r.phi_d, color=_COLORS.get(name), lw=1)
    a1.set_ylabel("phi (rad)")
    a1.legend(fontsize=8)
    a1.set_title(f"Fig. 8 (regime {rr.regime}): rotor angle")
    a2.set_ylabel("phi - phi_d (rad)")
    a2.set_xlabel("t (s)")
    for a in (a1, a2):
        a.axvline(tf, color="0.6", lw=0.8, ls="--")
        a.grid(alpha=0.3)
    out.append(_img(fig, f"Fig. 8, regime {rr.regime}: rotor angle phi against the reference, and the error"))

    # Fig. 9: rotor speed
    fig, ax = plt.subplots(figsize=(7, 3.2))
    _ref_line(ax, t, any_r.omega_d)
    for name, r in res.items():
        ax.plot(t, r.omega, color=_COLORS.get(name), lw=1, label=_LABELS.get(name, name))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("omega (rad/s)")
    ax.set_title(f"Fig. 9 (regime {rr.regime}): rotor speed")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    out.append(_img(fig, f"Fig. 9, regime {rr.regime}: rotor speed omega against the reference"))

    # Fig. 10: mobile link phase plane
    fig, ax = plt.subplots(figsize=(5.5, 4))
    ax.plot(any_r.beta_d, any_r.beta_dot_d, "r:", lw=2, label="reference")
    for name, r in res.items():
        ax.plot(r.beta, r.beta_dot, color=_COLORS.get(name), lw=1,
                label=_LABELS.get(name, name))
    ax.set_xlabel("beta (rad)")
    ax.set_ylabel("d beta/dt (rad/s)")
    ax.set_title(f"Fig. 10 (regime {rr.regime}): mobile link phase plane")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    out.append(_img(fig, f"Fig. 10, regime {rr.regime}: the mobile link in the phase plane (beta, d beta/dt)"))

    # Fig. 11: control voltage
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for name, r in res.items():
        ax.step(t, r.u, where="post", color=_COLORS.get(name), lw=1,
                label=_LABELS.get(name, name))
    us = any_r.u_supply
    ax.axhline(us, color="k", lw=0.6, ls="--")
    ax.axhline(-us, color="k", lw=0.6, ls="--", label=f"supply +-{us:g} V")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("u (V)")
    ax.set_title(f"Fig. 11 (regime {rr.regime}): control voltage")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    out.append(_img(fig, f"Fig. 11, regime {rr.regime}: control voltage"))

    # beta(t) and its error
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 4.5), sharex=True,
                                 gridspec_kw={"height_ratios": [2, 1]})
    _ref_line(a1, t, any_r.beta_d)
    for name, r in res.items():
        a1.plot(t, r.beta, color=_COLORS.get(name), lw=1, label=_LABELS.get(name, name))
        a2.plot(t, np.degrees(r.beta - r.beta_d), color=_COLORS.get(name), lw=1)
    a1.set_ylabel("beta (rad)")
    a1.set_title(f"Regime {rr.regime}: link angle beta")
    a1.legend(fontsize=8)
    a2.set_ylabel("beta - beta_d (deg)")
    a2.set_xlabel("t (s)")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    out.append(_img(fig, f"Regime {rr.regime}: link angle beta(t) and its error"))

    # V2 along the run (true state)
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for name, r in res.items():
        ax.semilogy(t, np.maximum(r.V2, 1e-12), color=_COLORS.get(name), lw=1,
                    label=_LABELS.get(name, name))
        if r.saturated.any():
            ax.semilogy(t[r.saturated], np.maximum(r.V2[r.saturated], 1e-12), "x",
                        color=_COLORS.get(name), ms=4)
    m = next(iter(rr.metrics.values()))
    ax.axhline(m.V2_floor, color="0.4", ls="--", lw=0.8, label="quantisation floor")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("V2")
    ax.set_title(f"Regime {rr.regime}: Lyapunov function V2 (x: saturated samples)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    out.append(_img(fig, f"Regime {rr.regime}: Lyapunov function V2 on the true state"))
    return out


def _fmt_table(df: pd.DataFrame) -> str:
    def f(v):
        if isinstance(v, (float, np.floating)):
            if not math.isfinite(v):
                return "-"
            return f"{v:.4g}"
        return html.escape(str(v)) if v is not None else "-"
    return df.to_html(formatters={c: f for c in df.columns}, escape=False, border=0,
                      classes="tbl", na_rep="-")


_METRIC_COLS = {
    "rms_phi": "RMS phi err (rad)", "max_phi": "max phi err (rad)",
    "rms_beta_deg": "RMS beta err (deg)", "max_beta_deg": "max beta err (deg)",
    "final_counts": "final err (counts)", "final_beta_deg": "final beta err (deg)",
    "t_within_count": "t within 1 count (s)", "u_peak": "peak |u| (V)",
    "u_rms": "RMS u (V)", "t_saturated": "time saturated (s)", "V2_max": "max V2",
    "V2_final": "final V2", "V2_monotone": "V2 non-increasing (unsat., above floor)",
}


def _robustness_section(rob: pd.DataFrame) -> str:
    parts = ["<h2>Robustness</h2>",
             "<p>The same moves with the plant changed and the controllers' model unchanged: "
             "parameter groups off by &plusmn;20 % (inertias J_M, J_1, J_2; friction b_M, b_i, "
             "M_FR_i; motor constant k_m = k_E), noise on the encoder counts the controller "
             "reads, and a load torque step on the link.</p>"]
    for regime, d in rob.groupby("regime"):
        tab = d.pivot_table(index="case", columns="controller",
                            values=["final_counts", "rms_phi", "rms_beta_deg", "t_saturated"],
                            sort=False)
        parts.append(f"<h3>Regime {regime}</h3>")
        parts.append(_fmt_table(tab))
        fig, ax = plt.subplots(figsize=(8, 3.2))
        cases = list(dict.fromkeys(d["case"]))
        ctrls = list(dict.fromkeys(d["controller"]))
        w = 0.8 / max(len(ctrls), 1)
        for j, c in enumerate(ctrls):
            v = [float(np.abs(d[(d.case == cs) & (d.controller == c)]["final_counts"]).max())
                 for cs in cases]
            ax.bar(np.arange(len(cases)) + j * w, np.maximum(v, 1e-3), w,
                   color=_COLORS.get(c), label=_LABELS.get(c, c))
        ax.set_yscale("log")
        ax.axhline(1.0, color="k", lw=0.8, ls="--", label="one count")
        ax.set_xticks(np.arange(len(cases)) + 0.4 - w / 2)
        ax.set_xticklabels(cases, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel("|final error| (counts)")
        ax.set_title(f"Regime {regime}: final error per case")
        ax.legend(fontsize=8)
        parts.append(_img(fig, f"Regime {regime}: final error per robustness case"))
    return "\n".join(parts)


def _mc_section(mc: pd.DataFrame, seed) -> str:
    n = int(mc["sample"].nunique())
    parts = [f"<h2>Monte-Carlo ({n} plants, seed {seed})</h2>",
             "<p>Each sample multiplies every plant parameter (J_M, J_1, J_2, b_M, b_i, M_FR_i, "
             "and k_m = k_E together) by an independent factor uniform in [0.8, 1.2] and adds "
             "encoder noise (1 count standard deviation); the controllers keep their model.</p>"]
    rows = []
    for (regime, c), d in mc.groupby(["regime", "controller"], sort=False):
        fe = np.abs(d["final_counts"].to_numpy())
        rp = d["rms_phi"].to_numpy()
        rb = d["rms_beta_deg"].to_numpy()
        rows.append({"regime": regime, "controller": c,
                     "|final| median (counts)": np.median(fe),
                     "|final| p95 (counts)": np.percentile(fe, 95),
                     "|final| max (counts)": fe.max(),
                     "within 1 count": float(np.mean(fe < 1.0)),
                     "RMS phi median (rad)": np.median(rp), "RMS phi p95 (rad)": np.percentile(rp, 95),
                     "RMS beta median (deg)": np.median(rb)})
    parts.append(_fmt_table(pd.DataFrame(rows).set_index(["regime", "controller"])))
    regimes = sorted(mc["regime"].unique())
    fig, axes = plt.subplots(len(regimes), 2, figsize=(9, 3.2 * len(regimes)), squeeze=False)
    for i, regime in enumerate(regimes):
        d = mc[mc.regime == regime]
        ctrls = list(dict.fromkeys(d["controller"]))
        for j, (col, lab, lg) in enumerate((("final_counts", "|final error| (counts)", True),
                                            ("rms_phi", "RMS phi error (rad)", True))):
            ax = axes[i, j]
            data = [np.maximum(np.abs(d[d.controller == c][col].to_numpy()), 1e-4) for c in ctrls]
            bp = ax.boxplot(data, patch_artist=True)
            for patch, c in zip(bp["boxes"], ctrls):
                patch.set_facecolor(_COLORS.get(c, "0.7"))
            ax.set_xticks(range(1, len(ctrls) + 1))
            ax.set_xticklabels([_SHORT.get(c, c) for c in ctrls], fontsize=8)
            if lg:
                ax.set_yscale("log")
            if col == "final_counts":
                ax.axhline(1.0, color="k", ls="--", lw=0.8)
            ax.set_ylabel(lab)
            ax.set_title(f"regime {regime}")
    fig.tight_layout()
    parts.append(_img(fig, "Monte-Carlo: distribution of final and RMS errors per controller"))
    return "\n".join(parts)


_CSS = """
body{font-family:sans-serif;max-width:1100px;margin:1em auto;padding:0 1em;color:#222}
h1{font-size:1.5em} h2{border-bottom:1px solid #ccc;margin-top:1.6em}
table.tbl{border-collapse:collapse;font-size:0.85em;margin:0.6em 0}
table.tbl td,table.tbl th{border:1px solid #ddd;padding:2px 6px;text-align:right}
img{max-width:100%;margin:0.3em 0} figure{margin:0.8em 0} figcaption{font-size:0.85em;color:#555} .ok{color:#070} .bad{color:#a00}
code{background:#f4f4f4;padding:0 3px}
"""


def render_html(v: ValidationResult) -> str:
    """The report as one HTML string."""
    h = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(v.title)}"
         f"</title><style>{_CSS}</style></head><body>",
         f"<h1>{html.escape(v.title)}</h1>",
         "<p>Controller model: <code>" + html.escape(v.model) + "</code><br>Plant: <code>"
         + html.escape(v.plant) + f"</code> (back-end: {html.escape(v.backend)})</p>"]
    if v.links:
        h.append("<p>" + " | ".join(f'<a href="{html.escape(href)}">{html.escape(lab)}</a>'
                                    for lab, href in v.links.items()) + "</p>")
    for note in v.notes:
        h.append(f"<p>{note}</p>")
    h.append("<h2>Checks</h2><ul>")
    for rr in v.regimes:
        m = rr.metrics.get("backstepping")
        if m is None:
            continue
        ok1 = abs(m.final_counts) < 1.0
        ok2 = m.rms_beta_deg < 0.5
        h.append(f"<li>regime {rr.regime}: backstepping final error {m.final_counts:.3f} counts "
                 f"<span class='{'ok' if ok1 else 'bad'}'>({'within' if ok1 else 'NOT within'} "
                 f"one count)</span>; beta RMS error {m.rms_beta_deg:.3g} deg "
                 f"<span class='{'ok' if ok2 else 'bad'}'>({'below' if ok2 else 'NOT below'} "
                 f"0.5 deg)</span>; V2 non-increasing on {100 * (m.V2_monotone or 0):.1f} % "
                 f"of the unsaturated steps above the quantisation floor "
                 f"({m.V2_floor:.3g})</li>")
    h.append("</ul>")
    for rr in v.regimes:
        meta = rr.trajectory.meta
        h.append(f"<h2>Regime {rr.regime}</h2>")
        h.append(f"<p>Time-optimal reference: sequence {meta.get('sequence')} V, switch at "
                 f"{meta.get('t_switch', float('nan')):.4f} s, end at "
                 f"{meta.get('t_final', float('nan')):.4f} s, from {meta.get('phi0', float('nan')):.5g} "
                 f"to {meta.get('phi_final', float('nan')):.5g} rad.</p>")
        tab = metrics_table(rr.metrics.values())
        tab = tab[[c for c in _METRIC_COLS if c in tab.columns]].rename(columns=_METRIC_COLS)
        h.append(_fmt_table(tab.T))
        if rr.pd_tuning is not None:
            t = rr.pd_tuning
            h.append(f"<p>PD + feed-forward, tuned with python-control on the model linearised "
                     f"at the middle of regime {rr.regime} (M = {t.M:.4g} kg m^2, c = {t.c:.4g} "
                     f"N m s/rad): Kp = {t.Kp:.4g} V/rad, Kd = {t.Kd:.4g} V s/rad; sampled loop "
                     f"(ZOH, one-sample delay, Kalman filter): gain margin {t.gain_margin_db:.3g} dB"
                     f" at {t.w_phase_crossover:.4g} rad/s, phase margin {t.phase_margin_deg:.3g} "
                     f"deg at {t.w_gain_crossover:.4g} rad/s.</p>")
        h.extend(_figures(rr))
    if v.robustness is not None and len(v.robustness):
        h.append(_robustness_section(v.robustness))
    if v.monte_carlo is not None and len(v.monte_carlo):
        h.append(_mc_section(v.monte_carlo, v.mc_seed))
    h.append("</body></html>")
    return "\n".join(h)


def write_report(path, v: ValidationResult) -> None:
    """Write ``report.html`` atomically."""
    atomic_write_text(path, render_html(v))
