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
* ``index.html``: both tables and the spread of every estimate over the logs,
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

__all__ = ["sweep_identify", "sweep_items", "identify_one", "SweepResult",
           "write_sweep"]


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
        path = Path(d) / name           # the log as a file where this run executes
        path.write_bytes(data)
        try:
            res = identify([path], ctx["rig"], offset=ctx["offset"], starts=ctx["starts"])
        except UserError as e:      # name the log as the user gave it, not this copy
            msg = str(e).replace(str(path), shown)
            if msg.startswith(f"{name}: "):        # named by its file name alone
                msg = f"{shown}: {msg[len(name) + 2:]}"
            raise IdentificationError(msg if shown in msg else f"{shown}: {msg}",
                                      getattr(e, "code", 2)) from None
    text = params_to_toml(res.params, header=f"Identified by dsd sweep identify from {name}")
    return {"log": shown, "table": res.to_pandas().to_dict(orient="records"),
            "params_toml": text, "timing": dict(res.timing)}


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
        s = pd.DataFrame({"mean": w.mean(), "std": w.std(ddof=1) if len(w) > 1 else math.nan,
                          "min": w.min(), "max": w.max()})
        s["rel_std"] = s["std"] / s["mean"].abs()
        s.index.name = "name"
        return s.reset_index()


def sweep_identify(paths, rig_path, *, campaign=None, starts=3, offset=None,
                   progress=None) -> SweepResult:
    """Identify every log of ``paths`` separately with the rig file ``rig_path``.

    ``campaign``: where the runs execute (see the module docstring); default: one after the
    other in this process.  ``progress(label)`` is called per finished log.
    """
    rig = load_rig(rig_path)                # a bad rig file fails here, before any run
    items = sweep_items(paths)
    ctx = {"rig": rig, "offset": (rig.offset if offset is None else bool(offset)),
           "starts": int(starts)}
    if campaign is None:
        runs = []
        for it in items:
            runs.append(identify_one(ctx, it))
            if progress is not None:
                progress(it[0])
        return SweepResult(runs, "serial (in-process)")
    runs = campaign.map(identify_one, items, context=ctx, progress=progress,
                        labels=[it[0] for it in items])
    return SweepResult(runs, campaign.where)


def _stems(runs):
    seen, out = {}, []
    for r in runs:
        stem = Path(r["log"]).stem
        seen[stem] = seen.get(stem, 0) + 1
        out.append(stem if seen[stem] == 1 else f"{stem}_{seen[stem]}")
    return out


def write_sweep(res: SweepResult, out_dir, rig_path) -> None:
    """``estimates.csv``, ``estimates_wide.csv``, ``index.html``, ``params/`` atomically."""
    with atomic_dir(out_dir) as tmp:
        tmp = Path(tmp)
        long = res.to_pandas()
        long.to_csv(tmp / "estimates.csv", index=False, float_format="%.8g")
        wide = res.wide()
        wide.to_csv(tmp / "estimates_wide.csv", index=False, float_format="%.8g")
        (tmp / "params").mkdir()
        links = []
        for r, stem in zip(res.runs, _stems(res.runs)):
            (tmp / "params" / f"{stem}.toml").write_text(r["params_toml"])
            links.append(f'<li><a href="params/{html.escape(stem)}.toml">'
                         f'{html.escape(r["log"])}</a></li>')
        status = long.pivot(index="log", columns="name", values="status")
        status = status.reindex(wide["log"])[list(wide.columns[1:])]
        page = f"""<!DOCTYPE html><html><head><meta charset="utf-8">
<title>Identification sweep</title><style>
body{{font-family:sans-serif;max-width:1200px;margin:1em auto;padding:0 1em}}
table{{border-collapse:collapse;font-size:0.85em}} td,th{{border:1px solid #ddd;padding:2px 6px}}
</style></head><body>
<h1>Identification sweep: {len(res.runs)} logs identified separately</h1>
<p>Rig file <code>{html.escape(str(rig_path))}</code>; runs: {html.escape(res.where)}.
Tables: <a href="estimates.csv">estimates.csv</a> (per log and parameter, with standard errors
and status), <a href="estimates_wide.csv">estimates_wide.csv</a>.</p>
<h2>Spread over the logs</h2>{res.spread().to_html(index=False, float_format="%.5g")}
<h2>Estimates per log</h2>{wide.to_html(index=False, float_format="%.5g")}
<h2>Status per log</h2>{status.reset_index().to_html(index=False)}
<h2>Identified parameter files</h2><ul>{''.join(links)}</ul>
</body></html>"""
        (tmp / "index.html").write_text(page)
