"""Speed of the plant simulators: compiled RK4 vs the scipy reference, on the same 20 s log.

Prints simulated seconds per wall second for each and their ratio, and the position difference.
Run: python benchmarks/bench_simulate.py
"""

from __future__ import annotations

import time

import numpy as np

from dsd_fmu.params import nominal
from dsd_fmu.simulate import simulate


def main():
    p = nominal()
    t = np.arange(0, 20.0, 1e-3)
    rng = np.random.default_rng(0)
    u = 6.0 + 5.0 * np.sin(2 * np.pi * 0.3 * t) + rng.normal(0, 1.0, t.size)  # turns the crank
    simulate(p, t[:10], u[:10])  # compile (numba cache) outside the timing
    t0 = time.perf_counter()
    n = 5
    for _ in range(n):
        fast = simulate(p, t, u)
    t_fast = (time.perf_counter() - t0) / n
    short = t < 2.0  # the reference restarts at every sample
    t0 = time.perf_counter()
    ref = simulate(p, t[short], u[short], method="reference")
    t_ref = (time.perf_counter() - t0) * (t.size / short.sum())
    err = np.max(np.abs(fast.phi[short] - ref.phi))
    print(
        f"rk4 (compiled, 8 substeps):  {t_fast * 1e3:8.1f} ms for 20 s at 1 kHz "
        f"({20.0 / t_fast:,.0f} x real time)"
    )
    print(f"reference (solve_ivp DOP853): {t_ref:8.1f} s  for 20 s (extrapolated from 2 s)")
    print(f"speed ratio rk4/reference: {t_ref / t_fast:,.0f} x; max |dphi| on 2 s: {err:.2e} rad")


if __name__ == "__main__":
    main()
