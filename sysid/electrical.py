"""Electrical equation: ``R_M`` and ``k_E`` from a current column.

With the armature inductance neglected (as the paper does) the terminal voltage is
``u = R_M i + k_E omega``.  It is fitted as ``i = u / R_M - (k_E / R_M) omega`` (current on
voltage and speed): the current sensor is the noisiest signal relative to its range, and a
noisy regressor biases least squares towards zero (errors in variables), while noise in the
regressand does not.  ``R_M`` and ``k_E`` and their covariance follow by the delta method.
In SI units the torque constant equals the back-EMF constant, ``k_m = k_E`` (the same energy
conversion seen from both sides), so this fixes the scale of every per-volt combination of
:mod:`sysid.model`.

>>> import numpy as np
>>> w = np.linspace(-100, 100, 400); i = np.sin(w / 7.0)
>>> fit = fit_electrical(2.0 * i + 0.05 * w, i, w)
>>> round(fit.R_M, 6), round(fit.k_E, 6)
(2.0, 0.05)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import IdentificationError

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
    """Fit ``i = u/R_M - (k_E/R_M) omega``; ``R_fixed``/``kE_fixed`` hold one of them known.

    The voltage must not be proportional to the speed (it is not while the drive
    accelerates); a rank-deficient fit raises an :class:`~sysid.errors.IdentificationError`.
    """
    u, i, omega = (np.asarray(a, float) for a in (u, i, omega))
    cov = np.zeros((2, 2))
    if R_fixed is not None and kE_fixed is not None:
        r = i - (u - kE_fixed * omega) / R_fixed
        return ElectricalFit(
            R_fixed, kE_fixed, cov, float(np.sqrt(np.mean(r**2))), len(u), ("R_M", "k_E")
        )
    if R_fixed is not None:  # i - u/R = -(k_E/R) omega
        X, y = omega[:, None], i - u / R_fixed
    elif kE_fixed is not None:  # i = (u - k_E omega) / R
        X, y = (u - kE_fixed * omega)[:, None], i
    else:
        X, y = np.column_stack([u, omega]), i
    n = np.linalg.norm(X, axis=0)
    if np.any(n == 0) or (X.shape[1] == 2 and np.linalg.svd(X / n, compute_uv=False)[-1] < 1e-6):
        raise IdentificationError(
            "current column: voltage and speed are proportional (or "
            "zero); R_M and k_E cannot be separated from these logs"
        )
    th, *_ = np.linalg.lstsq(X, y, rcond=None)
    r = y - X @ th
    s2 = float(r @ r) / max(len(y) - len(th), 1)
    C = s2 * np.linalg.inv(X.T @ X)
    if R_fixed is not None:
        R, kE = R_fixed, -th[0] * R_fixed
        cov[1, 1] = C[0, 0] * R_fixed**2
    elif kE_fixed is not None:
        R, kE = 1.0 / th[0], kE_fixed
        cov[0, 0] = C[0, 0] / th[0] ** 4
    else:
        a, b = th
        R, kE = 1.0 / a, -b / a
        G = np.array([[-1.0 / a**2, 0.0], [b / a**2, -1.0 / a]])
        cov = G @ C @ G.T
    for k, v in (("R_M", R), ("k_E", kE)):
        if not v > 0:
            raise IdentificationError(
                f"current column: the electrical fit gives {k} = {v:.4g} "
                "<= 0; check the sign of the current and of the encoder"
            )
    fixed = tuple(k for k, v in (("R_M", R_fixed), ("k_E", kE_fixed)) if v is not None)
    return ElectricalFit(float(R), float(kE), cov, float(np.sqrt(np.mean(r**2))), len(y), fixed)
