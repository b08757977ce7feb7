"""Metrics of a run against hand computations; the co-simulation back-ends agree."""

import math

import numpy as np
import pytest

from controllers.backstepping import Backstepping
from controllers.closed_loop import FmuImage, FmuPlant, OpenLoop, PythonPlant, run_closed_loop
from controllers.metrics import compute_metrics, settle_time, v2_floor, v2_monotone_fraction
from controllers.planner import plan
from dsd_fmu.params import nominal


def test_settle_time():
    t = np.arange(0, 1.0005, 1e-3)
    x = np.exp(-10 * t)
    assert settle_time(t, x, 0.0, 1e-2) == pytest.approx(math.log(100) / 10, abs=1e-3)
    assert math.isnan(settle_time(t, 1 + 0 * t, 0.0, 0.5))
    assert settle_time(t, 0 * t, 0.0, 0.5) == 0.0


def test_v2_monotone_fraction_and_floor():
    V = np.array([5.0, 4.0, 4.5, 3.0, 0.1, 0.2, 0.05])
    sat = np.zeros(V.size, bool)
    # above floor 1: steps from 5, 4, 4.5, 3 -> one increase (4 -> 4.5) of four
    assert v2_monotone_fraction(V, sat, 1.0) == pytest.approx(0.75)
    sat[1] = True  # removes the steps 5->4 and 4->4.5
    assert v2_monotone_fraction(V, sat, 1.0) == 1.0
    q = 2 * math.pi / 8000
    assert v2_floor(8000, 1e-3, 50.0, 1.0) == pytest.approx(
        0.5 * q * q + 0.5 * (50 * q + q / 1e-3) ** 2
    )


def test_metrics_by_hand():
    p = nominal()
    tr = plan(p, 2)
    r = run_closed_loop(OpenLoop(tr, 1e-3), PythonPlant(p), tr, p)
    m = compute_metrics(r)
    e = r.phi - r.phi_d
    assert m.rms_phi == pytest.approx(math.sqrt(np.mean(e**2)))
    assert m.max_phi == pytest.approx(np.abs(e).max())
    assert m.final_counts == pytest.approx((r.phi[-1] - tr.meta["phi_final"]) * p.counts_per_rad)
    assert m.u_peak == pytest.approx(p.experiment.u_max)
    assert m.t_saturated == 0.0
    # the open loop applies the planned voltage: its mean over the move is the plan's
    n = int(tr.t_final / 1e-3)
    impulse = r.u[: n + 1].sum() * 1e-3
    tt = np.linspace(0, tr.t_final, 200001)
    assert impulse == pytest.approx(np.trapezoid(tr.u_at(tt), tt), abs=2e-3)


def test_overshoot_lateness_and_settled_error_by_hand():
    """A backward move (regime 2) that passes its target by 3 counts and comes back: the
    overshoot in the move's direction, the mean error of the last 50 ms, the time lost
    against the plan; the tracked reference defaults to the plan."""
    p = nominal()
    tr = plan(p, 2)
    r = run_closed_loop(OpenLoop(tr, 1e-3), PythonPlant(p), tr, p)
    q = 2 * math.pi / p.encoder.counts_per_rev
    k_end = int(round(tr.t_final / 1e-3)) + 1
    phi = np.where(np.arange(r.t.size) < k_end, r.phi_d, r.phi_target)
    phi[k_end + 10] = r.phi_target - 3.0 * q  # past the target, backwards
    r.phi = phi
    m = compute_metrics(r)
    assert m.overshoot_counts == pytest.approx(3.0)
    assert m.final_counts == pytest.approx(0.0, abs=1e-9)
    assert m.settled_counts == pytest.approx(0.0, abs=1e-9)
    assert m.t_late == pytest.approx(r.t[k_end + 11] - tr.t_final)
    assert m.rms_phi_tracked == m.rms_phi and m.governor_lag == 0.0
    # never within one count: no time of arrival
    r.phi = phi + 5 * q
    assert math.isnan(compute_metrics(r).t_late)
    # the governed reference in meta is the tracked one
    r.meta["phi_tracked"] = r.phi
    assert compute_metrics(r).rms_phi_tracked == 0.0


@pytest.fixture(scope="module")
def fmu_path(tmp_path_factory):
    from dsd_fmu.fmu import build_fmu

    return build_fmu(nominal(), tmp_path_factory.mktemp("fmu") / "plant.fmu")


def test_fmu_and_python_plants_agree(fmu_path):
    """The same closed loop on the FMU (FMPy slave API) and on the Python stepper."""
    p = nominal()
    tr = plan(p, 1)
    with FmuImage(fmu_path) as im:
        pl = FmuPlant(im, p)
        try:
            rf = run_closed_loop(Backstepping(p, tr), pl, tr, p)
        finally:
            pl.close()
        # parameters set by name change the FMU's plant exactly as the Python plant's
        pv = p.with_values({"motor.J_M": 1.7e-5, "link.regime1.M_FR": 0.7})
        pl = FmuPlant(im, pv)
        try:
            rf2 = run_closed_loop(OpenLoop(tr, 1e-3), pl, tr, p)
        finally:
            pl.close()
    rp = run_closed_loop(Backstepping(p, tr), PythonPlant(p), tr, p)
    rp2 = run_closed_loop(OpenLoop(tr, 1e-3), PythonPlant(pv), tr, p)
    # two integrators (C and numba) agree to ~1e-12 rad, not bit for bit: a sample whose
    # angle lies that close to a count boundary may read one count apart
    d = np.abs(rf.encoder - rp.encoder)
    assert d.max() <= 1 and np.count_nonzero(d) <= 0.01 * d.size
    assert np.max(np.abs(rf.phi - rp.phi)) < 1e-6
    assert np.max(np.abs(rf2.phi - rp2.phi)) < 1e-6
    assert np.max(np.abs(rf.beta - rp.beta)) < 1e-8
    assert np.max(np.abs(rf.current - rp.current)) < 1e-6
