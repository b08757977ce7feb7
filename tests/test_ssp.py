"""The closed loop as an SSP 1.0 package, run as it is by two tools (FMPy and libcosim),
against ``dsd validate`` (:func:`controllers.validate`, the FMU plant
driven by the Python controller).

Must be shown (issue 7): final error and RMS error within 5% in both tools.  Measured: FMPy
reproduces validate's samples bit for bit, libcosim to 4e-13 rad (its communication points
are integer nanoseconds), the encoder counts and voltages identically.
"""
from __future__ import annotations

import zipfile

import numpy as np
import pytest

from controllers.validation import validate
from controllers.metrics import compute_metrics
from dsd_cli.main import main
from controllers.ssp import build_system, read_system, run_fmpy, run_libcosim

pytest.importorskip("libcosimpy")

REL = 0.05


@pytest.fixture(scope="module")
def packages(tmp_path_factory, nominal):
    d = tmp_path_factory.mktemp("ssp")
    return {r: build_system(nominal, d / f"DualSmartDrive{r}.ssp", regime=r) for r in (1, 2)}


@pytest.fixture(scope="module")
def validation(nominal):
    """What ``dsd validate --regime both --monte-carlo 0 --no-robustness`` computes."""
    v = validate(nominal, regimes=(1, 2), robustness=False, monte_carlo=0)
    return {rr.regime: rr for rr in v.regimes}


def _close(a, b, rel=REL):
    return abs(a - b) <= rel * abs(b)


@pytest.mark.parametrize("regime", [1, 2])
@pytest.mark.parametrize("runner", [run_fmpy, run_libcosim], ids=["fmpy", "libcosim"])
def test_ssp_reproduces_dsd_validate(packages, validation, runner, regime):
    ref = validation[regime].metrics["backstepping"]
    res = validation[regime].results["backstepping"]
    run = runner(packages[regime])
    cl = run.closed_loop()
    m = compute_metrics(cl)
    # the must-be-shown figures: within 5 %
    assert _close(m.final_phi, ref.final_phi)
    assert _close(m.rms_phi, ref.rms_phi)
    assert _close(m.rms_beta_deg, ref.rms_beta_deg)
    assert _close(m.final_beta_deg, ref.final_beta_deg)
    # and in fact the same run: same samples, same counts, same voltages
    assert cl.t.size == res.t.size
    assert np.array_equal(cl.encoder, res.encoder)
    assert np.max(np.abs(cl.u[:-1] - res.u[:-1])) <= 1e-9
    assert np.max(np.abs(cl.phi - res.phi)) <= 1e-9
    # the controller's own estimate, output by the FMU, equals the Python controller's
    n = res.t.size - 1
    assert np.max(np.abs(cl.phi_hat[:n] - res.phi_hat[:n])) <= 1e-9
    # a real move: from the start to the target within a few counts
    assert abs(m.final_counts) < 3 and abs(cl.phi[-1] - cl.phi[0]) > 100


def test_the_two_tools_agree(packages):
    a, b = run_fmpy(packages[1]), run_libcosim(packages[1])
    ca, cb = a.closed_loop(), b.closed_loop()
    assert np.array_equal(ca.encoder, cb.encoder)
    assert np.max(np.abs(ca.phi - cb.phi)) < 1e-9


def test_package_layout_and_schema(packages):
    from fmpy.ssp.ssd import read_ssd
    with zipfile.ZipFile(packages[1]) as zf:
        names = set(zf.namelist())
    assert names == {"SystemStructure.ssd", "resources/DualSmartDrive.fmu",
                     "resources/Controller.fmu", "resources/model.toml"}
    ssd = read_ssd(str(packages[1]), validate=True)     # the SSP 1.0 XML schema
    comps = {c.name: c.source for c in ssd.system.elements}
    assert comps == {"plant": "resources/DualSmartDrive.fmu",
                     "controller": "resources/Controller.fmu"}
    cons = {(c.startElement, c.startConnector, c.endElement, c.endConnector)
            for c in ssd.system.connections}
    assert cons == {("plant", "encoder", "controller", "encoder"),
                    ("controller", "u", "plant", "u")}
    # every input connector is connected (FMPy's runner would wire a loose one to the
    # previous connection's source)
    for c in ssd.system.elements:
        for k in c.connectors:
            if k.kind == "input":
                assert any(x.endElement == c.name and x.endConnector == k.name
                           for x in ssd.system.connections)
    info = read_system(packages[1])
    assert info.step_size == 1e-3 and info.t_start == 2e-3 and info.regime == 1
    assert read_system(packages[2]).regime == 2


@pytest.mark.slow
def test_mismatched_plant_matches_validate_with_plant(tmp_path, nominal):
    """``--plant``: the plant FMU carries other parameters than the controller's model."""
    plant = nominal.with_values({"motor.J_M": nominal.motor.J_M * 1.1,
                                 "link.regime1.M_FR": nominal.regime1.M_FR * 1.5})
    ssp = build_system(nominal, tmp_path / "m.ssp", plant=plant, regime=1)
    v = validate(nominal, plant, regimes=(1,), robustness=False, monte_carlo=0)
    ref = v.regimes[0].results["backstepping"]
    for runner in (run_fmpy, run_libcosim):
        cl = runner(ssp).closed_loop()
        assert np.array_equal(cl.encoder, ref.encoder)
        m, mr = compute_metrics(cl), compute_metrics(ref)
        assert _close(m.rms_phi, mr.rms_phi) and _close(m.final_phi, mr.final_phi)


def test_cli_build_and_run(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["fmu", "build-system", "--quiet", "-o", "DSD.ssp"]) == 0
    assert main(["fmu", "run-system", "DSD.ssp", "--tool", "libcosim", "-o", "run.csv"]) == 0
    err = capsys.readouterr().err
    assert "final error" in err and "libcosim" in err
    import pandas as pd
    df = pd.read_csv(tmp_path / "run.csv")
    assert {"time", "phi", "voltage", "phi_d", "e1"} <= set(df.columns)
    assert len(df) == 1480


def test_cli_bad_input(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["fmu", "build-system", "--plant", "missing.toml", "-o", "x.ssp"]) == 2
    assert "missing.toml" in capsys.readouterr().err
    assert main(["fmu", "build-system", "-o", "x.zip"]) == 2
    assert "must end in .ssp" in capsys.readouterr().err
    (tmp_path / "junk.ssp").write_text("not a zip")
    assert main(["fmu", "run-system", "junk.ssp"]) == 2
    assert "not an SSP package" in capsys.readouterr().err
    monkeypatch.setenv("CC", "false")
    assert main(["fmu", "build-system", "--quiet", "-o", "y.ssp"]) == 2
    assert not (tmp_path / "x.ssp").exists() and not (tmp_path / "y.ssp").exists()


def test_fmpy_as_it_is_without_the_bindings(packages):
    """``simulate_ssp`` with nothing but the package, stop time and step: the same run (the
    bindings written by build_system repeat the FMUs' start values)."""
    from fmpy.ssp.simulation import simulate_ssp
    run = run_fmpy(packages[2])
    res = simulate_ssp(str(packages[2]), stop_time=run.times[-1], step_size=1e-3)
    n = run.times.size
    assert res.size >= n
    assert np.array_equal(res["plant.phi"][:n], run.values["plant.phi"])
    assert np.array_equal(res["controller.u"][:n], run.values["controller.u"])


def test_parameter_bindings_are_applied_by_both_tools(packages, tmp_path):
    """Edit a binding of the package (the plant's start angle): both tools start there."""
    with zipfile.ZipFile(packages[1]) as zf:
        files = {n: zf.read(n) for n in zf.namelist()}
    ssd = files["SystemStructure.ssd"].decode()
    i = ssd.index('<ssv:Parameter name="phi_start"><ssv:Real value="') + 49
    j = ssd.index('"', i)
    phi0 = float(ssd[i:j])
    files["SystemStructure.ssd"] = (ssd[:i] + repr(phi0 + 5.0) + ssd[j:]).encode()
    edited = tmp_path / "edited.ssp"
    with zipfile.ZipFile(edited, "w") as zf:
        for n, b in files.items():
            zf.writestr(n, b)
    for runner in (run_fmpy, run_libcosim):
        run = runner(edited, stop_time=0.004)
        assert run.values["plant.phi"][0] == pytest.approx(phi0 + 5.0, abs=1e-12)
