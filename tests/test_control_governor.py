"""Reference governor (issue 13): idle = bit-identical, the demand kept within the supply, the
governed reference the plan slowed along its path, and a weaker motor still brought to the
target (final error, overshoot, voltage) in both regimes."""

import math

import numpy as np
import pytest

from controllers.backstepping import Backstepping
from controllers.closed_loop import PythonPlant, run_closed_loop
from controllers.governor import max_feasible_rate, table_at
from controllers.metrics import compute_metrics
from controllers.pid import PDFeedForward, tune_pd
from controllers.planner import plan
from controllers.validation import _one_run, _Plants
from dsd_fmu.dynamics import terms_nb


@pytest.fixture(scope="module")
def refs(nominal):
    return {r: plan(nominal, r) for r in (1, 2)}


@pytest.fixture(scope="module")
def tunings(nominal):
    return {r: tune_pd(nominal, r) for r in (1, 2)}


def motor(p, k):
    """The plant with the motor constant (k_m = k_E) off by the factor k."""
    return p.with_values({"motor.k_m": k * p.motor.k_m, "motor.k_E": k * p.motor.k_E})


def top_speed(p, phi, u):
    """|omega| where the drive torque under ``u`` balances friction at ``phi`` (bisection)."""
    P = p.vector()
    out = []
    for x, v in zip(phi, u):
        d = 1.0 if v >= 0 else -1.0
        lo, hi = 0.0, 2.0 * abs(v) / p.motor.k_E
        for _ in range(60):
            w = 0.5 * (lo + hi)
            _, A, F = terms_nb(x, d * w, v, 0.0, P)
            lo, hi = (w, hi) if d * A - F > 0 else (lo, w)
        out.append(lo)
    return np.array(out)


def voltages(c, plant, tr, p, **kw):
    r = run_closed_loop(c, PythonPlant(plant), tr, p, **kw)
    return r, r.u[:-1]


@pytest.mark.parametrize("regime", [1, 2])
def test_idle_governor_gives_bit_identical_voltages(nominal, refs, tunings, regime):
    """Nothing saturates nominally: with and without the governor the same voltages, to the
    bit, for backstepping and for PD + feed-forward; the governor never left the plan."""
    tr = refs[regime]
    g = Backstepping(nominal, tr)
    rg, ug = voltages(g, nominal, tr, nominal)
    _, uc = voltages(Backstepping(nominal, tr, governor=False), nominal, tr, nominal)
    assert np.array_equal(ug, uc)
    assert g.lag == 0.0 and g.r == 1.0 and not g.governed
    assert not rg.saturated.any() and np.max(np.abs(ug)) < nominal.experiment.u_supply
    p1 = PDFeedForward(nominal, tr, tuning=tunings[regime], governor=True)
    _, up = voltages(p1, nominal, tr, nominal)
    _, up0 = voltages(PDFeedForward(nominal, tr, tuning=tunings[regime]), nominal, tr, nominal)
    assert np.array_equal(up, up0) and p1.lag == 0.0


def test_idle_governor_bit_identical_with_noise_and_a_load(nominal, refs):
    """Encoder noise and a load step that stay within the supply and the stopping look-ahead:
    still bit-identical.  (At -0.2 N m the look-ahead already acts near the stop, at +0.1 N m
    the braking demand reaches the supply; -0.5 N m stayed idle with the white-jerk filter
    for this noise draw only.)"""
    tr = refs[1]
    kw = dict(encoder_noise=1.0, m_ext=lambda t: -0.1 if t > 0.5 else 0.0)
    _, ug = voltages(
        Backstepping(nominal, tr), nominal, tr, nominal, rng=np.random.default_rng(4), **kw
    )
    _, uc = voltages(
        Backstepping(nominal, tr, governor=False),
        nominal,
        tr,
        nominal,
        rng=np.random.default_rng(4),
        **kw,
    )
    assert np.max(np.abs(ug)) < nominal.experiment.u_supply
    assert np.array_equal(ug, uc)


@pytest.mark.parametrize("regime", [1, 2])
def test_weaker_motor_arrives(nominal, refs, tunings, regime):
    """Motor constant +20 %: back-EMF up 20 %, the top speed at 12 V below the reference's.
    Governed: final error <= 0.5 count 0.3 s after the end of the governed reference,
    overshoot <= 1 count, |u| <= u_supply, nothing clipped; the time given up is about the
    speed deficit.  Without the governor the drive falls tens of rad behind the plan."""
    tr = refs[regime]
    plant = motor(nominal, 1.2)
    us = nominal.experiment.u_supply
    r = _one_run(_Plants("python"), "backstepping", nominal, plant, tr, tunings[regime])
    m = compute_metrics(r)
    assert abs(m.final_counts) <= 0.5
    assert m.overshoot_counts <= 1.0
    assert np.max(np.abs(r.u)) <= us
    assert m.t_saturated == 0.0  # the governor kept every demand feasible
    lag = r.meta["governor_lag"]
    # the time lost: where the plan is faster than the plant's top speed at the supply, the
    # drive covers the path at that speed instead, dt (1 - top / |omega_d|) lost per dt
    t = np.linspace(0.0, tr.t_final, 4001)
    phi_d, om_d, _ = tr.at(t)
    expect = np.trapezoid(
        np.maximum(
            0.0, 1.0 - top_speed(plant, phi_d, np.sign(om_d) * us) / np.maximum(np.abs(om_d), 1e-9)
        ),
        t,
    )
    assert expect > 0.02
    assert lag == pytest.approx(expect, rel=0.15)
    # the reference it tracked is the plan, slowed: tracked closely, the plan left behind
    assert m.rms_phi_tracked < 1.0 and m.rms_phi > 2.0
    assert r.t[-1] == pytest.approx(tr.t_final + 0.3 + lag, abs=1e-3)
    clip = compute_metrics(
        _one_run(_Plants("python"), "backstepping_clip", nominal, plant, tr, tunings[regime])
    )
    assert clip.max_phi > 5.0 and clip.t_saturated > 0.3
    assert m.max_phi > 0 and m.rms_phi_tracked < 0.2 * clip.rms_phi_tracked


def test_weaker_motor_pd_with_the_governor(nominal, refs, tunings):
    """The same governor helps PD + feed-forward: within half a count, against 1.6 without."""
    tr = refs[1]
    plant = motor(nominal, 1.2)
    m = compute_metrics(_one_run(_Plants("python"), "pd_ff_gov", nominal, plant, tr, tunings[1]))
    m0 = compute_metrics(_one_run(_Plants("python"), "pd_ff", nominal, plant, tr, tunings[1]))
    assert abs(m.final_counts) <= 0.5 and m.overshoot_counts <= 1.0
    assert abs(m0.final_counts) > 1.0


def test_governed_demand_within_the_supply(nominal, refs):
    """Every demand the governor shapes fits the supply (the law is never clipped), the path
    speed stays in [0, 1] and the lag only grows; the governed reference is the plan read at
    t - lag (the same path)."""
    tr = refs[1]
    plant = motor(nominal, 1.2)
    c = Backstepping(nominal, tr)
    pl = PythonPlant(plant)
    us = nominal.experiment.u_supply
    lags, rs, un, sat = [], [], [], []
    for k in range(int(tr.t_final / 1e-3) + 100):
        u = c.step(k * 1e-3, pl.output().encoder)
        lags.append(c.lag)
        rs.append(c.r)
        un.append(c.u_unsat)
        sat.append(c.saturated)
        pl.step(u, 0.0, 1e-3)
    lags, rs, un = map(np.asarray, (lags, rs, un))
    assert lags[-1] > 0.05 and np.all(np.diff(lags) >= 0.0)
    assert np.all((rs >= 0.0) & (rs <= 1.0)) and rs.min() < 0.95
    assert np.max(np.abs(un)) <= us + 1e-9 and not any(sat)
    # the governed reference at the last reading, against the plan at t - lag
    t = (len(lags) - 1) * 1e-3
    phi_r = c.phi_hat - c.e1
    assert phi_r == pytest.approx(float(tr.at(t - lags[-1])[0]), abs=2e-3)


def test_compiled_and_python_paths_agree_when_governed(nominal, refs):
    """The Python path of step() (reference off the grid) gives the compiled path's voltages
    with the governor engaged too."""
    tr = refs[2]
    r = run_closed_loop(Backstepping(nominal, tr), PythonPlant(motor(nominal, 1.2)), tr, nominal)
    a, b = Backstepping(nominal, tr), Backstepping(nominal, tr)
    b.ref.index = lambda t: -1
    ua = [a.step(k * 1e-3, int(c)) for k, c in enumerate(r.encoder[:-1])]
    ub = [b.step(k * 1e-3, int(c)) for k, c in enumerate(r.encoder[:-1])]
    assert a.lag > 0.01
    np.testing.assert_allclose(ua, ub, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(ua, r.u[:-1])


def test_max_feasible_rate_against_a_grid():
    """The largest feasible path speed of random quadratic demands, against a fine grid."""
    rng = np.random.default_rng(0)
    grid = np.linspace(0.0, 1.0, 200001)
    for _ in range(300):
        a2, a1, a0 = rng.normal(0, 20, 3)
        cap = rng.uniform(0.2, 1.0)
        r, ok = max_feasible_rate(a2, a1, a0, 12.0, cap)
        g = grid[grid <= cap]
        feas = g[np.abs((a2 * g + a1) * g + a0) <= 12.0]
        if feas.size:
            assert ok and r == pytest.approx(feas.max(), abs=2e-5)
            assert abs((a2 * r + a1) * r + a0) <= 12.0 + 1e-9
        else:
            assert not ok
            worst = np.maximum(np.abs((a2 * g + a1) * g + a0) - 12.0, 0.0).min()
            assert max(abs((a2 * r + a1) * r + a0) - 12.0, 0.0) <= worst + 1e-6


def test_max_feasible_rate_cases():
    assert max_feasible_rate(0.0, 0.0, 5.0, 12.0, 1.0) == (1.0, True)  # no lever, feasible
    r, ok = max_feasible_rate(0.0, 0.0, 15.0, 12.0, 1.0)  # no lever, infeasible
    assert not ok and r in (0.0, 1.0)
    r, ok = max_feasible_rate(0.0, 10.0, 5.0, 12.0, 1.0)  # linear: r = 0.7
    assert ok and r == pytest.approx(0.7)


def test_table_interpolation_follows_the_plan(nominal, refs):
    """Off the grid the governor's reference is the plan's (cubic Hermite on the half-sample
    table): within 1e-6 rad and 0.1 rad/s of Trajectory.at away from the switch; at a node
    exactly the table's values."""
    from controllers.backstepping import ReferenceTable

    tr = refs[1]
    ref = ReferenceTable(tr, 1e-3)
    Rp, Ro, Ra = ref.arrays
    assert table_at(Rp, Ro, Ra, 100.0, ref.h) == (Rp[100], Ro[100], Ra[100])
    ts = np.linspace(0.01, tr.meta["t_switch"] - 0.01, 400) + 0.123e-3
    phi, om, _ = tr.at(ts)
    got = np.array([table_at(Rp, Ro, Ra, t / ref.h, ref.h)[:2] for t in ts])
    assert np.max(np.abs(got[:, 0] - phi)) < 1e-6
    assert np.max(np.abs(got[:, 1] - om)) < 0.1


def test_recovery_must_be_positive(nominal, refs):
    with pytest.raises(ValueError, match="recovery"):
        Backstepping(nominal, refs[1], recovery=0.0)


def test_no_governor_is_named_clip(nominal, refs):
    assert Backstepping(nominal, refs[1], governor=False).name == "backstepping_clip"
    assert Backstepping(nominal, refs[1]).name == "backstepping"
    assert math.isfinite(Backstepping(nominal, refs[1]).recovery)


# ---- issue 13: the bands in every robustness case of `dsd validate` (Python plant) ----


@pytest.fixture(scope="module")
def robustness_metrics(nominal, refs, tunings):
    """Governed backstepping in every robustness case of ``dsd validate``, both regimes,
    through the campaign's own run function on the Python plant (the FMU gives the same)."""
    from controllers.validation import campaign_context, campaign_run, campaign_tasks

    ctx = campaign_context("python", None, nominal, refs, tunings)
    # the cases of issue 13 and its load step, -1 N m from half the move (the load rows of
    # issue 19 at their defaults are the controller redesign's to pass)
    tasks = campaign_tasks(nominal, (1, 2), loads=("step:-1Nm",))
    tasks = [t for t in tasks if t[1] == "backstepping"]
    return {(t[0][1], t[0][2]): campaign_run(ctx, t) for t in tasks}


def test_robustness_cases_within_the_bands(robustness_metrics, nominal):
    """Final error <= 0.5 count, overshoot <= 1 count, |u| <= u_supply in every robustness
    case of both regimes, the encoder noise of 2 counts included (the rest gains under noise:
    before them regime 2 ended -0.65 count, the drive dithering about the target;
    docs/control.md)."""
    assert len(robustness_metrics) == 16
    for key, m in robustness_metrics.items():
        assert m["u_peak"] <= nominal.experiment.u_supply + 1e-12, key
        assert m["overshoot_counts"] <= 1.0, key
        assert abs(m["final_counts"]) <= 0.5, key


def test_weaker_braking_needs_the_look_ahead(robustness_metrics, nominal, refs, tunings):
    """Inertia +20 %: the plan's braking is infeasible for the plant at the supply. The
    adapted model and the stopping look-ahead bring it to the target without overshoot
    (387 counts before them); without the look-ahead (u_brake = 0) it overshoots by hundreds
    of counts even with the adapted model."""
    assert robustness_metrics[(1, "inertia +20%")]["overshoot_counts"] <= 1.0
    plant = nominal.with_values(
        {k: 1.2 * nominal.get(k) for k in ("motor.J_M", "link.regime1.J", "link.regime2.J")}
    )
    c = Backstepping(nominal, refs[1], u_brake=0.0)
    r = run_closed_loop(c, PythonPlant(plant), refs[1], nominal)
    assert compute_metrics(r).overshoot_counts > 100.0


def test_the_stop_rate_is_continuous_to_the_plans_end(servo):
    """The look-ahead's cap on the path speed (:func:`controllers.stopping.stop_rate`) for a
    model that brakes weaker than the plan (the Inteco-like servo planned at 10.8 V, its
    motor inertia x1.25): over the last 60 half-samples of the plan, sampled every 0.05
    half-sample, it never jumps by more than 0.02 and stays above 0.5 (no dead-lock at the
    end).  The rule before (1 within ``guard_tol`` of the target, ``sqrt(d / D)`` outside)
    jumped by 0.08 where the stop distance crossed the distance to go plus ``guard_tol``, and
    the governed reference stuttered in its last samples (1.45 counts over on the Inteco
    pipeline's inertia +20 % row)."""
    from controllers.planner import default_move
    from controllers.stopping import stop_rate

    servo10 = servo.with_values({"experiment.u_max": 10.8})
    tr = default_move(servo10, 1)
    c = Backstepping(servo10, tr)
    heavy = Backstepping(servo10.with_values({"motor.J_M": 1.25 * servo10.motor.J_M}), tr)
    Rp, Ro, Ra = c.ref.arrays
    xs = np.arange(c.ref.j_end - 60, c.ref.j_end + 1e-9, 0.05)
    r = np.array(
        [
            stop_rate(Rp, Ro, Ra, x, 0.5 * c.dt, heavy.P, c.omega_eps, c.u_brake, c.guard_tol)
            for x in xs
        ]
    )
    assert r.min() < 0.99  # the cap acts: the model cannot stop from the plan
    assert r.min() > 0.5 and r[-1] == 1.0
    assert np.abs(np.diff(r)).max() <= 0.02
