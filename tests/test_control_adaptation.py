"""The controller's estimator (controllers.adaptation): its solver against numpy, and what the
whole move's least squares learns on a fixed-ratio drive: a constant load, and the plant's
scales once the voltage has changed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers import Backstepping
from controllers.adaptation import ADAPT_STATE, LOAD, _solve_spd, load_reference
from controllers.closed_loop import PythonPlant, run_closed_loop
from controllers.loads import LoadSpec
from controllers.planner import default_move
from dsd_fmu.dynamics import terms_nb


@pytest.fixture(scope="module")
def servo10(servo):
    """The fixed-ratio servo of ``conftest`` planned with 10 % headroom (10.8 of 12 V)."""
    return servo.with_values({"experiment.u_max": 10.8})


def test_solve_spd_equals_numpy():
    rng = np.random.default_rng(3)
    for n in (4, 5):
        for _ in range(20):
            a = rng.normal(size=(n, n))
            A = a @ a.T + 0.1 * np.eye(n)
            b = rng.normal(size=n)
            np.testing.assert_allclose(_solve_spd(A, b), np.linalg.solve(A, b), rtol=1e-10)


def test_load_reference_of_a_fixed_ratio_is_K_Mb_K_G_K_D(servo10):
    servo = servo10
    """1 V holds K_Mb x 1 V at the motor, K_G K_D times that at the link."""
    kmb = servo.motor.k_m / servo.motor.R_M
    want = kmb * servo.geometry.K_G * servo.geometry.K_D
    assert load_reference(servo.vector()) == pytest.approx(want, rel=1e-12)


def _constant_torque(P, m_ext, direction):
    """The constant torque (N m at the motor) opposing a move in ``direction`` at low speed:
    the dry friction minus the link load's push along the move."""
    _, A1, F = terms_nb(0.0, 0.0, 0.0, m_ext, P)
    _, A0, _ = terms_nb(0.0, 0.0, 0.0, 0.0, P)
    return F - direction * (A1 - A0)


@pytest.mark.parametrize("volts", [0.5, -0.5])
def test_a_constant_load_is_learned(servo10, volts):
    """A constant link load of 0.5 V holding voltage (against and along the move).  During a
    move in one direction a load and the dry friction act alike, so what the estimate must
    get right is their sum: within 15 % of the model's dry friction at the end of the move
    (the load is 85 % of it; the load's integral action at rest, which moves it after the
    move, off for that check).  The drive then ends at least
    four times closer to the target 0.6 s after the move than without the estimator (against
    the move: within half a count)."""
    servo = servo10
    tr = default_move(servo, 1)
    q = 2 * math.pi / servo.encoder.counts_per_rev
    load = LoadSpec("constant", volts, "V").bind(servo, tr)
    d = tr.meta["direction"]

    def run(**kw):
        c = Backstepping(servo, tr, **kw)
        r = run_closed_loop(c, PythonPlant(servo), tr, servo, t_end=tr.t_final + 0.6, m_ext=load)
        return c, (r.phi[-1] - tr.meta["phi_final"]) / q

    c, e = run()
    c_move, _ = run(rest_load_gain=0.0)  # the estimate the move left (no integral at rest)
    want = _constant_torque(servo.vector(), load.torque_nm, d)
    got = _constant_torque(c_move.P[:-1], c_move.P[LOAD], d)
    friction = _constant_torque(servo.vector(), 0.0, d)
    assert abs(got - want) <= 0.15 * friction
    assert c.adapt_state[ADAPT_STATE.index("alpha")] == pytest.approx(1.0, abs=0.01)
    _, e_off = run(adapt=False)
    assert abs(e) <= abs(e_off) / 4.0
    if load.torque_nm * d < 0:  # against the move
        assert abs(e) <= 0.5


@pytest.mark.parametrize("regime", [1, 2])
def test_on_the_models_own_crank_drive_the_estimate_stays_at_the_model(nominal, regime):
    """Plant = model (the sample rig's crank drive, the paper's move): the regression,
    integrated sample by sample along the controller's own estimates, must describe the
    model's own plant, so the least squares end at the model (``alpha = beta = gamma = 1``, no
    load).  Held at the sample's start angle the torque factors ended 0.2 % low and the
    one-way move drifted the friction/load split to ``gamma`` 0.82 and a load of 9 % of what
    1 V holds (regime 2); at the middle angle with the two speed estimates' mean, no slope
    term and the start angle at its cell's centre, 0.9994 (torque factors), 1.019 (friction)
    and 1.1 % of that load.  On a one-way move the dry friction and a constant load act
    alike, so their split is the least determined: within 1 % here."""
    tr = default_move(nominal, regime)
    c = Backstepping(nominal, tr)
    run_closed_loop(c, PythonPlant(nominal), tr, nominal)
    est = {k: c.adapt_state[ADAPT_STATE.index(k)] for k in ("alpha", "beta", "gamma", "lam")}
    assert est["alpha"] == pytest.approx(1.0, abs=2e-4)
    assert est["beta"] == pytest.approx(1.0, abs=2e-4)
    assert est["gamma"] == pytest.approx(1.0, abs=0.01)
    assert abs(est["lam"]) <= 0.01 * load_reference(nominal.vector())


@pytest.mark.parametrize("regime", [1, 2])
def test_the_regression_integrates_the_models_own_motion_exactly(nominal, regime):
    """The estimator's double integral against an independent integration of the same model:
    the drive's motion under the controller's voltages, integrated by the plant's RK4 with 8
    substeps, fed to :func:`adapt_step` as exact angles, speeds and readings.  With the
    regressors' sample mean (the angle's advance as the speed) and slope the least squares are
    the model from the first samples on (1e-5; the offset within 0.05 count: the RK4's own
    error and the stop); with the mean of the two speeds and no slope term the first 8
    samples read 1.2 % of back-EMF that is not there."""
    from controllers.adaptation import ADAPT_BOUNDS, adapt_step, reset_state

    tr = default_move(nominal, regime)
    c = Backstepping(nominal, tr, adapt=False)
    r = run_closed_loop(c, PythonPlant(nominal), tr, nominal)
    n_end = int(np.searchsorted(r.t, tr.t_final))
    dt = float(r.t[1] - r.t[0])
    S = np.zeros(len(ADAPT_STATE))
    reset_state(S)
    S[ADAPT_STATE.index("phi0")] = r.phi[0]
    P = c.P0.copy()
    ref = load_reference(nominal.vector())
    for k in range(1, n_end):
        adapt_step(
            S, c.P0, P, r.phi[k - 1], r.phi[k], r.omega[k - 1], r.omega[k], r.u[k - 1], r.phi[k],
            dt, c._sgn, c.adapt_prior, *ADAPT_BOUNDS, c.load_max, 0.5 * c._q, c.adapt_brake,
        )  # fmt: skip
        if k in (8, 20, 100, n_end - 1):
            est = {n: S[ADAPT_STATE.index(n)] for n in ("alpha", "beta", "gamma", "lam", "delta")}
            assert est["alpha"] == pytest.approx(1.0, abs=1e-5), k
            assert est["beta"] == pytest.approx(1.0, abs=1e-5), k
            assert est["gamma"] == pytest.approx(1.0, abs=1e-3), k
            assert abs(est["lam"]) <= 1e-3 * ref, k
            assert abs(est["delta"]) <= 0.05 * c._q, k


@pytest.mark.parametrize("regime", [1, 2])
def test_a_heavy_weak_drive_is_estimated_outside_a_factor_two(nominal, regime):
    """Inertia x1.35 and motor constant x0.8 (the families' corner) make ``beta = s_k^2 / s_J``
    = 0.64 / 1.35 = 0.474, below half the model's: with the box at a factor 2 the estimate sat
    on 0.5, the law and the stopping look-ahead expected braking the drive does not have, and
    the move overshot 3.2 / 1.5 counts (regimes 1 / 2; with the bench's viscous and friction
    draws on top, 40-250).  Inside the box (a factor 4) the estimate reaches the plant and the
    drive stops within the bands (0.21 / 0 counts over)."""
    s_j, s_k = 1.35, 0.8
    keys_j = ("motor.J_M", "link.regime1.J", "link.regime2.J")
    plant = nominal.with_values(
        {
            **{k: nominal.get(k) * s_j for k in keys_j},
            "motor.k_m": nominal.motor.k_m * s_k,
            "motor.k_E": nominal.motor.k_E * s_k,
        }
    )
    tr = default_move(nominal, regime)
    c = Backstepping(nominal, tr)
    r = run_closed_loop(c, PythonPlant(plant), tr, nominal, settle=0.6)
    beta = c.adapt_state[ADAPT_STATE.index("beta")]
    assert beta == pytest.approx(s_k * s_k / s_j, rel=0.01)
    q = 2 * math.pi / nominal.encoder.counts_per_rev
    e = (r.phi - tr.meta["phi_final"]) * tr.meta["direction"] / q
    assert abs(e[-1]) <= 0.5 and e.max() <= 1.0


@pytest.mark.parametrize(
    "case", ["dry friction x0.4", "load along the move 0.8 V"], ids=["friction", "load"]
)
def test_an_excess_before_the_switch_is_read_as_the_weaker_braking(servo10, case):
    """On a fixed ratio at a constant voltage a torque error and a constant torque accelerate
    alike (the fixed-ratio argument, docs/control.md): a plant with less dry friction, or a
    load pushing along the move, accelerates faster than the model, and the prior alone reads
    the excess as a stronger motor, i.e. a stronger braking than the plant has.  The estimator
    keeps, of that reading and the load's, the one that brakes the weaker.  With less friction
    the drive then stops within the bands (overshoot <= 1 count, final within half a count 0.6
    s after the plan; the prior's reading alone, ``adapt_brake = 0``: 3.8 counts over).  With
    the load along the plant cannot brake as the plan does at the look-ahead's 11.4 V (10.6 V
    of it left), the governor gives up 1.7 ms, and the governed end inside a sample leaves
    2.2 counts of overshoot (docs/control.md); the prior's reading alone overshoots 17 counts:
    the reading must take at least four fifths of it away, and the drive end within half a
    count."""
    servo = servo10
    tr = default_move(servo, 1)
    q = 2 * math.pi / servo.encoder.counts_per_rev
    d = tr.meta["direction"]
    if case.startswith("dry"):
        dry = 0.4 * servo.get("link.regime1.M_FR")
        plant, load = servo.with_values({"link.regime1.M_FR": dry}), None
    else:  # a holding voltage against the move: the load pushes along it
        plant, load = servo, LoadSpec("constant", -0.8 * d, "V").bind(servo, tr)

    def run(**kw):
        c = Backstepping(servo, tr, **kw)
        r = run_closed_loop(c, PythonPlant(plant), tr, servo, t_end=tr.t_final + 0.6, m_ext=load)
        e = d * (r.phi - tr.meta["phi_final"]) / q
        return max(0.0, float(e.max())), float(e[-1])

    over, final = run()
    over_prior, _ = run(adapt_brake=0.0)
    assert abs(final) <= 0.5, final
    if load is None:
        assert over <= 1.0 and over_prior > 1.5, (over, over_prior)
    else:
        assert over <= over_prior / 5.0, (over, over_prior)
