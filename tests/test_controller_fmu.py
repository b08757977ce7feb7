"""The backstepping controller as a native FMU: the C controller against the Python one.

Fed the encoder counts of a Python closed loop, the FMU must give the voltages of
:class:`controllers.backstepping.Backstepping`: the C Kalman step is
:func:`sysid.kalman.predict_update` in its arithmetic order and the law, prediction and clip
those of ``controllers/backstepping.py``, so the measured difference is 0.0 V (bit for bit,
both regimes, with and without prediction, smoothed and exact friction sign); the tolerance is
1e-9 V.  The readings come from closed loops against other plants (saturation, encoder noise)
too, so the FMU is not only checked on its own trajectory.  The Python side runs without the
reference governor (``governor=False`` where ``Backstepping`` has one): the C controller has
none yet (issue 13).
"""
from __future__ import annotations

import inspect
import zipfile

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException

from controllers.backstepping import Backstepping
from controllers.closed_loop import PythonPlant, run_closed_loop
from controllers.planner import plan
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
    return {r: build_controller(nominal, d / f"Controller{r}.fmu", r, extra_cflags=flags)
            for r in (1, 2)}


@pytest.fixture(scope="module")
def trajs(nominal):
    return {r: plan(nominal, r) for r in (1, 2)}


def drive_fmu(fmu, encoder, start=None, phi=None):
    """Step the controller FMU at 1 kHz with reading ``encoder[k]`` at reference sample k.

    Returns the outputs after each step, aligned with the Python loop: row k is the voltage
    held on [t_k, t_k+1) (and the diagnostics of reading k-1).
    """
    s = open_slave(fmu, start or {})
    t_start = s.get_real(["t_start"])[0]
    k0 = int(round(t_start / DT))
    names = ("u", "phi_hat", "omega_hat", "e1", "z2", "V2", "u_unsat", "phi_d")
    out = {n: [] for n in names + ("saturated",)}
    vr_enc = s.vr["encoder"]
    try:
        for j in range(len(encoder) + k0 - 1):
            k = j - k0                                  # reference sample of this step
            s.fmu.setInteger([vr_enc], [int(encoder[max(k, 0)])])
            if phi is not None:
                s.set_real(["phi"], [float(phi[max(k, 0)])])
            s.fmu.doStep(currentCommunicationPoint=j * DT, communicationStepSize=DT)
            for n, v in zip(names, s.get_real(names)):
                out[n].append(v)
            out["saturated"].append(s.get_int(["saturated"])[0])
    finally:
        s.close()
    # the step at reference sample -1 outputs u_0
    return {n: np.asarray(v[k0 - 1:]) for n, v in out.items()}


#: The C controller has no reference governor yet (issue 13): compare with the plain clip.
_NO_GOVERNOR = ({"governor": False}
                if "governor" in inspect.signature(Backstepping).parameters else {})


def python_loop(params, plant_params, traj, **kw):
    c = Backstepping(params, traj, **_NO_GOVERNOR, **{k: v for k, v in kw.items()
                                                      if k in ("predict", "omega_eps")})
    r = run_closed_loop(c, PythonPlant(plant_params), traj, params,
                        encoder_noise=kw.get("noise", 0.0),
                        rng=np.random.default_rng(kw.get("seed", 0)))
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
    assert np.max(np.abs(out["phi_hat"][1:n + 1] - r.phi_hat[:n])) <= 1e-12
    assert np.max(np.abs(out["omega_hat"][1:n + 1] - r.omega_hat[:n])) <= 1e-9
    assert np.max(np.abs(out["V2"][1:n + 1] - r.V2_hat[:n])) <= 1e-9
    # the move was really tracked: the voltage leaves the bang-bang level and comes back
    assert np.max(np.abs(r.u)) > 10.8 and abs(r.phi[-1] - trajs[regime].meta["phi_final"]) < 0.01


def test_voltages_equal_python_against_another_plant_with_noise(fmus, trajs, nominal):
    """Readings of a mismatched plant (heavier, more friction) with encoder noise: the loop
    saturates and departs from the reference, the FMU still gives Python's voltages."""
    plant = nominal.with_values({"motor.J_M": nominal.motor.J_M * 1.3,
                                 "link.regime1.M_FR": nominal.regime1.M_FR * 2.0})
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
def test_without_prediction_and_with_the_exact_sign(fmus, trajs, nominal, regime):
    """The other branches of the law: predict = 0 (no delay compensation), omega_eps = 0.
    At rest at the end of the regime-2 move the speed estimate is ~1e-12 rad/s and the exact
    sign takes its sign: a Kalman step in another arithmetic order flipped it there (the
    friction term, 2.19e-6 V at that position)."""
    r = python_loop(nominal, nominal, trajs[regime], predict=False, omega_eps=0.0)
    out = drive_fmu(fmus[regime], r.encoder, {"predict": 0, "omega_eps": 0.0})
    n = len(r.u) - 1
    assert np.max(np.abs(out["u"][:n] - r.u[:n])) <= TOL_V
    assert np.max(np.abs(out["omega_hat"][1:n + 1] - r.omega_hat[:n])) <= 1e-9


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
        s.fmu.setInteger([s.vr["encoder"]], [123])      # a reading before t_start - dt: ignored
        s.fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=DT)
        assert s.get_real(["u"]) == [0.0]
        c0 = int(np.floor(nominal.phi0 * nominal.counts_per_rad))
        s.fmu.setInteger([s.vr["encoder"]], [c0])
        s.fmu.doStep(currentCommunicationPoint=DT, communicationStepSize=DT)
        u0, phi_d, phi_hat = s.get_real(["u", "phi_d", "phi_hat"])
    finally:
        s.close()
    assert u0 > 10.0                                   # the bang-bang start, plus feedback
    assert phi_d == pytest.approx(trajs[1].meta["phi0"], abs=1e-12)
    assert abs(phi_hat - nominal.phi0) < 2 * np.pi / nominal.encoder.counts_per_rev


def test_fmu_state_replays_the_same_voltages(fmus, nominal):
    r = python_loop(nominal, nominal, plan(nominal, 1))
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
    assert {"sources/model.c", "sources/reference.h", "sources/config.h", "sources/drive.h",
            "sources/cosimulation.c", "binaries/linux64/DualSmartDriveController.so"} <= names


def test_every_config_macro_is_used(fmus):
    """The controller's config.h (no states, no event indicators) has no dead macro either."""
    import re
    from test_fmu_build import config_macros_unused
    with zipfile.ZipFile(fmus[1]) as zf:
        sources = {n[len("sources/"):]: zf.read(n).decode() for n in zf.namelist()
                   if n.startswith("sources/") and n.endswith((".c", ".h"))
                   and not re.match(r"sources/fmi\d\w*\.h$", n)}
    assert "#define NX 0" in sources["config.h"]
    assert config_macros_unused(sources) == []


def test_bad_steps_are_errors(fmus):
    msgs = []
    s = open_slave(fmus[1], logger=lambda st, cat, m: msgs.append(m))
    try:
        with pytest.raises(FMICallException):
            s.fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=2 * DT)
    finally:
        s.close()
    assert any("needs exactly that step" in m for m in msgs)
    msgs.clear()
    s = open_slave(fmus[1], logger=lambda st, cat, m: msgs.append(m), start_time=0.25 * DT)
    try:
        with pytest.raises(FMICallException):
            s.fmu.doStep(currentCommunicationPoint=0.25 * DT, communicationStepSize=DT)
    finally:
        s.close()
    assert any("not on the controller's sample grid" in m for m in msgs)
    # a gain out of range is refused before anything runs
    msgs.clear()
    with pytest.raises(FMICallException):
        open_slave(fmus[1], {"k1": -1.0}, logger=lambda st, cat, m: msgs.append(m))
    assert any("'k1'" in m and "out of range" in m for m in msgs)


def test_no_model_exchange_interface(fmus):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Model
    md = read_model_description(str(fmus[1]))
    assert md.modelExchange is None and md.coSimulation is not None
    d = extract(str(fmus[1]))
    m = FMU2Model(guid=md.guid, unzipDirectory=d,
                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName="me")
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
