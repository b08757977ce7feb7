"""Reading and validating CSV logs of the rig.

A log is a CSV file with a header and the columns ``time`` (s), ``voltage`` (V), ``encoder``
(integer counts) and optionally ``current`` (A) and ``reference`` (counts, the position
reference of a closed loop); other columns are ignored.  Each log is one experiment; several
logs of one rig are fitted together.  A rig writes its own names and units: ``columns`` maps
them (``{"voltage": "u_norm"}``), ``voltage_scale`` turns the voltage column into volts (a
normalised command times the supply), ``start``/``stop`` (s) select the part of the log to
use, ``sample_rate`` (the rig's) is checked against the time column.

Separators ``,``, ``;``, tab or blanks are recognised from the header; with ``;``, tab or
blanks a decimal comma (``0,25``) is read too (a note says so).  Decimal commas in a
comma-separated file cannot be told from separators: rejected, saying so.

Every problem is an :class:`~sysid.errors.IdentificationError` naming the file, the row (the
line number in the file, the header being line 1) and the column.  Checks: missing columns,
non-numeric cells, NaN/inf, non-integer counts, time not strictly increasing, duplicated
samples, missing samples (a gap of more than 1.5 sample intervals), a time column in ms (or
at another rate than the rig's), a log too short to identify anything.  Time stamps may
jitter (``Log.jitter``): identification integrates on them or on a uniform grid, whichever
the encoder agrees with (:mod:`sysid.identification`).

A 16- or 32-bit encoder counter that rolls over is unwrapped (the jump of ``2^bits`` counts
between two samples is removed) and reported as a note, which the CLI prints on stderr.

Examples
--------
>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> rows = ["time,voltage,encoder"] + [f"{k/1000},1.0,{(65530 + 3*k) % 65536}"
...                                     for k in range(600)]
>>> _ = (d / "a.csv").write_text("\\n".join(rows))
>>> log = read_log(d / "a.csv")
>>> int(log.counts[-1] - log.counts[0])
1797
>>> log.notes[0]
'a.csv: encoder counter wrapped around 1 time (16-bit rollover); unwrapped'

A semicolon file with decimal commas, its own column names, a normalised command:

>>> rows = ["t;u;n"] + [f"{k/100:.2f};0,5;{k}".replace(".", ",") for k in range(800)]
>>> _ = (d / "b.csv").write_text("\\n".join(rows))
>>> log = read_log(d / "b.csv", columns={"time": "t", "voltage": "u", "encoder": "n"},
...                voltage_scale=12.0, stop=6.0)
>>> len(log), float(log.voltage[0]), log.notes[0]
(601, 6.0, "b.csv: read as ';'-separated with decimal commas")
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import IdentificationError

__all__ = ["Log", "read_log", "unwrap_counter", "MIN_SAMPLES", "REQUIRED", "OPTIONAL"]

REQUIRED = ("time", "voltage", "encoder")
OPTIONAL = ("current", "reference")
#: Fewest samples a log needs (0.5 s at 1 kHz): less cannot separate inertia from friction.
MIN_SAMPLES = 500


@dataclass
class Log:
    """One validated experiment (``first_row``: the file line of its first sample)."""

    name: str
    t: np.ndarray
    voltage: np.ndarray
    counts: np.ndarray  # unwrapped, float64 (exact integers)
    current: np.ndarray | None = None
    notes: list = field(default_factory=list)
    reference: np.ndarray | None = None  # counts
    first_row: int = 2

    @property
    def dt(self) -> float:
        return float(np.mean(np.diff(self.t)))

    @property
    def jitter(self) -> float:
        """Largest deviation of a sample interval from the median, over the median."""
        d = np.diff(self.t)
        med = float(np.median(d))
        return float(np.max(np.abs(d - med)) / med)

    def __len__(self):
        return len(self.t)

    def to_pandas(self) -> pd.DataFrame:
        d = {"time": self.t, "voltage": self.voltage, "encoder": self.counts}
        if self.current is not None:
            d["current"] = self.current
        if self.reference is not None:
            d["reference"] = self.reference
        return pd.DataFrame(d)


def unwrap_counter(raw: np.ndarray):
    """Remove 16/32-bit rollovers from a counter; returns (counts, bits or None, n_wraps).

    A step of more than half a counter range between two samples is a rollover when the raw
    values fit the counter (``[0, 2^bits)`` or ``[-2^(bits-1), 2^(bits-1))``).
    """
    raw = np.asarray(raw, dtype=np.int64)
    d = np.diff(raw)
    for bits in (16, 32):
        span = 1 << bits
        lo, hi = raw.min(), raw.max()
        fits = (lo >= 0 and hi < span) or (lo >= -(span >> 1) and hi < (span >> 1))
        jumps = np.abs(d) > (span >> 1)
        if fits and jumps.any():
            dd = (d + (span >> 1)) % span - (span >> 1)
            return (
                np.concatenate([[raw[0]], raw[0] + np.cumsum(dd)]).astype(float),
                bits,
                int(jumps.sum()),
            )
    return raw.astype(float), None, 0


_DECIMAL_COMMA = re.compile(r"^[-+]?\d+,\d*([eE][-+]?\d+)?$")
_SEP_NAME = {",": "','", ";": "';'", "\t": "tab", r"\s+": "blank"}


def _dialect(path: Path) -> tuple[str, bool]:
    """The separator (from the header) and whether numbers use a decimal comma."""
    try:
        with open(path, encoding="utf-8-sig") as fh:
            head = [line for _, line in zip(range(60), fh)]
    except FileNotFoundError:
        raise IdentificationError(f"{path}: no such log file") from None
    except IsADirectoryError:
        raise IdentificationError(f"{path}: is a directory, not a log file") from None
    except UnicodeDecodeError as e:
        raise IdentificationError(
            f"{path}: not a readable CSV file (not UTF-8 text: {e.reason} at byte {e.start})"
        ) from None
    lines = [ln.rstrip("\r\n") for ln in head if ln.strip()]
    if not lines:
        raise IdentificationError(f"{path}: not a readable CSV file: the file is empty")
    header = lines[0]
    counts = {c: header.count(c) for c in (",", ";", "\t")}
    sep = max(counts, key=counts.get)
    if counts[sep] == 0:
        sep = r"\s+" if len(header.split()) > 1 else ","
    fields = [f.strip().strip('"') for ln in lines[1:] for f in re.split(sep, ln.strip())]
    comma = any(_DECIMAL_COMMA.match(f) for f in fields)
    if sep == ",":
        n = len(header.split(","))
        for k, ln in enumerate(lines[1:], start=2):
            if '"' not in ln and len(ln.split(",")) > n:
                raise IdentificationError(
                    f"{path}: row {k}: {len(ln.split(','))} comma-separated fields, the header "
                    f"has {n}: decimal commas in a comma-separated file cannot be read; write "
                    "decimals with '.' or separate the columns with ';'"
                )
        comma = False
    return sep, comma


def _read_csv(path: Path, names: dict[str, str]) -> tuple[pd.DataFrame, bool, str]:
    """The file's cells as stripped strings (stripped headers), whether it uses decimal
    commas, its separator; the required columns present (by the log's own ``names``)."""
    sep, comma = _dialect(path)
    try:
        df = pd.read_csv(
            path,
            dtype=str,
            keep_default_na=False,
            sep=sep,
            engine="python" if sep == r"\s+" else "c",
            encoding="utf-8-sig",
        )
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise IdentificationError(f"{path}: not a readable CSV file: {str(e).strip()}") from None
    df.columns = [str(c).strip().strip('"') for c in df.columns]
    missing = [c for c in REQUIRED if names[c] not in df.columns]
    if missing:
        c = missing[0]
        mapped = f' (the rig\'s [columns] {c} = "{names[c]}")' if names[c] != c else ""
        raise IdentificationError(
            f"{path}: missing column '{names[c]}'{mapped} (a log needs "
            f"columns {', '.join(names[r] for r in REQUIRED)}; have: "
            f"{', '.join(df.columns)})"
        )
    return df, comma, sep


def _numbers(
    df: pd.DataFrame, path: Path, names: dict[str, str], comma: bool, first_row: int = 2
) -> dict:
    """The known columns as finite floats; the first bad cell is an error (row, column)."""
    vals = {}
    for c in REQUIRED + OPTIONAL:
        name = names[c]
        if name not in df.columns:
            continue
        s = df[name].str.strip()
        num = pd.to_numeric(
            s.str.replace(",", ".", regex=False) if comma else s, errors="coerce"
        ).to_numpy(dtype=float)
        bad = np.flatnonzero(~np.isfinite(num))
        if bad.size:
            r = int(bad[0])
            cell = s.iloc[r]
            what = "an empty cell" if cell == "" else repr(cell)
            hint = (
                " (a decimal comma in a comma-separated file: write decimals with '.' or "
                "separate the columns with ';')"
                if _DECIMAL_COMMA.match(cell)
                else ""
            )
            raise IdentificationError(
                f"{path}: row {r + first_row}, column '{name}': expected "
                f"a finite number, got {what}{hint}"
            )
        vals[c] = num
    return vals


def _check_time(t: np.ndarray, path: Path, first_row: int = 2, col: str = "time") -> None:
    """Strictly increasing, no duplicated, missing or extra samples (rows from ``first_row``).

    >>> _check_time(np.array([0.0, 0.001, 0.003, 0.004]), Path("a.csv"))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    sysid.errors.IdentificationError: a.csv: row 4, column 'time': missing samples (a gap of ...
    """
    dt = np.diff(t)

    def at(r):
        return f"{path}: row {r + first_row}, column '{col}'"

    if np.any(dt == 0):
        r = int(np.flatnonzero(dt == 0)[0]) + 1
        raise IdentificationError(
            f"{at(r)}: duplicated sample (time {t[r]:g} s repeats row {r + first_row - 1})"
        )
    if np.any(dt < 0):
        r = int(np.flatnonzero(dt < 0)[0]) + 1
        raise IdentificationError(
            f"{at(r)}: time not strictly increasing ({t[r]:g} s after {t[r - 1]:g} s)"
        )
    med = float(np.median(dt))
    gap = np.flatnonzero(dt > 1.5 * med)
    if gap.size:
        r = int(gap[0]) + 1
        raise IdentificationError(
            f"{at(r)}: missing samples (a gap of {dt[r - 1]:g} s after "
            f"{t[r - 1]:g} s, the sample interval is {med:g} s)"
        )
    short = np.flatnonzero(dt < 0.5 * med)
    if short.size:
        r = int(short[0]) + 1
        raise IdentificationError(
            f"{at(r)}: sample interval {dt[r - 1]:g} s is less than half "
            f"the log's {med:g} s (an extra sample?)"
        )


def _span(t_raw: np.ndarray, path: Path, start, stop, where: str) -> tuple[int, int]:
    """Rows ``[a, b)`` of the samples with ``start <= t <= stop`` (s)."""
    finite = np.isfinite(t_raw)
    tf = np.where(finite, t_raw, np.nan)
    a, b = 0, len(t_raw)
    if start is not None:
        idx = np.flatnonzero(tf >= start)
        if idx.size == 0:
            raise IdentificationError(
                f"{path}: {where} from = {start:g} s is after the log's "
                f"last sample ({np.nanmax(tf):g} s)"
            )
        a = int(idx[0])
    if stop is not None:
        idx = np.flatnonzero(tf[a:] > stop)
        b = a + int(idx[0]) if idx.size else b
        if b <= a:
            raise IdentificationError(
                f"{path}: {where} until = {stop:g} s is before the log's first sample ({tf[a]:g} s)"
            )
    return a, b


def _check_rate(t: np.ndarray, path: Path, sample_rate: float, col: str, rig: str) -> None:
    """The median interval against ``1/sample_rate``: a time column in ms or us, or at
    another rate, is an error saying so."""
    med = float(np.median(np.diff(t)))
    want = 1.0 / float(sample_rate)
    ratio = med / want
    for factor, unit in ((1e3, "milliseconds"), (1e6, "microseconds")):
        if abs(ratio / factor - 1) < 0.05:
            raise IdentificationError(
                f"{path}: column '{col}': the sample interval is {med:g}, the rig's "
                f"experiment.sample_rate = {sample_rate:g} Hz means {want:g} s: the time "
                f"column looks like {unit}; it must be in seconds (divide it by {factor:g})"
            )
    if abs(ratio - 1) > 0.05:
        raise IdentificationError(
            f"{path}: column '{col}': the sample interval is {med:g} s ({1 / med:.4g} Hz), "
            f"the rig's experiment.sample_rate is {sample_rate:g} Hz ({rig}): set "
            "sample_rate to the rate of the logs, or check the time column's unit"
        )


def read_log(
    path,
    min_samples: int = MIN_SAMPLES,
    max_step_counts: float | None = None,
    *,
    columns=None,
    voltage_scale: float = 1.0,
    start: float | None = None,
    stop: float | None = None,
    sample_rate: float | None = None,
    rig: str = "the rig file",
) -> Log:
    """Read and validate one log (see the module docstring).

    ``max_step_counts``: if given, an encoder step larger than this between two samples that
    is not a rollover is an error (a glitch or a lost counter).  ``columns``: log column ->
    the log's own name; ``voltage_scale``: volts per unit of the voltage column; ``start``,
    ``stop``: the part to use (s, on the time column; both ends included); ``sample_rate``:
    the rig's (Hz), checked against the time column; ``rig``: the rig file (for messages).

    Raises
    ------
    IdentificationError
        Naming the file, and the row (line in the file) and column of the first bad cell.
    """
    path = Path(path)
    names = {c: (columns or {}).get(c, c) for c in REQUIRED + OPTIONAL}
    df, comma, sep = _read_csv(path, names)
    notes = []
    if comma or sep != ",":
        notes.append(
            f"{path.name}: read as {_SEP_NAME[sep]}-separated"
            + (" with decimal commas" if comma else "")
        )
    where = f'[logs."{path.name}"] of {rig}'
    if start is not None or stop is not None:
        ts = df[names["time"]].str.strip()
        t_raw = pd.to_numeric(
            ts.str.replace(",", ".", regex=False) if comma else ts, errors="coerce"
        ).to_numpy(dtype=float)
        a, b = _span(t_raw, path, start, stop, where)
        df = df.iloc[a:b].reset_index(drop=True)
    else:
        a = 0
    first = 2 + a
    vals = _numbers(df, path, names, comma, first)
    if len(df) < min_samples:
        part = " between from and until" if a or start is not None or stop is not None else ""
        raise IdentificationError(
            f"{path}: too short to identify: {len(df)} samples{part}, need at least {min_samples}"
        )
    enc = vals["encoder"]
    frac = np.flatnonzero(enc != np.round(enc))
    if frac.size:
        r = int(frac[0])
        raise IdentificationError(
            f"{path}: row {r + first}, column '{names['encoder']}': "
            f"expected integer counts, got "
            f"{df[names['encoder']].iloc[r].strip()!r}"
        )
    _check_time(vals["time"], path, first, names["time"])
    if sample_rate is not None:
        _check_rate(vals["time"], path, sample_rate, names["time"], rig)
    counts, bits, nwrap = unwrap_counter(vals["encoder"].astype(np.int64))
    if bits:
        notes.append(
            f"{path.name}: encoder counter wrapped around {nwrap} time"
            f"{'s' if nwrap > 1 else ''} ({bits}-bit rollover); unwrapped"
        )
    if max_step_counts is not None:
        big = np.flatnonzero(np.abs(np.diff(counts)) > max_step_counts)
        if big.size:
            r = int(big[0]) + 1
            raise IdentificationError(
                f"{path}: row {r + first}, column '{names['encoder']}': jump of "
                f"{int(counts[r] - counts[r - 1])} counts in one sample (more than "
                f"{max_step_counts:g}); not a counter rollover"
            )
    return Log(
        name=path.name,
        t=vals["time"],
        voltage=vals["voltage"] * float(voltage_scale),
        counts=counts,
        current=vals.get("current"),
        notes=notes,
        reference=vals.get("reference"),
        first_row=first,
    )
