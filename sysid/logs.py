"""Reading and validating CSV logs of the rig.

A log is a CSV file with a header and the columns ``time`` (s), ``voltage`` (V), ``encoder``
(integer counts) and optionally ``current`` (A); other columns are ignored.  Each log is one
experiment; several logs of one rig are fitted together.

Every problem is an :class:`~sysid.errors.IdentificationError` naming the file, the row (the
line number in the file, the header being line 1) and the column.  Checks: missing columns,
non-numeric cells, NaN/inf, non-integer counts, time not strictly increasing, duplicated
samples, missing samples (a gap of more than 1.5 sample intervals), a log too short to identify
anything.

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
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import IdentificationError

__all__ = ["Log", "read_log", "unwrap_counter", "MIN_SAMPLES", "REQUIRED", "OPTIONAL"]

REQUIRED = ("time", "voltage", "encoder")
OPTIONAL = ("current",)
#: Fewest samples a log needs (0.5 s at 1 kHz): less cannot separate inertia from friction.
MIN_SAMPLES = 500


@dataclass
class Log:
    """One validated experiment."""
    name: str
    t: np.ndarray
    voltage: np.ndarray
    counts: np.ndarray          # unwrapped, float64 (exact integers)
    current: np.ndarray | None = None
    notes: list = field(default_factory=list)

    @property
    def dt(self) -> float:
        return float(np.mean(np.diff(self.t)))

    def __len__(self):
        return len(self.t)

    def to_pandas(self) -> pd.DataFrame:
        d = {"time": self.t, "voltage": self.voltage, "encoder": self.counts}
        if self.current is not None:
            d["current"] = self.current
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
            return (np.concatenate([[raw[0]], raw[0] + np.cumsum(dd)]).astype(float), bits,
                    int(jumps.sum()))
    return raw.astype(float), None, 0


def _read_csv(path: Path) -> pd.DataFrame:
    """The file's cells as stripped-header strings; its required columns present."""
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False)
    except FileNotFoundError:
        raise IdentificationError(f"{path}: no such log file") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise IdentificationError(f"{path}: not a readable CSV file: {str(e).strip()}") from None
    df.columns = [str(c).strip() for c in df.columns]
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise IdentificationError(f"{path}: missing column '{missing[0]}' (a log needs columns "
                                  f"{', '.join(REQUIRED)}; have: {', '.join(df.columns)})")
    return df


def _numbers(df: pd.DataFrame, path: Path) -> dict:
    """The known columns as finite floats; the first bad cell is an error (row, column)."""
    vals = {}
    for c in [c for c in REQUIRED + OPTIONAL if c in df.columns]:
        s = df[c].str.strip()
        num = pd.to_numeric(s, errors="coerce").to_numpy(dtype=float)
        bad = np.flatnonzero(~np.isfinite(num))
        if bad.size:
            r = int(bad[0])
            cell = s.iloc[r]
            what = "NaN" if cell.lower() in ("nan", "") or np.isnan(num[r]) and cell != "" else cell
            what = "an empty cell" if cell == "" else repr(what if what != "NaN" else cell)
            raise IdentificationError(f"{path}: row {r + 2}, column '{c}': expected a finite "
                                      f"number, got {what}")
        vals[c] = num
    return vals


def _check_time(t: np.ndarray, path: Path) -> None:
    """Strictly increasing, no duplicated, missing or extra samples.

    >>> _check_time(np.array([0.0, 0.001, 0.003, 0.004]), Path("a.csv"))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    sysid.errors.IdentificationError: a.csv: row 4, column 'time': missing samples (a gap of ...
    """
    dt = np.diff(t)
    if np.any(dt == 0):
        r = int(np.flatnonzero(dt == 0)[0]) + 1
        raise IdentificationError(f"{path}: row {r + 2}, column 'time': duplicated sample "
                                  f"(time {t[r]:g} s repeats row {r + 1})")
    if np.any(dt < 0):
        r = int(np.flatnonzero(dt < 0)[0]) + 1
        raise IdentificationError(f"{path}: row {r + 2}, column 'time': time not strictly "
                                  f"increasing ({t[r]:g} s after {t[r - 1]:g} s)")
    med = float(np.median(dt))
    gap = np.flatnonzero(dt > 1.5 * med)
    if gap.size:
        r = int(gap[0]) + 1
        raise IdentificationError(f"{path}: row {r + 2}, column 'time': missing samples (a gap "
                                  f"of {dt[r - 1]:g} s after {t[r - 1]:g} s, the sample "
                                  f"interval is {med:g} s)")
    short = np.flatnonzero(dt < 0.5 * med)
    if short.size:
        r = int(short[0]) + 1
        raise IdentificationError(f"{path}: row {r + 2}, column 'time': sample interval "
                                  f"{dt[r - 1]:g} s is less than half the log's {med:g} s (an "
                                  "extra sample?)")


def read_log(path, min_samples: int = MIN_SAMPLES, max_step_counts: float | None = None) -> Log:
    """Read and validate one log (see the module docstring).

    ``max_step_counts``: if given, an encoder step larger than this between two samples that
    is not a rollover is an error (a glitch or a lost counter).

    Raises
    ------
    IdentificationError
        Naming the file, and the row (line in the file) and column of the first bad cell.
    """
    path = Path(path)
    df = _read_csv(path)
    vals = _numbers(df, path)
    if len(df) < min_samples:
        raise IdentificationError(f"{path}: too short to identify: {len(df)} samples, need at "
                                  f"least {min_samples}")
    enc = vals["encoder"]
    frac = np.flatnonzero(enc != np.round(enc))
    if frac.size:
        r = int(frac[0])
        raise IdentificationError(f"{path}: row {r + 2}, column 'encoder': expected integer "
                                  f"counts, got {df['encoder'].iloc[r].strip()!r}")
    _check_time(vals["time"], path)
    counts, bits, nwrap = unwrap_counter(vals["encoder"].astype(np.int64))
    notes = []
    if bits:
        notes.append(f"{path.name}: encoder counter wrapped around {nwrap} time"
                     f"{'s' if nwrap > 1 else ''} ({bits}-bit rollover); unwrapped")
    if max_step_counts is not None:
        big = np.flatnonzero(np.abs(np.diff(counts)) > max_step_counts)
        if big.size:
            r = int(big[0]) + 1
            raise IdentificationError(
                f"{path}: row {r + 2}, column 'encoder': jump of "
                f"{int(counts[r] - counts[r - 1])} counts in one sample (more than "
                f"{max_step_counts:g}); not a counter rollover")
    return Log(name=path.name, t=vals["time"], voltage=vals["voltage"], counts=counts,
               current=vals.get("current"), notes=notes)
