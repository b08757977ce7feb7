"""The FMU in a second, independent importer: libcosim (Open Simulation Platform, FMI Library
loader, C++ master) gives the same results as FMPy's slave API."""

from __future__ import annotations

import numpy as np
import pytest

libcosim = pytest.importorskip("libcosimpy")
from libcosimpy.CosimExecution import CosimExecution  # noqa: E402
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level  # noqa: E402
from libcosimpy.CosimManipulator import CosimManipulator  # noqa: E402
from libcosimpy.CosimObserver import CosimObserver  # noqa: E402
from libcosimpy.CosimSlave import CosimLocalSlave  # noqa: E402

from dsd_fmu.fmu import build_cached  # noqa: E402
from dsd_fmu.fmu.drive import run_cosim  # noqa: E402
from dsd_fmu.simulate import simulate, step_profile  # noqa: E402


def _libcosim_run(fmu, n, k_switch, u0, m_ext=0.0, n_instances=1):
    log_output_level(CosimLogLevel.ERROR)
    ex = CosimExecution.from_step_size(1_000_000)  # 1 ms in ns
    idx = [
        ex.add_local_slave(CosimLocalSlave(fmu_path=str(fmu), instance_name=f"dsd{j}"))
        for j in range(n_instances)
    ]
    refs = {v.name.decode(): v.reference for v in ex.slave_variables(idx[0])}
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    man = CosimManipulator.create_override()
    ex.add_manipulator(man)
    for j, i in enumerate(idx):
        ex.real_initial_value(i, refs["u"], u0 * (1 - 0.1 * j))
        ex.real_initial_value(i, refs["M_ext"], m_ext)
    phi = np.empty((n_instances, n))
    enc = np.empty((n_instances, n), dtype=np.int64)
    for k in range(n):
        if k == k_switch:
            for j, i in enumerate(idx):
                man.slave_real_values(i, [refs["u"]], [-u0 * (1 - 0.1 * j)])
        assert ex.step()
        for j, i in enumerate(idx):
            phi[j, k] = obs.last_real_values(i, [refs["phi"]])[0]
            enc[j, k] = obs.last_integer_values(i, [refs["encoder"]])[0]
    return phi, enc


def test_libcosim_matches_fmpy_and_the_reference(nominal):
    fmu = build_cached(nominal, 2)
    n, k_switch = 1183, 1165
    phi, enc = _libcosim_run(fmu, n, k_switch, 10.8)
    t = np.arange(n + 1) * 1e-3
    u = np.where(np.arange(n + 1) < k_switch, 10.8, -10.8)
    r = run_cosim(fmu, t, u)
    # libcosim computes its times from integer nanoseconds, FMPy here from floats: the
    # substeps differ in the last bits only
    assert np.max(np.abs(phi[0] - r.phi[1:])) < 1e-10
    assert np.array_equal(enc[0], r.encoder[1:])
    ref = simulate(nominal, t, step_profile([(0.0, 10.8), (1.165, -10.8)]), method="reference")
    assert np.max(np.abs(phi[0] - ref.phi[1:])) < 1e-6
    assert phi[0, -1] - nominal.phi0 > 280


def test_libcosim_several_instances_are_independent(nominal):
    fmu = build_cached(nominal, 2)
    phi, _ = _libcosim_run(fmu, 300, 200, 10.8, m_ext=0.3, n_instances=3)
    t = np.arange(301) * 1e-3
    for j in range(3):
        u0 = 10.8 * (1 - 0.1 * j)
        u = np.where(np.arange(301) < 200, u0, -u0)
        r = run_cosim(fmu, t, u, np.full(301, 0.3))
        assert np.max(np.abs(phi[j] - r.phi[1:])) < 1e-10
    assert np.min(np.abs(np.diff(phi[:, -1]))) > 1.0  # the instances really differ
