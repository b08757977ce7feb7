"""Closed-loop records: the declared controller simulated with the model (DIDIM).

When the rig file declares the controller that ran while the logs were recorded
(``[controller]``, :class:`sysid.rig.ControllerSpec`) and the logs carry its ``reference``
(encoder counts), the loop can be simulated as it ran: the model driven by the controller,
the controller driven by the logged reference and the *simulated* encoder.  Two uses:

* **DIDIM** (Gautier, Janot and Vandanjon, "A new closed-loop output error method for
  parameter identification of robot dynamics", IEEE TCST 21(2), 2013): the parameters act
  through simulated states.  Iterate: simulate the loop with ``theta_k``; fit
  ``u_logged = Phi(simulated states) theta_(k+1)`` by the inverse LS of
  :mod:`sysid.inverse` (the regressor of noise-free simulated states: no errors in
  variables); stop when ``theta`` settles; keep the iterate whose simulated controller
  voltage is closest to the logged one.  The covariance is that of the last LS
  (cluster-robust, :mod:`sysid.inverse`).
* **validation and choice**: any estimate's closed-loop simulation against a record (the
  logged voltage and encoder), on held-out logs and on the folds of :mod:`sysid.choice`.

The PD law of ``kind = "pd"`` (what the rig file states)::

    u_k = clip(kp kv (r_k - q_k) - kv omega_k, -u_limit, u_limit)
    omega_k = (qf_k - qf_(k-1))/dt,  qf_k = (q_k + q_(k-1))/2      # speed = "average2"

with ``q_k`` the encoder angle (counts times ``2 pi/cpr``; the simulation uses the simulated
angle, unquantised) and ``r_k`` the logged reference (counts, likewise); the voltage computed
at sample ``k`` acts ``input_delay`` samples later, as the logged one does.

>>> from sysid.rig import ControllerSpec
>>> spec = ControllerSpec("pd", kp=100.0, kv=0.1, u_limit=10.0)
>>> pd_voltage(spec, 1.0, 0.5, 0.4, 0.3, 1e-3)    # 100*0.1*(1-0.5) - 0.1*(0.5-0.3)/(2e-3)
-5.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from dsd_fmu.simulate import substep

from .errors import IdentificationError
from .inverse import InverseResult, inverse_ls
from .kalman import KalmanEstimate
from .model import pack_theta

__all__ = [
    "Record",
    "records",
    "simulate_record",
    "fit_didim",
    "DidimFit",
    "pd_voltage",
    "closed_loop_rms",
    "check_controller",
]


def pd_voltage(spec, r, q, q1, q2, dt) -> float:
    """The declared PD law at one sample (``q1``, ``q2``: the angle one and two samples
    before; all angles in rad)."""
    w = (q - q2) / (2.0 * dt) if spec.speed == "average2" else (q - q1) / dt
    u = spec.kp * spec.kv * (r - q) - spec.kv * w
    lim = spec.u_limit
    return float(min(max(u, -lim), lim))


@numba.njit(cache=True)
def _pd_loop(P, phi0, om0, q1, q2, ref, u_pre, steps, nsub, kp, kv, lim, off, delay, avg2, dtc):
    """The PD loop from ``(phi0, om0)``: angles, speeds and controller voltages per sample.

    ``off``: the state angle minus the encoder angle (zero + half a count); ``q1``, ``q2``:
    encoder angles before the start; ``u_pre[k]``: the applied voltage of the first
    ``delay`` samples (computed before the start)."""
    n = ref.shape[0]
    phi = np.empty(n)
    om = np.empty(n)
    uc = np.empty(n)
    p, o = phi0, om0
    for k in range(n):
        phi[k] = p
        om[k] = o
        q = p - off
        if avg2:
            w = (q - q2) / (2.0 * dtc)
        else:
            w = (q - q1) / dtc
        u = kp * kv * (ref[k] - q) - kv * w
        if u > lim:
            u = lim
        elif u < -lim:
            u = -lim
        uc[k] = u
        q2 = q1
        q1 = q
        if k + 1 < n:
            ua = uc[k - delay] if k >= delay else u_pre[k]
            h = steps[k] / nsub
            for _ in range(nsub):
                p, o = substep(p, o, ua, 0.0, P, h)
    return phi, om, uc


@dataclass
class Record:
    """One closed-loop log ready to simulate: its smoothed states, the logged controller
    voltage (as the log's column: the command at each sample), the applied voltage
    (``input_delay`` later), the reference and the encoder angle (rad), the steps."""

    name: str
    t: np.ndarray
    est: KalmanEstimate
    u_logged: np.ndarray
    u_applied: np.ndarray
    ref: np.ndarray
    q: np.ndarray
    off: float
    steps: np.ndarray
    count: float = 1.0  # rad per encoder count


def check_controller(rig, logs) -> None:
    """A declared controller needs a ``reference`` column in every log (naming the log)."""
    if rig.controller is None:
        return
    name = rig.columns.get("reference", "reference")
    for lg in logs:
        if lg.reference is None:
            raise IdentificationError(
                f"{lg.name}: missing column '{name}' (the rig file {rig.source} declares the "
                "[controller] that ran: each log needs the position reference it ran on, in "
                "encoder counts)"
            )


def records(logs, states, applied, rig) -> list[Record]:
    """The closed-loop records of the logs (``applied``: the voltage acting on each
    sample)."""
    qs = 2.0 * math.pi / rig.counts_per_rev
    out = []
    for lg, est, ua in zip(logs, states, applied):
        q = lg.counts * qs
        off = float(np.mean(est.z - q)) if est.z is not None else 0.0
        t = np.asarray(est.t, float)
        out.append(
            Record(
                lg.name,
                t,
                est,
                np.asarray(lg.voltage, float),
                np.asarray(ua, float),
                lg.reference * qs,
                q,
                off,
                np.append(np.diff(t), np.mean(np.diff(t))),
                qs,
            )
        )
    return out


def simulate_record(
    theta,
    P_template,
    rec: Record,
    spec,
    delay: int,
    a: int = 0,
    b: int | None = None,
    nsub: int = 2,
):
    """The loop simulated on samples ``[a, b)`` of a record from its smoothed state at ``a``
    (the controller's history from the encoder before ``a``): ``(phi, omega, voltage)``."""
    if spec.kind != "pd":
        raise IdentificationError(f"controller kind '{spec.kind}' cannot be simulated here")
    b = len(rec.t) if b is None else b
    P = pack_theta(theta, P_template)
    u0 = theta.get("u0", 0.0)
    dtc = float(np.mean(rec.steps))
    q = rec.q
    q1 = q[a - 1] if a >= 1 else q[a] - rec.est.omega[a] * dtc
    q2 = q[a - 2] if a >= 2 else q1 - rec.est.omega[a] * dtc
    pre = np.zeros(max(delay, 1))
    for k in range(delay):
        pre[k] = rec.u_applied[min(a + k, len(rec.u_applied) - 1)] + u0
    phi, om, uc = _pd_loop(
        P,
        float(rec.est.phi[a]),
        float(rec.est.omega[a]),
        q1,
        q2,
        rec.ref[a:b].copy(),
        pre,
        rec.steps[a:b].copy(),
        nsub,
        spec.kp,
        spec.kv,
        spec.u_limit,
        rec.off,
        delay,
        spec.speed == "average2",
        dtc,
    )
    return phi, om, uc


def closed_loop_rms(theta, P_template, recs, spec, delay, spans=None) -> tuple[float, float]:
    """RMS of the simulated controller voltage against the logged one (V) and of the
    simulated angle against the encoder (counts) over ``spans`` (``[(record, a, b)]``,
    default: every record whole)."""
    spans = spans if spans is not None else [(i, 0, len(r.t)) for i, r in enumerate(recs)]
    su, sp, n = 0.0, 0.0, 0
    for i, a, b in spans:
        r = recs[i]
        phi, _, uc = simulate_record(theta, P_template, r, spec, delay, a, b)
        if not (np.all(np.isfinite(uc)) and np.all(np.isfinite(phi))):
            return float("inf"), float("inf")
        su += float(np.sum((uc - r.u_logged[a:b]) ** 2))
        sp += float(np.sum(((phi - r.est.z[a:b]) / r.count) ** 2))
        n += b - a
    return math.sqrt(su / max(n, 1)), math.sqrt(sp / max(n, 1))


@dataclass
class DidimFit:
    """The closed-loop output-error estimate: per-volt values (all, ``theta``; the free ones
    ``names`` with ``cov`` and ``effect_to_noise`` of the last LS), the simulated voltage's
    RMS against the logged one, the iterations' costs."""

    theta: dict
    names: list
    cov: np.ndarray
    std: dict
    effect_to_noise: dict
    rms_voltage: float
    rms_counts: float
    costs: list = field(default_factory=list)
    iterations: int = 0
    inverse: InverseResult | None = None


def _sim_states(theta, P_template, recs, spec, delay, spans):
    """Simulated states of the spans as KalmanEstimates (the regressor's input)."""
    out = []
    for i, a, b in spans:
        r = recs[i]
        phi, om, uc = simulate_record(theta, P_template, r, spec, delay, a, b)
        t = r.t[a:b]
        acc = np.gradient(om, t)
        z = np.zeros_like(phi)
        out.append(
            (
                KalmanEstimate(t, phi, om, acc, z, z, z, 0.0, True, 0.0, phi),
                uc,
                r.u_logged[a:b],
                r.u_applied[a:b],
            )
        )
    return out


def fit_didim(
    recs, rig, plan, theta0, P_template, spans=None, iters: int = 25, tol: float = 1e-7, say=None
) -> DidimFit:
    """The DIDIM iteration (see the module docstring) from ``theta0`` (all per-volt values)
    on ``spans`` of the records (default: all of them)."""
    spec, delay = rig.controller, rig.input_delay
    spans = spans if spans is not None else [(i, 0, len(r.t)) for i, r in enumerate(recs)]
    template = rig.template()
    th = {n: theta0[n] for n in plan.free}
    best = last = None
    costs = []
    for it in range(iters):
        full = plan.expand(th)
        sims = _sim_states(full, P_template, recs, spec, delay, spans)
        if not all(np.all(np.isfinite(s[0].phi)) for s in sims):
            break
        cost = math.sqrt(
            sum(float(np.sum((s[1] - s[2]) ** 2)) for s in sims) / sum(len(s[1]) for s in sims)
        )
        costs.append(cost)
        if best is None or cost < best[1]:
            best = (dict(th), cost, last[2] if last else None, sims)
        if len(costs) > 3 and cost > 1.5 * min(costs):  # diverging: keep the best
            last = None
            break
        try:
            inv = inverse_ls(
                [s[0] for s in sims],
                [s[3] for s in sims],
                template,
                plan.free,
                plan.const,
                zero_speed=rig.zero_speed,
                tied=plan.tied,
            )
        except IdentificationError:
            break
        new = {n: inv.theta[n] for n in plan.free}
        change = max((abs(new[n] - th[n]) / max(abs(th[n]), 1e-12) for n in plan.free), default=0.0)
        if say:
            say(f"  DIDIM iteration {it + 1}: voltage RMS {cost:.4g} V, change {change:.2g}")
        last = (new, cost, inv, sims)
        th = new
        if change < tol:
            break
    if last is None and (best is None or best[2] is None):
        raise IdentificationError(
            "closed-loop output error: the loop simulated with the inverse estimate diverges"
        )
    # the fixed point of the iteration (the last LS); the best iterate if it diverged
    th, cost, inv, sims = last if last is not None else best
    full = plan.expand(th)
    sims = _sim_states(full, P_template, recs, spec, delay, spans)
    cost = math.sqrt(
        sum(float(np.sum((s[1] - s[2]) ** 2)) for s in sims) / sum(len(s[1]) for s in sims)
    )
    full = plan.expand(th)
    qs = 2 * math.pi / rig.counts_per_rev
    pos = (
        math.sqrt(
            sum(
                float(np.sum((s[0].phi - recs[i].est.z[a:b]) ** 2))
                for s, (i, a, b) in zip(sims, spans)
            )
            / sum(b - a for _, a, b in spans)
        )
        / qs
    )
    return DidimFit(
        full,
        list(plan.free),
        inv.cov,
        dict(inv.std),
        dict(inv.effect_to_noise),
        cost,
        pos,
        costs,
        len(costs),
        inv,
    )
