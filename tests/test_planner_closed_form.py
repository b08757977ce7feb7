"""Against the closed form: a fixed-ratio drive is linear in omega (with constant dry friction),
so its time-optimal move has an analytic switch and end time.

With K = K_Ma + b_G g^2 (g = 1/K_D), M = J_M + J_G g^2, tau = M/K and the friction F:
arc 1 (+u) reaches omega_s = c1 (1 - exp(-t_s/tau)), c1 = (K_Mb u - F)/K; arc 2 (-u) stops
after Delta = tau ln((omega_s + c2)/c2), c2 = (K_Mb u + F)/K, and the distance is
D = c1 t_s - c2 Delta (the tau*omega_s terms of both arcs cancel).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from controllers.planner import plan, plan_move
from dsd_fmu.params import DriveParams


def fixed_ratio(nominal, K_D=4.0, **over) -> DriveParams:
    d = nominal.to_dict()
    d["geometry"] = {"K_G": 66.0, "K_D": K_D}
    del d["link"]["regime2"]
    d["experiment"]["phi0"] = 0.0
    p = DriveParams.from_dict(d)
    return p.with_values(over) if over else p


def closed_form(p, distance, u):
    m, r = p.motor, p.regime1
    K_G, g = p.geometry.K_G, 1.0 / p.geometry.K_D
    K_Mb = m.k_m / m.R_M
    K = m.b_M + m.k_E * m.k_m / m.R_M + r.b / K_G**2 * g * g
    M = m.J_M + r.J / K_G**2 * g * g
    F = r.M_FR / K_G * abs(g)
    tau, c1, c2 = M / K, (K_Mb * u - F) / K, (K_Mb * u + F) / K

    def delta(ts):
        ws = c1 * (1 - math.exp(-ts / tau))
        return tau * math.log((ws + c2) / c2)

    ts = brentq(
        lambda ts: c1 * ts - c2 * delta(ts) - distance, 1e-12, 100.0, xtol=1e-15, rtol=1e-15
    )
    return ts, ts + delta(ts)


@pytest.mark.parametrize("M_FR", [0.0, 0.5, 3.0])
@pytest.mark.parametrize("distance", [-50.0, 2.0, 400.0])
def test_fixed_ratio_move_matches_closed_form(nominal, M_FR, distance):
    p = fixed_ratio(nominal, **{"link.regime1.M_FR": M_FR})
    u = 9.0
    tr = plan_move(p, 0.0, distance, u_max=u)
    ts, tf = closed_form(p, abs(distance), u)
    assert tr.meta["t_switch"] == pytest.approx(ts, abs=1e-9)
    assert tr.meta["t_final"] == pytest.approx(tf, abs=1e-9)
    assert tr.meta["phi_final"] == pytest.approx(distance, abs=1e-8)
    assert tr.meta["sequence"] == [math.copysign(u, distance), -math.copysign(u, distance)]


def test_plan_on_a_fixed_ratio_drive_needs_a_target(nominal):
    p = fixed_ratio(nominal)
    tr = plan(p, regime=1, phi1=30.0)
    assert tr.meta["regime"] == 1
    ts, tf = closed_form(p, 30.0, p.experiment.u_max)
    assert tr.meta["t_final"] == pytest.approx(tf, abs=1e-9)
    # beta is the crank angle over the fixed ratio
    np.testing.assert_allclose(tr.beta, tr.phi / 66.0 / 4.0, rtol=1e-14)
