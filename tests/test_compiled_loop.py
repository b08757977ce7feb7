"""The compiled closed loop (:mod:`controllers.compiled_loop`: the plant FMU and the controller
FMU stepped by the C master) against the reference, the FMPy-stepped loop of
:func:`controllers.closed_loop.run_closed_loop` with the Python controller
(:class:`controllers.backstepping.Backstepping`, :class:`controllers.pid.PDFeedForward`) on the
same plant FMU: equal to 1e-12 rad on every robustness case of ``dsd validate`` (parameters
+-20 %, encoder noise, loads), with and without the governor, and the open loop; the link load forms of the master against the
Python loop; the errors."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.backstepping import Backstepping
from controllers.closed_loop import FmuImage, FmuPlant, OpenLoop, run_closed_loop
from controllers.compiled_loop import ControllerImage, LinkLoad, library_path, run_compiled
from controllers.fmu import build_controller
from controllers.planner import default_move
from controllers.validation import SETTLE, _one_run, _Plants, robustness_cases
from dsd_fmu.errors import DsdError, UserError
from dsd_fmu.fmu import build_cached

TOL_RAD = 1e-12


@pytest.fixture(scope="module")
def images(tmp_path_factory, nominal):
    d = tmp_path_factory.mktemp("compiled")
    trajs = {r: default_move(nominal, r) for r in (1, 2)}
    plant = FmuImage(build_cached(nominal, 2), tmpdir=d)
    ctls = {
        r: ControllerImage(build_controller(nominal, d / f"c{r}.fmu", trajectory=t), tmpdir=d)
        for r, t in trajs.items()
    }
    yield plant, ctls, trajs
    for im in (plant, *ctls.values()):
        im.close()


def _close(a, b):
    """Every logged column of two closed loops equal (phi to 1e-12 rad)."""
    assert len(a.t) == len(b.t)
    assert np.max(np.abs(a.phi - b.phi)) <= TOL_RAD
    assert np.max(np.abs(a.omega - b.omega)) <= 1e-9
    assert np.max(np.abs(a.u - b.u)) <= 1e-9
    assert np.array_equal(a.encoder, b.encoder)
    assert np.array_equal(a.saturated, b.saturated)
    assert np.array_equal(a.m_ext, b.m_ext)
    for x, y in ((a.phi_hat, b.phi_hat), (a.omega_hat, b.omega_hat), (a.V2_hat, b.V2_hat)):
        assert np.array_equal(np.isnan(x), np.isnan(y))
        assert np.nanmax(np.abs(x - y), initial=0.0) <= 1e-9


@pytest.mark.parametrize("regime", [1, 2])
@pytest.mark.parametrize(
    "name", ["backstepping", "backstepping_clip", "pd_ff", "pd_ff_gov", "open_loop"]
)
def test_every_robustness_case_equals_the_fmpy_loop(images, nominal, regime, name):
    plant, ctls, trajs = images
    traj = trajs[regime]
    cases = robustness_cases(nominal)
    assert len(cases) == 10 and {"constant", "step", "leg"} <= {
        kw["load"].kind for _, _, kw in cases if "load" in kw
    }
    compiled, ref = _Plants("fmu", plant, ctls), _Plants("fmu", plant)
    assert compiled.compiled(name, regime) and not ref.compiled(name, regime)
    lags = []
    for i, (case, pv, kw) in enumerate(cases):
        a = _one_run(ref, name, nominal, pv, traj, None, np.random.default_rng(i), **kw)
        b = _one_run(compiled, name, nominal, pv, traj, None, np.random.default_rng(i), **kw,
                     regime=regime)  # fmt: skip
        _close(a, b)
        assert a.meta.keys() == b.meta.keys(), case
        if "governor_lag" in a.meta:
            assert a.meta["governor_lag"] == b.meta["governor_lag"]
            assert np.max(np.abs(a.meta["phi_tracked"] - b.meta["phi_tracked"])) <= TOL_RAD
            lags.append(a.meta["governor_lag"])
        # the run really moved the drive to the target's neighbourhood
        assert abs(b.phi[-1] - traj.meta["phi_final"]) < 0.05 or name == "open_loop"
    if name in ("backstepping", "pd_ff_gov") and regime == 1:
        assert max(lags) > 0.0  # a case where the governor gave up time (the run repeated)


def test_angle_load_and_tables_equal_the_python_loop(images, nominal):
    """``M_ext = a + b sin(beta) + step`` and a tabulated torque, evaluated by the master,
    against the Python loop fed the same torque (from the compiled run's beta)."""
    plant, ctls, trajs = images
    traj = trajs[1]
    load = LinkLoad(a=0.05, b=0.3, t_on=0.4, step=-0.5)
    n = int(round((traj.t_final + SETTLE) / 1e-3))
    table = 0.1 * np.sin(np.arange(n + 1) * 1e-2)
    b = run_compiled(plant, nominal, traj, nominal, controller=ctls[1], m_ext=load, m_table=table)
    b.meta.pop("lags"), b.meta.pop("c_seconds")
    assert np.ptp(b.m_ext) > 0.5
    expected = [load(t, beta) + m for t, beta, m in zip(b.t, b.beta, table)]
    assert np.array_equal(b.m_ext, np.asarray(expected))
    # the Python loop fed the torque of each sample: the same run
    m_of = dict(zip(np.round(b.t / 1e-3).astype(int), b.m_ext))
    pl = FmuPlant(plant, nominal)
    try:
        a = run_closed_loop(
            Backstepping(nominal, traj), pl, traj, nominal, m_ext=lambda t: m_of[round(t / 1e-3)]
        )
    finally:
        pl.close()
    _close(a, b)


def test_open_loop_table_and_errors(images, nominal):
    plant, ctls, trajs = images
    traj = trajs[2]
    ol = OpenLoop(traj, 1e-3)
    b = run_compiled(plant, nominal, traj, nominal, u_table=ol.table[:100], t_end=0.2)
    assert np.array_equal(b.u[:100], np.asarray(ol.table[:100])) and not b.u[100:].any()
    with pytest.raises(ValueError, match="either controller or u_table"):
        run_compiled(plant, nominal, traj, nominal)
    with pytest.raises(UserError, match="needs rng"):
        run_compiled(plant, nominal, traj, nominal, u_table=ol.table, encoder_noise=1.0)
    with pytest.raises(UserError, match="refused"):
        run_compiled(
            plant, nominal, traj, nominal, controller=ctls[2], controller_start={"k1": -5.0}
        )


def test_library_is_built_once_per_source(tmp_path, monkeypatch):
    monkeypatch.setenv("DSD_CACHE_DIR", str(tmp_path))
    p = library_path()
    assert p.parent == tmp_path and p.is_file()
    mtime = p.stat().st_mtime_ns
    assert library_path() == p and p.stat().st_mtime_ns == mtime
    assert [q.name for q in tmp_path.iterdir()] == [p.name]  # no temporary left


def test_no_compiler_names_what_to_install(monkeypatch, tmp_path):
    monkeypatch.setenv("DSD_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("CC", raising=False)
    with pytest.raises(DsdError, match="install gcc"):  # dsd: error: ..., exit 2
        library_path()


def test_controller_fmu_cached_by_content(tmp_path, monkeypatch, nominal):
    """The same model and plan: the cached controller FMU (no second build), whose voltages
    are those of a fresh build; another plan: another file."""
    from controllers.compiled_loop import controller_fmu

    monkeypatch.setenv("DSD_CACHE_DIR", str(tmp_path))
    t1, t2 = default_move(nominal, 1), default_move(nominal, 2)
    a = controller_fmu(nominal, t1)
    mtime = a.stat().st_mtime_ns
    assert controller_fmu(nominal, t1) == a and a.stat().st_mtime_ns == mtime
    b = controller_fmu(nominal, t2)
    assert b != a and sorted(p.name for p in (tmp_path / "controllers").iterdir()) == sorted(
        [a.name, b.name]
    )
    fresh = build_controller(nominal, tmp_path / "fresh.fmu", trajectory=t1)
    plant = FmuImage(build_cached(nominal, 2), tmpdir=tmp_path)
    runs = []
    for f in (a, fresh):
        ci = ControllerImage(f, tmpdir=tmp_path)
        runs.append(run_compiled(plant, nominal, t1, nominal, controller=ci))
        ci.close()
    plant.close()
    assert np.array_equal(runs[0].u, runs[1].u) and np.ptp(runs[0].u) > 20.0


def test_plant_fmu_cached_by_content(tmp_path, monkeypatch, nominal):
    """The same parameters: the cached plant FMU (no second build), the trajectory of a fresh
    build; another parameter value: another file."""
    from controllers.compiled_loop import plant_fmu

    monkeypatch.setenv("DSD_CACHE_DIR", str(tmp_path))
    a = plant_fmu(nominal)
    mtime = a.stat().st_mtime_ns
    assert plant_fmu(nominal) == a and a.stat().st_mtime_ns == mtime
    other = nominal.with_values({"motor.J_M": 1.1 * nominal.motor.J_M})
    assert plant_fmu(other) != a and len(list((tmp_path / "plants").iterdir())) == 2
    t1 = default_move(nominal, 1)
    table = OpenLoop(t1, 1e-3).table
    runs = []
    for f in (a, build_cached(nominal, 2)):
        im = FmuImage(f, tmpdir=tmp_path)
        runs.append(run_compiled(im, nominal, t1, nominal, u_table=table))
        im.close()
    assert np.array_equal(runs[0].phi, runs[1].phi) and np.ptp(runs[0].phi) > 1.0
