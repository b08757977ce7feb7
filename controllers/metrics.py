"""Tracking metrics of one closed-loop run (:class:`~controllers.closed_loop.ClosedLoopResult`).

All errors are measured on the *true* plant state (the FMU's ``phi`` and ``beta``), not on
the controller's estimate.  The target is the planned end angle ``phi_final``.

Examples
--------
>>> import numpy as np
>>> t = np.arange(0, 1.001, 1e-3)
>>> settle_time(t, np.exp(-10 * t), 0.0, 1e-2)      # |x| < 0.01 from t = ln(100)/10 on
0.461
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

__all__ = [
    "Metrics",
    "compute_metrics",
    "settle_time",
    "v2_floor",
    "v2_monotone_fraction",
    "overshoot_counts",
    "metrics_table",
    "SETTLED_WINDOW",
]

#: Length of the end of a run whose mean error is ``settled_counts`` (s).
SETTLED_WINDOW = 0.05


def settle_time(t, x, target, tol) -> float:
    """First time after which ``|x - target| <= tol`` for the rest of the record (nan if never)."""
    bad = np.flatnonzero(np.abs(np.asarray(x) - target) > tol)
    if bad.size == 0:
        return float(t[0])
    if bad[-1] == len(t) - 1:
        return math.nan
    return float(t[bad[-1] + 1])


def v2_floor(counts_per_rev, dt, k1, kappa) -> float:
    """Quantisation floor of ``V2``: one count of position error and one count per sample of
    speed error, ``q^2/2 + kappa (k1 q + q/dt)^2 / 2`` with ``q = 2 pi / counts_per_rev``.

    Below it ``V2`` measures encoder quantisation and speed-estimate noise, not tracking, and
    its sample-to-sample changes are noise (0.34 nominal: 8000 counts/rev, 1 kHz, k1 = 50).
    """
    q = 2.0 * math.pi / counts_per_rev
    return 0.5 * q * q + 0.5 * kappa * (k1 * q + q / dt) ** 2


def v2_monotone_fraction(V2, saturated, floor=0.0) -> float:
    """Fraction of steps ``k -> k+1`` where ``V2`` did not increase (1.0 = monotone).

    A step counts when neither sample saturated and ``V2[k] > floor``; nan if none counts.
    """
    V2 = np.asarray(V2, float)
    ok = ~(np.asarray(saturated[:-1], bool) | np.asarray(saturated[1:], bool))
    ok &= np.isfinite(V2[:-1]) & np.isfinite(V2[1:]) & (V2[:-1] > floor)
    if not ok.any():
        return math.nan
    inc = np.diff(V2) > 0.0
    return float(1.0 - inc[ok].mean())


def overshoot_counts(phi, phi_start, phi_target, counts_per_rev) -> float:
    """Largest excursion past the target in the direction of the move, in encoder counts
    (0 if the drive never passed it).

    >>> overshoot_counts([0.0, 0.9, 1.002, 1.0], 0.0, 1.0, 2 * 3.141592653589793 / 1e-3)
    2.0
    """
    d = 1.0 if phi_target >= phi_start else -1.0
    q = 2.0 * math.pi / counts_per_rev
    past = d * (np.asarray(phi, float) - phi_target)
    return float(round(max(float(np.max(past)), 0.0) / q, 9))


@dataclass
class Metrics:
    """The table of one run (SI units; angles in rad unless the name says deg/counts)."""

    controller: str
    rms_phi: float
    max_phi: float
    rms_beta_deg: float
    max_beta_deg: float
    final_phi: float
    final_counts: float
    final_beta_deg: float
    t_within_count: float
    u_peak: float
    u_rms: float
    t_saturated: float
    V2_max: float
    V2_final: float
    V2_monotone: float
    V2_floor: float
    overshoot_counts: float = 0.0
    settled_counts: float = math.nan
    t_late: float = math.nan
    governor_lag: float = 0.0
    rms_phi_tracked: float = math.nan

    def to_dict(self):
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in asdict(self).items()
        }


def compute_metrics(r) -> Metrics:
    """Metrics of a :class:`ClosedLoopResult` ``r``.

    The tracking errors run over the whole record (the move and the settling time after it);
    ``final_*`` is at the last sample; ``t_within_count`` is when ``|phi - phi_target|``
    stays below one encoder count; ``t_saturated`` sums the samples whose unclipped voltage
    exceeded the supply; ``V2_monotone`` is :func:`v2_monotone_fraction` on the true state above
    :func:`v2_floor` (eq. 22 promises 1.0 where nothing saturates).

    ``overshoot_counts`` is :func:`overshoot_counts`; ``settled_counts`` the mean error over the
    last :data:`SETTLED_WINDOW` s (where a drive dithering under encoder noise settled);
    ``t_late`` is ``t_within_count`` minus the planned end, the time lost against the plan;
    ``governor_lag`` the time the reference governor gave up (``r.meta["governor_lag"]``, 0
    without a governor) and ``rms_phi_tracked`` the RMS error against the reference the
    controller tracked (``r.meta["phi_tracked"]``: the governed one; without it the plan's).
    """
    dt = float(r.t[1] - r.t[0])
    e = r.phi - r.phi_d
    eb = np.degrees(r.beta - r.beta_d)
    q = 2.0 * math.pi / r.counts_per_rev
    u = r.u[:-1]
    V2 = r.V2
    floor = v2_floor(r.counts_per_rev, dt, r.k1, r.kappa)
    n_end = max(1, int(round(SETTLED_WINDOW / dt)))
    phi_tr = np.asarray(r.meta.get("phi_tracked", r.phi_d), float)
    t_in = settle_time(r.t, r.phi, r.phi_target, q)
    return Metrics(
        controller=r.controller,
        rms_phi=float(np.sqrt(np.mean(e**2))),
        max_phi=float(np.max(np.abs(e))),
        rms_beta_deg=float(np.sqrt(np.mean(eb**2))),
        max_beta_deg=float(np.max(np.abs(eb))),
        final_phi=float(r.phi[-1] - r.phi_target),
        final_counts=float((r.phi[-1] - r.phi_target) / q),
        final_beta_deg=float(eb[-1]),
        t_within_count=t_in,
        u_peak=float(np.max(np.abs(u))),
        u_rms=float(np.sqrt(np.mean(u**2))),
        t_saturated=float(np.count_nonzero(r.saturated[:-1]) * dt),
        V2_max=float(np.max(V2)),
        V2_final=float(V2[-1]),
        V2_monotone=v2_monotone_fraction(V2, r.saturated, floor),
        V2_floor=floor,
        overshoot_counts=overshoot_counts(r.phi, r.phi[0], r.phi_target, r.counts_per_rev),
        settled_counts=float(np.mean(r.phi[-n_end:] - r.phi_target) / q),
        t_late=float(t_in - r.t_final),
        governor_lag=float(r.meta.get("governor_lag", 0.0)),
        rms_phi_tracked=float(np.sqrt(np.mean((r.phi - phi_tr) ** 2))),
    )


def metrics_table(metrics) -> pd.DataFrame:
    """One row per :class:`Metrics` (index: controller)."""
    return pd.DataFrame([m.to_dict() for m in metrics]).set_index("controller")
