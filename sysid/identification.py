"""The identification pipeline behind ``dsd identify``: logs + rig -> parameter file.

:func:`identify` composes stage functions, each returning a small typed result (each timed
in :attr:`Identification.timing` under the stage's name):

1. ``read`` (:func:`read_logs` -> :class:`LogSet`): read and validate the logs
   (:mod:`sysid.logs`), unwrap counter rollovers.
2. ``smooth`` (:func:`smooth_logs` -> :class:`SmoothedLogs`): RTS-smoothed angle, speed,
   acceleration per log (:mod:`sysid.kalman`), the voltage acting on each sample.
3. ``electrical`` (:func:`electrical_scale` -> :class:`Scale`): with a ``current`` column,
   ``R_M`` and ``k_E`` (and ``k_m = k_E``) from ``u = R_M i + k_E omega``
   (:mod:`sysid.electrical`); otherwise the rig file must fix ``motor.R_M`` (the scale cannot
   be seen in voltage and position alone).
4. ``inverse`` (:func:`inverse_stage` -> :class:`InverseStage`): the rig's fixed values per
   volt, weighted inverse-dynamics LS of the others (:mod:`sysid.inverse`), detection of
   parameters seen only in combination (:mod:`sysid.identifiability`).
5. ``output_error`` (:func:`output_error_stage` -> :class:`~sysid.output_error.OutputErrorFit`):
   refinement by simulation (:mod:`sysid.output_error`), covariance.
6. to physical values (:func:`to_physical` -> :class:`Physical`): the parameter table and the
   combinations; then the parameter file with its ``[identification]`` table
   (:func:`parameter_file`).
7. ``validate`` (optional, :func:`validate`): the identified model on a held-out log, fit
   percent.

The per-volt estimates are scaled to physical values with ``K_Mb = k_m / R_M`` and the power
of ``K_G`` of :mod:`sysid.model`; standard errors combine both by the delta method (the
electrical and mechanical fits use different equations, their errors are treated as
independent).

Examples
--------
A rig whose scale is neither measured (no current) nor fixed is refused, naming the rig file:

>>> import tempfile, pathlib
>>> from sysid.rig import RIG_EXAMPLE, load_rig
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> _ = (d / "rig.toml").write_text(RIG_EXAMPLE.replace("motor.R_M = 2.3", ""))
>>> rig = load_rig(d / "rig.toml")
>>> electrical_scale(LogSet([], []), SmoothedLogs([], []), rig)   # doctest: +ELLIPSIS
Traceback (most recent call last):
...
sysid.errors.IdentificationError: .../rig.toml: the scale of the drive cannot be identified ...
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from dsd_fmu.params import POSITIVE_FLOOR, ParamError, field_of

from .electrical import ElectricalFit, fit_electrical
from .errors import IdentificationError
from .inverse import InverseResult, inverse_ls
from .kalman import KalmanEstimate, smooth_log
from .logs import Log, read_log
from .model import physical_name
from .output_error import OutputErrorFit, fit_output_error, side_by_side, simulate_log
from .choice import Choice, Criterion, decide, held_out_folds
from .physical import SCALE, Plan, _row, make_plan, physical_table, scale_mode
from .zero import shifted
from .rig import Rig

__all__ = [
    "Identification",
    "identify",
    "validate",
    "fit_percent",
    "applied_voltage",
    "Validation",
    "LogSet",
    "SmoothedLogs",
    "Scale",
    "InverseStage",
    "Physical",
    "read_logs",
    "smooth_logs",
    "electrical_scale",
    "fixed_per_volt",
    "inverse_stage",
    "output_error_stage",
    "to_physical",
    "parameter_file",
]

_NO_SAY = lambda line: None


def applied_voltage(log: Log, delay: int) -> np.ndarray:
    """The voltage acting on each sample: the log's voltage ``delay`` samples earlier.

    >>> lg = Log("a.csv", np.arange(4.0), np.array([1.0, 2.0, 3.0, 4.0]), np.zeros(4))
    >>> applied_voltage(lg, 1)
    array([1., 1., 2., 3.])
    """
    u = log.voltage
    if delay == 0:
        return u.copy()
    return np.concatenate([np.full(delay, u[0]), u[:-delay]])


def fit_percent(y, yhat) -> float:
    """Fit percent, ``100 (1 - |y - yhat| / |y - mean(y)|)`` (NRMSE; 100 = perfect).

    >>> fit_percent([0.0, 1.0, 2.0], [0.0, 1.0, 2.5])
    64.64466094067262
    """
    y, yhat = np.asarray(y, float), np.asarray(yhat, float)
    den = np.linalg.norm(y - y.mean())
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / den)) if den > 0 else float("nan")


# ---- stage results ---------------------------------------------------------------------------
@dataclass(frozen=True)
class LogSet:
    """Stage ``read``: the validated logs and their notes (counter rollovers)."""

    logs: list[Log]
    notes: list[str]


@dataclass(frozen=True)
class SmoothedLogs:
    """Stage ``smooth``: per log the smoothed states and the voltage acting on each sample."""

    states: list[KalmanEstimate]
    voltages: list[np.ndarray]
    # per log: samples whose applied voltage is unknown (a command the drive clipped), or None
    unknown: list | None = None


@dataclass(frozen=True)
class Scale:
    """Stage ``electrical``: the motor constants known before the mechanical fit.

    ``R_M``, ``k_E``, ``k_m`` are fixed or measured (a current column; ``k_m = k_E`` in SI
    units when only one is known) or None; the mechanical fit gives the rest
    (:mod:`sysid.physical`).  ``cov`` is the covariance of ``(R_M, k_E)`` of the electrical
    fit; ``fixed`` the rig's ``[fixed]`` values.
    """

    R_M: float | None
    k_E: float | None
    k_m: float | None
    cov: np.ndarray
    electrical: ElectricalFit | None
    fixed: Mapping

    @property
    def K_Mb(self) -> float | None:
        """``k_m / R_M``, the torque per volt (None while unknown)."""
        return None if self.k_m is None or self.R_M is None else self.k_m / self.R_M


@dataclass(frozen=True)
class InverseStage:
    """Stage ``inverse``: which per-volt parameters are fitted, which held, and the fit.

    ``fixed`` holds the rig's fixed values per volt and 0 for the ``lumped`` ones (a
    parameter only seen together with its representative ``lumped[name]``); ``plan`` the
    whole :class:`~sysid.physical.Plan` (values tied to a fitted scale too).
    """

    names: list[str]
    free: list[str]
    fixed: dict[str, float]
    lumped: dict[str, str]
    result: InverseResult
    plan: Plan | None = None


@dataclass(frozen=True)
class Physical:
    """The physical parameter table: rows (name, estimate, std_error, ci95_low, ci95_high,
    status, effect_to_noise, note), the combinations, the values for the parameter file."""

    scale: Scale
    table: list[dict]
    combos: list[dict]
    values: dict[str, float]
    offset_torque: tuple | None = None  # (estimate, std) N m at the motor shaft


@dataclass
class Validation:
    """The identified model on a held-out log: simulated over the whole log from its first
    smoothed state (``fit_percent_position``, ``fit_percent_speed``, ``rms_counts``), and
    segment by segment as fitted (``segment`` s, each from its smoothed start:
    ``fit_percent_segments`` of the motion within the segments, ``rms_counts_segments``).
    An integrating axis in closed loop drifts in a whole-log open-loop simulation; the
    segment-wise numbers are its prediction skill."""

    name: str
    fit_percent_position: float
    fit_percent_speed: float
    rms_counts: float
    t: np.ndarray
    measured: np.ndarray
    simulated: np.ndarray
    speed_smoothed: np.ndarray
    speed_simulated: np.ndarray
    fit_percent_segments: float = float("nan")
    rms_counts_segments: float = float("nan")
    segment: float = float("nan")
    simulated_segments: np.ndarray | None = None
    encoder_zero: float = float("nan")  # fitted on this log when the rig says "estimate"
    # with a declared controller: the loop simulated from the logged reference (no drift)
    closed_loop_fit_position: float = float("nan")
    closed_loop_fit_voltage: float = float("nan")
    closed_loop_rms_voltage: float = float("nan")
    closed_loop_simulated: np.ndarray | None = None
    closed_loop_voltage: np.ndarray | None = None


def segment_fit(z, sim, starts) -> float:
    """Fit percent of the motion within segments: ``z`` and ``sim`` taken relative to the
    simulated start of each segment (``starts``: first samples), so a log's total travel
    does not count, only what the model predicts over each segment.

    >>> z = np.array([0.0, 1.0, 2.0, 10.0, 12.0, 14.0]); starts = np.array([0, 3])
    >>> sim = np.array([0.0, 1.1, 2.2, 10.0, 12.2, 14.4])       # 10 % too fast
    >>> segment_fit(z, z, starts), round(segment_fit(z, sim, starts), 3)
    (100.0, 85.256)
    """
    z, sim = np.asarray(z, float), np.asarray(sim, float)
    idx = np.repeat(np.asarray(starts), np.diff(np.append(starts, len(z))))
    return fit_percent(z - sim[idx], sim - sim[idx])


@dataclass
class Identification:
    """Everything ``dsd identify`` found; :attr:`params` is the identified parameter set."""

    params: object
    table: list  # rows: dict(name, estimate, std_error, ci95_low, ci95_high, ...)
    combos: list  # rows: dict(expression, estimate, std_error, unit)
    rig: Rig
    logs: list
    states: list
    voltages: list
    electrical: ElectricalFit | None
    inverse: InverseResult
    oe: OutputErrorFit
    timing: dict
    notes: list = field(default_factory=list)
    validation: list = field(default_factory=list)
    offset_torque: tuple | None = None  # (estimate, std) N m at the motor shaft
    P_template: np.ndarray | None = None  # the rig's kernel vector (geometry for simulation)
    oe_segment: float = 0.5  # output-error segment length (s)
    choice: Choice | None = None  # which estimate is reported, and why
    theta: dict | None = None  # the reported per-volt values (None: oe.theta)
    closed_loop: object | None = None  # ClosedLoop (records, DIDIM fit) with a controller
    plan: Plan | None = None  # what was fitted, held, tied, lumped (sysid.physical.Plan)

    def to_pandas(self) -> pd.DataFrame:
        """The parameter table: name, estimate, std_error, ci95_low, ci95_high, status, note
        (of the reported method, :attr:`choice`), then per method ``inverse_estimate``,
        ``inverse_std_error``, ``inverse_ci95_low``, ``inverse_ci95_high`` and the same for
        ``output_error`` (and ``didim`` with a declared controller)."""
        return pd.DataFrame(self.table)

    @property
    def reported(self) -> dict:
        """The per-volt values of the reported estimate (what the parameter file holds)."""
        return self.theta if self.theta is not None else self.oe.theta

    def draw_plants(self, n: int, rng=None):
        """``n`` plants drawn from the reported estimate and its covariance
        (:func:`sysid.uncertainty.draw_plants`, a :class:`~sysid.uncertainty.PlantDraws`)."""
        from .uncertainty import draw_plants

        return draw_plants(self, n, rng)

    def simulated(self, i, segment=None):
        """Simulated angle of log ``i`` with the reported estimate: segment-wise with
        ``segment`` seconds (as fitted with ``self.oe_segment``), or over the whole log from
        its first smoothed state (None)."""
        return simulate_log(
            self.reported, self.P_template, self.states[i], self.voltages[i], segment=segment
        )[0]


# ---- stages --------------------------------------------------------------------------------
@contextlib.contextmanager
def _about_rig(rig):
    """Name the rig file in an error of the physical values that does not name it."""
    try:
        yield
    except IdentificationError as e:
        if rig.source in str(e):
            raise
        raise IdentificationError(f"{rig.source}: {e}", e.code) from None


@contextlib.contextmanager
def _about(logs):
    """Name the logs in an identification error raised by the numerics."""
    try:
        yield
    except IdentificationError as e:
        names = ", ".join(lg.name for lg in logs)
        raise IdentificationError(f"{names}: {e}", e.code) from None


def read_rig_log(path, rig: Rig | None = None) -> Log:
    """One log read as the rig writes it (:func:`sysid.logs.read_log` with the rig's
    ``[columns]``, ``voltage_scale``, ``sample_rate`` and the log's ``[logs."NAME"]`` part).
    """
    if rig is None:
        return read_log(path)
    from pathlib import Path

    opt = rig.options_of(Path(path).name)
    rate = rig.known.get("experiment.sample_rate")
    return read_log(
        path,
        columns=rig.columns,
        voltage_scale=rig.voltage_scale,
        start=opt.start,
        stop=opt.stop,
        sample_rate=rate,
        rig=rig.source,
    )


def read_logs(paths, say=_NO_SAY, rig: Rig | None = None, also=()) -> LogSet:
    """Stage ``read``: every log read and validated (:func:`read_rig_log`); a
    ``[logs."NAME"]`` table of the rig that names no file beside the logs (``paths`` and
    ``also``, the held-out ones) is a note (a typo?)."""
    from pathlib import Path

    logs = [read_rig_log(p, rig) for p in paths]
    notes = [n for lg in logs for n in lg.notes]
    if rig is not None:
        from .closed_loop import check_controller

        check_controller(rig, logs)
        dirs = {Path(p).parent for p in (*paths, *also)}
        notes += [
            f'{rig.source}: [logs."{n}"] names no file beside the logs given'
            for n in rig.log_options
            if not any((d / n).exists() for d in dirs)
        ]
    for n in notes:
        say(n)
    return LogSet(logs, notes)


#: Relative jitter of the stamps below which a log is taken as uniformly sampled, and above
#: which the time base is said on stderr (a few % of the period).
JITTER_IGNORED, JITTER_NOTE = 1e-4, 0.02


def time_base(lg: Log, counts_per_rev: int, zero: float) -> tuple[KalmanEstimate, str | None]:
    """The smoothed states of a log on its time stamps, or, when they jitter and the encoder
    agrees better with uniform sampling (the Kalman filter's likelihood, both maximised over
    the jerk density), on the uniform grid fitted to them; a note above
    :data:`JITTER_NOTE` of the period.

    A jittered stamp either is when the sample was taken (integrate on it) or is a noisy
    record of a uniformly clocked sample (use the grid); the encoder tells which.
    """
    est = smooth_log(lg.t, lg.counts, counts_per_rev, phi_offset=zero)
    jit = lg.jitter
    if jit <= JITTER_IGNORED:
        return est, None
    k = np.arange(len(lg), dtype=float)
    T, t0 = np.polyfit(k, lg.t, 1)
    grid = smooth_log(t0 + T * k, lg.counts, counts_per_rev, phi_offset=zero)
    uniform = grid.log_likelihood > est.log_likelihood
    note = None
    if jit > JITTER_NOTE:
        dev = float(np.max(np.abs(lg.t - (t0 + T * k))))
        how = (
            f"uniform sampling: identified on the grid {t0:g} s + k {T * 1e3:.6g} ms "
            f"(stamps up to {dev * 1e3:.3g} ms from it)"
            if uniform
            else "the logged stamps: the model is integrated on them"
        )
        note = (
            f"{lg.name}: sample intervals jitter by up to {100 * jit:.0f} % of the "
            f"{T * 1e3:.4g} ms period; the encoder agrees better with {how} (Kalman "
            f"log-likelihood {max(grid.log_likelihood, est.log_likelihood):.6g} against "
            f"{min(grid.log_likelihood, est.log_likelihood):.6g})"
        )
    return (grid if uniform else est), note


def _zero(rig: Rig, lg: Log) -> float:
    """The log's encoder zero (rad); 0 for one to be estimated (:mod:`sysid.zero`)."""
    z = rig.zero_of(lg.name)
    return 0.0 if isinstance(z, str) else z


def _estimated(rig: Rig, logs) -> list[int]:
    """The logs whose encoder zero the rig file asks to estimate."""
    return [i for i, lg in enumerate(logs) if rig.zero_of(lg.name) == "estimate"]


@dataclass(frozen=True)
class Zeros:
    """Stage ``encoder_zero``: the coarse zero (rad) of each log to estimate, the states
    shifted by it, and for the ambiguous logs another zero that fits about as well."""

    coarse: dict[int, float]
    smoothed: SmoothedLogs
    rivals: dict[int, float] = field(default_factory=dict)


def zero_stage(
    logset: LogSet, smoothed: SmoothedLogs, rig: Rig, scale: Scale, offset: bool, say=_NO_SAY
) -> Zeros:
    """Stage ``encoder_zero``: a coarse zero for every log with ``encoder_zero =
    "estimate"`` (:func:`sysid.zero.coarse_zeros`); the output-error fit refines them.  On a
    fixed-ratio drive the angle does not enter the dynamics: nothing to estimate (a note)."""
    from .zero import coarse_zeros

    idx = _estimated(rig, logset.logs)
    if not idx:
        return Zeros({}, smoothed)
    if rig.fixed_ratio:
        note = (
            f'{rig.source}: encoder_zero = "estimate" on a fixed-ratio drive: the angle '
            "does not enter its dynamics, the zero is taken as 0 ("
            + ", ".join(logset.logs[i].name for i in idx)
            + ")"
        )
        logset.notes.append(note)
        say(note)
        return Zeros({}, smoothed)
    plan = _plan(rig, scale, offset)
    with _about([logset.logs[i] for i in idx]):
        coarse, rivals = coarse_zeros(
            smoothed.states, smoothed.voltages, rig.template(), plan, idx, rig.zero_speed, rig.K_G
        )
    for i, z in coarse.items():
        say(f"encoder zero of {logset.logs[i].name}: {z:.4g} rad (coarse, inverse LS)")
    states = [shifted(st, coarse.get(i, 0.0)) for i, st in enumerate(smoothed.states)]
    return Zeros(coarse, SmoothedLogs(states, smoothed.voltages, smoothed.unknown), rivals)


def zero_rows(
    logs, zeros: Zeros, oe: OutputErrorFit, rig: Rig, notes=None, say=_NO_SAY
) -> list[dict]:
    """Table rows ``encoder_zero[LOG]`` of the estimated zeros (coarse + the output-error
    offset, in ``[0, 2 pi K_G)``, with the output-error interval); a warning where the 95 %
    interval spans more than :data:`sysid.zero.WEAK_CRANK_DEG` of crank."""
    from .zero import WEAK_CRANK_DEG, period

    rows = []
    P = period(rig.K_G)
    for i, z0 in zeros.coarse.items():
        d = oe.zeros[i] if oe.zeros else 0.0
        sd = oe.zero_std[i] if oe.zero_std else float("nan")
        z = (z0 + d) % P
        half = 1.96 * sd / rig.K_G * 180.0 / math.pi  # degrees of crank
        rival = zeros.rivals.get(i)
        weak = not np.isfinite(sd) or half > WEAK_CRANK_DEG or rival is not None
        also = f"; {rival:.4g} rad fits about as well" if rival is not None else ""
        note = f"rotor angle at count 0; 95 % interval +-{half:.2g} deg of crank{also}" + (
            "; the data cannot pin it down" if weak else ""
        )
        rows.append(
            _row(f"encoder_zero[{logs[i].name}]", z, sd, "weak" if weak else "identified", note)
        )
        if weak:
            msg = (
                f"warning: {logs[i].name}: encoder_zero = {z:.4g} rad, 95 % interval "
                f"+-{half:.2g} deg of crank{also}: the data cannot pin it down (the crank "
                "must turn through its range while the drive moves)"
            )
            if notes is not None:
                notes.append(msg)
            say(msg)
    return rows


def smooth_logs(logset: LogSet, rig: Rig, say=_NO_SAY) -> SmoothedLogs:
    """Stage ``smooth``: RTS-smoothed states per log (:func:`time_base`: on the stamps or a
    uniform grid) and the voltage acting on each sample (the logged one
    ``rig.input_delay`` samples later)."""
    states = []
    # the logs are independent (the filter's kernels release the GIL), taken in log order
    bases = side_by_side(lambda lg: time_base(lg, rig.counts_per_rev, _zero(rig, lg)), logset.logs)
    for lg, (est, note) in zip(logset.logs, bases):
        if note:
            logset.notes.append(note)
            say(note)
        states.append(est)
        say(f"smoothed {lg.name}: {len(lg)} samples, jerk density {states[-1].jerk_psd:.3g}")
    supplied = [_supplied(lg, rig, logset.notes, say) for lg in logset.logs]
    return SmoothedLogs(states, [u for u, _ in supplied], [m for _, m in supplied])


def _supplied(lg: Log, rig: Rig, notes=None, say=_NO_SAY) -> tuple[np.ndarray, np.ndarray | None]:
    """The voltage acting on each sample and the mask of samples where it is unknown.

    A log holding commands beyond the supply ``experiment.u_supply`` (more than 2 % over: an
    unsaturated controller output the drive clipped) is clipped to it, and the samples
    beyond it are marked unknown: what a drive applies at full duty is not what it was told,
    nor exactly the supply (its current limit, its drop), and it was not measured.  The fit
    leaves them out (the inverse LS drops them, the output error the segments holding them);
    a note says so.  Logged noise around the supply is left as it is (mask None)."""
    u = applied_voltage(lg, rig.input_delay)
    lim = rig.known.get("experiment.u_supply")
    if lim is None or not np.any(np.abs(u) > 1.02 * lim):
        return u, None
    over = np.abs(u) > lim
    note = (
        f"{lg.name}: {int(np.count_nonzero(over))} samples of the voltage command exceed the "
        f"supply +-{lim:g} V (experiment.u_supply): the drive clipped them and what it applied "
        "there is not measured, so they are left out of the fit"
    )
    if notes is not None and note not in notes:
        notes.append(note)
        say(note)
    return np.clip(u, -lim, lim), over


def electrical_scale(logset: LogSet, smoothed: SmoothedLogs, rig: Rig, say=_NO_SAY) -> Scale:
    """Stage ``electrical``: ``R_M``, ``k_E``, ``k_m`` from the logs with current, or fixed;
    an :class:`IdentificationError` naming the rig file if the scale cannot be found
    (:func:`sysid.physical.scale_mode`)."""
    fx = rig.fixed
    R_fix = fx.get("motor.R_M")
    kE_fix = fx.get("motor.k_E", fx.get("motor.k_m"))
    km_fix = fx.get("motor.k_m", fx.get("motor.k_E"))
    logs, states, us = logset.logs, smoothed.states, smoothed.voltages
    with_i = [k for k, lg in enumerate(logs) if lg.current is not None]
    if with_i and not (R_fix is not None and kE_fix is not None):
        sel = [np.arange(20, len(logs[k]) - 20) for k in with_i]
        with _about([logs[k] for k in with_i]):
            elec = fit_electrical(
                np.concatenate([us[k][s] for k, s in zip(with_i, sel)]),
                np.concatenate([logs[k].current[s] for k, s in zip(with_i, sel)]),
                np.concatenate([states[k].omega[s] for k, s in zip(with_i, sel)]),
                R_fix,
                kE_fix,
            )
        say(
            f"electrical: R_M = {elec.R_M:.5g} ohm, k_E = {elec.k_E:.5g} V s/rad from "
            f"{len(with_i)} log(s) with current"
        )
        R, kE, cov = elec.R_M, elec.k_E, elec.cov
    else:
        R, kE, cov, elec = R_fix, kE_fix, np.zeros((2, 2)), None
    scale_mode(rig, R if elec is not None else None, kE if elec is not None else None)
    return Scale(R, kE, km_fix if km_fix is not None else kE, cov, elec, fx)


def _plan(rig: Rig, scale: Scale, offset: bool) -> Plan:
    elec = scale.electrical
    return make_plan(
        rig, elec.R_M if elec is not None else None, elec.k_E if elec is not None else None, offset
    )


def fixed_per_volt(rig: Rig, scale: Scale) -> dict[str, float]:
    """The rig's ``[fixed]`` motor and link values per volt, where the scale is known
    (:func:`sysid.physical.make_plan`; a structurally lumped value is not listed).

    >>> from sysid.rig import PartialParams, Rig
    >>> rig = Rig(PartialParams({"geometry.K_G": 66.0}),
    ...           PartialParams({"link.regime1.M_FR": 0.66, "motor.R_M": 2.0,
    ...                          "motor.k_E": 0.05}))
    >>> s = Scale(2.0, 0.05, 0.05, np.zeros((2, 2)), None, rig.fixed)
    >>> {k: round(v, 12) for k, v in fixed_per_volt(rig, s).items()}   # M_FR R_M/(k_m K_G)
    {'c_F1': 0.4}
    """
    plan = _plan(rig, scale, offset=False)
    return {n: v for n, v in plan.const.items() if n not in plan.lumped}


def _data_lumped(groups, plan: Plan) -> dict[str, str]:
    """Viscous terms the logs show only together with the motor's -> ``c_M``; any other
    combination cannot be resolved here and is an error."""
    lumped = {}
    for group in groups:
        if "c_M" in group and set(group) <= {"c_M", "c_b1", "c_b2"}:
            lumped.update({g: "c_M" for g in group if g != "c_M"})
            continue
        phys = ", ".join(
            "the scale k_m/R_M given by the fixed values" if g == SCALE else physical_name(g)
            for g in group
        )
        hint = (
            " (offset and dry friction look alike unless the drive turns both ways)"
            if "u0" in group
            else "; fix all but one of them in [fixed] of the rig file"
        )
        raise IdentificationError(
            f"not exciting enough: {phys} are only identifiable together on these logs{hint}"
        )
    return lumped


def inverse_stage(
    logset: LogSet, smoothed: SmoothedLogs, rig: Rig, scale: Scale, offset: bool, say=_NO_SAY
) -> InverseStage:
    """Stage ``inverse``: the per-volt parameters the rig's ``[fixed]`` set leaves free
    (:func:`sysid.physical.make_plan`) by inverse LS; viscous terms seen only together are
    set to 0 and the fit repeated without them."""
    plan = _plan(rig, scale, offset)
    template = rig.template()
    states, us = smoothed.states, smoothed.voltages

    def fit(pl):
        return inverse_ls(
            states,
            us,
            template,
            pl.free,
            pl.const,
            zero_speed=rig.zero_speed,
            tied=pl.tied,
            unknown=smoothed.unknown,
        )

    with _about(logset.logs):
        inv = fit(plan)
        extra = _data_lumped(inv.combinations, plan)
        if extra:
            combos = inv.combinations
            plan = plan.with_lumped(extra)
            inv = fit(plan)
            inv.combinations = combos
    say(
        f"inverse LS: {inv.n_used} of {inv.n_total} samples (|omega| > {rig.zero_speed:g} "
        f"rad/s), condition number {inv.condition_number:.3g}"
    )
    return InverseStage(plan.names, plan.free, plan.const, plan.lumped, inv, plan)


def output_error_stage(
    logset: LogSet,
    smoothed: SmoothedLogs,
    rig: Rig,
    inv: InverseStage,
    *,
    segment=0.5,
    starts=3,
    progress=None,
    say=_NO_SAY,
    zero_logs=(),
) -> OutputErrorFit:
    """Stage ``output_error``: the free per-volt parameters refined by simulation."""
    with _about(logset.logs):
        oe = fit_output_error(
            smoothed.states,
            smoothed.voltages,
            [st.t for st in smoothed.states],
            rig.template().vector(),
            inv.free,
            inv.result.theta,
            inv.fixed,
            segment=segment,
            starts=starts,
            counts_per_rev=rig.counts_per_rev,
            progress=progress,
            tied=inv.plan.tied if inv.plan else None,
            zero_logs=zero_logs,
            unknown=smoothed.unknown,
        )
    say(f"output error: rms residual {oe.rms_counts:.3g} counts over {oe.n_segments} segments")
    return oe


# ---- to physical values ------------------------------------------------------------------------
def _file_value(row) -> float:
    """The value a table row puts into the parameter file: the estimate, clipped into its
    admissible range (inertias > 0, frictions >= 0); the motor constants as they are."""
    path, est = row["name"], row["estimate"]
    if path in ("motor.R_M", "motor.k_E", "motor.k_m"):
        return est
    return max(est, POSITIVE_FLOOR) if field_of(path).rule == "pos" else max(est, 0.0)


def to_physical(oe, scale: Scale, inv: InverseStage, rig: Rig, offset: bool) -> Physical:
    """Per-volt estimates to physical values with standard errors and status
    (:func:`sysid.physical.physical_table`).  ``oe``: the output-error fit, or any fit
    with ``theta``, ``cov`` (of ``inv.free``) and ``effect_to_noise`` (the inverse
    stage's :class:`~sysid.inverse.InverseResult` too)."""
    plan = inv.plan if inv.plan is not None else _plan(rig, scale, offset)
    with _about_rig(rig):
        pt = physical_table(plan, rig, oe.theta, oe.cov, oe.effect_to_noise or {}, scale.electrical)
    table = pt.rows
    values = {
        r["name"]: _file_value(r)
        for r in table
        if r["name"] != "offset.M_0" and not r["name"].startswith("encoder_zero[")
    }
    offset_torque = None
    if offset:
        row = next(r for r in table if r["name"] == "offset.M_0")
        offset_torque = (row["estimate"], row["std_error"])
    resolved = dataclasses.replace(scale, R_M=pt.R_M, k_E=pt.k_E, k_m=pt.k_m)
    return Physical(resolved, table, pt.combos, values, offset_torque)


# ---- which estimate is reported ------------------------------------------------------------
def choice_stage(logset: LogSet, inv: InverseStage, oe: OutputErrorFit, say=_NO_SAY) -> Choice:
    """Stage ``choice``: the inverse and output-error estimates scored by held-out prediction
    (:mod:`sysid.choice`: cross-validation over log halves, segment-wise simulation error);
    the lower is reported."""
    res = oe.residual
    if res is None or not inv.free or not oe.fold_x:
        return Choice("output_error", {}, "nothing fitted by simulation: the held values")
    L = res.seg_len
    off = np.cumsum([0] + [len(a) for a in res.seg_starts])[:-1]
    r = inv.result
    seg = off[r.row_log] + r.row_k // np.asarray(L)[r.row_log]
    xs = [res.x0(r.without(np.isin(seg, f))) for f in oe.folds]
    c = decide(
        _open_loop_criterion(res, {"inverse": xs, "output_error": oe.fold_x}, oe.folds), False
    )
    say(f"reported: {c.reason}")
    return c


def _open_loop_criterion(res, cands: dict, folds) -> Criterion:
    """The held-out segment-wise open-loop simulation error of each candidate's fold
    estimates ``cands[method]`` (:func:`sysid.choice.held_out_folds`)."""
    per = {m: held_out_folds(res, xs, folds) for m, xs in cands.items()}
    return Criterion(
        "open_loop_segments",
        "held-out segment-wise simulation error (RMS counts)",
        "counts",
        {m: v[0] for m, v in per.items()},
        next(iter(per.values()))[1],
    )


def _merge(chosen: Physical, by_method: dict[str, Physical]) -> list[dict]:
    """The chosen table's rows with every method's estimate, std_error and interval."""
    idx = {m: {r["name"]: r for r in ph.table} for m, ph in by_method.items()}
    rows = []
    for r in chosen.table:
        row = dict(r)
        for m, tab in idx.items():
            o = tab.get(r["name"])
            for k in ("estimate", "std_error", "ci95_low", "ci95_high"):
                row[f"{m}_{k}"] = o[k] if o is not None else float("nan")
        rows.append(row)
    return rows


def _fold_spans(oe: OutputErrorFit) -> list[tuple[int, int, int]]:
    """The output error's folds as sample spans ``(log, a, b)``."""
    res = oe.residual
    off = np.cumsum([0] + [len(a) for a in res.seg_starts])
    spans = []
    for f in oe.folds:
        i = int(np.searchsorted(off, f[0], side="right") - 1)
        st = res.seg_starts[i]
        a = int(st[f[0] - off[i]])
        j = f[-1] - off[i]
        b = int(st[j + 1]) if j + 1 < len(st) else len(res.voltages[i])
        spans.append((i, a, b))
    return spans


@dataclass(frozen=True)
class ClosedLoop:
    """Stage ``didim``: the closed-loop records and the DIDIM estimate."""

    records: list
    fit: object


def didim_stage(
    logset: LogSet, smoothed: SmoothedLogs, rig: Rig, inv: InverseStage, say=_NO_SAY
) -> ClosedLoop:
    """Stage ``didim``: the closed-loop output-error fit with the declared controller
    (:func:`sysid.closed_loop.fit_didim`), from the inverse estimate."""
    from .closed_loop import fit_didim, records

    recs = records(logset.logs, smoothed.states, smoothed.voltages, rig)
    with _about(logset.logs):
        fit = fit_didim(
            recs, rig, inv.plan, inv.plan.expand(inv.result.theta), rig.template().vector(), say=say
        )
    say(
        f"closed-loop output error (DIDIM): voltage RMS {fit.rms_voltage:.4g} V, angle RMS "
        f"{fit.rms_counts:.4g} counts after {fit.iterations} iterations"
    )
    return ClosedLoop(recs, fit)


def closed_loop_choice(
    inv: InverseStage, oe: OutputErrorFit, cl: ClosedLoop, rig: Rig, say=_NO_SAY
) -> Choice:
    """Stage ``choice`` with a declared controller: the inverse, output-error and DIDIM
    estimates, each re-estimated without a fold (log halves; DIDIM refitted on the rest),
    scored by simulating the loop with the declared controller from the logged reference
    over the fold, as DIDIM does (:func:`sysid.closed_loop.closed_loop_rms`): the simulated
    controller voltage against the logged one decides (:func:`sysid.choice.decide`, DIDIM
    where it cannot tell them apart); the simulated encoder against the measured one and
    the open-loop segment-wise error are shown beside it, not deciding (an open-loop
    simulation of a record whose loop held the axis drifts with what the loop rejected)."""
    from .closed_loop import closed_loop_rms, fit_didim

    P0 = rig.template().vector()
    spec, delay = rig.controller, rig.input_delay
    res = oe.residual
    if res is None or not oe.fold_x:
        return Choice("output_error", {}, "nothing fitted by simulation: the held values")
    spans = _fold_spans(oe)
    r = inv.result
    plan = inv.plan
    cands = {"inverse": [], "output_error": [], "didim": []}
    for f, (i, a, b) in enumerate(spans):
        drop = (r.row_log == i) & (r.row_k >= a) & (r.row_k < b)
        cands["inverse"].append(res.x0(r.without(drop)))
        cands["output_error"].append(oe.fold_x[f])
        rest = [s for k, s in enumerate(spans) if k != f]
        try:
            th = fit_didim(cl.records, rig, plan, cl.fit.theta, P0, spans=rest, iters=8).theta
        except IdentificationError:
            th = cl.fit.theta
        cands["didim"].append(res.x0(th))
    volts, counts = {}, {}
    for m, xs in cands.items():
        loop = [
            closed_loop_rms(res.unpack(x), P0, cl.records, spec, delay, [s])
            for x, s in zip(xs, spans)
        ]
        volts[m], counts[m] = [v for v, _ in loop], [q for _, q in loop]
    sizes = [b - a for _, a, b in spans]
    what = f"closed loop with the declared controller ({spec.kind})"
    c = decide(
        Criterion(
            "closed_loop_voltage",
            f"held-out {what}: controller voltage against the logged one (RMS V)",
            "V",
            volts,
            sizes,
        ),
        True,
        others=(
            Criterion(
                "closed_loop_encoder",
                f"held-out {what}: encoder against the measured one (RMS counts)",
                "counts",
                counts,
                sizes,
            ),
            _open_loop_criterion(res, cands, oe.folds),
        ),
    )
    say(f"reported: {c.reason}")
    return c


def reported_physical(choice: Choice, by_method: dict[str, Physical]) -> Physical:
    """The reported method's :class:`Physical` with every method's columns in its rows."""
    chosen = by_method[choice.method]
    return dataclasses.replace(chosen, table=_merge(chosen, by_method))


# ---- the parameter file ------------------------------------------------------------------------
def _identification_table(
    phys: Physical,
    inv: InverseResult,
    oe: OutputErrorFit,
    logs,
    offset: bool,
    rig: Rig,
    choice: Choice | None = None,
) -> dict:
    """The ``[identification]`` table of the parameter file: per parameter the reported
    estimate with standard error, interval and status, and every method's estimate and
    interval (``inverse``, ``output_error``, ...); the choice and its reason."""
    d = {
        "method": "RTS-smoothed encoder, inverse-dynamics weighted LS, segment-wise "
        "output-error least squares (cluster-robust covariance)",
        "logs": [lg.name for lg in logs],
        "offset": bool(offset),
        "input_delay": rig.input_delay,
        "regressor_condition_number": float(inv.condition_number),
        "inverse_samples_used": int(inv.n_used),
        "output_error_rms_counts": float(oe.rms_counts),
        "output_error_start_costs": [float(c) for c in oe.start_costs],
    }
    params = {}
    for r in phys.table:
        node = params
        if r["name"].startswith("encoder_zero["):  # encoder_zero."LOG.csv"
            head, key = ["encoder_zero"], r["name"][len("encoder_zero[") : -1]
        else:
            *head, key = r["name"].split(".")
        for h in head:
            node = node.setdefault(h, {})
        node[key] = {
            "estimate": r["estimate"],
            "std_error": r["std_error"],
            "ci95": [r["ci95_low"], r["ci95_high"]],
            "status": r["status"],
        }
        if np.isfinite(r["effect_to_noise"]):
            node[key]["effect_to_noise"] = r["effect_to_noise"]
        if r["note"]:
            node[key]["note"] = r["note"]
        for m in ("inverse", "output_error", "didim"):
            if f"{m}_estimate" in r and np.isfinite(r[f"{m}_estimate"]):
                node[key][m] = {
                    "estimate": r[f"{m}_estimate"],
                    "std_error": r[f"{m}_std_error"],
                    "ci95": [r[f"{m}_ci95_low"], r[f"{m}_ci95_high"]],
                }
    d.update(params)
    if choice is not None:
        d["choice"] = choice.to_dict()
    d["combination"] = {
        f"c{i + 1}": {
            "expression": c["expression"],
            "estimate": c["estimate"],
            "std_error": c["std_error"],
            "unit": c["unit"],
        }
        for i, c in enumerate(phys.combos)
    }
    return d


def _with_identification(p, ident: dict):
    return type(p).from_dict({**p.to_dict(), "identification": ident}, source=p.source)


def parameter_file(
    logset: LogSet,
    rig: Rig,
    inv: InverseStage,
    oe: OutputErrorFit,
    phys: Physical,
    offset: bool,
    choice: Choice | None = None,
):
    """The identified DriveParams: the rig's known sections, the values, the
    ``[identification]`` table (method, logs, fit statistics, every row, combinations)."""
    logs = logset.logs
    try:
        p = rig.params_with(phys.values)
    except ParamError as e:
        raise IdentificationError(
            f"{', '.join(lg.name for lg in logs)}: the identified values "
            f"are not a valid parameter set: {e}"
        ) from None
    ident = _identification_table(phys, inv.result, oe, logs, offset, rig, choice)
    return _with_identification(p, ident)


# ---- composition -------------------------------------------------------------------------------
class _Timer:
    """``with timer("stage"):`` adds the stage's wall time to ``timer.timing``."""

    def __init__(self):
        self.timing = {}

    @contextlib.contextmanager
    def __call__(self, stage):
        t0 = time.perf_counter()
        yield
        self.timing[stage] = time.perf_counter() - t0


def identify(
    log_paths, rig: Rig, *, offset=None, validate_paths=(), starts=3, segment=0.5, progress=None
) -> Identification:
    """Identify the drive from logs; see the module docstring.

    Parameters
    ----------
    log_paths : list of path
        The logs (experiments), fitted together.
    rig : Rig
        What is known (:func:`sysid.rig.load_rig`).
    offset : bool, optional
        Estimate a constant offset torque (default: the rig's ``options.offset``).
    validate_paths : list of path
        Held-out logs to simulate the identified model on (:func:`validate`).
    starts : int
        Output-error starts against local minima.
    segment : float
        Output-error segment length (s).
    progress : callable, optional
        Called with a line of text per step.

    Raises
    ------
    IdentificationError
        A bad log (naming file, row, column), a scale that cannot be found, parameters the
        logs do not excite or only excite together (naming the parameters).
    """
    say = progress or _NO_SAY
    offset = rig.offset if offset is None else bool(offset)
    timer = _Timer()
    with timer("read"):
        logset = read_logs(log_paths, say, rig, also=validate_paths)
    with timer("smooth"):
        smoothed = smooth_logs(logset, rig, say)
    with timer("electrical"):
        scale = electrical_scale(logset, smoothed, rig, say)
    zeros = Zeros({}, smoothed)
    if _estimated(rig, logset.logs):
        with timer("encoder_zero"):
            zeros = zero_stage(logset, smoothed, rig, scale, offset, say)
        smoothed = zeros.smoothed
    with timer("inverse"):
        inv = inverse_stage(logset, smoothed, rig, scale, offset, say)
    with timer("output_error"):
        oe = output_error_stage(
            logset,
            smoothed,
            rig,
            inv,
            segment=segment,
            starts=starts,
            zero_logs=sorted(zeros.coarse),
            progress=progress,
            say=say,
        )
    by_method = {
        "inverse": to_physical(inv.result, scale, inv, rig, offset),
        "output_error": to_physical(oe, scale, inv, rig, offset),
    }
    thetas = {"inverse": inv.plan.expand(inv.result.theta), "output_error": oe.theta}
    cl = None
    if rig.controller is not None:
        with timer("didim"):
            cl = didim_stage(logset, smoothed, rig, inv, say)
        by_method["didim"] = to_physical(cl.fit, scale, inv, rig, offset)
        thetas["didim"] = cl.fit.theta
    with timer("choice"):
        choice = (
            closed_loop_choice(inv, oe, cl, rig, say)
            if cl is not None
            else choice_stage(logset, inv, oe, say)
        )
    phys = reported_physical(choice, by_method)
    theta = thetas[choice.method]
    if zeros.coarse:
        phys.table.extend(zero_rows(logset.logs, zeros, oe, rig, logset.notes, say))
        if choice.method == "output_error":
            smoothed = SmoothedLogs(
                [shifted(st, oe.zeros[i]) for i, st in enumerate(smoothed.states)],
                smoothed.voltages,
                smoothed.unknown,
            )
    res = Identification(
        params=parameter_file(logset, rig, inv, oe, phys, offset, choice),
        table=phys.table,
        combos=phys.combos,
        rig=rig,
        logs=logset.logs,
        states=smoothed.states,
        voltages=smoothed.voltages,
        electrical=scale.electrical,
        inverse=inv.result,
        oe=oe,
        timing=timer.timing,
        notes=logset.notes,
        offset_torque=phys.offset_torque,
        P_template=rig.template().vector(),
        oe_segment=segment,
        choice=choice,
        theta=theta,
        closed_loop=cl,
        plan=inv.plan,
    )
    if validate_paths:
        with timer("validate"):
            res.validation = [_validated(res, vp, say) for vp in validate_paths]
        res.params = _with_identification(
            res.params,
            {
                **res.params.identification,
                "validation": {
                    v.name.replace(".", "_"): {
                        "fit_percent_position": v.fit_percent_position,
                        "fit_percent_speed": v.fit_percent_speed,
                        "rms_counts": v.rms_counts,
                        "fit_percent_segments": v.fit_percent_segments,
                        "rms_counts_segments": v.rms_counts_segments,
                        "segment_s": v.segment,
                        **({"encoder_zero": v.encoder_zero} if np.isfinite(v.encoder_zero) else {}),
                        **(
                            {
                                "closed_loop_fit_percent_position": v.closed_loop_fit_position,
                                "closed_loop_fit_percent_voltage": v.closed_loop_fit_voltage,
                                "closed_loop_rms_voltage": v.closed_loop_rms_voltage,
                            }
                            if np.isfinite(v.closed_loop_fit_voltage)
                            else {}
                        ),
                    }
                    for v in res.validation
                },
            },
        )
    return res


def _validated(res, path, say) -> Validation:
    v = validate(res, path)
    say(
        f"validation on {v.name}: fit {v.fit_percent_position:.3f} % (position), "
        f"{v.fit_percent_speed:.2f} % (speed) over the whole log; "
        f"{v.fit_percent_segments:.2f} % over {v.segment:g} s segments"
    )
    return v


def validate(res: Identification, path) -> Validation:
    """Simulate the identified model over a whole held-out log from its first smoothed
    state: fit percent of the angle (against the encoder) and of the speed (against the
    RTS-smoothed speed)."""
    from dsd_fmu.simulate import simulate_zoh

    from .model import pack_theta
    from .output_error import sample_steps, simulate_states_var

    lg = read_rig_log(path, res.rig)
    est, _ = time_base(lg, res.rig.counts_per_rev, _zero(res.rig, lg))
    zero = float("nan")
    if _estimated(res.rig, [lg]) and not res.rig.fixed_ratio:
        from .zero import held_out_zero

        u0 = _supplied(lg, res.rig)[0]

        def cost(z):
            sim, _ = simulate_log(
                res.reported, res.P_template, shifted(est, z), u0, segment=res.oe_segment
            )
            return float(np.sum((sim - est.z - z) ** 2))

        zero = held_out_zero(cost, res.rig.K_G)
        est = shifted(est, zero)
    th = res.reported
    u = _supplied(lg, res.rig)[0] + th.get("u0", 0.0)
    P = pack_theta(th, res.P_template)
    steps = sample_steps(est.t)
    if steps is None:
        phi, om = simulate_zoh(
            P, est.phi[0], est.omega[0], u[:-1].copy(), np.zeros(len(u) - 1), lg.dt, 2
        )
    else:
        phi, om = simulate_states_var(P, est.phi[0], est.omega[0], u[:-1].copy(), steps, 2)
    q = 2 * math.pi / res.rig.counts_per_rev
    seg, starts = simulate_log(
        th, res.P_template, est, u - th.get("u0", 0.0), segment=res.oe_segment
    )
    v = Validation(
        lg.name,
        fit_percent(est.z, phi),
        fit_percent(est.omega, om),
        float(np.sqrt(np.mean((phi - est.z) ** 2)) / q),
        lg.t,
        est.z,
        phi,
        est.omega,
        om,
        segment_fit(est.z, seg, starts),
        float(np.sqrt(np.mean((seg - est.z) ** 2)) / q),
        res.oe_segment,
        seg,
        zero,
    )
    if res.rig.controller is not None:
        from .closed_loop import check_controller, records, simulate_record

        check_controller(res.rig, [lg])
        rec = records([lg], [est], [_supplied(lg, res.rig)[0]], res.rig)[0]
        cphi, _, cu = simulate_record(
            th, res.P_template, rec, res.rig.controller, res.rig.input_delay
        )
        v.closed_loop_fit_position = fit_percent(est.z, cphi)
        v.closed_loop_fit_voltage = fit_percent(rec.u_logged, cu)
        v.closed_loop_rms_voltage = float(np.sqrt(np.mean((cu - rec.u_logged) ** 2)))
        v.closed_loop_simulated = cphi
        v.closed_loop_voltage = cu
    return v
