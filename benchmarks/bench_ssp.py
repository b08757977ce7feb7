"""Wall time of the closed loop as an SSP package (FMPy, libcosim; FMI 3.0 in FMPy's slave
loop) against ``dsd validate``'s in-process loop (Python controller + plant FMU), and of one
controller sample (C FMU against the Python controller).

Run: ``.venv/bin/python benchmarks/bench_ssp.py [--repeat N]``.  Prints figures and ratios.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def best(f, repeat):
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    from controllers.backstepping import Backstepping
    from controllers.closed_loop import FmuPlant, PythonPlant, run_closed_loop
    from controllers.planner import plan
    from dsd_fmu.fmu import build_fmu
    from controllers.fmu import build_controller
    from dsd_fmu.fmu.drive import open_slave
    from controllers.ssp import build_system, run_fmpy, run_libcosim
    from dsd_fmu.params import nominal

    p = nominal()
    tmp = Path(tempfile.mkdtemp(prefix="bench_ssp_"))
    t0 = time.perf_counter()
    build_controller(p, tmp / "C.fmu", 1)
    t_bc = time.perf_counter() - t0
    t0 = time.perf_counter()
    ssp = build_system(p, tmp / "DSD.ssp", regime=1)
    t_bs = time.perf_counter() - t0
    ssp3 = build_system(p, tmp / "DSD3.ssp", regime=1, fmi_version=3)
    build_fmu(p, tmp / "P.fmu")
    traj = plan(p, 1)
    n = int(round((traj.t_final + 0.3) * p.experiment.sample_rate)) + 1

    def validate_loop():
        pl = FmuPlant(tmp / "P.fmu", p)
        try:
            run_closed_loop(Backstepping(p, traj), pl, traj, p)
        finally:
            pl.close()

    validate_loop()  # numba compilation out of the timing
    t_val = best(validate_loop, args.repeat)
    t_fmpy = best(lambda: run_fmpy(ssp), args.repeat)
    t_cosim = best(lambda: run_libcosim(ssp), args.repeat)
    t_slaves = best(lambda: run_fmpy(ssp, slaves=True), args.repeat)
    t_fmi3 = best(lambda: run_fmpy(ssp3), args.repeat)
    print(
        f"build-controller (plan + compile): {t_bc:.2f} s; build-system (both FMUs): {t_bs:.2f} s"
    )
    print(f"closed loop, regime 1, {n} samples at 1 kHz (best of {args.repeat}):")
    print(f"  dsd validate loop (Python controller + plant FMU): {t_val * 1e3:8.1f} ms")
    print(
        f"  SSP in FMPy (simulate_ssp)                        : {t_fmpy * 1e3:8.1f} ms "
        f"({t_fmpy / t_val:.2f} x validate)"
    )
    print(
        f"  SSP in libcosim (from_ssp_file, observer reads)   : {t_cosim * 1e3:8.1f} ms "
        f"({t_cosim / t_val:.2f} x validate)"
    )
    print(
        f"  SSP, FMI 2.0, FMPy slaves (simulate_slaves)       : {t_slaves * 1e3:8.1f} ms "
        f"({t_slaves / t_val:.2f} x validate)"
    )
    print(
        f"  SSP, FMI 3.0, FMPy slaves (simulate_slaves)       : {t_fmi3 * 1e3:8.1f} ms "
        f"({t_fmi3 / t_val:.2f} x validate)"
    )

    # one controller sample: C FMU doStep (through FMPy's ctypes) against Backstepping.step
    r = run_closed_loop(Backstepping(p, traj), PythonPlant(p), traj, p)
    enc = r.encoder

    def c_samples():
        s = open_slave(tmp / "C.fmu")
        f, c = s.fmu, s.fmu.component
        from fmpy.fmi2 import fmi2Integer, fmi2ValueReference

        vr = (fmi2ValueReference * 1)(s.vr["encoder"])
        val = (fmi2Integer * 1)()
        for j in range(enc.size + 1):
            val[0] = int(enc[max(j - 2, 0)])
            f.fmi2SetInteger(c, vr, 1, val)
            f.fmi2DoStep(c, j * 1e-3, 1e-3, 1)
        s.close()

    def py_samples():
        ctl = Backstepping(p, traj)
        for k in range(enc.size):
            ctl.step(k * 1e-3, int(enc[k]))

    t_c = best(c_samples, args.repeat) / (enc.size + 1)
    t_py = best(py_samples, args.repeat) / enc.size
    print(
        f"one controller sample: C FMU doStep {t_c * 1e6:.2f} us (incl. ctypes set/step), "
        f"Python Backstepping.step {t_py * 1e6:.2f} us ({t_py / t_c:.1f} x the FMU)"
    )


if __name__ == "__main__":
    main()
