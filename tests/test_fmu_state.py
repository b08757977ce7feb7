"""FMU state: get/set and serialize/deserialize reproduce the continuation bit for bit;
several instances at once; reset."""

from __future__ import annotations

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException

from dsd_fmu.fmu import build_cached
from dsd_fmu.fmu.drive import REAL_OUTPUTS, open_slave

FMI = [2, 3]
OUT = list(REAL_OUTPUTS)


def _run(s, n, u_of_k, k0=0, h=1e-3):
    rows = []
    for k in range(k0, k0 + n):
        s.set_real(("u", "M_ext"), (u_of_k(k), 0.1))
        s.do_step(h)
        rows.append(list(s.get_real(OUT)) + list(s.get_int(("regime", "encoder"))))
    return np.array(rows)


def _u(k):
    return 10.8 if k < 1165 else -10.8


@pytest.mark.parametrize("fmi", FMI)
def test_get_set_state_round_trip_is_bit_for_bit(nominal, fmi):
    s = open_slave(build_cached(nominal, fmi))
    try:
        _run(s, 1100, _u)
        state = s.fmu.getFMUState() if fmi == 3 else s.fmu.getFMUstate()
        t_saved = s.time
        a = _run(s, 83, _u, k0=1100)  # through the switch and the stop at the end
        (s.fmu.setFMUState if fmi == 3 else s.fmu.setFMUstate)(state)
        s.time = t_saved
        b = _run(s, 83, _u, k0=1100)
        assert np.array_equal(a, b)
        assert a[-1, 0] != a[0, 0]
        (s.fmu.freeFMUState if fmi == 3 else s.fmu.freeFMUstate)(state)
    finally:
        s.close()


@pytest.mark.parametrize("fmi", FMI)
def test_serialized_state_restores_in_another_instance(nominal, fmi):
    fmu = build_cached(nominal, fmi)
    s1, s2 = open_slave(fmu, instance_name="a"), open_slave(fmu, instance_name="b")
    try:
        _run(s1, 600, _u)
        get = s1.fmu.getFMUState if fmi == 3 else s1.fmu.getFMUstate
        ser = s1.fmu.serializeFMUState if fmi == 3 else s1.fmu.serializeFMUstate
        state = get()
        blob = ser(state)
        a = _run(s1, 200, _u, k0=600)
        des = s2.fmu.deserializeFMUState if fmi == 3 else s2.fmu.deSerializeFMUstate
        setst = s2.fmu.setFMUState if fmi == 3 else s2.fmu.setFMUstate
        setst(des(blob))
        s2.time = 0.6
        b = _run(s2, 200, _u, k0=600)
        assert np.array_equal(a, b)
    finally:
        s1.close()
        s2.close()


@pytest.mark.parametrize("fmi", FMI)
def test_corrupt_serialized_state_is_rejected(nominal, fmi):
    s = open_slave(build_cached(nominal, fmi))
    try:
        get = s.fmu.getFMUState if fmi == 3 else s.fmu.getFMUstate
        ser = s.fmu.serializeFMUState if fmi == 3 else s.fmu.serializeFMUstate
        blob = bytearray(ser(get()))
        des = s.fmu.deserializeFMUState if fmi == 3 else s.fmu.deSerializeFMUstate
        blob[0] ^= 0xFF
        with pytest.raises(FMICallException):
            des(bytes(blob))
    finally:
        s.close()


@pytest.mark.parametrize("fmi", FMI)
def test_several_instances_at_once(nominal, fmi):
    fmu = build_cached(nominal, fmi)
    slaves = [open_slave(fmu, {"R_M": 2.0 + j}, instance_name=f"i{j}") for j in range(3)]
    try:
        for _ in range(200):
            for s in slaves:  # interleaved
                s.set_real(("u",), (10.8,))
                s.do_step(1e-3)
        phis = [s.get_real(("phi",))[0] for s in slaves]
        alone = open_slave(fmu, {"R_M": 3.0}, instance_name="alone")
        for _ in range(200):
            alone.set_real(("u",), (10.8,))
            alone.do_step(1e-3)
        assert alone.get_real(("phi",))[0] == phis[1]
        alone.close()
        assert phis[0] > phis[1] > phis[2]  # higher resistance, slower
    finally:
        for s in slaves:
            s.close()


@pytest.mark.parametrize("fmi", FMI)
def test_reset_gives_a_fresh_run(nominal, fmi):
    s = open_slave(build_cached(nominal, fmi))
    try:
        a = _run(s, 100, _u)
        s.fmu.reset()
        if fmi == 2:
            s.fmu.setupExperiment(startTime=0.0)
            s.fmu.enterInitializationMode()
        else:
            s.fmu.enterInitializationMode(startTime=0.0)
        s.fmu.exitInitializationMode()
        s.time = 0.0
        b = _run(s, 100, _u)
        assert np.array_equal(a, b)
    finally:
        s.close()
