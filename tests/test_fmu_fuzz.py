"""Fuzz test: random FMI call sequences with random parameter and input values.

The calls run in a child process (this file run as a script) that talks to the shared library
directly through ctypes, so NULL pointers, wrong states, non-finite numbers, corrupt FMU
states and random value references all reach the C code.  A crash kills the child only and
fails the test with its signal.  The child also checks the FMU's promises: a call that returns
OK never hands out a NaN or an infinity.

Run by hand (e.g. under a memory checker)::

    python tests/test_fmu_fuzz.py FMU_FILE N_SEQUENCES SEED
"""

from __future__ import annotations

import ctypes as C
import math
import random
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import pytest

OK, WARNING, DISCARD, ERROR, FATAL = range(5)
N_VR = 40  # a few value references more than the model has


# --------------------------------------------------------------------------------------------
# the child: random sequences
# --------------------------------------------------------------------------------------------
def _values(rng, n):
    pool = [
        0.0,
        -0.0,
        1.0,
        -1.0,
        10.8,
        -10.8,
        1e-300,
        1e300,
        -1e300,
        math.nan,
        math.inf,
        -math.inf,
        5e-5,
        2.0,
        66.0,
        1.6922,
        -145.4,
        1e9,
        8000.0,
    ]
    out = []
    for _ in range(n):
        r = rng.random()
        out.append(
            rng.choice(pool)
            if r < 0.4
            else rng.uniform(-20, 20)
            if r < 0.8
            else math.copysign(10 ** rng.uniform(-12, 12), rng.random() - 0.5)
        )
    return out


class Fuzzer:
    def __init__(self, lib_path: str, fmi: int, token: str, rng: random.Random):
        self.lib = C.CDLL(lib_path)
        self.fmi, self.token, self.rng = fmi, token.encode(), rng
        self.p = f"fmi{fmi}"
        self.instances = []  # (handle, is_me)
        self.states = []  # (instance handle, state pointer)
        self.calls = 0
        self.status_counts = [0] * 6
        if fmi == 2:
            from fmpy.fmi2 import defaultCallbacks, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE

            self.cb = fmi2CallbackFunctions()
            self.cb.logger = fmi2CallbackLoggerTYPE(lambda *a: None)
            self.cb.allocateMemory = defaultCallbacks.allocateMemory
            self.cb.freeMemory = defaultCallbacks.freeMemory
        else:
            from fmpy.fmi3 import fmi3LogMessageCallback

            self.cb = fmi3LogMessageCallback(lambda *a: None)

    def f(self, name, restype=C.c_int):
        fn = getattr(self.lib, self.p + name)
        fn.restype = restype
        return fn

    def check(self, status, what):
        self.calls += 1
        if not (0 <= status <= 5):
            raise SystemExit(f"{what} returned the invalid status {status}")
        self.status_counts[status] += 1
        return status

    def finite(self, arr, n, what):
        for k in range(n):
            if not math.isfinite(arr[k]):
                raise SystemExit(f"{what} returned OK with a non-finite value {arr[k]}")

    # -- operations ------------------------------------------------------------------------
    def instantiate(self):
        if len(self.instances) >= 3:
            return
        rng = self.rng
        me = rng.random() < 0.5
        token = self.token if rng.random() < 0.9 else b"{bad}"
        name = rng.choice([b"a", b"instance", b""]) if rng.random() < 0.95 else None
        if self.fmi == 2:
            fn = self.f("Instantiate", C.c_void_p)
            h = fn(
                name,
                C.c_int(0 if me else 1),
                token,
                b"file:///tmp",
                C.byref(self.cb) if rng.random() < 0.97 else None,
                0,
                C.c_int(rng.random() < 0.5),
            )
        elif me:
            fn = self.f("InstantiateModelExchange", C.c_void_p)
            h = fn(name, token, b"/tmp/", 0, C.c_bool(rng.random() < 0.5), None, self.cb)
        else:
            fn = self.f("InstantiateCoSimulation", C.c_void_p)
            h = fn(
                name,
                token,
                b"/tmp/",
                0,
                C.c_bool(rng.random() < 0.5),
                C.c_bool(rng.random() < 0.05),
                0,
                None,
                C.c_size_t(0),
                None,
                self.cb,
                None,
            )
        self.calls += 1
        if h:
            self.instances.append((h, me))

    def pick(self):
        if not self.instances:
            self.instantiate()
        if not self.instances:
            return None, None
        return self.rng.choice(self.instances)

    def free(self, h):
        for s in [s for s in self.states if s[0] == h]:
            self.free_state(s)
        self.f("FreeInstance", None)(C.c_void_p(h))
        self.instances = [i for i in self.instances if i[0] != h]
        self.calls += 1

    def free_state(self, s):
        h, ptr = s
        name = "FreeFMUstate" if self.fmi == 2 else "FreeFMUState"
        self.check(self.f(name)(C.c_void_p(h), C.byref(ptr)), name)
        self.states.remove(s)

    def step(self):
        rng = self.rng
        h, me = self.pick()
        if h is None:
            return
        c = C.c_void_p(h)
        op = rng.randrange(24)
        d = C.c_double
        if op == 0:
            self.instantiate()
        elif op == 1 and rng.random() < 0.3:
            self.free(h)
        elif op == 2:
            t = rng.choice([0.0, 1.0, math.nan, -5.0])
            if self.fmi == 2:
                self.check(self.f("SetupExperiment")(c, 0, d(0), d(t), 0, d(0)), "setup")
                self.check(self.f("EnterInitializationMode")(c), "enterInit")
            else:
                self.check(
                    self.f("EnterInitializationMode")(
                        c, C.c_bool(0), d(0), d(t), C.c_bool(0), d(0)
                    ),
                    "enterInit",
                )
        elif op == 3:
            self.check(self.f("ExitInitializationMode")(c), "exitInit")
            if me and rng.random() < 0.8:
                self.event_update(c)
                self.check(self.f("EnterContinuousTimeMode")(c), "enterCT")
        elif op in (4, 5, 6):
            n = rng.randrange(0, 4)
            vrs = (C.c_uint * max(n, 1))(*[rng.randrange(N_VR) for _ in range(n)])
            vals = (d * max(n, 1))(*_values(rng, n))
            if rng.random() < 0.3:  # a valid parameter or input, with a fair value
                vrs[0], vals[0] = rng.choice(
                    [
                        (1, rng.uniform(-12, 12)),
                        (2, rng.uniform(-1, 1)),
                        (20, 10 ** rng.uniform(-7, -3)),
                        (23, rng.uniform(0.5, 5)),
                        (27, rng.uniform(0, 2)),
                        (32, rng.uniform(-300, 300)),
                        (33, rng.uniform(-500, 500)),
                    ]
                )
                n = max(n, 1)
            args = (
                c,
                vrs if rng.random() < 0.97 else None,
                C.c_size_t(n),
                vals if rng.random() < 0.97 else None,
            )
            name = "SetReal" if self.fmi == 2 else "SetFloat64"
            self.check(self.f(name)(*(args + ((C.c_size_t(n),) if self.fmi == 3 else ()))), name)
        elif op in (7, 8):
            n = rng.randrange(0, 5)
            vrs = (C.c_uint * max(n, 1))(*[rng.randrange(N_VR) for _ in range(n)])
            vals = (d * max(n, 1))()
            name = "GetReal" if self.fmi == 2 else "GetFloat64"
            extra = (C.c_size_t(n),) if self.fmi == 3 else ()
            st = self.check(self.f(name)(c, vrs, C.c_size_t(n), vals, *extra), name)
            if st == OK:
                self.finite(vals, n, name)
        elif op == 9:
            n = rng.randrange(0, 3)
            vrs = (C.c_uint * max(n, 1))(
                *[rng.choice([10, 12, 31, rng.randrange(N_VR)]) for _ in range(n)]
            )
            vals = (C.c_int * max(n, 1))(
                *[rng.choice([0, 1, -1, 8000, 2**31 - 1]) for _ in range(n)]
            )
            extra = (C.c_size_t(n),) if self.fmi == 3 else ()
            get = rng.random() < 0.5
            name = ("Get" if get else "Set") + ("Integer" if self.fmi == 2 else "Int32")
            self.check(self.f(name)(c, vrs, C.c_size_t(n), vals, *extra), name)
        elif op in (10, 11, 12):
            t = C.c_double()
            if self.fmi == 2:
                self.f("GetRealStatus")(c, 2, C.byref(t))
            hstep = rng.choice([1e-3, 1e-4, 0.01, 0.05, 0.0, -1e-3, math.nan, 2e-3])
            tcur = t.value if rng.random() < 0.9 else rng.uniform(-1, 1)
            if self.fmi == 2:
                self.check(self.f("DoStep")(c, d(tcur), d(hstep), 1), "doStep")
            else:
                b1, b2, b3, last = C.c_bool(), C.c_bool(), C.c_bool(), C.c_double()
                ptrs = [C.byref(b1), C.byref(b2), C.byref(b3), C.byref(last)]
                if rng.random() < 0.05:
                    ptrs[rng.randrange(4)] = None
                # FMI 3.0: the host keeps the time; use lastSuccessfulTime of the last call
                tcur = getattr(self, "_t3", {}).get(h, 0.0) if rng.random() < 0.9 else tcur
                st = self.check(
                    self.f("DoStep")(c, d(tcur), d(hstep), C.c_bool(1), *ptrs), "doStep"
                )
                if st == OK:
                    self.__dict__.setdefault("_t3", {})[h] = last.value
        elif op == 13:
            ptr = C.c_void_p()
            name = "GetFMUstate" if self.fmi == 2 else "GetFMUState"
            if self.check(self.f(name)(c, C.byref(ptr)), name) == OK and ptr.value:
                self.states.append((h, ptr))
        elif op == 14:
            mine = [s for s in self.states if s[0] == h]
            if mine:
                s = rng.choice(mine)
                name = "SetFMUstate" if self.fmi == 2 else "SetFMUState"
                self.check(self.f(name)(c, s[1]), name)
                if rng.random() < 0.5:
                    self.free_state(s)
        elif op == 15:
            mine = [s for s in self.states if s[0] == h]
            if mine:
                s = rng.choice(mine)
                size = C.c_size_t()
                sz = "SerializedFMUstateSize" if self.fmi == 2 else "SerializedFMUStateSize"
                if self.check(self.f(sz)(c, s[1], C.byref(size)), sz) == OK:
                    n = size.value
                    buf = (C.c_char * max(n, 1))()
                    ser = "SerializeFMUstate" if self.fmi == 2 else "SerializeFMUState"
                    small = rng.random() < 0.1
                    if (
                        self.check(
                            self.f(ser)(c, s[1], buf, C.c_size_t(n - 8 if small else n)), ser
                        )
                        == OK
                    ):
                        raw = bytearray(buf.raw[:n])
                        for _ in range(rng.choice([0, 0, 1, 5])):
                            raw[rng.randrange(n)] = rng.randrange(256)
                        if rng.random() < 0.1:
                            raw = raw[: rng.randrange(n)]
                        des = "DeSerializeFMUstate" if self.fmi == 2 else "DeserializeFMUState"
                        ptr = C.c_void_p()
                        data = (C.c_char * max(len(raw), 1)).from_buffer_copy(bytes(raw) or b"\0")
                        if (
                            self.check(
                                self.f(des)(c, data, C.c_size_t(len(raw)), C.byref(ptr)), des
                            )
                            == OK
                            and ptr.value
                        ):
                            self.states.append((h, ptr))
        elif op == 16:
            self.check(self.f("Reset")(c), "reset")
        elif op == 17:
            self.check(self.f("Terminate")(c), "terminate")
        elif op == 18:
            self.check(self.f("EnterEventMode")(c), "enterEventMode")
            self.event_update(c)
            self.check(self.f("EnterContinuousTimeMode")(c), "enterCT")
        elif op == 19:
            x = (
                (d * 2)(*_values(rng, 2))
                if rng.random() < 0.5
                else (d * 2)(rng.uniform(-300, 300), rng.uniform(-300, 300))
            )
            nx = rng.choice([2, 2, 2, 1, 3])
            self.check(self.f("SetTime")(c, d(rng.choice([0.1, 1.0, math.nan]))), "setTime")
            self.check(
                self.f("SetContinuousStates")(
                    c, x if rng.random() < 0.97 else None, C.c_size_t(nx)
                ),
                "setX",
            )
        elif op == 20:
            dx = (d * 3)()
            nx = rng.choice([2, 2, 2, 3, 0])
            name = "GetDerivatives" if self.fmi == 2 else "GetContinuousStateDerivatives"
            if self.check(self.f(name)(c, dx, C.c_size_t(nx)), name) == OK:
                self.finite(dx, 2, name)
            z = (d * 3)()
            if self.check(self.f("GetEventIndicators")(c, z, C.c_size_t(nx)), "z") == OK:
                self.finite(z, 2, "getEventIndicators")
            e, term = (C.c_int(), C.c_int()) if self.fmi == 2 else (C.c_bool(), C.c_bool())
            self.check(self.f("CompletedIntegratorStep")(c, 1, C.byref(e), C.byref(term)), "cis")
        elif op == 21:
            nu, nk = rng.randrange(0, 4), rng.randrange(0, 5)
            unk = (C.c_uint * max(nu, 1))(
                *[rng.choice([3, 4, 13, 14, 6, 9, 12, rng.randrange(N_VR)]) for _ in range(nu)]
            )
            kn = (C.c_uint * max(nk, 1))(
                *[rng.choice([1, 2, 3, 4, rng.randrange(N_VR)]) for _ in range(nk)]
            )
            seed = (d * max(nk, 1))(*_values(rng, nk))
            sens = (d * max(nu, 1))()
            args = [c, unk, C.c_size_t(nu), kn, C.c_size_t(nk), seed]
            if self.fmi == 3:
                args += [C.c_size_t(nk), sens, C.c_size_t(nu)]
            else:
                args += [sens]
            if self.check(self.f("GetDirectionalDerivative")(*args), "dd") == OK:
                self.finite(sens, nu, "getDirectionalDerivative")
        elif op == 22:
            cats = [b"logEvents", b"logAll", b"logStatusError", b"nonsense", None]
            n = rng.randrange(0, 3)
            arr = (C.c_char_p * max(n, 1))(*[rng.choice(cats) for _ in range(n)])
            self.check(
                self.f("SetDebugLogging")(
                    c,
                    C.c_int(rng.random() < 0.5) if self.fmi == 2 else C.c_bool(rng.random() < 0.5),
                    C.c_size_t(n),
                    arr,
                ),
                "setDebugLogging",
            )
        elif op == 23:
            # a run of valid steps after valid initialization, with a fair random drive
            self.check(self.f("Reset")(c), "reset")
            op2 = self.rng.random()
            if not me:
                self.fair_run(c, op2)

    def event_update(self, c):
        if self.fmi == 2:
            from fmpy.fmi2 import fmi2EventInfo

            info = fmi2EventInfo()
            self.check(self.f("NewDiscreteStates")(c, C.byref(info)), "newDiscreteStates")
        else:
            b = [C.c_bool() for _ in range(5)]
            t = C.c_double()
            self.check(
                self.f("UpdateDiscreteStates")(c, *[C.byref(x) for x in b], C.byref(t)),
                "updateDiscreteStates",
            )

    def fair_run(self, c, r):
        d = C.c_double
        rng = self.rng
        vrs = (C.c_uint * 4)(32, 33, 23, 27)
        vals = (d * 4)(
            rng.uniform(-300, 300), rng.uniform(-300, 300), rng.uniform(0.5, 5), rng.uniform(0, 2)
        )
        name = "SetReal" if self.fmi == 2 else "SetFloat64"
        extra = (C.c_size_t(4),) if self.fmi == 3 else ()
        self.check(self.f(name)(c, vrs, C.c_size_t(4), vals, *extra), name)
        if self.fmi == 2:
            self.check(self.f("SetupExperiment")(c, 0, d(0), d(0), 0, d(0)), "setup")
            self.check(self.f("EnterInitializationMode")(c), "enterInit")
        else:
            self.check(
                self.f("EnterInitializationMode")(c, C.c_bool(0), d(0), d(0), C.c_bool(0), d(0)),
                "enterInit",
            )
        self.check(self.f("ExitInitializationMode")(c), "exitInit")
        t = 0.0
        out = (d * 2)()
        ovr = (C.c_uint * 2)(3, 4)
        get = "GetReal" if self.fmi == 2 else "GetFloat64"
        for _ in range(rng.randrange(1, 30)):
            u = (d * 2)(rng.uniform(-12, 12), rng.uniform(-1, 1))
            self.check(
                self.f(name)(
                    c,
                    (C.c_uint * 2)(1, 2),
                    C.c_size_t(2),
                    u,
                    *((C.c_size_t(2),) if self.fmi == 3 else ()),
                ),
                name,
            )
            h = rng.choice([1e-4, 1e-3, 3.7e-3, 1e-2])
            if self.fmi == 2:
                st = self.check(self.f("DoStep")(c, d(t), d(h), 1), "doStep")
            else:
                b1, b2, b3, last = C.c_bool(), C.c_bool(), C.c_bool(), C.c_double()
                st = self.check(
                    self.f("DoStep")(
                        c,
                        d(t),
                        d(h),
                        C.c_bool(1),
                        C.byref(b1),
                        C.byref(b2),
                        C.byref(b3),
                        C.byref(last),
                    ),
                    "doStep",
                )
            if st != OK:
                break
            t += h
            if (
                self.check(
                    self.f(get)(
                        c, ovr, C.c_size_t(2), out, *((C.c_size_t(2),) if self.fmi == 3 else ())
                    ),
                    get,
                )
                == OK
            ):
                self.finite(out, 2, get)

    def close(self):
        for h, _ in list(self.instances):
            self.free(h)


def child(fmu_file: str, n_sequences: int, seed: int) -> None:
    from fmpy import read_model_description

    md = read_model_description(fmu_file)
    fmi = 2 if md.fmiVersion == "2.0" else 3
    tmp = tempfile.mkdtemp(prefix="dsd_fuzz_")
    zipfile.ZipFile(fmu_file).extractall(tmp)
    lib = next(Path(tmp, "binaries").rglob("DualSmartDrive.*"))
    rng = random.Random(seed)
    total = 0
    counts = [0] * 6
    for _ in range(n_sequences):
        fz = Fuzzer(str(lib), fmi, md.guid, rng)
        for _ in range(rng.randrange(5, 40)):
            fz.step()
        fz.close()
        total += fz.calls
        counts = [a + b for a, b in zip(counts, fz.status_counts)]
    print(
        f"fmi{fmi}: {n_sequences} sequences, {total} calls, status counts "
        f"OK/Warning/Discard/Error/Fatal/Pending = {counts}"
    )


# --------------------------------------------------------------------------------------------
# the tests: run the child, a crash is a failure
# --------------------------------------------------------------------------------------------
def _run_child(fmu, n, seed, timeout=120):
    res = subprocess.run(
        [sys.executable, __file__, str(fmu), str(n), str(seed)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert res.returncode == 0, (
        f"fuzz child failed with code {res.returncode} "
        f"(negative = signal)\n{res.stdout}\n{res.stderr[-3000:]}"
    )
    return res.stdout


@pytest.mark.parametrize("fmi", [2, 3])
def test_fuzz_random_call_sequences(nominal, fmi):
    from dsd_fmu.fmu import build_cached

    out = _run_child(build_cached(nominal, fmi), 3000, seed=fmi)
    calls = int(out.split(" calls")[0].split()[-1])
    assert calls > 100000, out
    ok, err = (int(x) for x in out.split("= [")[1].split(",")[0:4:3])
    assert ok > 1000 and err > 1000, out  # both paths really exercised


@pytest.mark.slow
@pytest.mark.parametrize("fmi", [2, 3])
def test_fuzz_many_sequences(nominal, fmi):
    from dsd_fmu.fmu import build_cached

    _run_child(build_cached(nominal, fmi), 30000, seed=100 + fmi, timeout=900)


if __name__ == "__main__":
    child(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
