"""The backstepping controller as a native FMU: the C controller against the Python one.

Fed the encoder counts of a Python closed loop, the FMU must give the voltages of
:class:`controllers.backstepping.Backstepping`: the C Kalman step is
:func:`sysid.kalman.predict_update` in its arithmetic order and the law, prediction and clip
those of ``controllers/backstepping.py``, so the measured difference is 0.0 V (bit for bit,
both regimes, with and without prediction, smoothed and exact friction sign); the tolerance is
1e-9 V.  The readings come from closed loops against other plants (saturation, encoder noise)
too, so the FMU is not only checked on its own trajectory.  Both sides run the reference
governor (issue 13: the C functions of controllers/governor.py), idle on the paper's moves and
engaged on the readings of a weaker motor, and both can run without it (``governor = 0``).
"""

from __future__ import annotations

import zipfile

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException

from controllers.backstepping import Backstepping
from controllers.closed_loop import PythonPlant, run_closed_loop
from controllers.planner import default_move
from dsd_cli.main import main
from controllers.fmu import build_controller
from dsd_fmu.fmu.drive import open_slave

DT = 1e-3
TOL_V = 1e-9


@pytest.fixture(scope="module")
def fmus(tmp_path_factory, nominal):
    d = tmp_path_factory.mktemp("controller")
    # -Werror -Wpedantic -Wshadow: the controller and the shared plumbing compile cleanly
    flags = ("-Werror", "-Wpedantic", "-Wshadow")
    out = {
        r: build_controller(nominal, d / f"Controller{r}.fmu", r, extra_cflags=flags)
        for r in (1, 2)
    }
    out["fmi3"] = build_controller(
        nominal, d / "Controller3.fmu", 1, fmi_version=3, extra_cflags=flags
    )
    return out


def set_int(s, name, value):
    (s.fmu.setInteger if s.fmi_version == 2 else s.fmu.setInt32)([s.vr[name]], [int(value)])


@pytest.fixture(scope="module")
def trajs(nominal):
    """The moves the FMUs carry (build_controller plans default_move: on the sample grid)."""
    return {r: default_move(nominal, r) for r in (1, 2)}


def drive_fmu(fmu, encoder, start=None, phi=None, dt=None):
    """Step the controller FMU at 1 kHz (or ``dt``) with reading ``encoder[k]`` at reference
    sample k.

    Returns the outputs after each step, aligned with the Python loop: row k is the voltage
    held on [t_k, t_k+1) (and the diagnostics of reading k-1).
    """
    DT_ = DT if dt is None else dt
    s = open_slave(fmu, start or {})
    t_start = s.get_real(["t_start"])[0]
    k0 = int(round(t_start / DT_))
    names = ("u", "phi_hat", "omega_hat", "e1", "z2", "V2", "u_unsat", "phi_d")
    out = {n: [] for n in names + ("saturated",)}
    try:
        for j in range(len(encoder) + k0 - 1):
            k = j - k0  # reference sample of this step
            set_int(s, "encoder", encoder[max(k, 0)])
            if phi is not None:
                s.set_real(["phi"], [float(phi[max(k, 0)])])
            s.fmu.doStep(currentCommunicationPoint=j * DT_, communicationStepSize=DT_)
            for n, v in zip(names, s.get_real(names)):
                out[n].append(v)
            out["saturated"].append(s.get_int(["saturated"])[0])
    finally:
        s.close()
    # the step at reference sample -1 outputs u_0
    return {n: np.asarray(v[k0 - 1 :]) for n, v in out.items()}


def python_loop(params, plant_params, traj, **kw):
    c = Backstepping(
        params, traj, **{k: v for k, v in kw.items() if k in ("predict", "omega_eps", "governor")}
    )
    r = run_closed_loop(
        c,
        PythonPlant(plant_params),
        traj,
        params,
        encoder_noise=kw.get("noise", 0.0),
        rng=np.random.default_rng(kw.get("seed", 0)),
    )
    return r


@pytest.mark.parametrize("regime", [1, 2])
def test_voltages_equal_python_on_the_paper_move(fmus, trajs, nominal, regime):
    r = python_loop(nominal, nominal, trajs[regime])
    out = drive_fmu(fmus[regime], r.encoder)
    n = len(r.u) - 1
    du = np.abs(out["u"][:n] - r.u[:n])
    assert np.max(du) <= TOL_V
    assert np.array_equal(out["saturated"][:n].astype(bool), r.saturated[:n])
    # diagnostics of reading k are output with the voltage of sample k+1
    assert np.max(np.abs(out["phi_hat"][1 : n + 1] - r.phi_hat[:n])) <= 1e-12
    assert np.max(np.abs(out["omega_hat"][1 : n + 1] - r.omega_hat[:n])) <= 1e-9
    assert np.max(np.abs(out["V2"][1 : n + 1] - r.V2_hat[:n])) <= 1e-9
    # the move was really tracked: the voltage leaves the bang-bang level and comes back
    assert np.max(np.abs(r.u)) > 10.8 and abs(r.phi[-1] - trajs[regime].meta["phi_final"]) < 0.01


def test_voltages_equal_python_against_another_plant_with_noise(fmus, trajs, nominal):
    """Readings of a mismatched plant (heavier, more friction) with encoder noise: the loop
    saturates and departs from the reference, the FMU still gives Python's voltages."""
    plant = nominal.with_values(
        {"motor.J_M": nominal.motor.J_M * 1.3, "link.regime1.M_FR": nominal.regime1.M_FR * 2.0}
    )
    r = python_loop(nominal, plant, trajs[1], noise=2.0, seed=7)
    assert r.saturated.any()
    # the noisy readings: rebuild them exactly as run_closed_loop drew them
    rng = np.random.default_rng(7)
    noise = np.rint(rng.normal(0.0, 2.0, len(r.encoder))).astype(np.int64)
    out = drive_fmu(fmus[1], r.encoder + noise)
    n = len(r.u) - 1
    assert np.max(np.abs(out["u"][:n] - r.u[:n])) <= TOL_V
    assert np.array_equal(out["saturated"][:n].astype(bool), r.saturated[:n])


@pytest.mark.parametrize("regime", [1, 2])
def test_governor_engaged_equals_python(fmus, trajs, nominal, regime):
    """Motor constant +20 %: the demand would exceed the supply, the governor slows the
    reference (tens of ms given up); the C governor gives Python's voltages, reference, lag
    and path speed, and nothing is clipped."""
    plant = nominal.with_values(
        {"motor.k_m": 1.2 * nominal.motor.k_m, "motor.k_E": 1.2 * nominal.motor.k_E}
    )
    c = Backstepping(nominal, trajs[regime])
    lags, rs, phi_r = [], [], []
    pl = PythonPlant(plant)
    enc = []
    n = int(round((trajs[regime].t_final + 0.3) / DT))
    for k in range(n):
        y = pl.output()
        enc.append(y.encoder)
        pl.step(c.step(k * DT, y.encoder), 0.0, DT)
        lags.append(c.lag)
        rs.append(c.r)
        phi_r.append(c.phi_hat - c.e1)  # the governed reference at the reading
    r = python_loop(nominal, plant, trajs[regime])
    assert np.array_equal(r.encoder[:n], enc) and c.lag > 0.02 and min(rs) < 0.95
    s = open_slave(fmus[regime])
    k0 = int(round(s.get_real(["t_start"])[0] / DT))
    got = {"u": [], "lag": [], "path_speed": [], "phi_d": [], "saturated": []}
    try:
        for j in range(n + k0 - 1):
            set_int(s, "encoder", enc[max(j - k0, 0)])
            s.fmu.doStep(currentCommunicationPoint=j * DT, communicationStepSize=DT)
            for name, v in zip(
                ("u", "lag", "path_speed", "phi_d"), s.get_real(["u", "lag", "path_speed", "phi_d"])
            ):
                got[name].append(v)
            got["saturated"].append(s.get_int(["saturated"])[0])
    finally:
        s.close()
    got = {k: np.asarray(v[k0 - 1 :]) for k, v in got.items()}
    assert np.max(np.abs(got["u"][:n] - r.u[:n])) <= TOL_V
    assert not got["saturated"].any() and not r.saturated.any()
    # the governor's state after reading k is output with the voltage of sample k+1
    np.testing.assert_allclose(got["lag"][1:n], lags[: n - 1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(got["path_speed"][1:n], rs[: n - 1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(got["phi_d"][1:n], phi_r[: n - 1], rtol=0, atol=1e-12)


def test_without_the_governor_equals_python_without(fmus, trajs, nominal):
    """governor = 0: the law only clipped, as Backstepping(governor=False), saturating."""
    plant = nominal.with_values(
        {"motor.k_m": 1.2 * nominal.motor.k_m, "motor.k_E": 1.2 * nominal.motor.k_E}
    )
    r = python_loop(nominal, plant, trajs[1], governor=False)
    assert r.saturated.sum() > 500
    out = drive_fmu(fmus[1], r.encoder, {"governor": 0})
    n = len(r.u) - 1
    assert np.max(np.abs(out["u"][:n] - r.u[:n])) <= TOL_V
    assert np.array_equal(out["saturated"][:n].astype(bool), r.saturated[:n])
    # fed the same (clip-only) readings, the governed FMU does not give those voltages
    assert np.max(np.abs(drive_fmu(fmus[1], r.encoder)["u"][:n] - r.u[:n])) > 0.1


@pytest.mark.parametrize("regime", [1, 2])
def test_without_prediction_and_with_the_exact_sign(fmus, trajs, nominal, regime):
    """The other branches of the law: predict = 0 (no delay compensation), omega_eps = 0.
    At rest at the end of the regime-2 move the speed estimate is ~1e-12 rad/s and the exact
    sign takes its sign: a Kalman step in another arithmetic order flipped it there (the
    friction term, 2.19e-6 V at that position)."""
    r = python_loop(nominal, nominal, trajs[regime], predict=False, omega_eps=0.0)
    out = drive_fmu(fmus[regime], r.encoder, {"predict": 0, "omega_eps": 0.0})
    n = len(r.u) - 1
    assert np.max(np.abs(out["u"][:n] - r.u[:n])) <= TOL_V
    assert np.max(np.abs(out["omega_hat"][1 : n + 1] - r.omega_hat[:n])) <= 1e-9


def test_phi_input_quantised_inside(fmus, trajs, nominal):
    """input_phi = 1: the FMU reads the angle and applies the plant's encoder model itself;
    the encoder input is ignored (fed garbage here)."""
    r = python_loop(nominal, nominal, trajs[1])
    junk = np.full(r.encoder.size, 7)
    out = drive_fmu(fmus[1], junk, {"input_phi": 1}, phi=r.phi)
    n = len(r.u) - 1
    assert np.max(np.abs(out["u"][:n] - r.u[:n])) <= TOL_V


def test_zero_before_the_first_reading_and_reference_outputs(fmus, trajs, nominal):
    s = open_slave(fmus[1])
    try:
        assert s.get_real(["u"]) == [0.0]
        s.fmu.setInteger([s.vr["encoder"]], [123])  # a reading before t_start - dt: ignored
        s.fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=DT)
        assert s.get_real(["u"]) == [0.0]
        c0 = int(np.floor(nominal.phi0 * nominal.counts_per_rad))
        s.fmu.setInteger([s.vr["encoder"]], [c0])
        s.fmu.doStep(currentCommunicationPoint=DT, communicationStepSize=DT)
        u0, phi_d, phi_hat = s.get_real(["u", "phi_d", "phi_hat"])
    finally:
        s.close()
    assert u0 > 10.0  # the bang-bang start, plus feedback
    assert phi_d == pytest.approx(trajs[1].meta["phi0"], abs=1e-12)
    assert abs(phi_hat - nominal.phi0) < 2 * np.pi / nominal.encoder.counts_per_rev


def test_fmu_state_replays_the_same_voltages(fmus, nominal):
    r = python_loop(nominal, nominal, default_move(nominal, 1))
    enc = r.encoder
    s = open_slave(fmus[1])
    vr = s.vr["encoder"]

    def run(j0, j1):
        us = []
        for j in range(j0, j1):
            s.fmu.setInteger([vr], [int(enc[max(j - 2, 0)])])
            s.fmu.doStep(currentCommunicationPoint=j * DT, communicationStepSize=DT)
            us.append(s.get_real(["u"])[0])
        return us

    try:
        run(0, 300)
        state = s.fmu.getFMUstate()
        blob = s.fmu.serializeFMUstate(state)
        a = run(300, 400)
        s.fmu.setFMUstate(state)
        b = run(300, 400)
        s.fmu.setFMUstate(s.fmu.deSerializeFMUstate(blob))
        c = run(300, 400)
        s.fmu.freeFMUstate(state)
    finally:
        s.close()
    assert a == b == c
    # step j outputs the voltage of reference sample j - 1
    assert np.max(np.abs(np.asarray(a) - r.u[299:399])) <= TOL_V


def test_validate_fmu_reports_no_problem(fmus):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmus[1])) == []
    with zipfile.ZipFile(fmus[1]) as zf:
        names = set(zf.namelist())
    assert {
        "sources/model.c",
        "sources/reference.h",
        "sources/config.h",
        "sources/drive.h",
        "sources/cosimulation.c",
        "binaries/linux64/DualSmartDriveController.so",
    } <= names


def test_every_config_macro_is_used(fmus):
    """The controller's config.h (no states, no event indicators) has no dead macro either."""
    import re
    from test_fmu_build import config_macros_unused

    with zipfile.ZipFile(fmus[1]) as zf:
        sources = {
            n[len("sources/") :]: zf.read(n).decode()
            for n in zf.namelist()
            if n.startswith("sources/")
            and n.endswith((".c", ".h"))
            and not re.match(r"sources/fmi\d\w*\.h$", n)
        }
    assert "#define NX 0" in sources["config.h"]
    assert config_macros_unused(sources) == []


def test_bad_steps_are_errors(fmus):
    msgs = []
    # the first reading (at t_start - dt) is before the start of the simulation
    t_start = 2 * DT
    s = open_slave(fmus[1], logger=lambda st, cat, m: msgs.append(m), start_time=t_start)
    try:
        with pytest.raises(FMICallException):
            s.fmu.doStep(currentCommunicationPoint=t_start, communicationStepSize=DT)
    finally:
        s.close()
    assert any("missed its first reading" in m for m in msgs)
    # a step of 1e6 s holds more samples than a step may
    msgs.clear()
    s = open_slave(fmus[1], logger=lambda st, cat, m: msgs.append(m))
    try:
        with pytest.raises(FMICallException):
            s.fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=1e6)
        assert any("samples of" in m and "limit" in m for m in msgs)
    finally:
        s.close()
    # a gain out of range is refused before anything runs
    msgs.clear()
    with pytest.raises(FMICallException):
        open_slave(fmus[1], {"k1": -1.0}, logger=lambda st, cat, m: msgs.append(m))
    assert any("'k1'" in m and "out of range" in m for m in msgs)


# ---- any master: the controller as a sampled component (issue 15) ----


def held_voltages(params, traj, ends, readings, t_start=2 * DT, start=0.0):
    """What the FMU must output after a master's steps ``[start, ends[0]), [ends[0], ends[1]),
    ...`` with input ``readings[i]`` over step ``i``: Python's :class:`Backstepping` run at the
    sample instants ``t_start + k dt`` (``k >= -1``), each fed the reading of the step it lies
    in (held from the step's start), and the voltage held at each step's end."""
    c = Backstepping(params, traj)
    ends = np.asarray(ends, float)
    x_end = (ends - t_start) / DT
    last = np.ceil(x_end - 1e-6) - 1  # the last instant before each step's end
    held = {}  # j -> the voltage of [t_j, t_j+1)
    k, out = -1, []
    for i in range(ends.size):
        while k <= last[i]:
            if k == -1 or k >= 1:  # k = 0 reads nothing (its voltage is known)
                j = max(k, 0)
                held[j] = c.step(j * DT, int(readings[i]))
                held[j + 1] = c.u_next
            k += 1
        j = int(np.floor(x_end[i] + 1e-6))
        out.append(0.0 if j < 0 else held[j])
    return np.asarray(out)


def step_fmu(fmu, starts, hs, readings, start_values=None):
    """Step the controller FMU by ``doStep(starts[i], hs[i])`` with ``encoder = readings[i]``;
    the output ``u`` after each step, and the instance's ``phi_hat`` after each."""
    s = open_slave(fmu, start_values or {}, start_time=float(starts[0]))
    u, phi_hat = [], []
    try:
        for t, h, c in zip(starts, hs, readings):
            set_int(s, "encoder", c)
            s.fmu.doStep(currentCommunicationPoint=float(t), communicationStepSize=float(h))
            u.append(s.get_real(["u"])[0])
            phi_hat.append(s.get_real(["phi_hat"])[0])
    finally:
        s.close()
    return np.asarray(u), np.asarray(phi_hat)


def _readings_at(r, times, t_start=2 * DT):
    """The closed loop's encoder at the sample at or before each time (the drive at rest
    before the move): readings a master would deliver at those times."""
    k = np.floor((np.asarray(times) - t_start) / DT + 1e-6).astype(int)
    return r.encoder[np.clip(k, 0, r.encoder.size - 1)]


@pytest.fixture(scope="module")
def paper_loop(nominal, trajs):
    return python_loop(nominal, nominal, trajs[1])


def test_a_step_of_stop_time_over_500_runs_each_sample_with_the_held_input(
    fmus, nominal, trajs, paper_loop
):
    """The Compliance Checker's default step (stopTime / 500 = 2.962 ms, 2-3 samples each):
    every instant in a step runs with the reading of the step's start, as Python fed that."""
    from fmpy import read_model_description

    stop = float(read_model_description(str(fmus[1])).defaultExperiment.stopTime)
    H = stop / 500
    starts = H * np.arange(500)
    readings = _readings_at(paper_loop, starts)
    u, _ = step_fmu(fmus[1], starts, np.full(500, H), readings)
    want = held_voltages(nominal, trajs[1], starts + H, readings)
    assert np.max(np.abs(u - want)) <= TOL_V
    assert np.isfinite(u).all() and np.max(np.abs(u)) <= nominal.experiment.u_supply
    # FMPy's own driver with that step runs it to the end as well
    from fmpy import simulate_fmu

    res = simulate_fmu(str(fmus[1]), stop_time=stop, output_interval=H, output=["u"])
    assert res["time"][-1] == pytest.approx(stop) and np.isfinite(res["u"]).all()


def test_steps_shorter_than_the_sample_period(fmus, nominal, trajs, paper_loop):
    """Sub-steps aligned with the samples give the 1 ms voltages bit for bit; irregular steps
    (0.3 / 0.7 / 1.6 ms) run each instant once, with the input held since the step's start."""
    n = 1200
    t1 = DT * np.arange(n)
    u1, _ = step_fmu(fmus[1], t1, np.full(n, DT), _readings_at(paper_loop, t1))
    for split in (2, 4):
        ts = (DT / split) * np.arange(n * split)
        us, _ = step_fmu(fmus[1], ts, np.full(ts.size, DT / split), _readings_at(paper_loop, ts))
        assert np.array_equal(us[split - 1 :: split], u1)
    hs = np.resize([0.3e-3, 0.7e-3, 1.6e-3, 0.4e-3], 900)
    starts = np.concatenate([[0.0], np.cumsum(hs)[:-1]])
    readings = _readings_at(paper_loop, starts)
    u, _ = step_fmu(fmus[1], starts, hs, readings)
    want = held_voltages(nominal, trajs[1], starts + hs, readings)
    assert np.max(np.abs(u - want)) <= TOL_V


@pytest.mark.parametrize("last", [1e-13, 5.24e-14])
def test_a_last_step_of_a_few_ulps_is_accepted(fmus, paper_loop, last):
    """A master that advances time by repeated addition ends with a step of a few ulps
    (OMSimulator: 5.24e-14 s): accepted, no new sample, then terminate and free as usual."""
    t, starts = 0.0, []
    for _ in range(1000):
        starts.append(t)
        t += DT
    starts.append(t)
    hs = [DT] * 1000 + [last]
    u, phi_hat = step_fmu(fmus[1], starts, hs, _readings_at(paper_loop, starts))
    assert u[-1] == u[-2] and phi_hat[-1] == phi_hat[-2]
    # and the next step samples as usual (the instant at t is not lost)
    s = open_slave(fmus[1])
    try:
        for t0, h in zip(starts, hs):
            s.fmu.doStep(currentCommunicationPoint=t0, communicationStepSize=h)
        before = s.get_real(["phi_hat", "u"])
        set_int(s, "encoder", 10**6)
        s.fmu.doStep(currentCommunicationPoint=starts[-1] + last, communicationStepSize=DT)
        assert s.get_real(["phi_hat"])[0] != before[0]
    finally:
        s.close()


def test_variable_step_size_is_declared(fmus):
    from fmpy import read_model_description

    for key in (1, "fmi3"):
        md = read_model_description(str(fmus[key]))
        assert md.coSimulation.canHandleVariableCommunicationStepSize is True


# ---- FMI 3.0 ----


def test_fmi3_controller_is_valid_and_gives_python_s_voltages(fmus, trajs, nominal, paper_loop):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmus["fmi3"])) == []
    md = read_model_description(str(fmus["fmi3"]))
    assert md.fmiVersion == "3.0" and md.modelExchange is None
    with zipfile.ZipFile(fmus["fmi3"]) as zf:
        names = set(zf.namelist())
        build = zf.read("sources/buildDescription.xml").decode()
    assert {
        "sources/fmi3Functions.c",
        "sources/reference.h",
        "binaries/x86_64-linux/DualSmartDriveController.so",
    } <= names
    assert 'modelIdentifier="DualSmartDriveController"' in build
    r = paper_loop
    out3, out2 = drive_fmu(fmus["fmi3"], r.encoder), drive_fmu(fmus[1], r.encoder)
    n = len(r.u) - 1
    assert np.max(np.abs(out3["u"][:n] - r.u[:n])) <= TOL_V
    for k in out2:
        assert np.array_equal(out3[k], out2[k])  # the same C, bit for bit
    # and any step in 3.0 as well
    H = 2.962e-3
    starts = H * np.arange(300)
    readings = _readings_at(r, starts)
    u, _ = step_fmu(fmus["fmi3"], starts, np.full(300, H), readings)
    assert np.max(np.abs(u - held_voltages(nominal, trajs[1], starts + H, readings))) <= TOL_V


def test_cli_builds_an_fmi3_controller(tmp_path, capsys):
    from fmpy import read_model_description

    out = tmp_path / "C3.fmu"
    assert main(["fmu", "build-controller", "--fmi", "3", "-o", str(out)]) == 0
    assert "FMI 3.0" in capsys.readouterr().err
    assert read_model_description(str(out)).fmiVersion == "3.0"


def test_no_model_exchange_interface(fmus):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Model

    md = read_model_description(str(fmus[1]))
    assert md.modelExchange is None and md.coSimulation is not None
    d = extract(str(fmus[1]))
    m = FMU2Model(
        guid=md.guid,
        unzipDirectory=d,
        modelIdentifier=md.coSimulation.modelIdentifier,
        instanceName="me",
    )
    with pytest.raises(Exception, match="Failed to instantiate"):
        m.instantiate()


def test_cli_bad_input_leaves_no_file(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text("[motor]\nJ_M = -1\n")
    assert main(["fmu", "build-controller", "--params", str(bad), "-o", "C.fmu"]) == 2
    assert "dsd: error:" in capsys.readouterr().err
    assert main(["fmu", "build-controller", "-o", "C.zip"]) == 2
    assert "must end in .fmu" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["fmu", "build-controller", "--regime", "3", "-o", "C.fmu"])
    assert e.value.code == 2
    # a failing compiler: no half-written FMU
    monkeypatch.setenv("CC", "false")
    assert main(["fmu", "build-controller", "--quiet", "-o", "C.fmu"]) == 2
    assert "compiling the FMU failed" in capsys.readouterr().err
    assert not list(tmp_path.glob("*.fmu"))


def test_cli_builds_a_working_controller(tmp_path, capsys, fmus):
    out = tmp_path / "Controller.fmu"
    assert main(["fmu", "build-controller", "--regime", "2", "-o", str(out)]) == 0
    assert "wrote" in capsys.readouterr().err
    from fmpy import read_model_description

    md = read_model_description(str(out))
    # the token covers the table and the reference: same for the same move, not for another
    assert md.guid == read_model_description(str(fmus[2])).guid
    assert md.guid != read_model_description(str(fmus[1])).guid


# ---- the adapted model, the stopping look-ahead and the stiction at rest (issues 12, 13) ----


@pytest.mark.parametrize("regime", [1, 2])
def test_adapted_model_and_stop_guard_equal_python(fmus, trajs, nominal, regime):
    """Inertia +20 %: the estimator adapts the model (alpha = beta = 1/1.2), the governor's
    look-ahead slows the reference and the stop guard lowers the braking voltage; the C
    controller gives Python's voltages and flags."""
    keys = ("motor.J_M", "link.regime1.J", "link.regime2.J")
    plant = nominal.with_values({k: 1.2 * nominal.get(k) for k in keys})
    c = Backstepping(nominal, trajs[regime])
    r = run_closed_loop(c, PythonPlant(plant), trajs[regime], nominal)
    from controllers.adaptation import ADAPT_STATE

    alpha = c.adapt_state[ADAPT_STATE.index("alpha")]
    assert alpha == pytest.approx(1 / 1.2, rel=5e-3) and c.lag > 0.0
    assert r.saturated.any()  # the stop guard acted (its samples are flagged)
    out = drive_fmu(fmus[regime], r.encoder)
    n = len(r.u) - 1
    assert np.max(np.abs(out["u"][:n] - r.u[:n])) <= TOL_V
    assert np.array_equal(out["saturated"][:n].astype(bool), r.saturated[:n])


def test_fixed_ratio_servo_with_stiction_equals_python(servo, tmp_path):
    """100 Hz, dry friction: the sampled gains (scaled from k1 = 50, k2 = 80 /s), the stiction
    compensation at rest and the adapted model of the C controller give Python's voltages;
    the drive reaches the target within half a count."""
    from controllers.planner import default_move

    tr = default_move(servo, 1)
    fmu = build_controller(servo, tmp_path / "Servo.fmu", 1, trajectory=tr)
    r = run_closed_loop(
        Backstepping(servo, tr), PythonPlant(servo), tr, servo, t_end=tr.t_final + 1.0
    )
    q = 2 * np.pi / servo.encoder.counts_per_rev
    assert abs(r.phi[-1] - tr.meta["phi_final"]) <= 0.5 * q
    out = drive_fmu(fmu, r.encoder, dt=0.01)
    n = len(r.u) - 1
    assert np.max(np.abs(out["u"][:n] - r.u[:n])) <= TOL_V


@pytest.mark.parametrize("k", [1.10, 1.20])
def test_load_integral_at_rest_equals_python(servo, tmp_path, k):
    """The plant's dry friction 10 % / 20 % above the model's and a leg's weight (a link
    torque with the link angle) the move's least squares fits only on average: the load's
    integral action at rest (rest_load_step; its state the estimate lam, its parameter
    rest_load_gain) moves the load after the move; the C controller gives Python's voltages,
    and rest_load_gain = 0 gives those of Backstepping(rest_load_gain=0)."""
    from controllers.loads import parse
    from controllers.planner import default_move

    tr = default_move(servo, 1)
    fmu = build_controller(servo, tmp_path / "Servo.fmu", 1, trajectory=tr)
    plant = servo.with_values({"link.regime1.M_FR": k * servo.regime1.M_FR})
    m_ext = parse("leg:0.5V").bind(plant, tr)
    for kw, start in (({}, {}), ({"rest_load_gain": 0.0}, {"rest_load_gain": 0.0})):
        c = Backstepping(servo, tr, **kw)
        log = LoadLog(c)
        r = run_closed_loop(log, PythonPlant(plant), tr, servo, m_ext=m_ext, t_end=tr.t_final + 0.5)
        k_end = int(np.ceil(tr.t_final / 0.01)) + 1
        moved = np.ptp(np.asarray(log.lams)[k_end:]) > 1e-3
        assert moved == ("rest_load_gain" not in kw)
        out = drive_fmu(fmu, r.encoder, start, dt=0.01)
        n = len(r.u) - 1
        assert np.max(np.abs(out["u"][:n] - r.u[:n])) <= TOL_V


@pytest.mark.parametrize("regime", [1, 2])
def test_rest_gains_under_noise_equal_python(fmus, trajs, nominal, regime):
    """3 counts of encoder noise, model = plant: the residual's rms detects the noise once the
    reference rests and the gains drop to rest_gain (state noise_var, noisy; parameters
    rest_noise, rest_gain, noise_time); the C controller gives Python's voltages, the
    readings' noise estimate (state nz0..nn) included.  (At 2 counts the residual is 2.5-3.0
    rms since the filter weighs the readings by their noise: under rest_noise.)"""
    tr = trajs[regime]
    c = Backstepping(nominal, tr)
    r = run_closed_loop(
        c,
        PythonPlant(nominal),
        tr,
        nominal,
        encoder_noise=3.0,
        rng=np.random.default_rng(5),
        t_end=tr.t_final + 0.3,
    )
    assert c.noisy
    rng = np.random.default_rng(5)
    noise = np.rint(rng.normal(0.0, 3.0, len(r.encoder))).astype(np.int64)
    out = drive_fmu(fmus[regime], r.encoder + noise)
    n = len(r.u) - 1
    assert np.max(np.abs(out["u"][:n] - r.u[:n])) <= TOL_V


def test_fmu_state_holds_the_rest_state(fmus, trajs, nominal):
    """The FMU state carries the rest gains' state (noise_var, noisy, the gains in use): saved
    at rest under noise, restored, the same voltages, which are Python's."""
    tr = trajs[2]
    r = run_closed_loop(
        Backstepping(nominal, tr),
        PythonPlant(nominal),
        tr,
        nominal,
        encoder_noise=2.0,
        rng=np.random.default_rng(5),
        t_end=tr.t_final + 0.3,
    )
    rng = np.random.default_rng(5)
    enc = r.encoder + np.rint(rng.normal(0.0, 2.0, len(r.encoder))).astype(np.int64)
    s = open_slave(fmus[2])
    vr = s.vr["encoder"]
    j_save = int(round((tr.t_final + 0.1) / DT)) + 2

    def run(j0, j1):
        us = []
        for j in range(j0, j1):
            s.fmu.setInteger([vr], [int(enc[max(j - 2, 0)])])
            s.fmu.doStep(currentCommunicationPoint=j * DT, communicationStepSize=DT)
            us.append(s.get_real(["u"])[0])
        return us

    try:
        run(0, j_save)
        state = s.fmu.getFMUstate()
        a = run(j_save, j_save + 100)
        s.fmu.setFMUstate(state)
        b = run(j_save, j_save + 100)
        s.fmu.freeFMUstate(state)
    finally:
        s.close()
    assert a == b
    assert np.max(np.abs(np.asarray(a) - r.u[j_save - 1 : j_save + 99])) <= TOL_V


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


def _pd_loop(params, plant_params, traj, regime, governor, noise=0.0, t_end=None):
    from controllers.pid import PDFeedForward, tune_pd

    tuning = tune_pd(params, regime)  # at the drive's own sample rate
    c = PDFeedForward(params, traj, tuning=tuning, governor=governor)
    lags = []
    step = c.step

    def logged(t, counts):  # the governor's lag after each reading
        u = step(t, counts)
        lags.append(c.lag)
        return u

    c.step = logged
    r = run_closed_loop(
        c,
        PythonPlant(plant_params),
        traj,
        params,
        encoder_noise=noise,
        rng=np.random.default_rng(3),
        t_end=t_end,
    )
    start = {"law": 1, "Kp": tuning.Kp, "Kd": tuning.Kd, "governor": int(governor)}
    return r, np.asarray(lags), start


@pytest.mark.parametrize("regime", [1, 2])
def test_pd_feed_forward_law_equals_python(fmus, trajs, nominal, regime):
    """law = 1: the FMU gives PDFeedForward's voltages and estimates on its own readings
    (nominal plant, governor idle) and on a noisy mismatched plant without the governor."""
    r, lags, start = _pd_loop(nominal, nominal, trajs[regime], regime, governor=True)
    out = drive_fmu(fmus[regime], r.encoder, start)
    n = len(r.u) - 1
    assert np.max(np.abs(out["u"][:n] - r.u[:n])) <= TOL_V
    assert np.max(np.abs(out["phi_hat"][1 : n + 1] - r.phi_hat[:n])) <= 1e-12
    assert not lags.any() and abs(r.phi[-1] - trajs[regime].meta["phi_final"]) < 0.01
    # PD, not backstepping: the FMU's own law gives other voltages on the same readings
    assert np.max(np.abs(drive_fmu(fmus[regime], r.encoder)["u"][:n] - r.u[:n])) > 0.01
    plant = nominal.with_values({"motor.J_M": 1.3 * nominal.motor.J_M})
    r, _, start = _pd_loop(nominal, plant, trajs[regime], regime, governor=False, noise=2.0)
    noise = np.rint(np.random.default_rng(3).normal(0.0, 2.0, len(r.encoder))).astype(np.int64)
    out = drive_fmu(fmus[regime], r.encoder + noise, start)
    assert r.saturated.any()
    assert np.max(np.abs(out["u"][:n] - r.u[:n])) <= TOL_V
    assert np.array_equal(out["saturated"][:n].astype(bool), r.saturated[:n])


@pytest.mark.parametrize("regime", [1, 2])
def test_pd_feed_forward_governed_equals_python(fmus, trajs, nominal, regime):
    """law = 1 with the governor engaged (motor constant -20 %: the demand exceeds the
    supply): Python's voltages, saturation flags and lag."""
    plant = nominal.with_values(
        {"motor.k_m": 0.8 * nominal.motor.k_m, "motor.k_E": 0.8 * nominal.motor.k_E}
    )
    r, lags, start = _pd_loop(nominal, plant, trajs[regime], regime, governor=True)
    assert lags[-1] > 1e-3  # engaged: more than a sample lost
    s = open_slave(fmus[regime], start)
    k0 = int(round(s.get_real(["t_start"])[0] / DT))
    got = {"u": [], "lag": [], "saturated": []}
    n = len(r.u) - 1
    try:
        for j in range(n + k0 - 1):
            set_int(s, "encoder", r.encoder[max(j - k0, 0)])
            s.fmu.doStep(currentCommunicationPoint=j * DT, communicationStepSize=DT)
            u, lag = s.get_real(["u", "lag"])
            got["u"].append(u)
            got["lag"].append(lag)
            got["saturated"].append(s.get_int(["saturated"])[0])
    finally:
        s.close()
    got = {k: np.asarray(v[k0 - 1 :]) for k, v in got.items()}
    assert np.max(np.abs(got["u"][:n] - r.u[:n])) <= TOL_V
    assert np.array_equal(got["saturated"][:n].astype(bool), r.saturated[:n])
    np.testing.assert_allclose(got["lag"][1:n], lags[: n - 1], rtol=0, atol=1e-15)


@pytest.mark.parametrize("governor", [True, False])
def test_pd_feed_forward_on_a_fixed_ratio_100_hz_servo_equals_python(servo, tmp_path, governor):
    """The other drive: law = 1 on the fixed-ratio 100 Hz servo (its own tuning at 10 ms),
    against a heavier, weaker plant with encoder noise: Python's voltages and flags."""
    from controllers.planner import default_move

    tr = default_move(servo, 1)
    fmu = build_controller(servo, tmp_path / "Servo.fmu", 1, trajectory=tr)
    plant = servo.with_values(
        {"motor.J_M": 1.2 * servo.motor.J_M, "motor.k_m": 0.9 * servo.motor.k_m,
         "motor.k_E": 0.9 * servo.motor.k_E}
    )  # fmt: skip
    r, lags, start = _pd_loop(servo, plant, tr, 1, governor, noise=1.0, t_end=tr.t_final + 1.0)
    assert r.saturated.any() and (lags[-1] > 0.0) == governor
    noise = np.rint(np.random.default_rng(3).normal(0.0, 1.0, len(r.encoder))).astype(np.int64)
    out = drive_fmu(fmu, r.encoder + noise, start, dt=0.01)
    n = len(r.u) - 1
    assert np.max(np.abs(out["u"][:n] - r.u[:n])) <= TOL_V
    assert np.array_equal(out["saturated"][:n].astype(bool), r.saturated[:n])


def test_speed_filter_densities_are_the_fmus_parameters(fmus, trajs, nominal):
    """The input-aware filter's ``q_omega`` and ``q_dist`` set at start in the FMU give the
    voltages of ``Backstepping`` with an ``InputKalman`` of the same densities (1e-9 V), on a
    mismatched plant with encoder noise; and they matter (the default densities differ by
    more than 1 mV somewhere)."""
    from controllers.law import default_omega_eps
    from controllers.speed_filter import InputKalman

    plant = nominal.with_values({"motor.J_M": nominal.motor.J_M * 1.2})
    tr = trajs[1]
    c = Backstepping(nominal, tr)
    c.estimator = InputKalman(
        nominal.encoder.counts_per_rev, c.P, default_omega_eps(nominal), DT, 1e3, 1e6
    )
    r = run_closed_loop(
        c, PythonPlant(plant), tr, nominal, encoder_noise=1.0, rng=np.random.default_rng(3)
    )
    noise = np.rint(np.random.default_rng(3).normal(0.0, 1.0, len(r.encoder))).astype(np.int64)
    n = len(r.u) - 1
    out = drive_fmu(fmus[1], r.encoder + noise, start={"q_omega": 1e3, "q_dist": 1e6})
    assert np.max(np.abs(out["u"][:n] - r.u[:n])) <= TOL_V
    default = drive_fmu(fmus[1], r.encoder + noise)
    assert np.max(np.abs(default["u"][:n] - r.u[:n])) > 1e-3


class ReadingLog:
    """A controller wrapped to log, after each step, whether its estimator's second reading
    (the load's) brakes the weaker: the one :func:`controllers.adaptation._least_favourable`
    keeps."""

    name = "reading_log"

    def __init__(self, c):
        self.c, self.second = c, []

    def step(self, t, counts):
        from controllers.adaptation import _normal_equations, _regressors, _solve_offset_in_cell

        c = self.c
        u = c.step(t, counts)
        w = _regressors(c.phi_hat, c.omega_hat, -c._sgn * c.u_supply, c.P0, c._sgn)
        a = []
        for weights in (c.adapt_prior[:3], c.adapt_prior[3:]):
            A, b = _normal_equations(c.adapt_state, *weights)
            th = _solve_offset_in_cell(A, b, c.offset_max)
            a.append(c._sgn * float(w[:4] @ th[:4]))
        self.second.append(a[1] > a[0])
        return u


def test_least_favourable_reading_equals_python(servo, tmp_path):
    """Dry friction x0.4 on the fixed-ratio servo: before the switch the plant accelerates
    faster than the model and the estimator keeps the load's reading for some samples and the
    torque's for others (controllers.adaptation._least_favourable).  The C controller gives
    Python's voltages with the comparison (parameter adapt_brake at its default, the supply)
    and without it (adapt_brake = 0, Backstepping(adapt_brake=0)); the two differ."""
    from controllers.planner import default_move

    tr = default_move(servo, 1)
    fmu = build_controller(servo, tmp_path / "Servo.fmu", 1, trajectory=tr)
    plant = servo.with_values({"link.regime1.M_FR": 0.4 * servo.regime1.M_FR})
    us, logs = [], []
    for kw in ({}, {"adapt_brake": 0.0}):
        log = ReadingLog(Backstepping(servo, tr, **kw))
        r = run_closed_loop(log, PythonPlant(plant), tr, servo, t_end=tr.t_final + 0.3)
        out = drive_fmu(fmu, r.encoder, dict(kw), dt=0.01)
        n = len(r.u) - 1
        assert np.max(np.abs(out["u"][:n] - r.u[:n])) <= TOL_V
        us.append(r.u[:n])
        logs.append(log)
    n_move = int(np.ceil(tr.t_final / 0.01))
    assert 0 < sum(logs[0].second[:n_move]) < n_move  # both readings taken during the move
    assert np.max(np.abs(us[0] - us[1])) > 0.1
