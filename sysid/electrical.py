"""Electrical equation: ``R_M`` and ``k_E`` from a current column.

With the armature inductance neglected (as the paper does) the terminal voltage is
``u = R_M i + k_E omega``: linear in ``(R_M, k_E)`` given the logged current and the smoothed
speed.  In SI units the torque constant equals the back-EMF constant, ``k_m = k_E`` (the same
energy conversion seen from both sides), so this fixes the scale of every per-volt
combination of :mod:`sysid.model`.

>>> import numpy as np
>>> w = np.linspace(-100, 100, 400); i = np.sin(w / 7.0)
>>> fit = fit_electrical(2.0 * i + 0.05 * w, i, w)
>>> round(fit.R_M, 6), round(fit.k_E, 6)
(2.0, 0.05)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dsd_fmu.io import UserError

__all__ = ["ElectricalFit", "fit_electrical"]


@dataclass
class ElectricalFit:
    """Least-squares estimate of ``R_M`` and ``k_E`` with covariance (order R_M, k_E)."""
    R_M: float
    k_E: float
    cov: np.ndarray
    rms_residual: float
    n: int
    fixed: tuple = ()

    @property
    def std(self):
        return np.sqrt(np.diag(self.cov))


def fit_electrical(u, i, omega, R_fixed=None, kE_fixed=None) -> ElectricalFit:
    """Fit ``u = R_M i + k_E omega``; ``R_fixed``/``kE_fixed`` hold one of them known.

    The current's excitation must not be proportional to the speed (it is not while the
    drive accelerates); a rank-deficient fit raises a :class:`UserError`.
    """
    u, i, omega = (np.asarray(a, float) for a in (u, i, omega))
    y = u.copy()
    cols, names = [], []
    if R_fixed is None:
        cols.append(i)
        names.append("R_M")
    else:
        y -= R_fixed * i
    if kE_fixed is None:
        cols.append(omega)
        names.append("k_E")
    else:
        y -= kE_fixed * omega
    vals = {"R_M": R_fixed, "k_E": kE_fixed}
    cov = np.zeros((2, 2))
    rms = float(np.sqrt(np.mean(y ** 2)))
    if cols:
        X = np.column_stack(cols)
        s = np.linalg.svd(X / np.linalg.norm(X, axis=0), compute_uv=False)
        if s[-1] < 1e-6 * s[0] or np.any(np.linalg.norm(X, axis=0) == 0):
            raise UserError("current column: current and speed are proportional (or zero); "
                            "R_M and k_E cannot be separated from these logs")
        th, *_ = np.linalg.lstsq(X, y, rcond=None)
        r = y - X @ th
        s2 = float(r @ r) / max(len(y) - len(th), 1)
        c = s2 * np.linalg.inv(X.T @ X)
        idx = {"R_M": 0, "k_E": 1}
        for a, na in enumerate(names):
            vals[na] = float(th[a])
            for b, nb in enumerate(names):
                cov[idx[na], idx[nb]] = c[a, b]
        rms = float(np.sqrt(np.mean(r ** 2)))
    for k, v in vals.items():
        if not v > 0:
            raise UserError(f"current column: the electrical fit gives {k} = {v:.4g} <= 0; "
                            "check the sign of the current and of the encoder")
    fixed = tuple(k for k, v in (("R_M", R_fixed), ("k_E", kE_fixed)) if v is not None)
    return ElectricalFit(vals["R_M"], vals["k_E"], cov, rms, len(y), fixed)
