"""doStep calls per second at 1 ms through FMPy's slave API (FMI 2.0 co-simulation).

Three FMUs, built here into a temporary folder, driven the same way (``fmpy.fmi2.FMU2Slave``):

(a) native  -- the product: ``dsd_fmu.fmu.build_fmu`` (C, RK4 substeps of cs_max_step = 250 us,
               event location);
(b) pythonfmu -- the peer a user would otherwise pick: the same plant exported with PythonFMU
               (``pythonfmu build`` of a generated script).  To be fair to the peer its
               physics uses the project's compiled numba kernel ``dsd_fmu.simulate.substep``
               with the same 250 us substeps; a pure-numpy peer would be slower still;
(c) null    -- an FMU whose functions do nothing (minimal C, built here): FMPy's own call
               overhead.

Two loops are timed: ``doStep`` alone, and a controller's loop (set ``u``, ``doStep``, get six
outputs).  Each figure is the best of ``--repeat`` runs of ``--steps`` steps; CPU time of
this process (``time.process_time``) is used, so other load on the machine disturbs less;
wall-clock rates are printed too.

Run::

    .venv/bin/python benchmarks/bench_fmu_dostep.py [--steps 5000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from dsd_fmu.fmu import build_fmu
from dsd_fmu.fmu.build import find_compiler, fmi_headers_dir, platform_folder
from dsd_fmu.params import nominal

PEER_SCRIPT = '''
"""The Dual Smart Drive plant as a PythonFMU slave (benchmark peer)."""
import math

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real

from dsd_fmu.params import nominal
from dsd_fmu.simulate import substep
from dsd_fmu.dynamics import current


class DualSmartDrivePy(Fmi2Slave):
    author = "dsd_fmu benchmark"
    description = "Dual Smart Drive plant, physics from dsd_fmu"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.p = nominal()
        self.P = self.p.vector()
        self.u = 0.0
        self.M_ext = 0.0
        self.phi = self.p.phi0
        self.omega = 0.0
        self.beta = 0.0
        self.beta_dot = 0.0
        self.i = 0.0
        self.encoder = 0
        self.cs_max_step = 2.5e-4
        self.register_variable(Real("u", causality=Fmi2Causality.input))
        self.register_variable(Real("M_ext", causality=Fmi2Causality.input))
        for name in ("phi", "omega", "beta", "beta_dot", "i"):
            self.register_variable(Real(name, causality=Fmi2Causality.output))
        self.register_variable(Integer("encoder", causality=Fmi2Causality.output,
                                       variability=Fmi2Variability.discrete))

    def do_step(self, current_time, step_size):
        n = max(1, math.ceil(step_size / self.cs_max_step - 1e-12))
        h = step_size / n
        phi, om = self.phi, self.omega
        for _ in range(n):
            phi, om = substep(phi, om, self.u, self.M_ext, self.P, h)
        self.phi, self.omega = phi, om
        lam, K_G = self.p.geometry.lam, self.p.geometry.K_G
        a = phi / K_G
        c = math.cos(a)
        g = (1 + lam * c) / (1 + lam * lam + 2 * lam * c)
        self.beta = math.atan2(math.sin(a), lam + c)
        self.beta_dot = g * om / K_G
        self.i = (self.u - self.p.motor.k_E * om) / self.p.motor.R_M
        self.encoder = int(math.floor(phi * self.p.encoder.counts_per_rev / (2 * math.pi)))
        return True
'''

NULL_C = r"""
#include <stddef.h>
#include "fmi2Functions.h"
static int dummy;
#define OKF(name, ...) fmi2Status name(__VA_ARGS__) { return fmi2OK; }
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Component fmi2Instantiate(fmi2String n, fmi2Type t, fmi2String g, fmi2String r,
                              const fmi2CallbackFunctions *f, fmi2Boolean v, fmi2Boolean l)
{ return &dummy; }
void fmi2FreeInstance(fmi2Component c) {}
OKF(fmi2SetDebugLogging, fmi2Component c, fmi2Boolean l, size_t n, const fmi2String cat[])
OKF(fmi2SetupExperiment, fmi2Component c, fmi2Boolean a, fmi2Real b, fmi2Real d, fmi2Boolean e,
    fmi2Real f)
OKF(fmi2EnterInitializationMode, fmi2Component c)
OKF(fmi2ExitInitializationMode, fmi2Component c)
OKF(fmi2Terminate, fmi2Component c)
OKF(fmi2Reset, fmi2Component c)
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[])
{ for (size_t k = 0; k < n; k++) v[k] = 0.0; return fmi2OK; }
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                          fmi2Integer v[]) { for (size_t k = 0; k < n; k++) v[k] = 0; return fmi2OK; }
OKF(fmi2GetBoolean, fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[])
OKF(fmi2GetString, fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[])
OKF(fmi2SetReal, fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[])
OKF(fmi2SetInteger, fmi2Component c, const fmi2ValueReference vr[], size_t n,
    const fmi2Integer v[])
OKF(fmi2SetBoolean, fmi2Component c, const fmi2ValueReference vr[], size_t n,
    const fmi2Boolean v[])
OKF(fmi2SetString, fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[])
OKF(fmi2GetFMUstate, fmi2Component c, fmi2FMUstate *s)
OKF(fmi2SetFMUstate, fmi2Component c, fmi2FMUstate s)
OKF(fmi2FreeFMUstate, fmi2Component c, fmi2FMUstate *s)
OKF(fmi2SerializedFMUstateSize, fmi2Component c, fmi2FMUstate s, size_t *n)
OKF(fmi2SerializeFMUstate, fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n)
OKF(fmi2DeSerializeFMUstate, fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s)
OKF(fmi2GetDirectionalDerivative, fmi2Component c, const fmi2ValueReference u[], size_t nu,
    const fmi2ValueReference k[], size_t nk, const fmi2Real dk[], fmi2Real du[])
OKF(fmi2EnterEventMode, fmi2Component c)
OKF(fmi2NewDiscreteStates, fmi2Component c, fmi2EventInfo *e)
OKF(fmi2EnterContinuousTimeMode, fmi2Component c)
OKF(fmi2CompletedIntegratorStep, fmi2Component c, fmi2Boolean a, fmi2Boolean *b, fmi2Boolean *d)
OKF(fmi2SetTime, fmi2Component c, fmi2Real t)
OKF(fmi2SetContinuousStates, fmi2Component c, const fmi2Real x[], size_t n)
OKF(fmi2GetDerivatives, fmi2Component c, fmi2Real x[], size_t n)
OKF(fmi2GetEventIndicators, fmi2Component c, fmi2Real x[], size_t n)
OKF(fmi2GetContinuousStates, fmi2Component c, fmi2Real x[], size_t n)
OKF(fmi2GetNominalsOfContinuousStates, fmi2Component c, fmi2Real x[], size_t n)
OKF(fmi2SetRealInputDerivatives, fmi2Component c, const fmi2ValueReference vr[], size_t n,
    const fmi2Integer o[], const fmi2Real v[])
OKF(fmi2GetRealOutputDerivatives, fmi2Component c, const fmi2ValueReference vr[], size_t n,
    const fmi2Integer o[], fmi2Real v[])
OKF(fmi2DoStep, fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean b)
OKF(fmi2CancelStep, fmi2Component c)
OKF(fmi2GetStatus, fmi2Component c, const fmi2StatusKind s, fmi2Status *v)
OKF(fmi2GetRealStatus, fmi2Component c, const fmi2StatusKind s, fmi2Real *v)
OKF(fmi2GetIntegerStatus, fmi2Component c, const fmi2StatusKind s, fmi2Integer *v)
OKF(fmi2GetBooleanStatus, fmi2Component c, const fmi2StatusKind s, fmi2Boolean *v)
OKF(fmi2GetStringStatus, fmi2Component c, const fmi2StatusKind s, fmi2String *v)
"""

NULL_XML = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="Null" guid="{null}">
  <CoSimulation modelIdentifier="Null" canHandleVariableCommunicationStepSize="true"/>
  <ModelVariables>
    <ScalarVariable name="u" valueReference="1" causality="input" variability="continuous"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="M_ext" valueReference="2" causality="input" variability="continuous"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="phi" valueReference="3" causality="output" variability="continuous" initial="calculated"><Real/></ScalarVariable>
    <ScalarVariable name="omega" valueReference="4" causality="output" variability="continuous" initial="calculated"><Real/></ScalarVariable>
    <ScalarVariable name="beta" valueReference="6" causality="output" variability="continuous" initial="calculated"><Real/></ScalarVariable>
    <ScalarVariable name="beta_dot" valueReference="7" causality="output" variability="continuous" initial="calculated"><Real/></ScalarVariable>
    <ScalarVariable name="i" valueReference="11" causality="output" variability="continuous" initial="calculated"><Real/></ScalarVariable>
    <ScalarVariable name="encoder" valueReference="12" causality="output" variability="discrete" initial="calculated"><Integer/></ScalarVariable>
  </ModelVariables>
  <ModelStructure><Outputs><Unknown index="3"/><Unknown index="4"/><Unknown index="5"/><Unknown index="6"/><Unknown index="7"/><Unknown index="8"/></Outputs>
  <InitialUnknowns><Unknown index="3"/><Unknown index="4"/><Unknown index="5"/><Unknown index="6"/><Unknown index="7"/><Unknown index="8"/></InitialUnknowns></ModelStructure>
</fmiModelDescription>
"""

OUTPUTS = ("phi", "omega", "beta", "beta_dot", "i")


def build_null(dst: Path) -> Path:
    root = dst / "null"
    src = root / "sources"
    src.mkdir(parents=True)
    (src / "null.c").write_text(NULL_C)
    for h in ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"):
        shutil.copy2(fmi_headers_dir() / h, src / h)
    folder, suffix = platform_folder(2)
    lib = root / "binaries" / folder / f"Null{suffix}"
    lib.parent.mkdir(parents=True)
    subprocess.run(
        [
            find_compiler(),
            "-shared",
            "-fPIC",
            "-O2",
            "-std=c99",
            f"-I{src}",
            "-o",
            str(lib),
            str(src / "null.c"),
        ],
        check=True,
    )
    (root / "modelDescription.xml").write_text(NULL_XML)
    out = dst / "Null.fmu"
    with zipfile.ZipFile(out, "w") as zf:
        for f in root.rglob("*"):
            if f.is_file():
                zf.write(f, f.relative_to(root).as_posix())
    return out


def build_peer(dst: Path) -> Path:
    script = dst / "DualSmartDrivePy.py"
    script.write_text(PEER_SCRIPT)
    subprocess.run(
        [sys.executable, "-m", "pythonfmu", "build", "-f", str(script), "-d", str(dst)],
        check=True,
        capture_output=True,
    )
    return dst / "DualSmartDrivePy.fmu"


def open_fmu(path: Path, tmp: Path, name: str):
    md = read_model_description(str(path))
    d = extract(str(path), unzipdir=tmp / f"x_{name}")
    f = FMU2Slave(
        guid=md.guid,
        unzipDirectory=d,
        modelIdentifier=md.coSimulation.modelIdentifier,
        instanceName=name,
    )
    f.instantiate()
    f.setupExperiment(startTime=0.0)
    f.enterInitializationMode()
    f.exitInitializationMode()
    vr = {v.name: v.valueReference for v in md.modelVariables}
    return f, vr


def rate(f, vr, steps, repeat, loop, clock):
    u_ref = [vr["u"]]
    out_ref = [vr[n] for n in OUTPUTS]
    enc_ref = [vr["encoder"]]
    best_cpu = best_wall = float("inf")
    t = clock[0]  # the FMU's time carries over from the warm-up
    f.setReal(u_ref, [10.8])
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        if loop == "doStep":
            for _ in range(steps):
                f.doStep(t, 1e-3)
                t += 1e-3
        else:
            for k in range(steps):
                f.setReal(u_ref, [10.8 if (k // 500) % 2 == 0 else -10.8])
                f.doStep(t, 1e-3)
                t += 1e-3
                f.getReal(out_ref)
                f.getInteger(enc_ref)
        best_cpu = min(best_cpu, time.process_time() - c0)
        best_wall = min(best_wall, time.perf_counter() - w0)
    clock[0] = t
    return steps / best_cpu, steps / best_wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_fmu_") as tmp:
        tmp = Path(tmp)
        print("building the three FMUs ...", file=sys.stderr)
        fmus = {
            "native": build_fmu(nominal(), tmp / "DualSmartDrive.fmu", 2),
            "pythonfmu": build_peer(tmp),
            "null": build_null(tmp),
        }
        results = {}
        for loop in ("doStep", "controller loop"):
            for name, path in fmus.items():
                f, vr = open_fmu(path, tmp, f"{name}_{loop[:4]}")
                clock = [0.0]
                rate(f, vr, 200, 1, loop, clock)  # warm-up (numba, caches)
                results[name, loop] = rate(f, vr, args.steps, args.repeat, loop, clock)
                f.terminate()
                f.freeInstance()
        print(
            f"doStep at 1 ms through fmpy.fmi2.FMU2Slave, best of {args.repeat} x "
            f"{args.steps} steps (calls per second, CPU time; wall clock in brackets)"
        )
        for loop in ("doStep", "controller loop"):
            print(
                f"\n{loop}{' (set u, doStep, get 5 reals + encoder)' if loop != 'doStep' else ''}:"
            )
            for name in fmus:
                cpu, wall = results[name, loop]
                print(f"  {name:10s} {cpu:12,.0f} /s   ({wall:,.0f} /s wall)")
            n, p, z = (results[k, loop][0] for k in ("native", "pythonfmu", "null"))
            print(f"  native / pythonfmu = {n / p:6.1f}   (goal >= 3)")
            print(
                f"  null / native      = {z / n:6.2f}   (goal <= 2: within 2x of FMPy's "
                "own call overhead)"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
