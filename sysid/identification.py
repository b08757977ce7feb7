"""The identification pipeline behind ``dsd identify``: logs + rig -> parameter file.

Stages (each timed in :attr:`Identification.timing`):

1. ``read``: read and validate the logs (:mod:`sysid.logs`), unwrap counter rollovers.
2. ``smooth``: RTS-smoothed angle, speed, acceleration per log (:mod:`sysid.kalman`).
3. ``electrical``: with a ``current`` column, ``R_M`` and ``k_E`` (and ``k_m = k_E``) from
   ``u = R_M i + k_E omega`` (:mod:`sysid.electrical`); otherwise the rig file must fix
   ``motor.R_M`` (the scale cannot be seen in voltage and position alone).
4. ``inverse``: weighted inverse-dynamics LS of the per-volt parameters (:mod:`sysid.inverse`),
   detection of parameters seen only in combination (:mod:`sysid.identifiability`).
5. ``output_error``: refinement by simulation (:mod:`sysid.output_error`), covariance.
6. ``validate`` (optional): the identified model on a held-out log, fit percent.

The per-volt estimates are scaled to physical values with ``K_Mb = k_m / R_M``; standard
errors combine both by the delta method (the electrical and mechanical fits use different
equations, their errors are treated as independent).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from dsd_fmu.io import UserError

from .electrical import ElectricalFit, fit_electrical
from .identifiability import status_of
from .inverse import InverseResult, inverse_ls
from .kalman import smooth_log
from .logs import Log, read_log
from .model import DESCRIPTION, theta_names
from .output_error import OutputErrorFit, fit_output_error, simulate_log
from .rig import Rig

__all__ = ["Identification", "identify", "validate", "fit_percent", "applied_voltage",
           "Validation"]

_MULT = {"a_M": 0, "a_J": 2, "c_b": 2, "c_F": 1, "u0": 0}     # power of K_G in the scaling


def _mult(name, K_G):
    return K_G ** _MULT[name[:3] if name != "u0" else "u0"]


def applied_voltage(log: Log, delay: int) -> np.ndarray:
    """The voltage acting on each sample: the log's voltage ``delay`` samples earlier."""
    u = log.voltage
    if delay == 0:
        return u.copy()
    return np.concatenate([np.full(delay, u[0]), u[:-delay]])


def fit_percent(y, yhat) -> float:
    """Fit percent, ``100 (1 - |y - yhat| / |y - mean(y)|)`` (NRMSE; 100 = perfect)."""
    y, yhat = np.asarray(y, float), np.asarray(yhat, float)
    den = np.linalg.norm(y - y.mean())
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / den)) if den > 0 else float("nan")


@dataclass
class Validation:
    """The identified model on a held-out log."""
    name: str
    fit_percent_position: float
    fit_percent_speed: float
    rms_counts: float
    t: np.ndarray
    measured: np.ndarray
    simulated: np.ndarray
    speed_smoothed: np.ndarray
    speed_simulated: np.ndarray


@dataclass
class Identification:
    """Everything ``dsd identify`` found; :attr:`params` is the identified parameter set."""
    params: object
    table: list                  # rows: dict(name, estimate, std_error, ci95_low, ci95_high, status, note)
    combos: list                 # rows: dict(expression, estimate, std_error)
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
    offset_torque: tuple | None = None     # (estimate, std) N m at the motor shaft

    def to_pandas(self) -> pd.DataFrame:
        """The parameter table: name, estimate, std_error, ci95_low, ci95_high, status, note."""
        return pd.DataFrame(self.table)

    P_template: np.ndarray | None = None  # the rig's kernel vector (geometry for simulation)
    oe_segment: float = 0.5               # output-error segment length (s)

    def simulated(self, i, segment=None):
        """Simulated angle of log ``i``: segment-wise with ``segment`` seconds (as fitted with
        ``self.oe_segment``), or over the whole log from its first smoothed state (None)."""
        return simulate_log(self.oe.theta, self.P_template, self.states[i], self.voltages[i],
                            self.logs[i].dt, segment=segment)[0]


def _row(name, est, std, status, note="", effect=float("nan")):
    lo, hi = (est - 1.96 * std, est + 1.96 * std) if np.isfinite(std) else (est, est)
    return {"name": name, "estimate": float(est), "std_error": float(std),
            "ci95_low": float(lo), "ci95_high": float(hi), "status": status,
            "effect_to_noise": float(effect), "note": note}


def identify(log_paths, rig: Rig, offset=None, validate_paths=(), starts=3, segment=0.5,
             progress=None) -> Identification:
    """Identify the drive from logs; see the module docstring.  ``progress(line)`` or None."""
    say = progress or (lambda s: None)
    timing = {}
    t0 = time.perf_counter()
    offset = rig.offset if offset is None else bool(offset)
    cpr = rig.counts_per_rev
    logs = [read_log(p) for p in log_paths]
    notes = [n for lg in logs for n in lg.notes]
    for n in notes:
        say(n)
    timing["read"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    states = []
    for lg in logs:
        states.append(smooth_log(lg.t, lg.counts, cpr, phi_offset=rig.encoder_zero))
        say(f"smoothed {lg.name}: {len(lg)} samples, jerk density {states[-1].jerk_psd:.3g}")
    us = [applied_voltage(lg, rig.input_delay) for lg in logs]
    timing["smooth"] = time.perf_counter() - t0

    # ---- scale: R_M, k_E, k_m -------------------------------------------------------------
    t0 = time.perf_counter()
    fx = rig.fixed
    R_fix = fx.get("motor.R_M")
    kE_fix = fx.get("motor.k_E", fx.get("motor.k_m"))
    km_fix = fx.get("motor.k_m", fx.get("motor.k_E"))
    with_i = [k for k, lg in enumerate(logs) if lg.current is not None]
    elec = None
    cov_RkE = np.zeros((2, 2))
    if with_i and not (R_fix is not None and kE_fix is not None):
        sel = [np.arange(20, len(logs[k]) - 20) for k in with_i]
        elec = fit_electrical(np.concatenate([us[k][s] for k, s in zip(with_i, sel)]),
                              np.concatenate([logs[k].current[s] for k, s in zip(with_i, sel)]),
                              np.concatenate([states[k].omega[s] for k, s in zip(with_i, sel)]),
                              R_fix, kE_fix)
        R, kE, cov_RkE = elec.R_M, elec.k_E, elec.cov
        say(f"electrical: R_M = {R:.5g} ohm, k_E = {kE:.5g} V s/rad from "
            f"{len(with_i)} log(s) with current")
    else:
        if R_fix is None:
            raise UserError(f"{rig.source}: the scale of the drive cannot be identified from "
                            "voltage and position alone: add a 'current' column to a log or fix "
                            "motor.R_M in [fixed] of the rig file")
        R, kE = R_fix, kE_fix
    km = km_fix if km_fix is not None else kE
    timing["electrical"] = time.perf_counter() - t0

    # ---- fixed per-volt values --------------------------------------------------------------
    K_G = rig.K_G
    template = rig.template()
    names = theta_names(rig.fixed_ratio, offset)
    fixed_theta = {}
    K_Mb = km / R if km is not None else None
    for path, v in fx.items():
        key = {"motor.J_M": "a_M"}.get(path)
        if path.startswith("link."):
            reg = path.split(".")[1][-1]
            key = {"J": "a_J", "b": "c_b", "M_FR": "c_F"}[path.split(".")[2]] + reg
        if key is None:
            continue
        if K_Mb is None:
            raise UserError(f"{rig.source}: fixing '{path}' needs the scale k_m/R_M: fix "
                            "motor.k_E too or add a current column")
        fixed_theta[key] = v / (_mult(key, K_G) * K_Mb)
    if "motor.b_M" in fx and kE is not None:
        fixed_theta["c_M"] = kE + fx["motor.b_M"] * R / km
    free = [n for n in names if n not in fixed_theta]

    # ---- inverse LS, combinations ------------------------------------------------------------
    t0 = time.perf_counter()
    inv = inverse_ls(states, us, template, free, fixed_theta, zero_speed=rig.zero_speed)
    lumped = {}
    for group in inv.combinations:
        if set(group) <= {"c_M", "c_b1", "c_b2"}:
            rep = "c_M" if "c_M" in group else group[0]
            for g in group:
                if g != rep:
                    lumped[g] = rep
        else:
            phys = ", ".join(_physname(g) for g in group)
            hint = (" (offset and dry friction look alike unless the drive turns both ways)"
                    if "u0" in group else "; fix all but one of them in [fixed] of the rig file")
            raise UserError(f"not exciting enough: {phys} are only identifiable together on "
                            f"these logs{hint}")
    if lumped:
        for g in lumped:
            fixed_theta[g] = 0.0
        free = [n for n in free if n not in lumped]
        inv2 = inverse_ls(states, us, template, free, fixed_theta, zero_speed=rig.zero_speed)
        inv2.combinations = inv.combinations
        inv = inv2
    say(f"inverse LS: {inv.n_used} of {inv.n_total} samples (|omega| > {rig.zero_speed:g} "
        f"rad/s), condition number {inv.condition_number:.3g}")
    timing["inverse"] = time.perf_counter() - t0

    # ---- output error -------------------------------------------------------------------------
    t0 = time.perf_counter()
    P_template = template.vector()
    oe = fit_output_error(states, us, [lg.t for lg in logs], P_template, free, inv.theta,
                          fixed_theta, segment=segment, starts=starts, counts_per_rev=cpr,
                          progress=progress)
    say(f"output error: rms residual {oe.rms_counts:.3g} counts over {oe.n_segments} segments")
    timing["output_error"] = time.perf_counter() - t0

    # ---- physical values ------------------------------------------------------------------------
    th, sd = oe.theta, oe.std
    if kE is None:       # no current, k_E not fixed: from c_M = k_E + b_M R/k_m, k_m = k_E
        cM = th["c_M"]
        bM = fx.get("motor.b_M")
        if bM is not None:
            disc = cM * cM - 4 * bM * R
            if disc <= 0:
                raise UserError(f"{rig.source}: motor.b_M = {bM} is too large for the identified "
                                f"damping k_E + b_M R_M/k_m = {cM:.4g}")
            kE = 0.5 * (cM + math.sqrt(disc))
        else:
            kE = cM
        km = kE if km_fix is None else km_fix
        var_kE = sd["c_M"] ** 2
        cov_RkE = np.array([[0.0, 0.0], [0.0, var_kE]])
    K_Mb = km / R
    if km_fix is not None and "motor.k_m" in fx:
        gK = np.array([-km / R ** 2, 0.0])
    else:
        gK = np.array([-km / R ** 2, 1.0 / R])
    if R_fix is not None:
        gK[0] = 0.0
    var_K = float(gK @ cov_RkE @ gK)
    table, combos, values = [], [], {}
    elec_status = "identified" if elec is not None else "derived"
    for path, val, var, src in (("motor.R_M", R, cov_RkE[0, 0], R_fix),
                                ("motor.k_E", kE, cov_RkE[1, 1], fx.get("motor.k_E")),
                                ("motor.k_m", km, cov_RkE[1, 1], fx.get("motor.k_m"))):
        st = "fixed" if src is not None else elec_status
        note = "" if src is not None else (
            "from u = R_M i + k_E omega" if elec is not None else
            "from k_E + b_M R_M/k_m (k_m = k_E)")
        if path == "motor.k_m" and src is None:
            note = "k_m = k_E (SI)"
            var = var if fx.get("motor.k_E") is None else 0.0
        if src is not None:
            var = 0.0
        table.append(_row(path, val, math.sqrt(max(var, 0.0)), st, note))
        values[path] = float(val)
    for n in names:
        if n in ("c_M", "u0"):
            continue
        path = _physname(n)
        m = _mult(n, K_G)
        if n in fixed_theta and n not in lumped:
            table.append(_row(path, fx[path], 0.0, "fixed"))
            values[path] = fx[path]
            continue
        if n in lumped:
            table.append(_row(path, 0.0, float("nan"), "combination",
                              f"only in {DESCRIPTION[lumped[n]]} + ...: set to 0, see "
                              "the combination table"))
            values[path] = 0.0
            continue
        est = th[n] * m * K_Mb
        std = m * math.sqrt((K_Mb * sd[n]) ** 2 + th[n] ** 2 * var_K)
        eff = oe.effect_to_noise.get(n, float("inf"))
        st = status_of(est, std, eff)
        note = ("effect below the noise of these logs" if st == "weak" else "")
        table.append(_row(path, est, std, st, note, eff))
        values[path] = max(est, 1e-30) if path.endswith(".J") or path.endswith("J_M") else max(est, 0.0)
    # b_M from c_M
    KMa_guess = th["c_M"] * K_Mb
    if "motor.b_M" in fx:
        table.append(_row("motor.b_M", fx["motor.b_M"], 0.0, "fixed"))
        values["motor.b_M"] = fx["motor.b_M"]
    elif elec is not None or fx.get("motor.k_E") is not None:
        est = (th["c_M"] - kE) * km / R
        std = km / R * math.sqrt(sd["c_M"] ** 2 + cov_RkE[1, 1])
        # its share of the damping term's effect on the angle
        eff = oe.effect_to_noise.get("c_M", float("inf")) * abs(est) / max(KMa_guess, 1e-300)
        st = "combination" if lumped else status_of(est, std, eff)
        note = ("contains the link viscous friction: only their sum is identifiable"
                if lumped else ("effect below the noise of these logs" if st == "weak" else ""))
        table.append(_row("motor.b_M", est, std, st, note, eff))
        values["motor.b_M"] = max(est, 0.0)
        if lumped:
            combos.append({"expression": "b_M + b_1/(K_G K_D)^2" if rig.fixed_ratio else
                           "b_M + " + " + ".join(f"b_{g[-1]} g^2/K_G^2" for g in lumped),
                           "estimate": est, "std_error": std, "unit": "N m s/rad"})
    else:
        table.append(_row("motor.b_M", 0.0, float("nan"), "combination",
                          "only k_E + b_M R_M/k_m is identifiable without current: set to 0"))
        values["motor.b_M"] = 0.0
    # combination table: c_M always (the damping per volt), and lumped groups
    KMa = th["c_M"] * K_Mb
    combos.append({"expression": "K_Ma = b_M + k_E k_m/R_M" + (
        " + b_1/(K_G K_D)^2" if lumped and rig.fixed_ratio else ""),
        "estimate": KMa, "std_error": math.sqrt((K_Mb * sd["c_M"]) ** 2 + th["c_M"] ** 2 * var_K),
        "unit": "N m s/rad"})
    offset_torque = None
    if offset:
        est = th["u0"] * K_Mb
        std = math.sqrt((K_Mb * sd["u0"]) ** 2 + th["u0"] ** 2 * var_K)
        offset_torque = (est, std)
        eff = oe.effect_to_noise.get("u0", float("inf"))
        table.append(_row("offset.M_0", est, std, status_of(est, std, eff),
                          "constant torque at the motor shaft (not part of the model file)",
                          eff))
    p = rig.params_with(values)
    ident = _ident_table(p, table, combos, inv, oe, logs, elec, offset, rig)
    p = type(p).from_dict({**p.to_dict(), "identification": ident}, source=p.source)
    res = Identification(params=p, table=table, combos=combos, rig=rig, logs=logs,
                         states=states, voltages=us, electrical=elec, inverse=inv, oe=oe,
                         timing=timing, notes=notes, offset_torque=offset_torque,
                         P_template=P_template, oe_segment=segment)
    t0 = time.perf_counter()
    for vp in validate_paths:
        res.validation.append(validate(res, vp))
        v = res.validation[-1]
        say(f"validation on {v.name}: fit {v.fit_percent_position:.3f} % (position), "
            f"{v.fit_percent_speed:.2f} % (speed)")
    if validate_paths:
        timing["validate"] = time.perf_counter() - t0
        ident["validation"] = {v.name.replace(".", "_"): {
            "fit_percent_position": v.fit_percent_position,
            "fit_percent_speed": v.fit_percent_speed, "rms_counts": v.rms_counts}
            for v in res.validation}
        res.params = type(p).from_dict({**p.to_dict(), "identification": ident},
                                       source=p.source)
    return res


def _physname(n):
    from .model import physical_name
    return physical_name(n)


def _ident_table(p, table, combos, inv, oe, logs, elec, offset, rig):
    d = {"method": "RTS-smoothed encoder, inverse-dynamics weighted LS, segment-wise "
                   "output-error least squares (cluster-robust covariance)",
         "logs": [lg.name for lg in logs], "offset": bool(offset),
         "input_delay": rig.input_delay,
         "regressor_condition_number": float(inv.condition_number),
         "inverse_samples_used": int(inv.n_used),
         "output_error_rms_counts": float(oe.rms_counts),
         "output_error_start_costs": [float(c) for c in oe.start_costs]}
    params = {}
    for r in table:
        node = params
        *head, key = r["name"].split(".")
        for h in head:
            node = node.setdefault(h, {})
        node[key] = {"estimate": r["estimate"], "std_error": r["std_error"],
                     "ci95": [r["ci95_low"], r["ci95_high"]], "status": r["status"]}
        if np.isfinite(r["effect_to_noise"]):
            node[key]["effect_to_noise"] = r["effect_to_noise"]
        if r["note"]:
            node[key]["note"] = r["note"]
    d.update(params)
    d["combination"] = {f"c{i + 1}": {"expression": c["expression"], "estimate": c["estimate"],
                                       "std_error": c["std_error"], "unit": c["unit"]}
                        for i, c in enumerate(combos)}
    return d


def validate(res: Identification, path) -> Validation:
    """Simulate the identified model over a whole held-out log from its first smoothed
    state: fit percent of the angle (against the encoder) and of the speed (against the
    RTS-smoothed speed)."""
    from dsd_fmu.simulate import simulate_zoh
    from .model import pack_theta
    lg = read_log(path)
    est = smooth_log(lg.t, lg.counts, res.rig.counts_per_rev, phi_offset=res.rig.encoder_zero)
    u = applied_voltage(lg, res.rig.input_delay) + res.oe.theta.get("u0", 0.0)
    P = pack_theta(res.oe.theta, res.P_template)
    phi, om = simulate_zoh(P, est.phi[0], est.omega[0], u[:-1].copy(), np.zeros(len(u) - 1),
                           lg.dt, 2)
    q = 2 * math.pi / res.rig.counts_per_rev
    return Validation(lg.name, fit_percent(est.z, phi), fit_percent(est.omega, om),
                      float(np.sqrt(np.mean((phi - est.z) ** 2)) / q), lg.t, est.z, phi,
                      est.omega, om)
