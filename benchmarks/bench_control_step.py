"""Cost of one controller sample (goal: backstepping ``step()`` < 50 us in Python, with the
reference governor too).

Prints microseconds per sample for: the whole ``Backstepping.step`` (Kalman filter from
``sysid.kalman`` + prediction + law) with the governor idle (the nominal move) and engaged
(the readings of a closed loop on a plant whose motor constant is 20 % high: the governor
slows the reference on most samples) and with the stopping look-ahead acting (the readings of
a plant with 20 % more inertia: the adapted model finds the plan's braking infeasible, the
governor's look-ahead and the stop guard act at the end of the move), without the governor, its parts (the Kalman step
alone, the compiled law alone), the PD + feed-forward step with and without the governor
(engaged), and as a peer the same law written with the numpy ``dsd_fmu.dynamics.terms`` on
scalars (no compiled kernel), with the ratio.

    .venv/bin/python benchmarks/bench_control_step.py [--samples N]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from controllers.backstepping import Backstepping, make_estimator
from controllers.law import backstepping_law
from controllers.closed_loop import PythonPlant, run_closed_loop
from controllers.pid import PDFeedForward
from controllers.planner import plan
from dsd_fmu import kinematics as kin
from dsd_fmu.dynamics import terms
from dsd_fmu.params import nominal
from dsd_fmu.simulate import encoder_counts, simulate


def law_numpy(phi, om, pd_, od, dd, p, k1, k2, kappa, eps):
    """The same law with numpy scalars (peer, no numba)."""
    a = phi / p.geometry.K_G
    lam = p.geometry.lam
    reg = 1 if 1 + lam * math.cos(a) >= 0 else 2
    link = p.link(reg)
    m = p.motor
    M, A0, F = terms(
        kin.g(a, lam),
        kin.dg_dalpha(a, lam),
        om,
        0.0,
        0.0,
        p.geometry.K_G,
        m.J_M,
        m.k_m,
        m.k_E,
        m.R_M,
        m.b_M,
        link.J,
        link.b,
        link.M_FR,
    )
    f = (A0 - F * np.tanh(om / eps)) / M
    K = m.k_m / m.R_M / M
    e1 = phi - pd_
    z2 = om - od + k1 * e1
    return (-e1 / kappa + dd - k1 * (om - od) - f - k2 * z2) / K


def per_sample(fn, n):
    t0 = time.perf_counter()
    fn(n)
    return (time.perf_counter() - t0) / n * 1e6


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1179)
    args = ap.parse_args()
    p = nominal()
    tr = plan(p, 1)
    n = min(args.samples, int(tr.t_final * 1000))
    t = np.arange(n) * 1e-3
    counts = encoder_counts(simulate(p, t, tr.u_at(t)).phi, p.encoder.counts_per_rev).tolist()
    P = p.vector()
    g = p.backstepping
    # readings of a governed closed loop on a weaker motor (the governor acts on them)
    weak = p.with_values({"motor.k_m": 1.2 * p.motor.k_m, "motor.k_E": 1.2 * p.motor.k_E})
    gov_counts = run_closed_loop(Backstepping(p, tr), PythonPlant(weak), tr, p).encoder.tolist()
    heavy = p.with_values(
        {k: 1.2 * p.get(k) for k in ("motor.J_M", "link.regime1.J", "link.regime2.J")}
    )
    guard_counts = run_closed_loop(Backstepping(p, tr), PythonPlant(heavy), tr, p).encoder
    guard_counts = guard_counts.tolist()
    engaged = Backstepping(p, tr)
    active = 0
    for i in range(n):
        engaged.step(i * 1e-3, gov_counts[i])
        active += engaged.governed
    print(
        f"governor engaged on {active} of {n} samples of the motor +20 % readings "
        f"({1e3 * engaged.lag:.1f} ms given up)"
    )

    def run_bs(k):
        c = Backstepping(p, tr)
        for i in range(k):
            c.step(i * 1e-3, counts[i])

    def run_bs_gov(k):
        c = Backstepping(p, tr)
        for i in range(k):
            c.step(i * 1e-3, gov_counts[i])

    def run_bs_guard(k):
        c = Backstepping(p, tr)
        for i in range(k):
            c.step(i * 1e-3, guard_counts[i])

    def run_bs_clip(k):
        c = Backstepping(p, tr, governor=False)
        for i in range(k):
            c.step(i * 1e-3, counts[i])

    def run_pd(k):
        c = PDFeedForward(p, tr, tuning=tun)
        for i in range(k):
            c.step(i * 1e-3, counts[i])

    def run_pd_gov(k):
        c = PDFeedForward(p, tr, tuning=tun, governor=True)
        for i in range(k):
            c.step(i * 1e-3, gov_counts[i])

    def run_kf(k):
        e = make_estimator(p, 1e-3)
        for i in range(k):
            e.step(counts[i], 1e-3)

    phis = [c * 2 * math.pi / 8000 for c in counts]

    def run_law(k):
        for i in range(k):
            backstepping_law(phis[i], 100.0, phis[i], 100.0, 50.0, P, g.k1, g.k2, g.kappa, 1.57)

    def run_law_np(k):
        for i in range(k):
            law_numpy(phis[i], 100.0, phis[i], 100.0, 50.0, p, g.k1, g.k2, g.kappa, 1.57)

    from controllers.pid import tune_pd

    tun = tune_pd(p, 1)
    for fn in (
        run_bs,
        run_bs_gov,
        run_bs_guard,
        run_bs_clip,
        run_pd,
        run_pd_gov,
        run_law,
        run_law_np,
        run_kf,
    ):
        fn(10)  # compile / warm up
    best = {}
    for name, fn in (
        ("backstepping step (total)", run_bs),
        ("  governor engaged (motor +20 %)", run_bs_gov),
        ("  stop look-ahead (inertia +20 %)", run_bs_guard),
        ("  without the governor", run_bs_clip),
        ("  Kalman step (sysid.kalman)", run_kf),
        ("  compiled law (numba)", run_law),
        ("PD + feed-forward step", run_pd),
        ("  governor engaged (motor +20 %) ", run_pd_gov),
        ("peer: law with numpy scalars", run_law_np),
    ):
        best[name] = min(per_sample(fn, n) for _ in range(5))
        print(f"{name:34s} {best[name]:8.2f} us/sample")
    tot = max(
        best["backstepping step (total)"],
        best["  governor engaged (motor +20 %)"],
        best["  stop look-ahead (inertia +20 %)"],
    )
    print(
        f"goal 50 us (governor idle and engaged): {'met' if tot < 50 else 'NOT met'} "
        f"({tot:.1f} us, {1000 / tot:.0f}x real time at 1 kHz)"
    )
    ratio = best["peer: law with numpy scalars"] / best["  compiled law (numba)"]
    print(f"compiled law vs numpy peer: {ratio:.1f}x faster")
    idle = best["backstepping step (total)"]
    print(f"Kalman share of the step: {100 * best['  Kalman step (sysid.kalman)'] / idle:.0f} %")


if __name__ == "__main__":
    main()
