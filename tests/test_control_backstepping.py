"""Backstepping controller: tracking on the paper's moves, robustness, eq. (22), delay, limits."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from controllers.backstepping import Backstepping
from controllers.law import backstepping_law, default_omega_eps
from controllers.closed_loop import OpenLoop, PythonPlant, run_closed_loop
from controllers.metrics import compute_metrics, v2_floor
from controllers.planner import plan
from dsd_fmu.dynamics import omega_dot
from dsd_fmu.params import nominal


@pytest.fixture(scope="module")
def p():
    return nominal()


@pytest.fixture(scope="module")
def refs(p):
    return {r: plan(p, r) for r in (1, 2)}


GROUPS = {
    "inertia": ("motor.J_M", "link.regime1.J", "link.regime2.J"),
    "friction": (
        "motor.b_M",
        "link.regime1.b",
        "link.regime2.b",
        "link.regime1.M_FR",
        "link.regime2.M_FR",
    ),
    "motor": ("motor.k_m", "motor.k_E"),
}


def scaled(p, group, k):
    """Plant with one parameter group off by the factor k."""
    return p.with_values({key: p.get(key) * k for key in GROUPS[group]})


@pytest.mark.parametrize("regime", [1, 2])
def test_nominal_tracking_within_one_count(p, refs, regime):
    tr = refs[regime]
    r = run_closed_loop(Backstepping(p, tr), PythonPlant(p), tr, p)
    m = compute_metrics(r)
    assert abs(m.final_counts) < 1.0
    assert m.rms_beta_deg < 0.5
    assert np.isfinite(m.t_within_count) and m.t_within_count < tr.t_final + 0.2
    # the target is the far extreme position
    assert abs(r.phi_target - tr.meta["phi_final"]) < 1e-12
    assert np.all(np.abs(r.u) <= p.experiment.u_supply + 1e-12)


# motor constant +20% is left out: k_E k_m/R_M grows by 44 %, the top speed at 12 V drops below
# the reference's 255 rad/s and every controller saturates (shown in the validation report).
@pytest.mark.parametrize(
    "group,k",
    [("inertia", 0.8), ("inertia", 1.2), ("friction", 0.8), ("friction", 1.2), ("motor", 0.8)],
)
def test_open_loop_degrades_backstepping_holds(p, refs, group, k):
    plant = scaled(p, group, k)
    for regime in (1, 2):
        tr = refs[regime]
        bs = compute_metrics(run_closed_loop(Backstepping(p, tr), PythonPlant(plant), tr, p))
        ol = compute_metrics(run_closed_loop(OpenLoop(tr, 1e-3), PythonPlant(plant), tr, p))
        assert abs(bs.final_counts) < 1.0
        # open loop ends far from the target and tracks visibly worse
        assert abs(ol.final_counts) > 1.5
        assert abs(ol.final_counts) > 5 * abs(bs.final_counts)
        assert ol.rms_phi > 5 * bs.rms_phi
        assert ol.rms_beta_deg > 5 * bs.rms_beta_deg


@pytest.mark.parametrize("regime", [1, 2])
def test_v2_monotone_without_saturation(p, regime):
    """A feasible (slower, u_max = 6 V) reference and a 0.3 rad initial error: V2 never
    increases above the quantisation floor, nothing saturates."""
    tr = plan(p, regime, u_max=6.0)
    start = p.phi0 + (0.3 if regime == 1 else -0.3)
    r = run_closed_loop(Backstepping(p, tr), PythonPlant(p, phi0=start), tr, p)
    assert not r.saturated.any()
    floor = v2_floor(p.encoder.counts_per_rev, 1e-3, p.backstepping.k1, p.backstepping.kappa)
    V = r.V2
    above = V[:-1] > floor
    assert above.sum() > 20  # the transient is well above the floor
    assert np.all(np.diff(V)[above] <= 0.0)
    assert compute_metrics(r).V2_monotone == 1.0
    # it converges: e1 ends within one count
    assert abs(r.e1[-1]) < 2 * math.pi / p.encoder.counts_per_rev


def test_eq22_continuous_time(p):
    """Continuous closed loop (true state, exact sign, no saturation) integrated by solve_ivp:
    dV2/dt from the solution equals -k1 e1^2 - kappa k2 z2^2 (eq. 22).  A 6 V reference
    leaves the feedback room under the 12 V supply."""
    tr = plan(p, 1, u_max=6.0)
    P = p.vector()
    k1, k2, kappa = p.backstepping.k1, p.backstepping.k2, p.backstepping.kappa
    umax_seen = [0.0]

    def ctrl(t, x):
        pd_, od, dd = (float(v) for v in tr.at(t))
        u, e1, z2 = backstepping_law(x[0], x[1], pd_, od, dd, P, k1, k2, kappa, 0.0)
        umax_seen[0] = max(umax_seen[0], abs(u))
        return u, e1, z2

    def rhs(t, x):
        u, _, _ = ctrl(t, x)
        return [x[1], float(omega_dot(x[0], x[1], u, p))]

    x = [p.phi0 - 0.2, 5.0]  # behind the reference, already moving forward
    t1 = 0.25  # the transient; the switch comes later (~1.8 s)
    assert tr.meta["t_switch"] > t1
    sol = solve_ivp(rhs, (0.0, t1), x, method="DOP853", rtol=1e-11, atol=1e-12, dense_output=True)
    assert sol.success
    assert umax_seen[0] < p.experiment.u_supply  # eq. 22 holds only unsaturated
    _assert_eq22(sol, tr, t1, k1, k2, kappa)


def _assert_eq22(sol, tr, t1, k1, k2, kappa, extra=None):
    """On a dense solve_ivp solution: V (``V2``, plus ``extra(xs)``) has the derivative of eq.
    22, ``-k1 e1^2 - kappa k2 z2^2`` (central difference), and decreases, where it is above
    the integration's rounding level; the drive moves forward throughout.  Returns the states
    on the grid."""
    tt = np.linspace(0.0, t1, 500)[1:-1]
    h = 1e-6

    def v(tq):
        xs = sol.sol(tq)
        e1 = xs[0] - tr.at(tq)[0]
        z2 = xs[1] - tr.at(tq)[1] + k1 * e1
        V = 0.5 * e1**2 + 0.5 * kappa * z2**2 + (0.0 if extra is None else extra(xs))
        return V, e1, z2, xs

    V, e1, z2, xs = v(tt)
    dV = (v(tt + h)[0] - v(tt - h)[0]) / (2 * h)
    pred = -k1 * e1**2 - kappa * k2 * z2**2
    assert np.all(xs[1] > 0)  # moving forward: the exact friction sign is smooth
    live = V > 1e-6 * V[0]
    assert live.sum() > 100
    np.testing.assert_allclose(dV[live], pred[live], rtol=1e-3, atol=1e-9 * abs(pred).max())
    assert np.all(np.diff(V)[live[:-1]] < 0)
    return xs


@pytest.mark.slow  # solve_ivp on the vectorised plant, about 8 s
def test_eq22_holds_for_V3_with_the_load_tuning_function(p):
    """Continuous closed loop with an unknown constant link torque (0.3 N m) and the load's
    tuning function running (``dlam/dt = gamma_l kappa w_l z2``, ``w_l`` the plant's
    acceleration per unit link torque, the law on ``lam_hat``), integrated by solve_ivp:
    ``V3 = V2 + (lam - lam_hat)^2 / (2 gamma_l)`` has the derivative of eq. 22, ``-k1 e1^2 -
    kappa k2 z2^2``, and decreases; the argument of docs/control.md, checked on the crank
    drive, whose ``w_l`` changes with the angle."""
    from controllers.adaptation import LOAD, rest_load_gain

    tr = plan(p, 1, u_max=6.0)
    P = np.append(p.vector(), 0.0)
    k1, k2, kappa = p.backstepping.k1, p.backstepping.k2, p.backstepping.kappa
    L, gam = 0.3, rest_load_gain(P, k1, k2, kappa)

    def rhs(t, x):
        Pl = P.copy()
        Pl[LOAD] = x[2]
        pd_, od, dd = (float(v) for v in tr.at(t))
        u, e1, z2 = backstepping_law(x[0], x[1], pd_, od, dd, Pl, k1, k2, kappa, 0.0)
        wl = float(omega_dot(x[0], x[1], 0.0, p, 1.0) - omega_dot(x[0], x[1], 0.0, p, 0.0))
        return [x[1], float(omega_dot(x[0], x[1], u, p, L)), gam * kappa * wl * z2]

    t1 = 0.25
    x0 = [p.phi0 - 0.2, 5.0, 0.0]
    sol = solve_ivp(rhs, (0.0, t1), x0, method="DOP853", rtol=1e-11, atol=1e-12, dense_output=True)
    assert sol.success
    xs = _assert_eq22(sol, tr, t1, k1, k2, kappa, lambda xs: (L - xs[2]) ** 2 / (2 * gam))
    assert abs(xs[2, -1] - L) < abs(x0[2] - L)  # the estimate moved toward the load


def test_law_finite_at_extreme_position(p):
    """At the extreme position g = 0: K(x) = K_Mb/J_M, f = -K_Ma omega / J_M (link decoupled)."""
    P = p.vector()
    phi, om = p.phi0, 3.0
    pd_, od, dd = phi + 0.01, 2.0, 100.0
    k1, k2, kappa = 50.0, 80.0, 1.0
    u, e1, z2 = backstepping_law(phi, om, pd_, od, dd, P, k1, k2, kappa, 1.0)
    m = p.motor
    K = (m.k_m / m.R_M) / m.J_M
    f = -(m.b_M + m.k_E * m.k_m / m.R_M) * om / m.J_M
    e1_ = phi - pd_
    z2_ = om - od + k1 * e1_
    expect = (-e1_ / kappa + dd - k1 * (om - od) - f - k2 * z2_) / K
    assert math.isfinite(u)
    assert u == pytest.approx(expect, rel=1e-9)
    assert (e1, z2) == pytest.approx((e1_, z2_))


def test_one_sample_delay_and_saturation(p, refs):
    tr = refs[1]
    c = Backstepping(p, tr, governor=False)  # the clip alone (the governor fits the demand)
    n0 = int(np.floor(p.phi0 * p.counts_per_rad))
    c.step(0.0, n0)
    prev = c.u_next
    # a reading far off the reference: the next computed voltage saturates, but the voltage
    # applied now is still the one computed at the previous sample
    u = c.step(1e-3, n0 - 5000)
    assert u == prev
    assert abs(c.u_next) == p.experiment.u_supply and abs(c.u_unsat) > p.experiment.u_supply
    u2 = c.step(2e-3, n0 - 5000)
    assert abs(u2) == p.experiment.u_supply and c.saturated


def test_omega_eps_is_two_counts_per_sample(p):
    assert default_omega_eps(p) == pytest.approx(2 * 2 * math.pi / 8000 * 1000.0)


def test_compiled_step_equals_python_path(p, refs):
    """The one-call compiled sample and the Python path of step() give the same voltages."""
    tr = refs[2]
    r = run_closed_loop(Backstepping(p, tr), PythonPlant(p), tr, p)
    a, b = Backstepping(p, tr), Backstepping(p, tr)
    b.ref.index = lambda t: -1  # force the Python path (reference via ref.at)
    ua, ub, va, vb = [], [], [], []
    for k, c in enumerate(r.encoder[:-1]):
        ua.append(a.step(k * 1e-3, int(c)))
        ub.append(b.step(k * 1e-3, int(c)))
        va.append(a.V2)
        vb.append(b.V2)
    np.testing.assert_allclose(ua, ub, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(va, vb, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ua, r.u[:-1], rtol=0, atol=0)


# ---- the adapted model (issue 13) ----


@pytest.mark.parametrize(
    "group, keys, k, want",
    [
        ("inertia", ("motor.J_M", "link.regime1.J", "link.regime2.J"), 1.2, (1 / 1.2, 1 / 1.2)),
        ("motor constant", ("motor.k_m", "motor.k_E"), 0.8, (0.8, 0.64)),
    ],
)
def test_adapted_scales(p, refs, group, keys, k, want):
    """The least-squares estimate of ``alpha = s_k / s_J`` and ``beta = s_k^2 / s_J`` after
    its window (the acceleration from rest) is within 0.5 % of the plant's, and the
    controller's model is the plant's to that accuracy."""
    from controllers.adaptation import ADAPT_STATE

    plant = p.with_values({key: p.get(key) * k for key in keys})
    c = Backstepping(p, refs[1])
    run_closed_loop(c, PythonPlant(plant), refs[1], p)
    i = ADAPT_STATE.index("alpha")
    al, be = c.adapt_state[i], c.adapt_state[i + 1]
    assert al == pytest.approx(want[0], rel=5e-3) and be == pytest.approx(want[1], rel=5e-3)
    for key in keys:
        assert c.P[__import__("dsd_fmu.dynamics").dynamics.IDX[key]] == pytest.approx(
            plant.get(key), rel=1e-2
        )


def test_adaptation_off_keeps_the_model(p, refs):
    c = Backstepping(p, refs[1], adapt=False)
    run_closed_loop(c, PythonPlant(p), refs[1], p)
    assert np.array_equal(c.P[:-1], p.vector(), equal_nan=True) and c.P[-1] == 0.0  # no load


def test_nominal_final_error_within_a_fifth_of_a_count(p, refs):
    """Model = plant: the estimator (which sees no error to learn) leaves the final error
    within 0.2 count (issue 19) and nothing overshoots a count."""
    for regime in (1, 2):
        r = run_closed_loop(Backstepping(p, refs[regime]), PythonPlant(p), refs[regime], p)
        m = compute_metrics(r)
        assert abs(m.final_counts) <= 0.2 and m.overshoot_counts <= 1.0


# ---- a fixed-ratio drive at 100 Hz with dry friction (issue 12) ----


def test_sampled_gains(p, servo):
    """At 1 kHz the gains are the rig's; at 100 Hz k1 = 50, k2 = 80 /s would make the sampled
    loop diverge (loop gain 2.4 on its own voltage): both are scaled to loop gain 0.5."""
    from controllers.law import MAX_LOOP_GAIN, sampled_gains

    assert sampled_gains(50.0, 80.0, 1.0, 1e-3) == (50.0, 80.0)
    k1, k2 = sampled_gains(50.0, 80.0, 1.0, 1e-2)
    h = 1.5e-2
    assert k1 / k2 == pytest.approx(50.0 / 80.0)
    assert (k1 + k2) * h + (1 + k1 * k2) * h * h / 2 == pytest.approx(MAX_LOOP_GAIN)


@pytest.mark.parametrize("off", [1.5, 4.0])
def test_fixed_ratio_drive_with_stiction_reaches_the_target(servo, off):
    """A drive stuck ``off`` counts short of a resting target (100 Hz servo, the model's own
    stiction): the linear feedback of a few counts is below the dry friction, so without the
    stiction compensation at rest it never moves; with it, it breaks away and ends within 0.5
    count, with no +-u_supply limit cycle at rest.  (The estimator is off: its integral action
    at rest would mask the compensation.)"""
    from controllers.trajectory import Trajectory

    q = 2 * math.pi / servo.encoder.counts_per_rev
    phi_t = 100.5 * q  # a cell centre
    t = np.linspace(0.0, 2.0, 201)
    tr = Trajectory(t, phi_t + 0 * t, 0 * t, 0 * t, 0 * t)

    def final(**kw):
        c = Backstepping(servo, tr, adapt=False, **kw)
        r = run_closed_loop(c, PythonPlant(servo, phi0=phi_t - off * q), tr, servo, t_end=1.0)
        return (r.phi[-1] - phi_t) / q, r.u

    e_off, _ = final(rest_deadband=0.0)
    e_on, u = final()
    assert e_off == pytest.approx(-off, abs=0.05)
    assert abs(e_on) <= 0.5
    assert np.max(np.abs(u[-20:])) < 1.0


def _servo_final(servo, tr, plant, m_ext=0.0, settle=0.6, **kw):
    """(final error, largest error past the target) in counts ``settle`` s after the move,
    and the load estimate (``lam``) of every sample."""
    q = 2 * math.pi / servo.encoder.counts_per_rev
    c = Backstepping(servo, tr, **kw)
    log = LoadLog(c)
    r = run_closed_loop(log, PythonPlant(plant), tr, servo, m_ext=m_ext, t_end=tr.t_final + settle)
    e = (r.phi - tr.meta["phi_final"]) / q
    return e[-1], e.max(), np.asarray(log.lams)


def test_more_dry_friction_than_the_model_is_learned(servo):
    """The plant's dry friction 3 % / 10 % above the model's, 100 Hz: the whole move's least
    squares (controllers.adaptation) learns it, and the drive ends within one count 0.6 s
    after the move."""
    from controllers.planner import default_move

    tr = default_move(servo, 1)
    for k in (1.03, 1.10):
        plant = servo.with_values({"link.regime1.M_FR": k * servo.regime1.M_FR})
        e, _, _ = _servo_final(servo, tr, plant)
        assert abs(e) <= 1.0


def test_integral_action_at_rest_holds_a_load_that_came_after_the_move(servo):
    """A link load that appears as the move ends (the move's least squares never saw it),
    holding 0.9 V against the 0.59 V stiction: it shoves the drive 2.5-3.5 counts off the
    target, where it sticks without the load's integral action at rest (rest_load_gain = 0).
    With it the load estimate moves only once the reference rests, toward the load, and the
    drive ends within half a count of the target, past it by no more than the shove.  Slowly:
    the integral's rate is proportional to the error, and 3 counts of error against a 1.5 V
    torque gap take about 1.3 s (docs/control.md)."""
    from controllers.adaptation import load_reference
    from controllers.planner import default_move

    tr = default_move(servo, 1)
    for sign in (1.0, -1.0):
        L = sign * 0.9 * load_reference(np.append(servo.vector(), 0.0))

        def m_ext(t, L=L):
            return L if t >= tr.t_final else 0.0

        kw = dict(m_ext=m_ext, settle=1.6)
        e_off, max_off, lam_off = _servo_final(servo, tr, servo, rest_load_gain=0.0, **kw)
        e_on, e_max, lam = _servo_final(servo, tr, servo, **kw)
        k_end = int(np.ceil(tr.t_final / 0.01)) + 1
        assert abs(e_off) > 2.0 and np.all(lam_off[k_end:] == lam_off[k_end])
        assert abs(e_on) <= 0.5 and e_max <= max(max_off, 1.0) + 0.1, (sign, e_on, e_max)
        assert np.all(lam[: k_end - 1] == lam_off[: k_end - 1])  # the move: the same
        assert np.sign(lam[-1] - lam[k_end]) == np.sign(L)


def test_no_load_integral_where_a_load_has_no_effect(p, refs):
    """The crank drive ends at its dead centre, where a link torque does not reach the motor
    (``w_l`` about 0): the load hardly moves at rest (by less than 1e-5 N m) and the voltages
    are those without the integral action to 1e-9 V."""
    for regime in (1, 2):
        tr = refs[regime]
        ca, cb = Backstepping(p, tr), Backstepping(p, tr, rest_load_gain=0.0)
        a = run_closed_loop(ca, PythonPlant(p), tr, p, t_end=tr.t_final + 0.6)
        b = run_closed_loop(cb, PythonPlant(p), tr, p, t_end=tr.t_final + 0.6)
        assert np.max(np.abs(a.u - b.u)) <= 1e-9
        assert abs(ca.adapt_state[-1] - cb.adapt_state[-1]) < 1e-5


def test_rest_load_step_rules(servo, p):
    """The tuning function at rest against an independent regressor (the plant's acceleration
    per unit link torque, ``dsd_fmu.dynamics.omega_dot`` at 1 N m minus at none): one step
    moves ``lam`` by ``dt gain kappa w_l (omega + k1 e1)``; held in the deadband; projected
    onto the load's bound; the adapted model's load slot is ``lam s_J``.  The default gain
    puts the integral's corner at ``k1``."""
    from controllers.adaptation import (
        ADAPT_STATE,
        LOAD,
        reset_state,
        rest_load_gain,
        rest_load_step,
    )
    from dsd_fmu.dynamics import omega_dot

    q = 2 * math.pi / servo.encoder.counts_per_rev
    P0 = np.append(servo.vector(), 0.0)
    S = np.zeros(len(ADAPT_STATE))
    reset_state(S)
    S[ADAPT_STATE.index("alpha")], S[ADAPT_STATE.index("beta")] = 1.1, 1.21  # s_J = 1
    P = P0.copy()
    phi, om, k1, kappa, gain, dt, db = 0.3, 0.02, 12.0, 1.0, 0.5, 0.01, 0.5 * q
    wl = omega_dot(phi, 1.0, 0.0, servo, 1.0) - omega_dot(phi, 1.0, 0.0, servo, 0.0)
    e1 = -3 * q
    rest_load_step(S, P0, P, phi, om, e1, k1, kappa, gain, dt, db, 10.0)
    lam = S[ADAPT_STATE.index("lam")]
    assert lam == pytest.approx(dt * gain * kappa * wl * (om + k1 * e1), rel=1e-9)
    assert P[LOAD] == pytest.approx(lam * (1.21 / 1.1) / 1.1, rel=1e-12)
    rest_load_step(S, P0, P, phi, om, 0.4 * q, k1, kappa, gain, dt, db, 10.0)  # in the cell
    assert S[ADAPT_STATE.index("lam")] == lam
    rest_load_step(S, P0, P, phi, om, -1e6 * q, k1, kappa, gain, dt, db, 1e-3)
    assert S[ADAPT_STATE.index("lam")] == pytest.approx(math.copysign(1e-3, wl * -1.0))
    # the corner: gain kappa w_l^2 k1 / (1/kappa + k1 k2) = k1 at the drive's best ratio (a
    # fixed ratio: everywhere)
    k2 = 19.0
    g = rest_load_gain(P0, k1, k2, kappa)
    assert g * kappa * wl * wl * k1 / (1 / kappa + k1 * k2) == pytest.approx(k1, rel=1e-9)
    Pc = np.append(p.vector(), 0.0)  # the crank: the largest w_l over the circle
    phis = np.linspace(0.0, 2 * math.pi * p.geometry.K_G, 2001)
    wmax = max(abs(omega_dot(x, 1.0, 0.0, p, 1.0) - omega_dot(x, 1.0, 0.0, p, 0.0)) for x in phis)
    gc = rest_load_gain(Pc, 50.0, 80.0, 1.0)
    assert gc * wmax**2 * 50.0 / (1 + 50.0 * 80.0) == pytest.approx(50.0, rel=2e-3)


def test_encoder_noise_at_rest_within_half_a_count(p, refs):
    """3 counts of encoder noise, model = plant, eight seeds, both regimes: the drive floats at
    the crank's dead centre (no dry friction there) and the noise reaches the voltage through
    the speed estimate; with the rest gains (the residual's rms above REST_NOISE_COUNTS: 0.7 of
    k1, k2 once the reference rests) the last sample is within the noisy band of one count
    (median within 0.3: 0.27 measured) and nothing overshoots a count (0.78); with the tracking
    gains at rest (rest_gain = 1) a run ends outside the noisy band (1.18) and one overshoots
    a count (1.39).  (At 2 counts the filter, weighing the readings by their measured noise,
    holds every run within the band without the rest gains: max 0.87 / 0.95 count.)"""
    out = {}
    for g in (None, 1.0):
        for regime in (1, 2):
            tr = refs[regime]
            for seed in range(8):
                c = Backstepping(p, tr, rest_gain=g)
                r = run_closed_loop(
                    c,
                    PythonPlant(p),
                    tr,
                    p,
                    encoder_noise=3.0,
                    rng=np.random.default_rng(seed),
                    t_end=tr.t_final + 0.3,
                )
                m = compute_metrics(r)
                assert c.noisy  # detected
                out[g, regime, seed] = (abs(m.final_counts), m.overshoot_counts)
    on = np.array([v for k, v in out.items() if k[0] is None])
    off = np.array([v for k, v in out.items() if k[0] == 1.0])
    assert np.all(on[:, 0] <= 1.0) and np.median(on[:, 0]) <= 0.3
    assert np.all(on[:, 1] <= 1.0) and np.median(on[:, 1]) < 0.6
    assert np.max(off[:, 0]) > 1.0 and np.max(off[:, 1]) > 1.0


def test_no_noise_no_rest_gains(p, refs):
    """Without encoder noise the residual stays below REST_NOISE_COUNTS: the gains at rest are
    the tracking gains, the voltages those with rest_gain = 1 bit for bit (here and in every
    noiseless robustness case of ``dsd validate``: docs/control.md)."""
    for regime in (1, 2):
        tr = refs[regime]
        c = Backstepping(p, tr)
        a = run_closed_loop(c, PythonPlant(p), tr, p, t_end=tr.t_final + 0.3)
        b = run_closed_loop(
            Backstepping(p, tr, rest_gain=1.0), PythonPlant(p), tr, p, t_end=tr.t_final + 0.3
        )
        assert not c.noisy and np.array_equal(a.u, b.u)


class LoadLog:
    """A Backstepping controller, forwarded, with its load estimate logged per step."""

    def __init__(self, controller):
        self.controller, self.lams = controller, []

    def step(self, t, n):
        u = self.controller.step(t, n)
        self.lams.append(float(self.controller.adapt_state[-1]))
        return u

    def __getattr__(self, name):
        return getattr(self.controller, name)
