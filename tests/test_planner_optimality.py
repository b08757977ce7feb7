"""Optimality, independent of the shooting: a search over all control sequences with up to
two switches (+u,-u,+u and -u,+u,-u with switch times 0 <= t1 <= t2 <= T, which contain every
sequence with fewer switches) finds none that ends at the target at rest sooner.

The end state is computed by a separate integrator (fixed-step RK4 of
:func:`dsd_fmu.simulate.substep`, steps fitted to the switch times), not by the planner's
DOP853 arcs.  The miss of an end state is ``hypot(phi - phi1, tau * omega)`` with ``tau`` the
motor's mechanical time constant (a speed ``omega`` coasts about ``tau * omega`` further).
At ``T = t_final`` the search must find the plan's own solution (miss ~ 3e-8, the RK4 error
at 0.5 ms steps: it can find a solution when one exists); one sample earlier the best miss
is large.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
from scipy.optimize import minimize

from controllers.planner import plan
from dsd_fmu.simulate import substep


@numba.njit(cache=True)
def end_state(P, phi0, u0, t1, t2, T, hmax):
    """State at T under u0 on [0, t1), -u0 on [t1, t2), u0 on [t2, T], from rest."""
    phi, om = phi0, 0.0
    edges = np.array([0.0, t1, t2, T])
    for j in range(3):
        d = edges[j + 1] - edges[j]
        if d <= 0.0:
            continue
        n = max(1, int(math.ceil(d / hmax)))
        h = d / n
        u = u0 if j != 1 else -u0
        for _ in range(n):
            phi, om = substep(phi, om, u, 0.0, P, h)
    return phi, om


def best_miss(p, tr, T, n_grid=15, n_starts=2, hmax=5e-4):
    """Smallest miss over both 2-switch patterns: grid over (t1, t2), then Nelder-Mead."""
    m = tr.meta
    P = p.vector()
    tau = p.motor.J_M / (p.motor.b_M + p.motor.k_E * p.motor.k_m / p.motor.R_M)

    def miss(u0, t1, t2):
        t1 = min(max(t1, 0.0), T)
        t2 = min(max(t2, t1), T)
        a, b = end_state(P, m["phi0"], u0, t1, t2, T, hmax)
        return math.hypot(a - m["phi_target"], tau * b)

    best = (math.inf, None)
    g = np.linspace(0.0, T, n_grid)
    for u0 in (m["u_max"], -m["u_max"]):
        vals = sorted((miss(u0, a, b), a, b) for i, a in enumerate(g) for b in g[i:])
        for _, a, b in vals[:n_starts]:
            r = minimize(
                lambda x, u0=u0: miss(u0, x[0], x[1]),
                [a, b],
                method="Nelder-Mead",
                options=dict(
                    xatol=1e-8,
                    fatol=1e-10,
                    maxiter=400,
                    initial_simplex=[[a, b], [a + T / 40, b], [a, b - T / 40]],
                ),
            )
            if r.fun < best[0]:
                best = (float(r.fun), (u0, *r.x))
    return best


@pytest.mark.parametrize("regime", [1, 2])
def test_no_two_switch_sequence_arrives_sooner(nominal, regime):
    tr = plan(nominal, regime=regime)
    m = tr.meta
    tf = m["t_final"]
    # the search finds the plan at T = t_final: one switch, at the planner's switch time
    found, (u0, t1, t2) = best_miss(nominal, tr, tf)
    assert found < 1e-6
    assert u0 == m["sequence"][0] or t1 <= 0.0  # a leading empty arc is the same control
    assert m["t_switch"] in (pytest.approx(t1, abs=1e-6), pytest.approx(t2, abs=1e-6))
    # one sample (1 ms) sooner nothing gets there: the miss is ~ peak speed * 1 ms; a tenth
    # of a sample sooner, a tenth of that (far above the 3e-8 floor of the search)
    earlier, _ = best_miss(nominal, tr, tf - 1e-3)
    assert earlier > 0.1
    slightly, _ = best_miss(nominal, tr, tf - 1e-4)
    assert 0.01 < slightly < earlier


@pytest.mark.slow
@pytest.mark.parametrize("regime", [1, 2])
def test_no_two_switch_sequence_arrives_much_sooner(nominal, regime):
    tr = plan(nominal, regime=regime)
    tf = tr.meta["t_final"]
    misses = [
        best_miss(nominal, tr, T, n_grid=31, n_starts=3)[0] for T in (tf - 3e-3, 0.9 * tf, 0.5 * tf)
    ]
    assert min(misses) > 0.3
    assert misses == sorted(misses)  # the sooner, the farther from the target
