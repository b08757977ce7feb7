"""Bad input and wrong use: an FMI error status and a logged message, never a crash or a NaN."""

from __future__ import annotations

import ctypes
import math

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException

from dsd_fmu.fmu import build_cached
from dsd_fmu.fmu.drive import open_slave

FMI = [2, 3]
ERROR = 3


class Log(list):
    def __call__(self, status, category, message):
        self.append((status, category, message))

    def text(self):
        return "\n".join(m for _, _, m in self)


def _open(nominal, fmi, start=None, **kw):
    log = Log()
    s = open_slave(build_cached(nominal, fmi), start, logger=log, **kw)
    return s, log


def _setr(s, name, value):
    s.set_real((name,), (value,))


@pytest.mark.parametrize("fmi", FMI)
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 1e4])
def test_bad_input_value_is_an_error_with_a_message(nominal, fmi, value):
    s, log = _open(nominal, fmi)
    try:
        s.do_step(1e-3)
        before = s.get_real(("phi", "omega"))
        with pytest.raises(FMICallException):
            _setr(s, "u", value)
        assert any(st == ERROR and cat == "logStatusError" and "'u'" in m for st, cat, m in log)
        assert ("finite" in log.text()) or ("out of range" in log.text())
        # the instance is in the error state: stepping is refused, the values stay valid
        with pytest.raises(FMICallException):
            s.do_step(1e-3)
        after = s.get_real(("phi", "omega"))
        assert after == before and all(map(math.isfinite, after))
    finally:
        s.fmu.freeInstance()


@pytest.mark.parametrize("fmi", FMI)
@pytest.mark.parametrize(
    "name,value",
    [("R_M", -1.0), ("J_M", 0.0), ("lam", 1.0), ("K_G", math.nan), ("cs_max_step", 1.0)],
)
def test_out_of_range_parameter_is_rejected(nominal, fmi, name, value):
    log = Log()
    with pytest.raises(FMICallException):
        open_slave(build_cached(nominal, fmi), {name: value}, logger=log)
    assert f"'{name}'" in log.text()


@pytest.mark.parametrize("fmi", FMI)
def test_fixed_parameter_after_initialization_is_an_error(nominal, fmi):
    s, log = _open(nominal, fmi)
    try:
        with pytest.raises(FMICallException):
            _setr(s, "K_G", 50.0)
        assert "fixed parameter" in log.text()
    finally:
        s.fmu.freeInstance()


@pytest.mark.parametrize("fmi", FMI)
def test_tunable_parameter_between_steps(nominal, fmi):
    """R_M changed in step mode: the continuation equals the Python model with the new R_M."""
    from dsd_fmu.simulate import simulate

    s, _ = _open(nominal, fmi)
    try:
        _setr(s, "u", 10.8)
        s.do_step(0.05)
        phi1, w1 = s.get_real(("phi", "omega"))
        _setr(s, "R_M", 4.0)  # tunable: allowed in step mode
        s.do_step(0.05)
        t = np.array([0.0, 0.05])
        ref = simulate(
            nominal.with_values({"motor.R_M": 4.0}),
            t,
            np.full(2, 10.8),
            phi0=phi1,
            omega0=w1,
            method="reference",
        )
        assert abs(s.get_real(("phi",))[0] - ref.phi[-1]) < 1e-6
        same = simulate(nominal, t, np.full(2, 10.8), phi0=phi1, omega0=w1, method="reference")
        assert abs(same.phi[-1] - ref.phi[-1]) > 1e-3  # the change matters
    finally:
        s.close()


@pytest.mark.parametrize("fmi", FMI)
def test_outputs_and_locals_are_not_settable(nominal, fmi):
    s, log = _open(nominal, fmi)
    try:
        with pytest.raises(FMICallException):
            _setr(s, "phi", 1.0)
        assert "not settable" in log.text()
    finally:
        s.fmu.freeInstance()


@pytest.mark.parametrize("fmi", FMI)
@pytest.mark.parametrize("t,h", [(0.0, 0.0), (0.0, -1e-3), (0.0, math.nan), (0.5, 1e-3)])
def test_bad_do_step_arguments(nominal, fmi, t, h):
    s, log = _open(nominal, fmi)
    try:
        with pytest.raises(FMICallException):
            s.fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)
        assert "doStep" in log.text()
    finally:
        s.fmu.freeInstance()


@pytest.mark.parametrize("fmi", FMI)
def test_wrong_state_calls(nominal, fmi, tmp_path):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave

    fmu = build_cached(nominal, fmi)
    md = read_model_description(str(fmu))
    cls = FMU2Slave if fmi == 2 else FMU3Slave
    f = cls(
        guid=md.guid,
        unzipDirectory=extract(str(fmu), unzipdir=tmp_path),
        modelIdentifier="DualSmartDrive",
        instanceName="w",
    )
    f.instantiate()
    with pytest.raises(FMICallException):  # doStep before initialization
        f.doStep(0.0, 1e-3)
    f.reset()  # reset leaves the error state
    with pytest.raises(FMICallException):  # exit without enter
        f.exitInitializationMode()
    f.freeInstance()


@pytest.mark.parametrize("fmi", FMI)
def test_null_pointers_return_an_error(nominal, fmi):
    s, log = _open(nominal, fmi)
    try:
        dll = s.fmu.dll
        c = ctypes.c_void_p(s.fmu.component)
        p = f"fmi{fmi}"
        for name, args in [
            (
                "GetReal" if fmi == 2 else "GetFloat64",
                (c, None, ctypes.c_size_t(1), None) + ((ctypes.c_size_t(1),) if fmi == 3 else ()),
            ),
            ("GetFMUstate" if fmi == 2 else "GetFMUState", (c, None)),
            ("SetContinuousStates", (c, None, ctypes.c_size_t(2))),
            (
                "GetDirectionalDerivative",
                (c, None, ctypes.c_size_t(1), None, ctypes.c_size_t(1), None)
                + ((ctypes.c_size_t(1), None, ctypes.c_size_t(1)) if fmi == 3 else (None,)),
            ),
        ]:
            fn = getattr(dll, p + name)
            fn.restype = ctypes.c_int
            n_null = log.text().count("must not be NULL")
            assert fn(*args) == ERROR, name
            if "ContinuousStates" not in name:  # (a CS instance refuses it by state)
                assert log.text().count("must not be NULL") == n_null + 1, name
            s.fmu.reset()
            if fmi == 2:
                s.fmu.setupExperiment(startTime=0.0)
                s.fmu.enterInitializationMode()
            else:
                s.fmu.enterInitializationMode(startTime=0.0)
            s.fmu.exitInitializationMode()
        # a NULL instance
        fn = getattr(dll, p + "Reset")
        fn.restype = ctypes.c_int
        assert fn(None) == ERROR
        assert "must not be NULL" in log.text()
    finally:
        s.fmu.freeInstance()


@pytest.mark.parametrize("fmi", FMI)
def test_non_finite_state_is_an_error_not_a_nan(nominal, fmi):
    # an absurd but admissible parameter set whose motion overflows
    start = {"K_G": 1e-6, "J_1": 1e9, "J_2": 1e9, "omega_start": 1e6, "phi_start": 1e-7}
    log = Log()
    try:
        s = open_slave(build_cached(nominal, fmi), start, logger=log)
    except Exception:
        assert "not finite" in log.text()
        return
    try:
        with pytest.raises(FMICallException):
            for _ in range(1000):
                s.do_step(1e-3)
        # whichever check trips first (a non-finite value, or an encoder count that no longer
        # fits an Int32) it is an error with a message, and the last valid values stay
        assert any(w in log.text() for w in ("non-finite", "not finite", "Int32"))
        assert all(map(math.isfinite, s.get_real(("phi", "omega", "K_D", "i"))))
    finally:
        s.fmu.freeInstance()


@pytest.mark.parametrize("fmi", FMI)
def test_encoder_overflow_is_reported(nominal, fmi):
    log = Log()
    with pytest.raises(FMICallException):
        open_slave(build_cached(nominal, fmi), {"phi_start": 1e8}, logger=log)
    assert "Int32" in log.text()


@pytest.mark.parametrize("fmi", FMI)
def test_log_categories(nominal, fmi):
    # events are logged only when their category is on
    s, log = _open(nominal, fmi, {"u": -10.8})
    try:
        s.do_step(0.01)
        assert not [m for _, cat, m in log if cat == "logEvents"]
        s.fmu.setDebugLogging(True, ["logEvents"])
        for _ in range(60):
            s.do_step(0.01)
        ev = [m for _, cat, m in log if cat == "logEvents"]
        assert ev and "regime" in ev[0]
        with pytest.raises(FMICallException):
            s.fmu.setDebugLogging(True, ["logNoSuchThing"])
        assert "unknown log category" in log.text()
    finally:
        s.close()


@pytest.mark.parametrize("fmi", FMI)
def test_wrong_token_fails_to_instantiate(nominal, fmi, tmp_path):
    from fmpy import extract
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave

    cls = FMU2Slave if fmi == 2 else FMU3Slave
    f = cls(
        guid="{not-the-token}",
        unzipDirectory=extract(str(build_cached(nominal, fmi)), unzipdir=tmp_path),
        modelIdentifier="DualSmartDrive",
        instanceName="x",
    )
    with pytest.raises(Exception, match="Failed to instantiate"):
        f.instantiate()
