"""HTML report of an identification: the answer first, then figures and tables.

One self-contained ``index.html`` (figures embedded as PNG at 2x, styled by
:mod:`dsd_fmu.plotstyle`).  It opens with its answer (:func:`verdict`): the fit on the held-out
logs, which parameters are weak or only identifiable in combination, and whether the residual
is white, in words.  Then the held-out logs' whole-log simulation against the measurement, the
parameter table (estimate, unit, standard error, 95 % interval, status; weak and combined rows
marked), the combinations, and for every fitted log the measured and simulated angle
(segment-wise simulation as fitted), the residual in counts, the smoothed speed and the
residual's autocorrelation; the timing of each stage.

Beside it :func:`write_report` writes ``parameters.csv``, ``summary.json`` (the verdict's
numbers) and ``heldout_STEM.png`` per held-out log (for a page that links this report, such as
the pipeline's index).
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path

import numpy as np

from dsd_fmu.io import atomic_dir
from dsd_fmu.params import field_of
from dsd_fmu.plotstyle import (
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

__all__ = [
    "write_report",
    "autocorrelation",
    "render_html",
    "whiteness",
    "summary",
    "verdict",
    "heldout_figure",
]

_MEASURED, _SIMULATED = "#000000", "#D55E00"
_SPLIT = ("weak", "combination")  # statuses a reader must not take as identified


def autocorrelation(r, max_lag):
    """Normalised autocorrelation of ``r`` for lags ``0..max_lag`` (FFT).

    >>> autocorrelation([1.0, -1.0, 1.0, -1.0], 2).round(3)
    array([ 1.  , -0.75,  0.5 ])
    """
    r = np.asarray(r, float) - np.mean(r)
    n = len(r)
    f = np.fft.rfft(r, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[: max_lag + 1]
    return ac / ac[0] if ac[0] > 0 else ac


def whiteness(r, dt, max_lag_s=0.5) -> dict:
    """How far the residual ``r`` (sampled every ``dt`` s) is from white noise.

    ``band``: the 95 % band of white noise's autocorrelation, ``1.96/sqrt(n)``;
    ``t_inside_ms``: the first lag whose autocorrelation is inside it (None if none up to
    ``max_lag_s``); ``t_1e_ms``: the first lag below 1/e; ``outside``: the fraction of the lags
    up to ``max_lag_s`` outside the band (about 5 % for white noise); ``after``: the largest
    absolute autocorrelation after ``t_inside_ms``; ``white``: at most 10 % outside.

    >>> w = whiteness(np.random.default_rng(0).standard_normal(5000), 1e-3)
    >>> w["white"], w["t_inside_ms"] <= 3
    (True, True)
    >>> whiteness(np.sin(np.arange(5000) * 1e-3), 1e-3)["white"]
    False
    """
    r = np.asarray(r, float)
    lag = max(1, min(len(r) - 1, int(round(max_lag_s / dt))))
    ac = autocorrelation(r, lag)
    band = 1.96 / math.sqrt(len(r))
    inside = np.flatnonzero(np.abs(ac[1:]) < band)
    below = np.flatnonzero(ac[1:] < 1 / math.e)
    t_in = float((inside[0] + 1) * dt * 1e3) if inside.size else None
    t_e = float((below[0] + 1) * dt * 1e3) if below.size else None
    outside = float(np.mean(np.abs(ac[1:]) >= band))
    after = float(np.max(np.abs(ac[inside[0] + 1 :]))) if inside.size else float("nan")
    return {
        "band": band,
        "t_inside_ms": t_in,
        "t_1e_ms": t_e,
        "max_lag_ms": lag * dt * 1e3,
        "outside": outside,
        "after": after,
        "white": outside <= 0.1,
        "lags_ms": np.arange(lag + 1) * dt * 1e3,
        "acf": ac,
    }


def _unit(name: str) -> str:
    try:
        return field_of(name).unit
    except Exception:  # not a parameter file key (an offset torque, a combination)
        return ""


def _residual(res, i):
    q = 2 * math.pi / res.rig.counts_per_rev
    sim = res.simulated(i, res.oe_segment)
    return sim, (sim - res.states[i].z) / q


def summary(res, residuals=None) -> dict:
    """The numbers of the verdict (JSON types): held-out fits, parameters by status, residual
    whiteness per fitted log."""
    if residuals is None:
        residuals = [_residual(res, i)[1] for i in range(len(res.logs))]
    by = {}
    for row in res.table:
        by.setdefault(str(row.get("status", "")), []).append(row["name"])
    white = []
    for lg, r in zip(res.logs, residuals):
        w = whiteness(r, lg.dt)
        white.append(
            {
                "log": lg.name,
                "rms_counts": float(np.sqrt(np.mean(r**2))),
                **{
                    k: w[k]
                    for k in (
                        "band",
                        "t_inside_ms",
                        "t_1e_ms",
                        "white",
                        "max_lag_ms",
                        "outside",
                        "after",
                    )
                },
            }
        )
    return {
        "logs": [lg.name for lg in res.logs],
        "held_out": [
            {
                "name": v.name,
                "fit_percent_position": float(v.fit_percent_position),
                "fit_percent_speed": float(v.fit_percent_speed),
                "rms_counts": float(v.rms_counts),
                "fit_percent_segments": float(v.fit_percent_segments),
                "rms_counts_segments": float(v.rms_counts_segments),
                "closed_loop_fit_position": float(v.closed_loop_fit_position),
                "figure": f"heldout_{Path(v.name).stem}.png",
            }
            for v in res.validation
        ],
        "status": by,
        "combinations": [
            {k: (float(x) if isinstance(x, (float, np.floating)) else x) for k, x in c.items()}
            for c in res.combos
        ],
        "residual": white,
        "segment_s": float(res.oe_segment),
        "quantisation_rms_counts": 1 / math.sqrt(12),
    }


#: Held-out position fit (%) of a good model, and of a usable one: a real rig's logs carry
#: what no rigid model has (flexibility, backlash), so 95 % is good on measured data.
HELD_OUT_GOOD, HELD_OUT_USABLE = 95.0, 85.0


def _held_out_item(v: dict) -> tuple[str, str]:
    """One held-out log's line: judged by its best prediction measure (the whole log from its
    first state; segment by segment, the prediction skill of an integrating axis in closed
    loop whose whole-log simulation drifts; the declared loop simulated from the reference)."""
    nan = float("nan")
    seg, cl = v.get("fit_percent_segments", nan), v.get("closed_loop_fit_position", nan)
    best = max(x for x in (v["fit_percent_position"], seg, cl) if x == x)
    kind = "ok" if best >= HELD_OUT_GOOD else "weak" if best >= HELD_OUT_USABLE else "bad"
    text = (
        f"Held-out log <b>{html.escape(v['name'])}</b> (not used in the fit), "
        "simulated whole from its first state: fit "
        f"{v['fit_percent_position']:.3f} % of the angle and "
        f"{v['fit_percent_speed']:.2f} % of the speed "
        f"(NRMSE), RMS error {eng(v['rms_counts'], 3)} counts"
    )
    if seg == seg:
        text += (
            f"; segment by segment (each from its smoothed state): fit {seg:.2f} %, RMS "
            f"{eng(v.get('rms_counts_segments', nan), 3)} counts"
        )
    if cl == cl:
        text += f"; the declared loop from the logged reference: fit {cl:.2f} %"
    return kind, text


def verdict(s: dict) -> list[tuple[str, str]]:
    """The page's answer as ``[(kind, html)]`` from a :func:`summary`."""
    items = []
    if s["held_out"]:
        for v in s["held_out"]:
            items.append(_held_out_item(v))
    else:
        items.append(
            (
                "weak",
                "No held-out log: the fit is not checked on data it was not "
                "fitted to (give <code>--validate LOG</code>).",
            )
        )
    st = s["status"]
    n_id = len(st.get("identified", []))
    line = f"{n_id} parameters identified"
    if st.get("fixed"):
        line += f", fixed by the rig file: {', '.join(map(html.escape, st['fixed']))}"
    weak = [k for k in _SPLIT if st.get(k)]
    if not weak:
        items.append(("ok", line + "; none weak, none only identifiable in combination."))
    else:
        items.append(("ok" if n_id else "weak", line + "."))
        if st.get("weak"):
            items.append(
                (
                    "weak",
                    f"<b>Weak</b> (effect on the angle below the noise, or 95 % "
                    f"interval wider than half the estimate): "
                    f"{', '.join(map(html.escape, st['weak']))}. Their values are "
                    "not to be trusted.",
                )
            )
        if st.get("combination"):
            combos = "; ".join(
                html.escape(f"{c['expression']} = {eng(c['estimate'], 4)} {c.get('unit', '')}")
                for c in s["combinations"]
            )
            items.append(
                (
                    "weak",
                    f"<b>Only in combination</b>: "
                    f"{', '.join(map(html.escape, st['combination']))} &mdash; "
                    f"the logs determine {combos}, not each value alone.",
                )
            )
    for w in s["residual"]:
        q = s["quantisation_rms_counts"]
        if w["white"]:
            items.append(
                (
                    "ok",
                    f"Residual of {html.escape(w['log'])}: white (autocorrelation "
                    f"outside the white-noise band at {100 * w['outside']:.0f} % "
                    f"of the lags up to {w['max_lag_ms']:.0f} ms), RMS "
                    f"{eng(w['rms_counts'], 3)} counts.",
                )
            )
            continue
        items.append(
            (
                "weak",
                f"Residual of {html.escape(w['log'])} is <b>not white</b>: "
                f"{_correlated(w)}. RMS "
                f"{eng(w['rms_counts'], 3)} counts against {q:.2f} of encoder "
                "quantisation alone: what remains is slow error of the simulated "
                "angle (noise on the logged voltage, model error, the segments' "
                "initial states), not encoder noise. The standard errors are "
                f"cluster-robust per {s['segment_s']:g} s segment: they allow for "
                "correlation within a segment, not between segments.",
            )
        )
    return items


def _correlated(w) -> str:
    """``correlated over about 326 ms (...)`` of a :func:`whiteness` result."""
    if w["t_inside_ms"] is None:
        return (
            f"correlated beyond {w['max_lag_ms']:.0f} ms (autocorrelation outside the "
            f"white-noise band &plusmn;{w['band']:.3f} at every lag)"
        )
    txt = f"correlated over about {w['t_inside_ms']:.0f} ms (autocorrelation "
    if w["t_1e_ms"] is not None and w["t_1e_ms"] < w["t_inside_ms"]:
        txt += f"1/e at {w['t_1e_ms']:.0f} ms, "
    txt += f"first inside the white-noise band &plusmn;{w['band']:.3f} at {w['t_inside_ms']:.0f} ms"
    if w["after"] >= w["band"]:
        txt += f", then up to {w['after']:.2f} again"
    return (
        txt + f"; outside it at {100 * w['outside']:.0f} % of the lags up to "
        f"{w['max_lag_ms']:.0f} ms)"
    )


def _time_panels(axes):
    for a in axes:
        a.tick_params(labelbottom=True)
        a.set_xlabel("t (s)")


def heldout_figure(v, counts_per_rev: int):
    """The held-out log's whole-log simulation against the measurement (a matplotlib
    figure): angle, the error in encoder counts on its own scale, speed."""
    fig, ax = new_figure(
        3, 1, size=(9.5, 7.6), sharex=True, gridspec_kw={"height_ratios": [1.4, 1, 1.2]}
    )
    ax[0].plot(v.t, v.measured, color=_MEASURED, lw=1.6, label="measured (encoder)")
    ax[0].plot(
        v.t,
        v.simulated,
        "--",
        color=_SIMULATED,
        lw=1.3,
        label="simulated (whole log, identified model)",
    )
    ax[0].set_ylabel("φ (rad)")
    ax[0].legend(loc="best")
    ax[0].set_title(f"Held-out log {v.name}: measured against simulated")
    per_rad = counts_per_rev / (2 * math.pi)
    ax[1].plot(v.t, (v.simulated - v.measured) * per_rad, color=_SIMULATED, lw=0.9)
    ax[1].set_ylabel("simulated − measured\n(counts)")
    ax[2].plot(v.t, v.speed_smoothed, color=_MEASURED, lw=1.4, label="smoothed from the encoder")
    ax[2].plot(v.t, v.speed_simulated, "--", color=_SIMULATED, lw=1.1, label="simulated")
    ax[2].set_ylabel("ω (rad/s)")
    ax[2].legend(loc="best")
    _time_panels(ax)
    return fig


def _heldout_section(v, counts_per_rev: int) -> str:
    fig = heldout_figure(v, counts_per_rev)
    return (
        f"<h2 id='held-out'>Held-out log {html.escape(v.name)}</h2><p>Simulated over the "
        "whole log from its first smoothed state with the identified parameters (nothing of "
        f"this log was fitted): fit {v.fit_percent_position:.4f} % of the angle, "
        f"{v.fit_percent_speed:.3f} % of the speed (NRMSE), RMS error "
        f"{eng(v.rms_counts, 4)} counts.</p>"
        + figure_html(
            fig,
            f"Held-out log {v.name}: rotor angle measured and simulated, "
            "their difference in encoder counts, speed",
        )
    )


_COLS = [
    ("name", "parameter", ""),
    ("unit", "unit", ""),
    ("estimate", "estimate", ""),
    ("std_error", "standard error", ""),
    ("ci95", "95 % interval", ""),
    ("rel", "rel. std. error", "%"),
    ("status", "status", ""),
    ("effect_to_noise", "effect / noise", ""),
    ("note", "note", ""),
]


_METHODS = (("inverse", "inverse LS"), ("output_error", "output error"), ("didim", "DIDIM"))


def _methods_section(res) -> str:
    """Every method's estimate with its 95 % interval beside the reported one, and why that
    one is reported (held-out prediction)."""
    rows = list(res.table)
    methods = [(m, lab) for m, lab in _METHODS if rows and f"{m}_estimate" in rows[0]]
    if len(methods) < 2:
        return ""
    chosen = res.choice.method if res.choice is not None else None
    out, marks = [], []
    for r in rows:
        if str(r.get("status")) == "fixed" or r["name"].startswith("encoder_zero["):
            continue
        row = {
            "name": Html(f"<code>{html.escape(r['name'])}</code>"),
            "unit": Marked(Html(unit_html(_unit(r["name"])) or "-"), "u"),
        }
        for m, _ in methods:
            est, lo, hi = (r.get(f"{m}_{k}") for k in ("estimate", "ci95_low", "ci95_high"))
            txt = "-" if est is None or not math.isfinite(est) else eng(est, 5)
            if lo is not None and math.isfinite(lo) and est is not None and math.isfinite(est):
                txt += f" <span class='small'>({eng(lo, 4)} .. {eng(hi, 4)})</span>"
            row[m] = Html(f"<b>{txt}</b>" if m == chosen else txt)
        out.append(row)
        marks.append(None)
    cols = [("name", "parameter", ""), ("unit", "unit", "")] + [
        (m, lab + (" (reported)" if m == chosen else ""), "") for m, lab in methods
    ]
    why = ""
    if res.choice is not None:
        name = dict(_METHODS).get(chosen, str(chosen))
        why = (
            f"<p>Reported: <b>{html.escape(name)}</b>: {html.escape(res.choice.reason)} "
            f"(criterion: {html.escape(res.choice.criterion)}).</p>"
        )
    return (
        "<h2 id='methods'>Estimates by method</h2>"
        + why
        + _criteria_table(res.choice, [m for m, _ in methods])
        + html_table(out, cols, marks=marks)
        + "<p class='small'>Each method's estimate with its 95 % interval; the reported "
        "one (bold) is the one that predicts held-out data best.</p>"
    )


def _criteria_table(choice, methods) -> str:
    """Every held-out criterion (columns) with every method's score and its standard error
    from the fold-to-fold spread (rows); the deciding criterion marked, and whether it told
    the methods apart (:mod:`sysid.choice`)."""
    if choice is None or not choice.criteria:
        return ""
    names = dict(_METHODS)
    rows = []
    for m in methods:
        row = {"method": Html(f"<b>{names[m]}</b>" if m == choice.method else names[m])}
        for c in choice.criteria:
            v, se = c.scores.get(m), c.std_errors.get(m)
            txt = "-" if v is None else ("diverged" if not math.isfinite(v) else eng(v, 4))
            if v is not None and math.isfinite(v) and se is not None and math.isfinite(se):
                txt += f" <span class='small'>&plusmn; {eng(se, 2)}</span>"
            row[c.key] = Html(f"<b>{txt}</b>" if m == choice.method else txt)
        rows.append(row)
    cols = [("method", "method", "")] + [
        (c.key, c.label + (" [decided]" if c.key == choice.decided_by else ""), "")
        for c in choice.criteria
    ]
    record = (
        "closed-loop record (the rig file declares the controller)"
        if choice.closed_loop
        else "open-loop record"
    )
    told = (
        "it told the reported method from every other (paired fold-by-fold relative differences of at "
        "least two standard errors)"
        if choice.distinguishable
        else "it could <b>not</b> tell them apart (paired fold-by-fold relative differences within two "
        "standard errors), so the method whose assumptions match the data is reported"
        + (": DIDIM, which models the loop" if choice.closed_loop else ": the lowest score")
    )
    return (
        html_table(rows, cols)
        + f"<p class='small'>Held-out folds (log halves, each estimate refitted without its "
        f"fold); score &plusmn; standard error from the fold-to-fold spread; {record}: the "
        f"criterion marked [decided] chose, and {told}. The others are shown, not used.</p>"
    )


def _param_table(res) -> str:
    rows, marks = [], []
    for r in res.table:
        st = str(r.get("status", ""))
        est, se = r.get("estimate"), r.get("std_error")
        rel = 100 * abs(se / est) if est and se is not None and math.isfinite(se) else None
        lo, hi = r.get("ci95_low"), r.get("ci95_high")
        ci = "-" if lo is None or not math.isfinite(lo) else f"{eng(lo, 5)} .. {eng(hi, 5)}"
        rows.append(
            {
                "name": Html(f"<code>{html.escape(r['name'])}</code>"),
                "unit": Marked(Html(unit_html(_unit(r["name"])) or "-"), "u"),
                "estimate": Html(eng(est, 5)),
                "std_error": se,
                "ci95": ci,
                "rel": rel,
                "status": Marked(st, "weak" if st in _SPLIT else None),
                "effect_to_noise": r.get("effect_to_noise"),
                "note": r.get("note") or "",
            }
        )
        marks.append("weak" if st in _SPLIT else None)
    return html_table(rows, _COLS, marks=marks)


def _combo_table(res) -> str:
    rows = [
        {
            "expression": c["expression"],
            "unit": Marked(Html(unit_html(c.get("unit", "")) or "-"), "u"),
            "estimate": c["estimate"],
            "std_error": c["std_error"],
        }
        for c in res.combos
    ]
    return html_table(
        rows,
        [
            ("expression", "combination", ""),
            ("unit", "unit", ""),
            ("estimate", "estimate", ""),
            ("std_error", "standard error", ""),
        ],
    )


def _log_section(res, i, sim, r) -> str:
    """One fitted log: angle, residual and smoothed speed against time; the residual's
    autocorrelation."""
    lg, est = res.logs[i], res.states[i]
    fig, ax = new_figure(
        3, 1, size=(9.5, 7.6), sharex=True, gridspec_kw={"height_ratios": [1.3, 1, 1]}
    )
    ax[0].plot(lg.t, est.z, color=_MEASURED, lw=1.6, label="measured (encoder)")
    ax[0].plot(
        lg.t,
        sim,
        "--",
        color=_SIMULATED,
        lw=1.2,
        label=f"simulated ({res.oe_segment:g} s segments, as fitted)",
    )
    ax[0].set_ylabel("φ (rad)")
    ax[0].legend(loc="best")
    ax[0].set_title(f"Log {lg.name}: fit")
    ax[1].plot(lg.t, r, color=_SIMULATED, lw=0.6)
    ax[1].set_ylabel("residual (counts)")
    ax[2].plot(lg.t, est.omega, color=_MEASURED, lw=0.8)
    ax[2].set_ylabel("smoothed ω (rad/s)")
    _time_panels(ax)
    w = whiteness(r, lg.dt)
    fig2, a = new_figure(size=HALF)
    a.plot(w["lags_ms"], w["acf"], color=_SIMULATED, lw=1.4, label="residual")
    a.axhspan(-w["band"], w["band"], color="0.8", lw=0, zorder=0, label="white noise (95 %)")
    if w["t_inside_ms"] is not None:
        a.axvline(
            w["t_inside_ms"],
            color="0.3",
            ls="--",
            lw=0.9,
            label=f"first inside the band: {w['t_inside_ms']:.0f} ms",
        )
    a.set_xlabel("lag (ms)")
    a.set_ylabel("autocorrelation")
    a.set_title(f"Log {lg.name}: residual autocorrelation")
    a.legend(loc="upper right")
    words = "white" if w["white"] else "not white: " + _correlated(w)
    return (
        f"<h2 id='log{i + 1}'>Fitted log {html.escape(lg.name)}</h2><p>RMS residual "
        f"{eng(float(np.sqrt(np.mean(r**2))), 3)} counts; the residual is {words}.</p>"
        + figure_html(
            fig,
            f"Log {lg.name}: measured and simulated angle (segment-wise, as "
            "fitted), the residual in encoder counts, the smoothed speed",
        )
        + figure_html(
            fig2,
            f"Log {lg.name}: autocorrelation of the residual (grey: the 95 % band of white noise)",
        )
    )


def _details(res) -> str:
    inv, oe = res.inverse, res.oe
    return (
        f"<h2 id='method'>Fit</h2><p>Logs fitted together: "
        f"{', '.join(html.escape(lg.name) for lg in res.logs)}. Rig file: "
        f"<code>{html.escape(str(res.rig.source))}</code>. Inverse-dynamics least squares: "
        f"regressor condition number (column-normalised) {inv.condition_number:.3g}, "
        f"{inv.n_used} of {inv.n_total} samples used. Output error: RMS residual "
        f"{eng(oe.rms_counts, 3)} counts over {oe.n_segments} segments of "
        f"{res.oe_segment:g} s; costs of the starts "
        f"{', '.join(eng(c, 7) for c in oe.start_costs)}.</p>"
    )


def _render(res, residuals, s) -> str:
    parts = ["<h1>Identification report</h1>", verdict_html("Answer", verdict(s))]
    for n in res.notes:
        parts.append(f"<p><b>Note:</b> {html.escape(n)}</p>")
    parts += [_heldout_section(v, res.rig.counts_per_rev) for v in res.validation]
    parts.append("<h2 id='parameters'>Parameters</h2>")
    parts.append(_param_table(res))
    parts.append(
        "<p class='small'>status: <i>identified</i>; <i>fixed</i> by the rig file; "
        "<i>weak</i> (amber): effect on the angle below the residual noise or 95 % "
        "interval wider than half the estimate; <i>combination</i> (amber): only "
        "identifiable together with others (below). Effect / noise: the RMS of the "
        "parameter's first-order effect on the fitted angle (Jacobian column times "
        "value) over the RMS residual.</p>"
    )
    parts.append(_methods_section(res))
    if res.combos:
        parts.append("<h2 id='combinations'>Identifiable combinations</h2>" + _combo_table(res))
    parts.append(_details(res))
    parts += [_log_section(res, i, *residuals[i]) for i in range(len(res.logs))]
    parts.append(
        "<h2 id='times'>Stage times</h2>"
        + html_table(
            [{"stage": k, "seconds": v} for k, v in res.timing.items()],
            [("stage", "stage", ""), ("seconds", "time", "s")],
        )
    )
    nav = [("parameters.csv", "parameters.csv"), ("summary.json", "summary.json")]
    return page("Identification report", parts, nav=nav)


def render_html(res) -> str:
    """The report's HTML text: the answer, the held-out logs, the tables, one section per
    fitted log, the stage times."""
    residuals = [_residual(res, i) for i in range(len(res.logs))]
    return _render(res, residuals, summary(res, [r for _, r in residuals]))


def write_report(res, directory) -> None:
    """Write ``DIRECTORY/index.html``, ``parameters.csv``, ``summary.json`` and
    ``heldout_STEM.png`` per held-out log atomically (all or nothing)."""
    residuals = [_residual(res, i) for i in range(len(res.logs))]
    s = summary(res, [r for _, r in residuals])
    text = _render(res, residuals, s)
    with atomic_dir(directory) as tmp:
        tmp = Path(tmp)
        (tmp / "index.html").write_text(text, encoding="utf-8")
        res.to_pandas().to_csv(tmp / "parameters.csv", index=False)
        for v, item in zip(res.validation, s["held_out"]):
            fig = heldout_figure(v, res.rig.counts_per_rev)
            (tmp / item["figure"]).write_bytes(figure_png(fig))
        (tmp / "summary.json").write_text(json.dumps(s, indent=2), encoding="utf-8")
