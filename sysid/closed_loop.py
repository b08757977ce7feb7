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

Other kinds are plugins, found through the entry-point group :data:`ENTRY_POINTS`
(``importlib.metadata``), so sysid simulates a controller of a package above it without
importing that package: the project's ``backstepping`` is registered by ``controllers``
(``pyproject.toml``: ``[project.entry-points."dsd.loop_controllers"]``).  An entry point
names a class of the :class:`LoopController` protocol: its rig-file keys
(:meth:`LoopController.options`, called by :func:`sysid.rig.load_rig`), what each log needs
(:meth:`LoopController.check`) and the loop simulation (:meth:`LoopController.simulate`):
the plant of the fitted per-volt parameters, a record's start state, the controller fed
the simulated encoder.

>>> from sysid.rig import ControllerSpec
>>> spec = ControllerSpec("pd", kp=100.0, kv=0.1, u_limit=10.0)
>>> pd_voltage(spec, 1.0, 0.5, 0.4, 0.3, 1e-3)    # 100*0.1*(1-0.5) - 0.1*(0.5-0.3)/(2e-3)
-5.0
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Protocol

import numba
import numpy as np

from dsd_fmu.simulate import substep

from .errors import IdentificationError
from .inverse import InverseResult, inverse_ls
from .kalman import KalmanEstimate
from .model import pack_theta

__all__ = [
    "ENTRY_POINTS",
    "LoopController",
    "PdLoop",
    "loop_kinds",
    "loop_kind",
    "loop_of",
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
def _pd_loop(P, phi0, om0, q1, q2, ref, u_pre, steps, nsub, kp, kv, lim, off, delay, avg2, dtc, u0):
    """The PD loop from ``(phi0, om0)``: angles, speeds and controller voltages per sample.

    ``off``: the state angle minus the encoder angle (zero + half a count); ``q1``, ``q2``:
    encoder angles before the start; ``u_pre[k]``: the applied voltage of the first
    ``delay`` samples (computed before the start, the offset ``u0`` included); the drive
    sees the controller's voltage plus ``u0``."""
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
            ua = uc[k - delay] + u0 if k >= delay else u_pre[k]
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
    ref: np.ndarray | None  # None: the log has no reference column (a kind not needing it)
    q: np.ndarray
    off: float
    steps: np.ndarray
    count: float = 1.0  # rad per encoder count


#: The entry-point group of the controller kinds besides the built-in ``"pd"``: each entry
#: point's name is a ``kind`` of the rig file's ``[controller]``, its object a class of the
#: :class:`LoopController` protocol.
ENTRY_POINTS = "dsd.loop_controllers"


class LoopController(Protocol):
    """A declared controller kind as DIDIM simulates it (what an entry point of
    :data:`ENTRY_POINTS` names; :class:`PdLoop` is the built-in one).

    The class reads its keys of the rig file's ``[controller]`` table; an instance (made
    from the :class:`~sysid.rig.ControllerSpec` once per rig, :func:`loop_of`) checks the
    logs and simulates the loop."""

    #: whether every log needs the ``reference`` column (the position reference, counts)
    needs_reference: bool

    @classmethod
    def options(cls, table: Mapping, source: str, base: Path) -> dict:
        """The kind's keys of ``[controller]`` (``kind`` removed) checked: a plain dict of
        TOML values (file names resolved against ``base``, the rig file's folder); an
        unknown, missing or bad key is an :class:`IdentificationError` naming ``source``
        and the key."""
        ...

    def check(self, rig, logs) -> None:
        """What each log needs beyond the ``reference`` column (its trajectory, ...):
        :class:`IdentificationError` naming the rig file, the key and the log."""
        ...

    def simulate(
        self, P: np.ndarray, u0: float, rec: Record, a: int, b: int, delay: int, nsub: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The loop on samples ``[a, b)`` of ``rec``: the plant of kernel vector ``P``
        (per-volt: ``k_m = R_M = 1``, :func:`sysid.model.pack_theta`) from the smoothed state
        at ``a``, the drive seeing the controller's voltage plus ``u0``, that voltage acting
        ``delay`` samples after the sample it is computed at (the first ``delay`` samples:
        the logged voltage, ``rec.u_applied``, plus ``u0``), ``nsub`` RK4 substeps per
        sample (:func:`dsd_fmu.simulate.substep`); the controller reads the simulated angle
        as encoder counts, ``(phi - rec.off)/rec.count`` (unquantised), from the history it
        had at ``a`` (the logged counts before it).  Returns the angles, speeds and
        controller voltages of the samples (``b - a`` each)."""
        ...


class PdLoop:
    """The built-in ``kind = "pd"`` (the module docstring; its keys are read by
    :func:`sysid.rig.load_rig`)."""

    needs_reference = True

    def __init__(self, spec):
        self.spec = spec

    @classmethod
    def options(cls, table, source, base) -> dict:  # pragma: no cover - parsed in sysid.rig
        return dict(table)

    def check(self, rig, logs) -> None:
        pass

    def simulate(self, P, u0, rec, a, b, delay, nsub):
        spec = self.spec
        dtc = float(np.mean(rec.steps))
        q = rec.q
        q1 = q[a - 1] if a >= 1 else q[a] - rec.est.omega[a] * dtc
        q2 = q[a - 2] if a >= 2 else q1 - rec.est.omega[a] * dtc
        pre = np.zeros(max(delay, 1))
        for k in range(delay):
            pre[k] = rec.u_applied[min(a + k, len(rec.u_applied) - 1)] + u0
        return _pd_loop(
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
            float(u0),
        )


#: The built-in kinds (the others: :data:`ENTRY_POINTS`).
BUILTIN = {"pd": PdLoop}


def _entry_points() -> dict:
    """The registered plugins: kind -> entry point."""
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINTS)}


def loop_kinds() -> list[str]:
    """Every kind a rig file may declare: the built-in ones, then the registered plugins."""
    return [*BUILTIN, *sorted(k for k in _entry_points() if k not in BUILTIN)]


def loop_kind(kind, source: str = "<rig>"):
    """The :class:`LoopController` class of ``kind``; an unknown kind (or one whose
    plugin is not registered or does not load) is an :class:`IdentificationError` naming
    ``source`` and the kinds available."""
    if kind in BUILTIN:
        return BUILTIN[kind]
    eps = _entry_points()
    avail = ", ".join(repr(k) for k in loop_kinds())
    if not isinstance(kind, str) or kind not in eps:
        hint = (
            f" (no plugin registered for {kind!r} in the entry-point group '{ENTRY_POINTS}'"
            "; the project's controllers package registers 'backstepping' when installed, "
            "pip install -e .)"
            if isinstance(kind, str)
            else ""
        )
        raise IdentificationError(
            f"{source}: 'controller.kind' must be one of {avail}, got {kind!r}{hint}"
        )
    try:
        cls = eps[kind].load()
    except Exception as e:  # a broken plugin: say which, not a traceback
        raise IdentificationError(
            f"{source}: controller kind {kind!r}: its plugin {eps[kind].value} "
            f"(entry-point group '{ENTRY_POINTS}') cannot be loaded: {type(e).__name__}: {e}"
        ) from None
    return cls


_LOOPS: dict = {}


def loop_of(spec, fresh: bool = False) -> LoopController:
    """The loop simulator of a declared controller: one per spec, kept; ``fresh`` makes it
    again (its files read again: :func:`check_controller` does, at each identification)."""
    key = (spec.kind, repr(spec))
    if fresh or key not in _LOOPS:
        _LOOPS[key] = loop_kind(spec.kind)(spec)
    return _LOOPS[key]


def check_controller(rig, logs) -> None:
    """A declared controller's needs of every log: the ``reference`` column (for the PD),
    what its kind checks (a trajectory per log for the backstepping), naming the log."""
    if rig.controller is None:
        return
    loop = loop_of(rig.controller, fresh=True)
    name = rig.columns.get("reference", "reference")
    for lg in logs:
        if loop.needs_reference and lg.reference is None:
            raise IdentificationError(
                f"{lg.name}: missing column '{name}' (the rig file {rig.source} declares the "
                "[controller] that ran: each log needs the position reference it ran on, in "
                "encoder counts)"
            )
    loop.check(rig, logs)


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
                None if lg.reference is None else lg.reference * qs,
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
    (the controller's history from the encoder before ``a``): ``(phi, omega, voltage)``.
    The controller is the declared kind's (:func:`loop_of`)."""
    b = len(rec.t) if b is None else b
    P = pack_theta(theta, P_template)
    return loop_of(spec).simulate(P, float(theta.get("u0", 0.0)), rec, a, b, delay, nsub)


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
    """Simulated states of the spans: ``(states, voltage, logged, applied, phi)``, the
    ``states`` (a KalmanEstimate, the regressor's input) those of each sample interval
    ``[t_k, t_k+1)`` the applied voltage is held over: the mean acceleration
    ``(omega_(k+1) - omega_k)/dt`` at the interval's mean angle and speed (the trapezoid),
    so the regressor is that of the zero-order hold.  (The point values of the samples with
    a central acceleration put ``c_M dt/2`` into the inertia, 1.5 % on the closed-loop
    benchmark's motor, and smear a jumpy controller's voltage over two samples.)"""
    out = []
    for i, a, b in spans:
        r = recs[i]
        phi, om, uc = simulate_record(theta, P_template, r, spec, delay, a, b)
        t = r.t[a:b]
        pm, wm = 0.5 * (phi[1:] + phi[:-1]), 0.5 * (om[1:] + om[:-1])
        acc = np.diff(om) / np.diff(t)
        z = np.zeros_like(pm)
        out.append(
            (
                KalmanEstimate(t[:-1], pm, wm, acc, z, z, z, 0.0, True, 0.0, pm),
                uc,
                r.u_logged[a:b],
                r.u_applied[a : b - 1],
                phi,
            )
        )
    return out


def fit_didim(
    recs,
    rig,
    plan,
    theta0,
    P_template,
    spans=None,
    iters: int = 25,
    tol: float = 1e-7,
    say=None,
    patience: int = 6,
) -> DidimFit:
    """The DIDIM iteration (see the module docstring) from ``theta0`` (all per-volt values)
    on ``spans`` of the records (default: all of them): at most ``iters`` LS steps, stopped
    when every parameter changes by less than ``tol`` (of its value, or of its standard
    error near 0), when the loop diverges, or when ``patience`` iterations found no smaller
    voltage RMS.  The estimate is the iterate (``theta0`` excluded) whose simulated
    controller voltage is closest to the logged one: the fixed point where the iteration
    settles, the best iterate where it does not (a loop through a quantised encoder maps
    nearby parameters to different count sequences, so the iteration wanders in a small
    region instead of settling).  Its covariance is that of the LS that gave it."""
    spec, delay = rig.controller, rig.input_delay
    spans = spans if spans is not None else [(i, 0, len(r.t)) for i, r in enumerate(recs)]
    template = rig.template()
    th = {n: theta0[n] for n in plan.free}
    made_by = None  # the LS that gave th (None: theta0)
    best = None  # (cost, theta, LS, sims) of the iterate with the smallest voltage RMS
    costs = []
    settled = False
    for it in range(iters + 1):
        sims = _sim_states(plan.expand(th), P_template, recs, spec, delay, spans)
        if not all(np.all(np.isfinite(s[4])) for s in sims):
            break
        cost = math.sqrt(
            sum(float(np.sum((s[1] - s[2]) ** 2)) for s in sims) / sum(len(s[1]) for s in sims)
        )
        costs.append(cost)
        if made_by is not None and (best is None or cost < best[0]):
            best = (cost, dict(th), made_by, sims)
        if settled or it == iters:
            break
        if len(costs) > 3 and cost > 1.5 * min(costs):  # diverging: keep the best
            break
        if len(costs) > patience and min(costs[-patience:]) > min(costs[:-patience]):
            break  # no better iterate for `patience` iterations (a noisy map: quantised loop)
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
        # the change against the value, or its standard error where the value is near 0 (u0)
        change = max(
            (
                abs(new[n] - th[n]) / max(abs(th[n]), float(inv.std.get(n, 0.0)), 1e-12)
                for n in plan.free
            ),
            default=0.0,
        )
        if say:
            say(f"  DIDIM iteration {it + 1}: voltage RMS {cost:.4g} V, change {change:.2g}")
        th, made_by = new, inv
        settled = change < tol
    if best is None:
        raise IdentificationError(
            "closed-loop output error: the loop simulated with the inverse estimate diverges"
        )
    cost, th, inv, sims = best
    full = plan.expand(th)
    qs = 2 * math.pi / rig.counts_per_rev
    pos = (
        math.sqrt(
            sum(
                float(np.sum((s[4] - recs[i].est.z[a:b]) ** 2)) for s, (i, a, b) in zip(sims, spans)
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
