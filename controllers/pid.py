"""PD + feed-forward baseline, tuned with python-control on the model linearised mid-regime.

Linear model: at the middle of a regime's crank interval (``alpha = 0`` for regime 1,
``alpha = pi`` for regime 2) ``dg/dalpha = 0``, so the ``omega^2`` term of the finite-form
dynamics has no first-order effect and the rotor angle obeys ::

    M phi'' = K_Mb u - c phi',   M = J_M + J_G g^2,  c = K_Ma + b_G g^2   (g = g(alpha_mid))

(dry friction is a constant torque along a move: the feed-forward carries it).

Control law (one per move, gains of the move's regime)::

    u_k+1 = u_d(t_k+1) + Kp (phi_d(t_k) - phi_hat_k) + Kd (omega_d(t_k) - omega_hat_k)

with the planned voltage ``u_d`` as feed-forward, the same causal Kalman filter as the
backstepping controller for ``(phi_hat, omega_hat)``, and the same one-sample computation delay
(the feedback computed at ``t_k`` is applied from ``t_k+1``), saturated to ``u_supply``.

Tuning (:func:`tune_pd`): the gains place the continuous closed-loop poles of the linear model
where the backstepping error dynamics have theirs (``s = -k1, -k2``: the same bandwidth, a fair
comparison); python-control then builds the *sampled* loop (ZOH plant, one-sample delay, the
steady-state Kalman filter as a linear system) and computes its gain and phase margins.  If the
phase margin falls below ``pm_min`` (45 deg) the bandwidth is reduced until it does not.

Examples
--------
>>> from dsd_fmu.params import nominal
>>> t = tune_pd(nominal(), regime=1)
>>> t.phase_margin_deg > 45 and t.gain_margin_db > 6
True
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np

from dsd_fmu import kinematics as kin

from dsd_fmu.dynamics import terms_nb

from .backstepping import ReferenceTable, make_estimator
from .closed_loop import sample_means
from .governor import DEFAULT_RECOVERY, max_feasible_rate, table_at

if TYPE_CHECKING:
    import control

__all__ = ["PDTuning", "linear_model", "tune_pd", "kalman_gain", "PDFeedForward"]


def _mid_alpha(params, regime):
    return 0.0 if regime == 1 or params.fixed_ratio else math.pi


def linear_model(params, regime=1) -> control.TransferFunction:
    """``phi(s)/u(s) = K_Mb / (s (M s + c))`` at the middle of ``regime``."""
    import control  # lazily: python-control loads matplotlib (~2 s at start-up)

    m = params.motor
    K_G = params.geometry.K_G
    link = params.link(regime)
    if params.fixed_ratio:
        g = 1.0 / params.geometry.K_D
    else:
        g = float(kin.g(_mid_alpha(params, regime), params.geometry.lam))
    M = m.J_M + link.J / K_G**2 * g * g
    c = m.b_M + m.k_E * m.k_m / m.R_M + link.b / K_G**2 * g * g
    return control.tf([m.k_m / m.R_M], [M, c, 0.0])


def kalman_gain(params, dt, n=4000) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state ``(F, K)`` of the controller's Kalman filter: the transition and the gain
    :func:`sysid.kalman.predict_update` applies after ``n`` steps (converged)."""
    est = make_estimator(params, dt)
    est.step(0, dt)
    for _ in range(n + 1):
        est.step(0, dt)
    return np.array(est.F, float), np.array(est.K, float)


def _estimator_ss(params, dt):
    """Kalman filter as a linear system: measured phi -> (phi_hat, omega_hat), posterior."""
    import control  # lazily: python-control loads matplotlib (~2 s at start-up)

    F, K = kalman_gain(params, dt)
    H = np.array([[1.0, 0.0, 0.0]])
    A = (np.eye(3) - K @ H) @ F
    # x_k|k = A x_k-1|k-1 + K z_k  ->  output y_k = C x_k|k = C A x + C K z
    C = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    return control.ss(A, K, C @ A, C @ K, dt)


@dataclass
class PDTuning:
    """Gains and margins of one regime's PD loop (sampled, with delay and Kalman filter)."""

    regime: int
    Kp: float
    Kd: float
    wn: float
    zeta: float
    gain_margin_db: float
    phase_margin_deg: float
    w_gain_crossover: float
    w_phase_crossover: float
    M: float
    c: float

    def to_dict(self):
        return asdict(self)


def loop_transfer(params, regime, Kp, Kd, dt) -> control.StateSpace:
    """Sampled open loop ``L(z) = [Kp Kd] E(z) z^-1 P_zoh(z)`` (break at the plant input)."""
    import control  # lazily: python-control loads matplotlib (~2 s at start-up)

    Pd = control.c2d(control.ss(linear_model(params, regime)), dt, "zoh")
    delay = control.tf([1.0], [1.0, 0.0], dt)
    E = _estimator_ss(params, dt)
    Ck = control.ss(np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((1, 0)), [[Kp, Kd]], dt)
    return control.series(Pd, control.ss(delay), E, Ck)


def tune_pd(params, regime=1, dt=None, pm_min=45.0) -> PDTuning:
    """PD gains for ``regime`` (pole placement at ``-k1, -k2``) and their sampled margins."""
    import control  # lazily: python-control loads matplotlib (~2 s at start-up)

    dt = float(dt if dt is not None else 1.0 / params.experiment.sample_rate)
    G = linear_model(params, regime)
    b = float(G.num[0][0][-1])
    M, c = (float(v) for v in G.den[0][0][:2])
    k1, k2 = params.backstepping.k1, params.backstepping.k2
    wn, zeta = math.sqrt(k1 * k2), (k1 + k2) / (2.0 * math.sqrt(k1 * k2))
    for _ in range(40):
        Kp = M * wn * wn / b
        Kd = max((2.0 * zeta * wn * M - c) / b, 0.0)
        L = loop_transfer(params, regime, Kp, Kd, dt)
        with warnings.catch_warnings():  # python-control falls back to its FRD method
            warnings.simplefilter("ignore")
            gm, pm, wpc, wgc = control.margin(L)
        if pm >= pm_min:
            break
        wn *= 0.9
    gm_db = 20.0 * math.log10(gm) if np.isfinite(gm) and gm > 0 else math.inf
    return PDTuning(regime, Kp, Kd, wn, zeta, gm_db, float(pm), float(wgc), float(wpc), M, c)


class PDFeedForward:
    """PD on the Kalman estimate plus the planned voltage as feed-forward (see module doc).

    With ``governor=True`` (name ``pd_ff_gov``) the reference governor of
    :mod:`controllers.governor` slows the reference along its path when the demand would
    exceed the supply; governed, the feed-forward is the controller's model inverted along the
    governed reference (the planned voltage is only valid at the plan's speed).  Idle (and the
    voltages those of ``governor=False``) until a demand exceeds the supply.
    """

    name = "pd_ff"

    def __init__(
        self,
        params,
        trajectory,
        *,
        regime=None,
        dt=None,
        estimator=None,
        tuning=None,
        t0=0.0,
        governor=False,
        recovery=DEFAULT_RECOVERY,
    ):
        self.params = params
        self.dt = float(dt if dt is not None else 1.0 / params.experiment.sample_rate)
        regime = regime if regime is not None else trajectory.meta.get("regime", 1)
        if not isinstance(regime, int):
            regime = int(regime[0])
        self.tuning = tuning if tuning is not None else tune_pd(params, regime, self.dt)
        self.Kp, self.Kd = self.tuning.Kp, self.tuning.Kd
        self.u_supply = float(params.experiment.u_supply)
        self.trajectory = trajectory
        self.ref = ReferenceTable(trajectory, self.dt, t0)
        self._ff_table = sample_means(trajectory, self.dt, t0).tolist()
        self.t0 = float(t0)
        self.estimator = estimator if estimator is not None else make_estimator(params, self.dt)
        self.governor = bool(governor)
        self.recovery = float(recovery)
        if self.governor:
            self.name = "pd_ff_gov"
        self.P = params.vector()
        self._K_Mb = params.motor.k_m / params.motor.R_M
        from .backstepping import default_omega_eps

        self._eps = default_omega_eps(params)
        self.u = self.u_next = 0.0
        self.saturated = self._sat_next = False
        self.phi_hat = self.omega_hat = math.nan
        self.lag, self.r = 0.0, 1.0
        self._t_last = None

    @property
    def governed(self) -> bool:
        return not (self.lag == 0.0 and self.r == 1.0)

    def _ff(self, t):
        """Mean planned voltage over the sample starting at ``t``."""
        k = int(round((t - self.t0) / self.dt))
        return self._ff_table[k] if 0 <= k < len(self._ff_table) else 0.0

    def step(self, t, counts):
        """Read the encoder at ``t``; return the voltage applied on ``[t, t + dt)``."""
        first = self._t_last is None
        dt = self.dt if first else t - self._t_last
        if abs(dt - self.dt) <= 1e-9 * self.dt:
            dt = self.dt  # rounding of t: keep the filter's F and Q (rebuilt on a change)
        self._t_last = t
        phi, om = self.estimator.step(counts, dt)
        self.phi_hat, self.omega_hat = float(phi), float(om)
        if first:  # the loop ran before the move, at rest (see Backstepping.step)
            self.u, self.saturated = self._law(phi, om, t, t)
        else:
            self.u, self.saturated = self.u_next, self._sat_next
        if not self.governed:
            self.u_next, self._sat_next = self._law(phi, om, t, t + self.dt)
            if not (self.governor and self._sat_next):
                return self.u
        self.u_next, self._sat_next = self._governed_law(phi, om, t)
        return self.u

    def _law(self, phi, om, t_meas, t_apply):
        pd_, od, _ = self.ref.at(t_meas)
        u = self._ff(t_apply) + self.Kp * (pd_ - phi) + self.Kd * (od - om)
        lim = self.u_supply
        return (lim if u > lim else (-lim if u < -lim else u)), (u > lim or u < -lim)

    def _governed_law(self, phi, om, t):
        """PD on the governed reference at ``t``, the model's inverse along it at the middle
        of the sample the voltage is held over; the path speed from the quadratic demand."""
        ref, dt, h = self.ref, self.dt, 0.5 * self.dt
        x = (t - ref.t0) / h - self.lag / h
        pd_, od, _ = table_at(*ref.arrays, x, h)
        fb = self.Kp * (pd_ - phi) + self.Kd * (self.r * od - om)
        pa, oa, aa = table_at(*ref.arrays, x + 3.0, h)  # t + 1.5 dt on the path
        M, A1, F = terms_nb(pa, oa, 0.0, 0.0, self.P)
        _, Am, _ = terms_nb(pa, -oa, 0.0, 0.0, self.P)
        lin, quad = 0.5 * (A1 - Am), 0.5 * (A1 + Am)  # A0(r oa) = r lin + r^2 quad
        s = math.tanh(oa / self._eps)
        Kb = self._K_Mb
        a2 = (M * aa - quad) / Kb
        a1 = (M * oa / dt - lin) / Kb
        a0 = (-M * self.r * oa / dt + F * s) / Kb + fb
        lim = self.u_supply
        r, ok = max_feasible_rate(a2, a1, a0, lim, min(1.0, self.r + self.recovery * dt))
        u = (a2 * r + a1) * r + a0
        self.r, self.lag = r, self.lag + (1.0 - r) * dt
        return (lim if u > lim else (-lim if u < -lim else u)), not ok
