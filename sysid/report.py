"""HTML report of an identification: plots (matplotlib, embedded as base64 PNG) and tables.

One self-contained ``index.html`` (no external files): for every log the measured and
simulated angle (segment-wise simulation as fitted), the residual in counts and its
autocorrelation, the smoothed speed; the validation logs' whole-log simulation; the
parameter table with standard errors, 95 % intervals and status; the combinations; the
timing of each stage.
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

from dsd_fmu.io import atomic_dir  # noqa: E402

__all__ = ["write_report", "autocorrelation", "render_html"]


def autocorrelation(r, max_lag):
    """Normalised autocorrelation of ``r`` for lags ``0..max_lag`` (FFT).

    >>> autocorrelation([1.0, -1.0, 1.0, -1.0], 2).round(3)
    array([ 1.  , -0.75,  0.5 ])
    """
    r = np.asarray(r, float) - np.mean(r)
    n = len(r)
    f = np.fft.rfft(r, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:max_lag + 1]
    return ac / ac[0] if ac[0] > 0 else ac


def _png(fig) -> str:
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return f'<img src="data:image/png;base64,{base64.b64encode(buf.getvalue()).decode()}"/>'


def _fmt(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.5g}"
    return html.escape(str(v))


def _table(rows, cols):
    h = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(r.get(c, ''))}</td>" for c in cols) + "</tr>"
                   for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def _summary(res) -> list[str]:
    """Head, the fit statistics, the notes, the parameter and combination tables."""
    parts = ["<html><head><meta charset='utf-8'><title>dsd identify report</title><style>"
             "body{font-family:sans-serif;max-width:1100px;margin:auto}table{border-collapse:"
             "collapse}td,th{border:1px solid #999;padding:2px 6px;text-align:right}</style>"
             "</head><body><h1>Identification report</h1>"]
    parts.append(f"<p>Logs: {', '.join(html.escape(lg.name) for lg in res.logs)}. "
                 f"Rig: {html.escape(res.rig.source)}. Regressor condition number (column-"
                 f"normalised): {res.inverse.condition_number:.3g}; inverse LS used "
                 f"{res.inverse.n_used} of {res.inverse.n_total} samples. Output-error RMS "
                 f"residual {res.oe.rms_counts:.3g} counts over {res.oe.n_segments} segments; "
                 f"start costs {', '.join(f'{c:.6g}' for c in res.oe.start_costs)}.</p>")
    for n in res.notes:
        parts.append(f"<p><b>Note:</b> {html.escape(n)}</p>")
    parts.append("<h2>Parameters</h2>")
    parts.append(_table(res.table, ["name", "estimate", "std_error", "ci95_low", "ci95_high",
                                    "status", "effect_to_noise", "note"]))
    parts.append("<p>status: <i>identified</i>; <i>fixed</i> by the rig file; <i>weak</i>: "
                 "effect on the angle below the residual noise or 95% interval wider than half "
                 "the estimate; <i>combination</i>: only identifiable together with others "
                 "(see below).</p><h2>Identifiable combinations</h2>")
    parts.append(_table(res.combos, ["expression", "estimate", "std_error", "unit"]))
    return parts


def _log_section(res, i) -> str:
    """One fitted log: angle, residual, its autocorrelation, smoothed speed."""
    lg, est = res.logs[i], res.states[i]
    q = 2 * math.pi / res.rig.counts_per_rev
    sim = res.simulated(i, res.oe_segment)
    r = (sim - est.z) / q
    fig, ax = plt.subplots(4, 1, figsize=(10, 10), sharex=False)
    ax[0].plot(lg.t, est.z, label="measured (encoder)")
    ax[0].plot(lg.t, sim, "--", label="simulated (segment-wise)")
    ax[0].set_ylabel("phi (rad)")
    ax[0].legend()
    ax[1].plot(lg.t, r, lw=0.5)
    ax[1].set_ylabel("residual (counts)")
    lag = min(len(r) - 1, int(0.5 / lg.dt))
    ac = autocorrelation(r, lag)
    ax[2].plot(np.arange(lag + 1) * lg.dt * 1e3, ac)
    ax[2].axhline(1.96 / math.sqrt(len(r)), ls=":", c="k")
    ax[2].axhline(-1.96 / math.sqrt(len(r)), ls=":", c="k")
    ax[2].set_xlabel("lag (ms)")
    ax[2].set_ylabel("residual autocorrelation")
    ax[3].plot(lg.t, est.omega, lw=0.7)
    ax[3].set_ylabel("smoothed omega (rad/s)")
    ax[3].set_xlabel("time (s)")
    return (f"<h2>Log {html.escape(lg.name)}</h2><p>Top to bottom: measured and "
            "simulated angle, residual (counts), residual autocorrelation (dotted: "
            "the 95% band of white noise), smoothed speed. RMS residual "
            f"{np.sqrt(np.mean(r ** 2)):.3g} counts.</p>" + _png(fig))


def _validation_section(v) -> str:
    """One held-out log: whole-log simulation against the measurement."""
    fig, ax = plt.subplots(2, 1, figsize=(10, 6))
    ax[0].plot(v.t, v.measured, label="measured")
    ax[0].plot(v.t, v.simulated, "--", label="simulated (whole log)")
    ax[0].set_ylabel("phi (rad)")
    ax[0].legend()
    ax[1].plot(v.t, v.speed_smoothed, label="smoothed")
    ax[1].plot(v.t, v.speed_simulated, "--", label="simulated")
    ax[1].set_ylabel("omega (rad/s)")
    ax[1].legend()
    return (f"<h2>Validation on {html.escape(v.name)}</h2><p>fit percent (NRMSE) "
            f"position {v.fit_percent_position:.4f} %, speed "
            f"{v.fit_percent_speed:.3f} %, RMS {v.rms_counts:.4g} counts</p>" + _png(fig))


def render_html(res) -> str:
    """The report's HTML text: summary and tables, one section per log and per validation
    log, the stage times."""
    parts = _summary(res)
    parts += [_log_section(res, i) for i in range(len(res.logs))]
    parts += [_validation_section(v) for v in res.validation]
    parts.append("<h2>Stage times</h2>" + _table(
        [{"stage": k, "seconds": v} for k, v in res.timing.items()], ["stage", "seconds"]))
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(res, directory) -> None:
    """Write ``DIRECTORY/index.html`` and ``parameters.csv`` atomically (all or nothing)."""
    text = render_html(res)
    with atomic_dir(directory) as tmp:
        (tmp / "index.html").write_text(text, encoding="utf-8")
        res.to_pandas().to_csv(tmp / "parameters.csv", index=False)
