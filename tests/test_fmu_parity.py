"""Parity of the FMU with a tight-tolerance solution of the Python model (< 1e-6 rad).

The reference is ``dsd_fmu.simulate.simulate(..., method="reference")`` (DOP853, rtol 1e-11,
restarted at input breakpoints and speed zero crossings).  The FMU sees the paper's
bang-bang of eq. (23) through its communication grid: the switch happens at the first
communication point at or after the paper's switching time, and the reference gets exactly
that profile.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from fmpy import simulate_fmu

from dsd_fmu.fmu import build_cached
from dsd_fmu.fmu.drive import run_cosim
from dsd_fmu.params import DriveParams, nominal
from dsd_fmu.simulate import simulate, step_profile

FMI = [2, 3]
PAPER = {1: (10.8, 1.165, 1.183), 2: (-10.8, 0.500, 0.518)}  # u0, t_switch, t_end
STEPS = [1e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2]
TOL = 1e-6  # rad


@functools.lru_cache(maxsize=None)
def reference(regime: int, t_switch: float, t_end: float):
    """Reference on a 1 ms grid, switch at ``t_switch``."""
    u0 = PAPER[regime][0]
    t = np.arange(round(t_end / 1e-3) + 1) * 1e-3
    return simulate(nominal(), t, step_profile([(0.0, u0), (t_switch, -u0)]), method="reference")


def grid(regime, H):
    u0, ts, te = PAPER[regime]
    n = math.ceil(te / H - 1e-9)
    k_switch = math.ceil(ts / H - 1e-9)
    t = np.arange(n + 1) * H
    u = np.where(np.arange(n + 1) < k_switch, u0, -u0)
    return t, u, round(k_switch * H, 12), round(n * H, 12)


def on_ms_grid(t):
    """Indices of times that are multiples of 1 ms, and those multiples."""
    k = np.round(t / 1e-3)
    sel = np.abs(t - k * 1e-3) < 1e-12
    return sel, k[sel].astype(int)


# FMI 3.0 shares model.c with 2.0: its smallest and largest step suffice (keeps tests fast)
# the fast tier keeps the 1 ms step of the drive's own sample rate; the rest of the grid of
# steps runs in the slow one
CASES = [
    pytest.param(2, r, H, marks=() if H == 1e-3 else pytest.mark.slow)
    for r in (1, 2)
    for H in STEPS
] + [(3, r, H) for r in (1, 2) for H in (STEPS[0], STEPS[-1])]


@pytest.mark.parametrize("fmi,regime,H", CASES)
def test_cosim_parity_paper_bang_bang(nominal, fmi, regime, H):
    t, u, ts, te = grid(regime, H)
    r = run_cosim(build_cached(nominal, fmi), t, u)
    ref = reference(regime, ts, te)
    sel, k = on_ms_grid(t)
    assert sel.sum() >= 50
    err = np.max(np.abs(r.phi[sel] - ref.phi[k]))
    assert err < TOL, f"max |phi_fmu - phi_ref| = {err:.3g} rad at H = {H}"
    assert np.max(np.abs(r.omega[sel] - ref.omega[k])) < 1e-4
    # the move really goes through its regime (and the test is not trivially satisfied)
    assert abs(r.phi[-1] - r.phi[0]) > 100
    assert r.regime[len(t) // 2] == regime


@pytest.mark.parametrize("fmi", FMI)
def test_cosim_variable_step_size(nominal, fmi):
    """Irregular communication steps that hit the switching time exactly."""
    rng = np.random.default_rng(3)
    t = [0.0]
    for target in (1.165, 1.183):
        while t[-1] < target - 1e-12:
            t.append(min(t[-1] + rng.uniform(1e-4, 4e-3), target))
    t = np.array(t)
    u = np.where(t < 1.165 - 1e-12, 10.8, -10.8)
    r = run_cosim(build_cached(nominal, fmi), t, u)
    ref = simulate(nominal, t, step_profile([(0.0, 10.8), (1.165, -10.8)]), method="reference")
    assert np.max(np.abs(r.phi - ref.phi)) < TOL
    assert len(set(np.round(np.diff(t), 9))) > 100  # really variable


def _me_or_cs(nominal, fmi, regime, kind):
    u0, ts, te = PAPER[regime]
    sig = np.array(
        [(0.0, u0, 0.0), (ts, u0, 0.0), (ts, -u0, 0.0), (te, -u0, 0.0)],
        dtype=[("time", float), ("u", float), ("M_ext", float)],
    )
    res = simulate_fmu(
        str(build_cached(nominal, fmi)),
        fmi_type=kind,
        stop_time=te,
        output_interval=1e-3,
        input=sig,
        relative_tolerance=1e-10,
        output=["phi", "omega", "regime", "encoder"],
    )
    tt = res["time"]
    last = np.r_[tt[1:] != tt[:-1], True]  # after an event: the value after it
    ref = reference(regime, ts, te)
    phi = np.interp(ref.t, tt[last], res["phi"][last])
    return res, ref, phi


@pytest.mark.parametrize("fmi", FMI)
@pytest.mark.parametrize("regime", [1, 2])
def test_model_exchange_parity_fmpy_cvode(nominal, fmi, regime):
    res, ref, phi = _me_or_cs(nominal, fmi, regime, "ModelExchange")
    err = np.max(np.abs(phi - ref.phi))
    assert err < TOL, f"ME: max |phi - phi_ref| = {err:.3g} rad"
    assert abs(res["phi"][-1] - res["phi"][0]) > 100


@pytest.mark.parametrize("fmi", FMI)
def test_simulate_fmu_cosimulation(nominal, fmi):
    res, ref, phi = _me_or_cs(nominal, fmi, 1, "CoSimulation")
    assert np.max(np.abs(phi - ref.phi)) < TOL
    enc = np.floor(res["phi"] * 8000 / (2 * np.pi)).astype(int)
    assert np.array_equal(res["encoder"], enc)


def _stiction_case(p):
    """Stuck (|A| <= F), breakaway, reversal through zero, stop and stick again."""
    steps = [(0.0, 0.1), (0.05, 2.0), (0.15, -2.0), (0.25, 0.05), (0.40, 0.05)]
    t = np.arange(0, 401) * 1e-3
    prof = step_profile(steps)
    u = prof(t)
    return t, u, prof


@pytest.mark.parametrize("fmi", FMI)
@pytest.mark.parametrize("H", [1e-3, pytest.param(1e-2, marks=pytest.mark.slow)])
def test_cosim_stick_slip_with_external_torque(nominal, fmi, H):
    """Stuck, breakaway, reversal and a stop inside communication steps of 1 and 10 ms."""
    p = nominal.with_values({"experiment.phi0": 0.0})
    t, u, prof = _stiction_case(p)
    ref = simulate(p, t, prof, -0.2, method="reference")
    every = round(H / 1e-3)
    tc = t[::every]
    r = run_cosim(build_cached(p, fmi), tc, prof(tc), np.full(tc.size, -0.2))
    assert np.max(np.abs(r.phi - ref.phi[::every])) < TOL
    n_stuck = 50 // every
    assert np.all(r.phi[:n_stuck] == 0.0) and np.all(r.omega[:n_stuck] == 0.0)  # stuck exactly
    assert r.phi[150 // every] > 0.5 and np.min(r.omega) < -1.0  # moved and reversed
    assert np.all(r.omega[-n_stuck:] == 0.0) and np.ptp(r.phi[-n_stuck:]) == 0.0  # stuck again


@pytest.mark.parametrize("fmi", FMI)
def test_cosim_regime_changes_inside_long_steps(nominal, fmi):
    """Constant voltage for 3 s: the crank turns on through both regimes several times; the
    boundary crossings fall inside 10 ms communication steps and are located there."""
    t = np.arange(301) * 1e-2
    ref = simulate(nominal, t, np.full(t.size, 10.8), method="reference")
    r = run_cosim(build_cached(nominal, fmi), t, np.full(t.size, 10.8))
    assert np.max(np.abs(r.phi - ref.phi)) < TOL
    assert np.count_nonzero(np.diff(r.regime)) >= 3
    assert np.array_equal(r.regime, ref.regime)


@pytest.mark.parametrize("kind", ["ModelExchange", "CoSimulation"])
def test_stick_slip_me_and_cs_through_simulate_fmu(nominal, kind):
    p = nominal.with_values({"experiment.phi0": 0.0})
    t, u, prof = _stiction_case(p)
    ref = simulate(p, t, prof, method="reference")
    times = [0.0, 0.05, 0.05, 0.15, 0.15, 0.25, 0.25, 0.40]
    vals = [0.1, 0.1, 2.0, 2.0, -2.0, -2.0, 0.05, 0.05]
    sig = np.array(
        list(zip(times, vals, [0.0] * 8)), dtype=[("time", float), ("u", float), ("M_ext", float)]
    )
    res = simulate_fmu(
        str(build_cached(p, 2)),
        fmi_type=kind,
        stop_time=0.4,
        output_interval=1e-3,
        input=sig,
        relative_tolerance=1e-10,
        output=["phi", "omega"],
    )
    tt = res["time"]
    last = np.r_[tt[1:] != tt[:-1], True]
    phi = np.interp(t, tt[last], res["phi"][last])
    assert np.max(np.abs(phi - ref.phi)) < TOL
    assert np.ptp(ref.phi[-50:]) == 0.0 and abs(ref.phi[-1]) > 0.1


@pytest.mark.parametrize("fmi", FMI)
def test_fixed_ratio_drive_parity(nominal, fmi):
    d = nominal.to_dict()
    del d["geometry"]["lam"], d["link"]["regime2"]
    d["geometry"]["K_D"] = 2.0
    d["experiment"]["phi0"] = 1.0
    p = DriveParams.from_dict(d)
    t = np.arange(0, 301) * 1e-3
    prof = step_profile([(0.0, 5.0), (0.2, -5.0)])
    ref = simulate(p, t, prof, method="reference")
    r = run_cosim(build_cached(p, fmi), t, prof(t))
    assert np.max(np.abs(r.phi - ref.phi)) < TOL
    np.testing.assert_allclose(r.beta, r.alpha / 2.0, rtol=0, atol=1e-15)
    assert np.all(r.regime == 1) and np.ptp(r.phi) > 10
