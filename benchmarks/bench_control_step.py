"""Cost of one controller sample (goal: backstepping ``step()`` < 50 us in Python).

Prints microseconds per sample for: the whole ``Backstepping.step`` (Kalman filter from
``sysid.kalman`` + prediction + law), its parts (the Kalman step alone, the compiled law
alone), the PD + feed-forward step, and as a peer the same law written with the numpy
``dsd_fmu.dynamics.terms`` on scalars (no compiled kernel), with the ratio.

    .venv/bin/python benchmarks/bench_control_step.py [--samples N]
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from controllers.backstepping import Backstepping, backstepping_law, make_estimator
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
    M, A0, F = terms(kin.g(a, lam), kin.dg_dalpha(a, lam), om, 0.0, 0.0, p.geometry.K_G,
                     m.J_M, m.k_m, m.k_E, m.R_M, m.b_M, link.J, link.b, link.M_FR)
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

    def run_bs(k):
        c = Backstepping(p, tr)
        for i in range(k):
            c.step(i * 1e-3, counts[i])

    def run_pd(k):
        c = PDFeedForward(p, tr, tuning=tun)
        for i in range(k):
            c.step(i * 1e-3, counts[i])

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
    run_bs(10), run_pd(10), run_law(10), run_law_np(10), run_kf(10)      # compile / warm up
    best = {}
    for name, fn in (("backstepping step (total)", run_bs), ("  Kalman step (sysid.kalman)", run_kf),
                     ("  compiled law (numba)", run_law), ("PD + feed-forward step", run_pd),
                     ("peer: law with numpy scalars", run_law_np)):
        best[name] = min(per_sample(fn, n) for _ in range(5))
        print(f"{name:34s} {best[name]:8.2f} us/sample")
    tot = best["backstepping step (total)"]
    print(f"goal 50 us: {'met' if tot < 50 else 'NOT met'} ({tot:.1f} us, "
          f"{1000 / tot:.0f}x real time at 1 kHz)")
    print(f"compiled law vs numpy peer: {best['peer: law with numpy scalars'] / best['  compiled law (numba)']:.1f}x faster")
    print(f"Kalman share of the step: {100 * best['  Kalman step (sysid.kalman)'] / tot:.0f} %")


if __name__ == "__main__":
    main()
