"""Synthetic logs of a rig whose true parameters differ from nominal (seeded, reproducible).

``python -m sysid.synth data/logs`` writes the shipped sample data:

* ``data/logs/run1_current.csv``  20 s at 1 kHz with a ``current`` column (seed 1),
* ``data/logs/run2_nocurrent.csv`` 20 s at 1 kHz without current (seed 2),
* ``data/logs/run3_validate.csv`` 10 s held out for ``--validate`` (seed 3),
* ``data/rig_true.toml``  the truth (a full parameter file, :data:`TRUE_VALUES`),
* ``data/rig.toml``       what a user of that rig would know (geometry, encoder, the copied
  sections, ``input_delay = 1``).

How a log is made (:func:`synth_log`): the voltage command is a random-phase multi-sine
around a bias that makes the crank turn (forward, a rest, backward, a rest: both regimes,
both directions, stick phases for dry friction); the drive sees it one sample late
(``input_delay``) through :func:`dsd_fmu.simulate.simulate_zoh` (8 RK4 substeps, stick/slip
friction); the logged voltage carries white measurement noise (0.02 V, about an ADC step),
the encoder is ``floor(phi * cpr / 2 pi)`` (quantization), the current ``(u - k_E omega)/R_M``
plus 0.01 A noise.

>>> df, truth = synth_log(true_params(), seed=0, duration=1.0)
>>> list(df.columns), len(df)
(['time', 'voltage', 'encoder', 'current'], 1000)
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
import pandas as pd

from dsd_fmu.io import atomic_path, atomic_write_text
from dsd_fmu.params import nominal, save_params
from dsd_fmu.simulate import encoder_counts, simulate_zoh, substep

__all__ = [
    "TRUE_VALUES",
    "true_params",
    "excitation",
    "synth_log",
    "write_sample_data",
    "write_logs",
    "RIG_TOML",
    "CLOSED_LOOP_RIG",
    "closed_loop_truth",
    "closed_loop_log",
    "Effects",
    "moves",
    "disturbance_of",
]

#: The sample rig's truth: every motor and link value differs from nominal by 10-25 %.
TRUE_VALUES = {
    "motor.J_M": 1.6e-5,
    "motor.k_m": 0.046,
    "motor.k_E": 0.046,
    "motor.R_M": 2.3,
    "motor.b_M": 2.0e-6,
    "link.regime1.J": 0.12,
    "link.regime1.b": 0.08,
    "link.regime1.M_FR": 0.6,
    "link.regime2.J": 0.025,
    "link.regime2.b": 0.06,
    "link.regime2.M_FR": 0.3,
}

RIG_TOML = """\
# What the user of the sample rig knows (data/rig_true.toml holds the truth).
[geometry]
K_G = 66.0
lam = 1.6922
[encoder]
ppr = 2000
decoding = 4
[experiment]
phi0 = "extreme"
u_max = 10.8
u_supply = 12.0
sample_rate = 1000.0
[backstepping]
k1 = 50.0
k2 = 80.0
kappa = 1.0
[fixed]           # nothing fixed: the logs with current give R_M and k_E
[options]
offset = false
input_delay = 1   # the voltage logged at sample k acts from sample k+1
"""


def true_params(fixed_ratio_KD: float | None = None):
    """The sample rig's DriveParams (or a fixed-ratio variant with ``K_D``)."""
    p = nominal().with_values(TRUE_VALUES)
    if fixed_ratio_KD is None:
        return p
    d = p.to_dict()
    d["geometry"] = {"K_G": p.geometry.K_G, "K_D": float(fixed_ratio_KD)}
    del d["link"]["regime2"]
    d["experiment"]["phi0"] = 0.0
    return type(p).from_dict(d, source="<fixed-ratio truth>")


def excitation(t, rng, bias=6.0, amp=3.0, u_supply=12.0):
    """Command voltage: forward, rest, backward, rest; multi-sine on top while moving.

    The bias makes the crank turn several times each way (both regimes, both directions);
    the rests at a voltage below breakaway let dry friction stop and hold the drive.
    """
    T = t[-1] + (t[1] - t[0])
    freqs = np.array([0.31, 0.73, 1.37, 2.9, 5.3, 8.1])
    ph = rng.uniform(0, 2 * np.pi, freqs.size)
    ms = sum(np.sin(2 * np.pi * f * t + p) for f, p in zip(freqs, ph)) / np.sqrt(freqs.size / 2)
    # phases (start, end, level) as fractions of the log; the level ramps in and out over
    # RAMP seconds (smoothstep): a voltage step would be a jump in acceleration that no
    # smooth motion model follows, and a real rig's commands are not steps either
    RAMP = 0.25
    env = np.zeros_like(t)
    for a, b, level in ((0.02, 0.45, 1.0), (0.52, 0.95, -1.0)):
        ta, tb = a * T, b * T
        x_in = np.clip((t - ta) / RAMP, 0, 1)
        x_out = np.clip((tb - t) / RAMP, 0, 1)
        env += level * (x_in * x_in * (3 - 2 * x_in)) * (x_out * x_out * (3 - 2 * x_out))
    u = env * bias + np.abs(env) * amp * ms
    rest = np.abs(env) == 0.0
    u = np.where(rest, 0.05 * np.sin(2 * np.pi * 3 * t), u)  # below breakaway
    return np.clip(u, -u_supply, u_supply)


def synth_log(
    p,
    seed,
    duration=20.0,
    rate=1000.0,
    current=True,
    u_noise=0.02,
    i_noise=0.01,
    delay=1,
    offset_torque=0.0,
    bias=6.0,
    amp=3.0,
    nsub=8,
    u_cmd=None,
):
    """One log of drive ``p``: (DataFrame time/voltage/encoder[/current], truth dict).

    ``u_cmd``: a command voltage per sample instead of :func:`excitation`.
    ``truth`` has ``t, phi, omega`` at the samples and ``u_applied``.
    """
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate
    n = int(round(duration * rate))
    t = np.arange(n) * dt
    if u_cmd is None:
        u_cmd = excitation(t, rng, bias, amp, p.experiment.u_supply)
    u_cmd = np.asarray(u_cmd, float)
    u_app = np.concatenate([np.full(delay, u_cmd[0]), u_cmd[: n - delay]]) if delay else u_cmd
    K_Mb = p.motor.k_m / p.motor.R_M
    u_eff = u_app + offset_torque / K_Mb  # an offset torque acts like a voltage bias
    phi, om = simulate_zoh(p.vector(), p.phi0, 0.0, u_eff.copy(), np.zeros(n), dt, nsub)
    phi, om = phi[:n], om[:n]
    df = pd.DataFrame(
        {
            "time": t,
            "voltage": u_cmd + u_noise * rng.standard_normal(n),
            "encoder": encoder_counts(phi, p.encoder.counts_per_rev),
        }
    )
    if current:
        df["current"] = (u_app - p.motor.k_E * om) / p.motor.R_M + i_noise * rng.standard_normal(n)
    return df, {"t": t, "phi": phi, "omega": om, "u_applied": u_app}


def _write_csv(df, path):
    with atomic_path(path) as tmp:
        df.to_csv(tmp, index=False, float_format="%.6g")


def write_logs(directory, p, seeds, duration=10.0, currents=(True, False), **kw):
    """Write one log per (seed, current flag) to ``directory``; return their paths.

    Used by the tests and benchmarks: a multi-experiment set with known truth ``p``.
    """
    directory = Path(directory)
    paths = []
    for seed, cur in zip(seeds, currents):
        df, _ = synth_log(p, seed, duration=duration, current=cur, **kw)
        path = directory / f"synth_{seed}{'_i' if cur else ''}.csv"
        _write_csv(df, path)
        paths.append(path)
    return paths


def write_sample_data(log_dir, rig_dir=None, quiet=False):
    """Write the shipped sample data (see the module docstring)."""
    log_dir = Path(log_dir)
    rig_dir = Path(rig_dir) if rig_dir is not None else log_dir.parent
    p = true_params()
    runs = [
        ("run1_current.csv", 1, 20.0, True),
        ("run2_nocurrent.csv", 2, 20.0, False),
        ("run3_validate.csv", 3, 10.0, True),
    ]
    for name, seed, dur, cur in runs:
        df, _ = synth_log(p, seed, duration=dur, current=cur)
        _write_csv(df, log_dir / name)
        if not quiet:
            print(f"wrote {log_dir / name}: {len(df)} rows", file=sys.stderr)
    save_params(
        p,
        rig_dir / "rig_true.toml",
        header="True parameters of the synthetic sample rig (sysid.synth.TRUE_VALUES).\n"
        "Logs: input delay 1 sample, voltage noise 0.02 V, current noise 0.01 A,\n"
        "encoder quantization 8000 counts/rev. Made by: "
        "python -m sysid.synth data/logs",
    )
    atomic_write_text(rig_dir / "rig.toml", RIG_TOML)
    if not quiet:
        print(f"wrote {rig_dir / 'rig_true.toml'} and {rig_dir / 'rig.toml'}", file=sys.stderr)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sysid.synth", description=__doc__.split("\n")[0])
    ap.add_argument("log_dir", help="directory for the CSV logs (e.g. data/logs)")
    ap.add_argument(
        "--rig-dir",
        help="directory for rig.toml and rig_true.toml (default: the parent of LOG_DIR)",
    )
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    write_sample_data(a.log_dir, a.rig_dir, a.quiet)
    return 0


if __name__ == "__main__":
    sys.exit(main())


# ---- closed-loop records (issue 11): a position loop running while the log is recorded -----
CLOSED_LOOP_RIG = """\
# A fixed-ratio axis under a PD position loop (sysid.synth.closed_loop_log).
[geometry]
K_G = 66.0
K_D = 3.0
[encoder]
ppr = 2000
decoding = 4
[experiment]
phi0 = 0.0
u_max = 10.0
u_supply = 12.0
sample_rate = 1000.0
[backstepping]
k1 = 50.0
k2 = 80.0
kappa = 1.0
[fixed]           # the motor's datasheet
motor.R_M = 2.3
motor.k_E = 0.046
motor.k_m = 0.046
motor.b_M = 2e-6
[options]
offset = true
input_delay = 1
[controller]
kind = "pd"
kp = 60.0
kv = 0.12
speed = "average2"
u_limit = 10.0
"""


def closed_loop_truth(J_1=0.6, M_0=0.0):
    """The closed-loop benchmark's axis: the sample motor on a fixed-ratio drive (K_D = 3)
    with a load as heavy as the rotor (``J_1/(K_G K_D)^2`` about ``J_M``)."""
    return true_params(fixed_ratio_KD=3.0).with_values({"link.regime1.J": J_1})


def moves(t, rng, travel=40.0, dwell=0.25):
    """A position reference (rad at the motor): point-to-point moves of random length and
    speed (smoothstep profiles, some short and steep enough to saturate the loop), dwells."""
    ref = np.zeros_like(t)
    T = t[-1]
    t0, x = 0.1, 0.0
    while t0 < T:
        dur = rng.uniform(0.1, 0.2) if rng.random() < 0.35 else rng.uniform(0.25, 1.2)
        dx = rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 1.0) * travel
        x1 = float(np.clip(x + dx, -travel, travel))
        s = np.clip((t - t0) / dur, 0.0, 1.0)
        seg = t >= t0
        ref = np.where(seg, x + (x1 - x) * s * s * (3 - 2 * s), ref)
        x, t0 = x1, t0 + dur + rng.uniform(0.5, 2.0) * dwell
    return ref


@dataclass(frozen=True)
class Effects:
    """What the closed-loop benchmark's plant has and the model lacks: a flexible load (the
    load's share of the inertia, resonance in Hz, damping ratio), asymmetric dry friction
    (``M_FR (1 +- asym)``), a voltage gain error (applied = ``gain`` x commanded)."""

    load_share: float = 0.5
    resonance_hz: float = 40.0
    damping: float = 0.05
    asym: float = 0.15
    gain: float = 1.03


@numba.njit(cache=True)
def _two_mass(x, u, Jm, Jl, ks, cs, KMb, KMa, bl, Fp, Fn, M0, eps):
    """Derivatives of (theta_m, omega_m, theta_l, omega_l): motor and load (at the motor
    shaft) coupled by a spring; the load's dry friction Fp/Fn by direction, smoothed over
    ``eps`` rad/s."""
    tm, wm, tl, wl = x[0], x[1], x[2], x[3]
    spring = ks * (tm - tl) + cs * (wm - wl)
    F = (Fp if wl > 0 else Fn) * math.tanh(wl / eps)
    return np.array([wm, (KMb * u - KMa * wm - spring) / Jm, wl, (spring - bl * wl - F + M0) / Jl])


@numba.njit(cache=True)
def _pd_truth(
    x0, ref_c, n, dt, nsub, kp, kv, lim, cpr, Jm, Jl, ks, cs, KMb, KMa, bl, Fp, Fn, M0, eps, gain
):
    """The PD loop on the two-mass plant, quantised encoder, one-sample delay: counts and
    commanded voltage per sample."""
    q = 2.0 * math.pi / cpr
    counts = np.empty(n)
    ucmd = np.empty(n)
    x = x0.copy()
    q1 = q2 = math.floor(x[0] / q) * q
    u_prev = 0.0
    h = dt / nsub
    for k in range(n):
        c = math.floor(x[0] / q)
        counts[k] = c
        qk = c * q
        w = (qk - q2) / (2.0 * dt)
        u = kp * kv * (ref_c[k] * q - qk) - kv * w
        u = min(max(u, -lim), lim)
        ucmd[k] = u
        q2, q1 = q1, qk
        ua = gain * u_prev
        for _ in range(nsub):
            k1 = _two_mass(x, ua, Jm, Jl, ks, cs, KMb, KMa, bl, Fp, Fn, M0, eps)
            k2 = _two_mass(x + 0.5 * h * k1, ua, Jm, Jl, ks, cs, KMb, KMa, bl, Fp, Fn, M0, eps)
            k3 = _two_mass(x + 0.5 * h * k2, ua, Jm, Jl, ks, cs, KMb, KMa, bl, Fp, Fn, M0, eps)
            k4 = _two_mass(x + h * k3, ua, Jm, Jl, ks, cs, KMb, KMa, bl, Fp, Fn, M0, eps)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        u_prev = u
    return counts, ucmd


def closed_loop_log(
    p,
    seed,
    duration=20.0,
    rate=1000.0,
    kp=60.0,
    kv=0.12,
    u_limit=10.0,
    effects: Effects | None = None,
    offset_torque=0.0,
    travel=40.0,
    disturbance=0.0,
    disturbance_hz=2.0,
):
    """One closed-loop record of the fixed-ratio drive ``p`` under the PD loop of
    :data:`CLOSED_LOOP_RIG` (``u = kp kv (r - q) - kv omega``, ``average2`` speed, clipped,
    one-sample delay, quantised encoder): DataFrame ``time, voltage, encoder, reference``
    (the voltage column is the controller's command).  ``effects``: the plant is the
    two-mass plant of :class:`Effects` instead of the model (rigid, stick/slip).

    ``disturbance`` (V, RMS; the rigid plant only): an unmeasured voltage the drive adds to
    the command (supply ripple, a load torque per volt), white noise low-passed at
    ``disturbance_hz`` (first order).  The loop rejects it; an open-loop simulation from the
    logged command does not see it and drifts (:func:`disturbance_of`)."""
    if disturbance and effects is not None:
        raise ValueError("disturbance: only on the rigid plant (effects=None)")
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate
    n = int(round(duration * rate))
    t = np.arange(n) * dt
    cpr = p.encoder.counts_per_rev
    q = 2 * np.pi / cpr
    ref_c = moves(t, rng, travel) / q
    u_off = offset_torque / (p.motor.k_m / p.motor.R_M) + disturbance_of(
        n, dt, disturbance, disturbance_hz, np.random.default_rng([seed, 1])
    )
    m = p.motor
    K = (p.geometry.K_G * p.geometry.K_D) ** 2
    KMb, KMa = m.k_m / m.R_M, m.b_M + m.k_E * m.k_m / m.R_M
    J = m.J_M + p.regime1.J / K
    bl, F = p.regime1.b / K, p.regime1.M_FR / (p.geometry.K_G * p.geometry.K_D)
    if effects is None:
        e = Effects(load_share=0.5, resonance_hz=1e4, damping=1.0, asym=0.0, gain=1.0)
        rigid = True
    else:
        e, rigid = effects, False
    Jl = e.load_share * J
    Jm = J - Jl
    wr = 2 * np.pi * e.resonance_hz
    ks = wr * wr / (1 / Jm + 1 / Jl)
    cs = 2 * e.damping * wr / (1 / Jm + 1 / Jl)
    if rigid:
        counts, ucmd = _pd_model(p.vector(), ref_c, n, dt, 8, kp, kv, u_limit, cpr, u_off)
    else:
        counts, ucmd = _pd_truth(
            np.zeros(4),
            ref_c,
            n,
            dt,
            16,
            kp,
            kv,
            u_limit,
            cpr,
            Jm,
            Jl,
            ks,
            cs,
            KMb,
            KMa,
            bl,
            F * (1 + e.asym),
            F * (1 - e.asym),
            offset_torque,
            0.05,
            e.gain,
        )
    return pd.DataFrame(
        {
            "time": t,
            "voltage": ucmd,
            "encoder": counts.astype(np.int64),
            "reference": np.round(ref_c, 3),
        }
    )


def disturbance_of(n, dt, rms, hz, rng) -> np.ndarray:
    """``n`` samples of white noise low-passed at ``hz`` (first order, started in its
    stationary state), scaled to ``rms``; zeros for ``rms = 0``.

    >>> d = disturbance_of(200_000, 1e-3, 0.5, 2.0, np.random.default_rng(0))
    >>> round(float(np.sqrt(np.mean(d**2))), 1), disturbance_of(3, 1e-3, 0.0, 2.0, None)
    (0.5, array([0., 0., 0.]))
    """
    if rms == 0:
        return np.zeros(n)
    a = math.exp(-2.0 * math.pi * hz * dt)
    w = rng.standard_normal(n) * math.sqrt(1.0 - a * a)
    w[0] = rng.standard_normal()
    d = np.empty(n)
    d[0] = w[0]
    for k in range(1, n):
        d[k] = a * d[k - 1] + w[k]
    return rms * d


@numba.njit(cache=True)
def _pd_model(P, ref_c, n, dt, nsub, kp, kv, lim, cpr, u_off):
    """The PD loop on the model plant (:func:`dsd_fmu.simulate.substep`, stick/slip); the
    drive sees the command one sample late plus ``u_off[k]`` (V: the offset torque per volt
    and the disturbance)."""
    q = 2.0 * math.pi / cpr
    counts = np.empty(n)
    ucmd = np.empty(n)
    p, o = 0.0, 0.0
    q1 = q2 = 0.0
    u_prev = 0.0
    h = dt / nsub
    for k in range(n):
        c = math.floor(p / q)
        counts[k] = c
        qk = c * q
        w = (qk - q2) / (2.0 * dt)
        u = kp * kv * (ref_c[k] * q - qk) - kv * w
        u = min(max(u, -lim), lim)
        ucmd[k] = u
        q2, q1 = q1, qk
        for _ in range(nsub):
            p, o = substep(p, o, u_prev + u_off[k], 0.0, P, h)
        u_prev = u
    return counts, ucmd
