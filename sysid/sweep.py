"""Identify each of many logs separately, one table: the spread of every estimate.

Each log is identified on its own (the same :func:`sysid.identification.identify` as ``dsd
identify LOG --rig RIG``), one run per log.  The runs are independent: :func:`sweep_identify`
runs them in this process, or on any *campaign* given to it, an object with
``map(fn, items, context=, progress=, labels=) -> list`` and ``where`` (``dsd sweep identify``
passes a :class:`controllers.campaign.Campaign`, a Dask cluster).  The logs travel as bytes,
so a distributed scheduler's workers need not share the file system.  :func:`write_sweep`
writes ``DIR`` (atomically):

* ``estimates.csv``: one row per log and parameter (estimate, std_error, ci95, status),
* ``estimates_wide.csv``: one row per log, one column per parameter estimate,
* ``index.html``: the spread of every estimate over the logs (a figure per parameter, weak,
  combined and fixed values left out) and both tables,
* ``params/STEM.toml``: the identified parameter file of each log.

A log the identification rejects stops the sweep with its error (naming the log, row,
column), exit code 2 and no ``DIR``.

Examples
--------
>>> import tempfile, pathlib
>>> from sysid.synth import synth_log, true_params
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> synth_log(true_params(), seed=1, duration=2.0)[0].to_csv(d / "a.csv", index=False)
>>> sweep_items([d / "a.csv"])[0][0]
'a.csv'
"""

from __future__ import annotations

import html
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from dsd_fmu.io import UserError, atomic_dir

from .errors import IdentificationError
from .identification import identify
from .rig import load_rig

__all__ = [
    "sweep_identify",
    "sweep_items",
    "identify_one",
    "SweepResult",
    "write_sweep",
    "spread_table",
    "SPREAD_EXCLUDES",
]


def sweep_items(paths) -> list:
    """``[(file name, bytes, the path as given)]`` of the logs (read here, sent as bytes)."""
    items = []
    for p in paths:
        p = Path(p)
        try:
            items.append((p.name, p.read_bytes(), str(p)))
        except FileNotFoundError:
            raise IdentificationError(f"{p}: no such log file") from None
        except IsADirectoryError:
            raise IdentificationError(f"{p}: is a directory, not a log file") from None
    if not items:
        raise IdentificationError("no log given")
    return items


def identify_one(ctx, item) -> dict:
    """One log identified on a worker: its parameter table, parameter file text, timing."""
    from dsd_fmu.params import params_to_toml

    name, data, shown = item
    with tempfile.TemporaryDirectory(prefix="dsd_sweep_") as d:
        path = Path(d) / name  # the log as a file where this run executes
        path.write_bytes(data)
        try:
            res = identify([path], ctx["rig"], offset=ctx["offset"], starts=ctx["starts"])
        except UserError as e:  # name the log as the user gave it, not this copy
            msg = str(e).replace(str(path), shown)
            if msg.startswith(f"{name}: "):  # named by its file name alone
                msg = f"{shown}: {msg[len(name) + 2 :]}"
            raise IdentificationError(
                msg if shown in msg else f"{shown}: {msg}", getattr(e, "code", 2)
            ) from None
    text = params_to_toml(res.params, header=f"Identified by dsd sweep identify from {name}")
    return {
        "log": shown,
        "table": res.to_pandas().to_dict(orient="records"),
        "params_toml": text,
        "timing": dict(res.timing),
    }


@dataclass
class SweepResult:
    """The per-log identifications of a sweep, in the order of the logs."""

    runs: list
    where: str

    def to_pandas(self) -> pd.DataFrame:
        """One row per log and parameter."""
        rows = [{"log": r["log"], **t} for r in self.runs for t in r["table"]]
        return pd.DataFrame(rows)

    def wide(self) -> pd.DataFrame:
        """One row per log, one column per parameter estimate."""
        df = self.to_pandas()
        w = df.pivot(index="log", columns="name", values="estimate")
        w = w.reindex([r["log"] for r in self.runs])[list(dict.fromkeys(df["name"]))]
        w.columns.name = None
        return w.reset_index()

    def spread(self) -> pd.DataFrame:
        """Per parameter over the logs: mean, standard deviation, min, max, relative spread."""
        w = self.wide().set_index("log")
        s = pd.DataFrame(
            {
                "mean": w.mean(),
                "std": w.std(ddof=1) if len(w) > 1 else math.nan,
                "min": w.min(),
                "max": w.max(),
            }
        )
        s["rel_std"] = s["std"] / s["mean"].abs()
        s.index.name = "name"
        return s.reset_index()


def sweep_identify(
    paths, rig_path, *, campaign=None, starts=3, offset=None, progress=None
) -> SweepResult:
    """Identify every log of ``paths`` separately with the rig file ``rig_path``.

    ``campaign``: where the runs execute (see the module docstring); default: one after the
    other in this process.  ``progress(label)`` is called per finished log.
    """
    rig = load_rig(rig_path)  # a bad rig file fails here, before any run
    items = sweep_items(paths)
    ctx = {
        "rig": rig,
        "offset": (rig.offset if offset is None else bool(offset)),
        "starts": int(starts),
    }
    if campaign is None:
        runs = []
        for it in items:
            runs.append(identify_one(ctx, it))
            if progress is not None:
                progress(it[0])
        return SweepResult(runs, "serial (in-process)")
    runs = campaign.map(
        identify_one, items, context=ctx, progress=progress, labels=[it[0] for it in items]
    )
    return SweepResult(runs, campaign.where)


def _stems(runs):
    seen, out = {}, []
    for r in runs:
        stem = Path(r["log"]).stem
        seen[stem] = seen.get(stem, 0) + 1
        out.append(stem if seen[stem] == 1 else f"{stem}_{seen[stem]}")
    return out


#: Statuses whose estimate is not the parameter's own value: left out of the spread.
SPREAD_EXCLUDES = ("weak", "combination", "fixed")


def spread_table(res: SweepResult) -> pd.DataFrame:
    """Per parameter over the logs, counting only the estimates that are the parameter's own
    (status not in :data:`SPREAD_EXCLUDES`): logs used, mean, std, relative std, min, max, the
    median standard error, the spread over it, and the logs left out (with their status)."""
    long = res.to_pandas()
    rows = []
    for name, g in long.groupby("name", sort=False):
        use = g[~g["status"].isin(SPREAD_EXCLUDES)]
        x = use["estimate"].to_numpy(float)
        se = use["std_error"].to_numpy(float)
        n = len(x)
        std = float(x.std(ddof=1)) if n > 1 else math.nan
        mean = float(x.mean()) if n else math.nan
        med_se = float(pd.Series(se).median()) if n else math.nan
        rows.append(
            {
                "name": name,
                "n": n,
                "mean": mean,
                "std": std,
                "rel_std": std / abs(mean) if n > 1 and mean else math.nan,
                "min": float(x.min()) if n else math.nan,
                "max": float(x.max()) if n else math.nan,
                "median_std_error": med_se,
                "spread_over_se": std / med_se if med_se and med_se > 0 else math.nan,
                "excluded": "; ".join(
                    f"{Path(r.log).name} ({r.status})"
                    for r in g[g["status"].isin(SPREAD_EXCLUDES)].itertuples()
                ),
                "derived": "; ".join(
                    f"{Path(r.log).name} ({r.note})"
                    for r in g[g["status"] == "derived"].itertuples()
                ),
            }
        )
    return pd.DataFrame(rows)


def _unit_of(name: str) -> str:
    from dsd_fmu.params import field_of

    try:
        return field_of(name).unit
    except Exception:  # not a parameter file key
        return ""


def _spread_figure(name: str, g: pd.DataFrame, stems: dict, row) -> str:
    """One parameter: each log's estimate with its 95 % interval; left-out ones hollow."""
    import numpy as np

    from dsd_fmu.plotstyle import COLORS, figure_html, new_figure

    fig, ax = new_figure(size=(5.5, 3.4))
    xs = np.arange(len(g))
    for x, r in zip(xs, g.itertuples()):
        out = r.status in SPREAD_EXCLUDES
        lo, hi = r.ci95_low, r.ci95_high
        yerr = None
        if math.isfinite(lo) and math.isfinite(hi) and hi > lo:
            yerr = [[r.estimate - lo], [hi - r.estimate]]
        color = "0.55" if out else COLORS[0]
        ax.errorbar(
            [x],
            [r.estimate],
            yerr=yerr,
            fmt="o",
            ms=6,
            capsize=4,
            color=color,
            mfc="white" if out else color,
            lw=1.4,
        )
        if out:
            ax.annotate(
                r.status,
                (x, r.estimate),
                textcoords="offset points",
                xytext=(7, 4),
                fontsize=9,
                color="0.35",
            )
    if row["n"] > 1 and math.isfinite(row["std"]):
        ax.axhline(row["mean"], color=COLORS[2], lw=1.2, ls="--", label="mean")
        ax.axhspan(
            row["mean"] - row["std"],
            row["mean"] + row["std"],
            color=COLORS[2],
            alpha=0.15,
            lw=0,
            label="± std over the logs",
        )
        ax.legend(loc="best", fontsize=8.5)
    ax.set_xticks(xs)
    ax.set_xticklabels([stems[r.log] for r in g.itertuples()], rotation=15, ha="right")
    ax.set_xlim(-0.5, len(g) - 0.5)
    ax.set_xlabel("log")
    unit = _unit_of(name)
    unit = unit.replace("^2", "²")
    ax.set_ylabel(f"estimate ({unit})" if unit and unit != "1" else "estimate")
    ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 4), useMathText=True)
    ax.set_title(name)
    return figure_html(
        fig, f"{name}: estimate and 95 % interval per log (hollow: left out of the spread)"
    )


def _sweep_answer(sp: pd.DataFrame) -> list:
    from dsd_fmu.plotstyle import eng

    items = []
    used = sp[sp["n"] > 1].dropna(subset=["rel_std"])
    if len(used):
        top = used.sort_values("rel_std", ascending=False).head(3)
        items.append(
            (
                "ok",
                "Largest spread over the logs (relative standard deviation of the "
                "identified estimates): "
                + ", ".join(
                    f"<code>{html.escape(r.name)}</code> {100 * r.rel_std:.2g} %"
                    for r in top.itertuples()
                ),
            )
        )
        wide = used[used["spread_over_se"] > 3]
        if len(wide):
            items.append(
                (
                    "weak",
                    "The logs disagree by more than three of their standard "
                    "errors: "
                    + ", ".join(
                        f"<code>{html.escape(r.name)}</code> (spread "
                        f"{r.spread_over_se:.2g} x the median standard error)"
                        for r in wide.itertuples()
                    )
                    + ": an error from a single log understates the real spread.",
                )
            )
        else:
            items.append(
                (
                    "ok",
                    "Every spread is within three median standard errors: the "
                    "logs agree within their error bars.",
                )
            )
    for r in sp[sp["derived"] != ""].itertuples():
        items.append(
            (
                "info",
                f"<code>{html.escape(r.name)}</code> is derived, not fitted, for "
                f"{html.escape(r.derived)}: counted in the spread",
            )
        )
    for r in sp[sp["excluded"] != ""].itertuples():
        items.append(
            (
                "weak" if "fixed" not in r.excluded else "info",
                f"<code>{html.escape(r.name)}</code> left out of the spread for "
                f"{html.escape(r.excluded)}"
                + (f"; spread over the other {r.n} log(s)" if r.n else ""),
            )
        )
    if not items:
        items.append(("info", f"{len(sp)} parameters; one log only: no spread ({eng(0)})"))
    return items


def write_sweep(res: SweepResult, out_dir, rig_path) -> None:
    """``estimates.csv``, ``estimates_wide.csv``, ``index.html``, ``params/`` atomically.

    The page opens with its answer (the largest spreads, the parameters whose logs disagree by
    more than their standard errors, the values left out), then a spread figure per parameter
    (estimate and 95 % interval per log), the spread table (units; weak, combined and fixed
    values left out) and the estimates per log (parameters as rows, so the table fits the
    page)."""
    from dsd_fmu.plotstyle import Html, Marked, eng, html_table, page, unit_html, verdict_html

    with atomic_dir(out_dir) as tmp:
        tmp = Path(tmp)
        long = res.to_pandas()
        long.to_csv(tmp / "estimates.csv", index=False, float_format="%.8g")
        wide = res.wide()
        wide.to_csv(tmp / "estimates_wide.csv", index=False, float_format="%.8g")
        (tmp / "params").mkdir()
        links = []
        stems = dict(zip([r["log"] for r in res.runs], _stems(res.runs)))
        for r, stem in zip(res.runs, _stems(res.runs)):
            (tmp / "params" / f"{stem}.toml").write_text(r["params_toml"])
            links.append(
                f'<li><a href="params/{html.escape(stem)}.toml">params/'
                f"{html.escape(stem)}.toml</a>: identified from "
                f"<code>{html.escape(r['log'])}</code></li>"
            )
        sp = spread_table(res)
        unit = {n: unit_html(_unit_of(n)) or "-" for n in sp["name"]}
        spread_rows = [
            {
                "name": Html(f"<code>{html.escape(r.name)}</code>"),
                "unit": Marked(Html(unit[r.name]), "u"),
                "n": r.n,
                "mean": r.mean,
                "std": r.std,
                "rel": 100 * r.rel_std,
                "ratio": Marked(r.spread_over_se, "weak" if r.spread_over_se > 3 else None),
                "min": r.min,
                "max": r.max,
                "se": r.median_std_error,
                "excluded": Marked(r.excluded or "-", "t"),
            }
            for r in sp.itertuples()
        ]
        spread_cols = [
            ("name", "parameter", ""),
            ("unit", "unit", ""),
            ("n", "logs used", ""),
            ("mean", "mean", ""),
            ("std", "std", ""),
            ("rel", "rel. std", "%"),
            ("min", "min", ""),
            ("max", "max", ""),
            ("se", "median std. error", ""),
            ("ratio", "std / std. error", ""),
            ("excluded", "left out", ""),
        ]
        logs = [r["log"] for r in res.runs]
        per_log = []
        for name, g in long.groupby("name", sort=False):
            by = {r.log: r for r in g.itertuples()}
            row = {
                "name": Html(f"<code>{html.escape(name)}</code>"),
                "unit": Marked(Html(unit.get(name, "-")), "u"),
            }
            for lg in logs:
                r = by.get(lg)
                if r is None:
                    row[lg] = None
                    continue
                se = (
                    f" &plusmn; {eng(r.std_error, 2)}"
                    if math.isfinite(r.std_error) and r.std_error > 0
                    else ""
                )
                st = "" if r.status == "identified" else f" <i>({html.escape(r.status)})</i>"
                row[lg] = Marked(
                    Html(f"{eng(r.estimate, 5)}{se}{st}"),
                    "weak" if r.status in ("weak", "combination") else None,
                )
            per_log.append(row)
        log_cols = [("name", "parameter", ""), ("unit", "unit", "")] + [
            (lg, stems[lg], "") for lg in logs
        ]
        figs = [
            _spread_figure(name, g, stems, sp.set_index("name").loc[name])
            for name, g in long.groupby("name", sort=False)
        ]
        body = [
            f"<h1>Identification sweep: {len(res.runs)} logs identified separately</h1>",
            verdict_html("Answer", _sweep_answer(sp)),
            f"<p>Rig file <code>{html.escape(str(rig_path))}</code>; runs: "
            f"{html.escape(res.where)}. Each log is identified on its own, as "
            "<code>dsd identify LOG --rig RIG</code> would. Tables: "
            '<a href="estimates.csv">estimates.csv</a> (per log and parameter, with '
            'standard errors, 95 % intervals and status), <a href="estimates_wide.csv">'
            "estimates_wide.csv</a> (a row per log).</p>",
            "<h2 id='spread'>Spread over the logs</h2>",
            "<p class='small'>Only the parameters' own estimates count: weak, combination "
            "(only identifiable together with others) and fixed values are left out "
            "(hollow in the figures). std / std. error: the spread over the logs against "
            "the median standard error one log gives (about 1 when the logs agree within "
            "their error bars).</p>",
            html_table(spread_rows, spread_cols),
            "<div class='grid2'>" + "".join(figs) + "</div>",
            "<h2 id='per-log'>Estimates per log</h2><p class='small'>estimate &plusmn; "
            "standard error; amber: weak or combination.</p>",
            "<div class='wrap'>" + html_table(per_log, log_cols) + "</div>",
            f"<h2 id='params'>Identified parameter files</h2><ul>{''.join(links)}</ul>",
        ]
        nav = [
            ("estimates.csv", "estimates.csv"),
            ("estimates_wide.csv", "estimates_wide.csv"),
            ("params/", "params/"),
        ]
        (tmp / "index.html").write_text(
            page("Identification sweep", body, nav=nav, index_slot=False), encoding="utf-8"
        )
