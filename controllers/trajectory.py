"""Reference trajectories: the contract between the planner and the tracking controllers.

A :class:`Trajectory` holds a dense, time-ordered table of the reference state and can be
evaluated at any time: ``phi_d`` by cubic Hermite interpolation on ``(phi_d, omega_d)``,
``omega_d`` by cubic Hermite interpolation on ``(omega_d, domega_d)`` and ``domega_d`` linearly
(it jumps at a bang-bang switch, so the table carries the switch time twice: the limits from the
left and from the right).  Before the start and after the end the reference holds its end
states at rest.  Cost of the interpolation: O(dt^4) in phi between samples.

Examples
--------
>>> import numpy as np
>>> t = np.linspace(0, 1, 101)
>>> tr = Trajectory(t, 0.5 * t**2, t, np.ones_like(t), np.zeros_like(t))
>>> [round(float(v), 12) for v in tr.at(0.505)[:2]]
[0.1275125, 0.505]
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike

from dsd_fmu.errors import UserError
from dsd_fmu.io import atomic_path

__all__ = ["Trajectory", "CSV_COLUMNS"]

#: Column order of a trajectory CSV (``dsd plan -o``).
CSV_COLUMNS = ["time", "phi_d", "omega_d", "domega_d", "u_d", "beta_d", "beta_dot_d"]


@dataclass
class Trajectory:
    """Reference ``phi_d(t)``, ``omega_d(t)``, ``domega_d(t)`` and feed-forward ``u_d(t)``.

    ``t`` is non-decreasing; a repeated time marks a jump of ``domega_d``/``u_d`` (the left
    limit first).  ``meta`` carries the planner's description (regime, sequence, switch time).
    """

    t: np.ndarray
    phi: np.ndarray
    omega: np.ndarray
    domega: np.ndarray
    u: np.ndarray
    beta: np.ndarray | None = None
    beta_dot: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.t = np.asarray(self.t, float)
        if self.t.ndim != 1 or self.t.size < 2:
            raise UserError(
                f"a trajectory needs a 1-D time column of >= 2 rows, got shape {self.t.shape}"
            )
        for name in ("phi", "omega", "domega", "u"):
            a = np.asarray(getattr(self, name), float)
            if a.shape != self.t.shape:
                raise UserError(
                    f"trajectory column {name} has shape {a.shape}, expected the "
                    f"shape of the time column {self.t.shape}"
                )
            setattr(self, name, a)
        if np.any(np.diff(self.t) < 0):
            i = int(np.flatnonzero(np.diff(self.t) < 0)[0]) + 1
            raise UserError(
                f"trajectory times must be non-decreasing, got t[{i}] = "
                f"{self.t[i]:.9g} s after t[{i - 1}] = {self.t[i - 1]:.9g} s"
            )

    @property
    def t_final(self) -> float:
        return float(self.t[-1])

    @property
    def t_start(self) -> float:
        return float(self.t[0])

    def at(self, tq: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(phi_d, omega_d, domega_d)`` at time(s) ``tq``."""
        tq = np.asarray(tq, float)
        t = self.t
        tc = np.clip(tq, t[0], t[-1])
        # right-continuous: at a repeated (switch) time this picks the segment after it
        i = np.clip(np.searchsorted(t, tc, side="right") - 1, 0, len(t) - 2)
        h = t[i + 1] - t[i]
        hs = np.where(h > 0, h, 1.0)
        s = np.where(h > 0, (tc - t[i]) / hs, 0.0)
        phi = _hermite(s, hs, self.phi[i], self.phi[i + 1], self.omega[i], self.omega[i + 1])
        om = _hermite(s, hs, self.omega[i], self.omega[i + 1], self.domega[i], self.domega[i + 1])
        dom = (1 - s) * self.domega[i] + s * self.domega[i + 1]
        outside = (tq < t[0]) | (tq > t[-1])
        om = np.where(outside, 0.0 if self._at_rest() else om, om)
        dom = np.where(outside, 0.0, dom)
        return phi, om, dom

    def u_at(self, tq: ArrayLike) -> np.ndarray:
        """Feed-forward voltage (held: the value of the segment ``tq`` falls in)."""
        tq = np.asarray(tq, float)
        i = np.clip(np.searchsorted(self.t, tq, side="right") - 1, 0, len(self.t) - 1)
        return np.where((tq < self.t[0]) | (tq > self.t[-1]), 0.0, self.u[i])

    def _at_rest(self) -> bool:
        return abs(self.omega[0]) < 1e-9 and abs(self.omega[-1]) < 1e-9

    # -- conversion ---------------------------------------------------------------------
    def to_pandas(self) -> pd.DataFrame:
        cols = {
            "time": self.t,
            "phi_d": self.phi,
            "omega_d": self.omega,
            "domega_d": self.domega,
            "u_d": self.u,
        }
        if self.beta is not None:
            cols["beta_d"] = self.beta
        if self.beta_dot is not None:
            cols["beta_dot_d"] = self.beta_dot
        return pd.DataFrame(cols)

    def save(self, path: str | Path) -> None:
        """CSV of :data:`CSV_COLUMNS`, with ``path + '.json'`` holding ``meta``."""
        path = Path(path)
        with atomic_path(path) as tmp:
            self.to_pandas().to_csv(tmp, index=False, float_format="%.12g")
        if self.meta:
            with atomic_path(path.with_suffix(path.suffix + ".json")) as tmp:
                tmp.write_text(json.dumps(self.meta, indent=2, default=float))

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        """Read a CSV written by :meth:`save` (and its ``.json`` meta, if present); a bad file
        raises :class:`~dsd_fmu.errors.UserError` naming the file, row and column."""
        path = Path(path)
        try:
            df = pd.read_csv(path)
        except FileNotFoundError:
            raise UserError(f"{path}: no such file") from None
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
            raise UserError(f"{path}: not a readable CSV: {e}") from None
        missing = [c for c in CSV_COLUMNS[:5] if c not in df.columns]
        if missing:
            raise UserError(f"{path}: missing trajectory columns {missing}")
        col = {
            c: pd.to_numeric(df[c], errors="coerce").to_numpy(float)
            for c in CSV_COLUMNS
            if c in df.columns
        }
        for c, v in col.items():
            if not np.all(np.isfinite(v)):
                r = int(np.flatnonzero(~np.isfinite(v))[0])
                raise UserError(
                    f"{path}: row {r + 2}, column '{c}': not a finite number ({df[c].iloc[r]!r})"
                )
        meta_path = path.with_suffix(path.suffix + ".json")
        try:
            meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
        except json.JSONDecodeError as e:
            raise UserError(f"{meta_path}: not valid JSON: {e}") from None
        try:
            return cls(
                col["time"],
                col["phi_d"],
                col["omega_d"],
                col["domega_d"],
                col["u_d"],
                col.get("beta_d"),
                col.get("beta_dot_d"),
                meta,
            )
        except UserError as e:
            raise UserError(f"{path}: {e}") from None


def _hermite(s, h, y0, y1, d0, d1):
    s2, s3 = s * s, s * s * s
    return (
        (2 * s3 - 3 * s2 + 1) * y0
        + (s3 - 2 * s2 + s) * h * d0
        + (-2 * s3 + 3 * s2) * y1
        + (s3 - s2) * h * d1
    )
