"""Directional derivatives (for linearisation) against finite differences of the Python model."""

from __future__ import annotations

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Model
from fmpy.fmi3 import FMU3Model

from dsd_fmu import kinematics as kin
from dsd_fmu.dynamics import current, omega_dot
from dsd_fmu.fmu import build_cached

FMI = [2, 3]
KNOWNS = ["phi", "omega", "u", "M_ext"]
UNKNOWNS = ["der(phi)", "der(omega)", "alpha", "beta", "beta_dot", "g", "i"]


def python_unknowns(p, phi, omega, u, m):
    """The same quantities from dsd_fmu's numpy model (independent of the C code)."""
    a = phi / p.geometry.K_G
    lam = p.geometry.lam
    g = kin.g(a, lam)
    return np.array(
        [
            omega,
            float(omega_dot(phi, omega, u, p, m)),
            a,
            kin.beta(a, lam),
            g * omega / p.geometry.K_G,
            g,
            float(current(omega, u, p)),
        ]
    )


def python_jacobian(p, x):
    J = np.empty((len(UNKNOWNS), 4))
    for j in range(4):
        h = 1e-6 * max(1.0, abs(x[j]))
        xp, xm = np.array(x, float), np.array(x, float)
        xp[j] += h
        xm[j] -= h
        J[:, j] = (python_unknowns(p, *xp) - python_unknowns(p, *xm)) / (2 * h)
    return J


def _model_exchange(fmu_path, fmi, start):
    md = read_model_description(str(fmu_path))
    d = extract(str(fmu_path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    cls = FMU2Model if fmi == 2 else FMU3Model
    m = cls(
        guid=md.guid,
        unzipDirectory=d,
        modelIdentifier=md.modelExchange.modelIdentifier,
        instanceName="me",
    )
    m.instantiate()
    setr = m.setReal if fmi == 2 else m.setFloat64
    if fmi == 2:
        m.setupExperiment(startTime=0.0)
    for k, v in start.items():
        setr([vr[k]], [v])
    if fmi == 2:
        m.enterInitializationMode()
    else:
        m.enterInitializationMode(startTime=0.0)
    m.exitInitializationMode()
    (m.newDiscreteStates if fmi == 2 else m.updateDiscreteStates)()
    m.enterContinuousTimeMode()
    return m, vr


@pytest.mark.parametrize("fmi", FMI)
@pytest.mark.parametrize("phi,omega", [(-100.0, 80.0), (30.0, -40.0), (-200.0, 120.0)])
def test_directional_derivatives_match_finite_differences(nominal, fmi, phi, omega):
    u, m_ext = 7.0, 0.3
    model, vr = _model_exchange(
        build_cached(nominal, fmi),
        fmi,
        {"phi_start": phi, "omega_start": omega, "u": u, "M_ext": m_ext},
    )
    try:
        J_py = python_jacobian(nominal, [phi, omega, u, m_ext])
        unk = [vr[n] for n in UNKNOWNS]
        for j, name in enumerate(KNOWNS):
            seed = [0.0] * 4
            seed[j] = 1.0
            col = np.array(model.getDirectionalDerivative(unk, [vr[n] for n in KNOWNS], seed))
            np.testing.assert_allclose(
                col,
                J_py[:, j],
                rtol=1e-6,
                atol=1e-9 * (1 + np.abs(J_py[:, j]).max()),
                err_msg=f"d/d{name}",
            )
        # linearity in the seed: a combined direction is the sum of the columns
        seed = [0.5, -2.0, 3.0, 1.5]
        comb = np.array(model.getDirectionalDerivative(unk, [vr[n] for n in KNOWNS], seed))
        np.testing.assert_allclose(comb, J_py @ np.array(seed), rtol=1e-6, atol=1e-6)
        # phi = -200 rad lies in regime 2: the FMU uses the regime-2 link parameters there
        geti = model.getInteger if fmi == 2 else model.getInt32
        assert geti([vr["regime"]])[0] == (2 if phi == -200.0 else 1)
    finally:
        model.terminate()
        model.freeInstance()


@pytest.mark.parametrize("fmi", FMI)
def test_directional_derivative_rejects_non_differentiable_variables(nominal, fmi):
    model, vr = _model_exchange(build_cached(nominal, fmi), fmi, {"omega_start": 10.0})
    try:
        with pytest.raises(FMICallException):
            model.getDirectionalDerivative([vr["encoder"]], [vr["u"]], [1.0])
    finally:
        model.freeInstance()
