"""The closed loop as an SSP 1.0 package, run as it is by two tools (FMPy and libcosim),
against ``dsd validate`` (:func:`controllers.validate`, the FMU plant
driven by the Python controller).

Must be shown (issue 7): final error and RMS error within 5% in both tools.  Measured: FMPy
reproduces validate's samples bit for bit, libcosim to 4e-13 rad (its communication points
are integer nanoseconds), the encoder counts and voltages identically.

Issue 15: what the tools that are not installable here rely on.  OMSimulator 3 (its PyPI
package downloads its binaries from its own server when it builds) reads the system's master
algorithm from its vendor annotation and steps to the package's stop time with a last step of
a few ulps; the FMI Compliance Checker steps with stopTime / 500.  Tested: the SSD against the
SSP 1.0 schemas, the annotations as those tools parse them, those masters' steps on the closed
loop (FMPy's slave classes), and the FMI 3.0 package against the 2.0 one.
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
def package3(tmp_path_factory, nominal):
    """The regime-1 package with FMI 3.0 FMUs."""
    return build_system(
        nominal, tmp_path_factory.mktemp("ssp3") / "DSD3.ssp", regime=1, fmi_version=3
    )


@pytest.fixture(scope="module")
def validation(nominal):
    """What ``dsd validate --regime both --monte-carlo 0 --no-robustness`` computes."""
    v = validate(nominal, regimes=(1, 2), robustness=False, monte_carlo=0)
    return {rr.regime: rr for rr in v.regimes}


def _close(a, b, rel=REL):
    return abs(a - b) <= rel * abs(b)


@pytest.mark.slow  # the validation it reproduces: both regimes through the FMU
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
    assert names == {
        "SystemStructure.ssd",
        "resources/DualSmartDrive.fmu",
        "resources/Controller.fmu",
        "resources/model.toml",
    }
    ssd = read_ssd(str(packages[1]), validate=True)  # the SSP 1.0 XML schema
    comps = {c.name: c.source for c in ssd.system.elements}
    assert comps == {
        "plant": "resources/DualSmartDrive.fmu",
        "controller": "resources/Controller.fmu",
    }
    cons = {
        (c.startElement, c.startConnector, c.endElement, c.endConnector)
        for c in ssd.system.connections
    }
    assert cons == {
        ("plant", "encoder", "controller", "encoder"),
        ("controller", "u", "plant", "u"),
    }
    # every input connector is connected (FMPy's runner would wire a loose one to the
    # previous connection's source)
    for c in ssd.system.elements:
        for k in c.connectors:
            if k.kind == "input":
                assert any(
                    x.endElement == c.name and x.endConnector == k.name
                    for x in ssd.system.connections
                )
    info = read_system(packages[1])
    assert info.step_size == 1e-3 and info.t_start == 2e-3 and info.regime == 1
    assert read_system(packages[2]).regime == 2


@pytest.mark.slow
def test_mismatched_plant_matches_validate_with_plant(tmp_path, nominal):
    """``--plant``: the plant FMU carries other parameters than the controller's model."""
    plant = nominal.with_values(
        {"motor.J_M": nominal.motor.J_M * 1.1, "link.regime1.M_FR": nominal.regime1.M_FR * 1.5}
    )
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


# ---- issue 15: every importer ----

SSD_NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
}


def _ssd_bytes(ssp):
    with zipfile.ZipFile(ssp) as zf:
        return zf.read("SystemStructure.ssd")


@pytest.mark.parametrize("which", ["fmi2", "fmi3"])
def test_ssd_is_valid_against_the_ssp_1_0_schemas(packages, package3, which):
    """The SSD against SystemStructureDescription.xsd of SSP 1.0 (shipped by FMPy, importing
    SystemStructureCommon and SystemStructureParameterValues), with lxml directly: no error."""
    import os
    import fmpy.ssp
    from lxml import etree

    schema_dir = os.path.join(os.path.dirname(fmpy.ssp.__file__), "schema")
    schema = etree.XMLSchema(file=os.path.join(schema_dir, "SystemStructureDescription.xsd"))
    doc = etree.fromstring(_ssd_bytes(packages[1] if which == "fmi2" else package3))
    assert schema.validate(doc), [str(e) for e in schema.error_log]
    assert doc.get("version") == "1.0"


def test_omsimulator_annotation_is_present_and_well_formed(packages):
    """OMSimulator 3 takes the system's type and master from the *first* ``ssc:Annotation``
    of the system's ``ssd:Annotations`` (pugixml: literal qualified names), of type
    ``org.openmodelica``: ``oms:Annotations/oms:SimulationInformation/oms:FixedStepMaster``
    with a known master name and the step; its schema types the numbers ``xs:decimal``."""
    import re
    import xml.etree.ElementTree as ET
    from controllers.ssp import OMS_NS

    text = _ssd_bytes(packages[1]).decode()
    assert f'xmlns:oms="{OMS_NS}"' in text  # the prefix is part of the format
    root = ET.fromstring(text)
    system = root.find("ssd:System", SSD_NS)
    annotations = system.findall("ssd:Annotations", SSD_NS)
    assert len(annotations) == 1 and list(system)[-1] is annotations[0]  # last, as the xsd
    first = annotations[0].find("ssc:Annotation", SSD_NS)
    assert first.get("type") == "org.openmodelica"
    oms = {"oms": OMS_NS}
    info = first.findall("oms:Annotations/oms:SimulationInformation", oms)
    assert len(first) == 1 and len(info) == 1
    master = info[0].find("oms:FixedStepMaster", oms)
    assert master is not None and master.get("description") == "oms-ma"
    decimal = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)$")
    for a in ("stepSize", "absoluteTolerance", "relativeTolerance"):
        assert decimal.match(master.get(a)), (a, master.get(a))
    assert float(master.get("stepSize")) == read_system(packages[1]).step_size
    # written with the prefixes OMSimulator matches literally
    for tag in (
        '<ssc:Annotation type="org.openmodelica">',
        "<oms:Annotations>",
        "<oms:SimulationInformation>",
        "<oms:FixedStepMaster ",
    ):
        assert text.count(tag) == 1, tag


def test_default_experiment_where_each_tool_reads_it(packages):
    """Start and stop in ``ssd:DefaultExperiment`` (OMSimulator's scripting import and
    libcosim read them), the step in the OSP annotation there (libcosim: ``osp:Algorithm``
    without attributes) and in OMSimulator's system annotation; the controller FMU's own
    default experiment (FMPy's ``simulate_fmu``, the Compliance Checker) agrees."""
    import xml.etree.ElementTree as ET
    from fmpy import read_model_description
    from controllers.ssp import OSP_NS, OMS_NS

    ssp = packages[1]
    root = ET.fromstring(_ssd_bytes(ssp))
    de = root.find("ssd:DefaultExperiment", SSD_NS)
    info = read_system(ssp)
    assert float(de.get("startTime")) == 0.0 and float(de.get("stopTime")) == info.stop_time
    osp = de.find("ssd:Annotations/ssc:Annotation[@type='com.opensimulationplatform']", SSD_NS)
    alg = osp.find(f"{{{OSP_NS}}}Algorithm")
    assert alg.attrib == {}
    assert float(alg.find(f"{{{OSP_NS}}}FixedStepAlgorithm").get("baseStepSize")) == 1e-3
    oms = root.find(
        f"ssd:System/ssd:Annotations/ssc:Annotation/{{{OMS_NS}}}Annotations/"
        f"{{{OMS_NS}}}SimulationInformation/{{{OMS_NS}}}FixedStepMaster",
        SSD_NS,
    )
    assert float(oms.get("stepSize")) == 1e-3
    with zipfile.ZipFile(ssp) as zf:
        zf.extract("resources/Controller.fmu", str(ssp.parent / "x"))
    md = read_model_description(str(ssp.parent / "x" / "resources" / "Controller.fmu"))
    assert float(md.defaultExperiment.stopTime) == info.stop_time
    assert float(md.defaultExperiment.stepSize) == 1e-3


def test_omsimulator_master_to_the_stop_time_with_a_last_step_of_ulps(packages):
    """OMSimulator's oms-ma stepping (``min(time + h, stop)``, time by addition) ends with a
    step of 5.24e-14 s, which the controller accepts; before it, the run is FMPy's."""
    from controllers.ssp import simulate_slaves

    info = read_system(packages[1])
    res = simulate_slaves(packages[1], info.stop_time, info.step_size, clip=True)
    last = info.stop_time - res["time"][-1]
    assert 0 < last < 1e-12  # the step of a few ulps
    ref = run_fmpy(packages[1])
    n = ref.times.size
    assert np.array_equal(res["controller.u"][:n], ref.values["controller.u"])
    assert np.array_equal(res["plant.encoder"][:n], ref.values["plant.encoder"])
    # the last step changes no sample
    assert res["controller.u"][-1] == res["controller.u"][-2]
    assert res["controller.phi_hat"][-1] == res["controller.phi_hat"][-2]


def test_checker_step_stop_time_over_500_in_closed_loop(packages, nominal):
    """The closed loop with the Compliance Checker's default step, stopTime / 500 (2.962 ms,
    2-3 samples per step): it runs to the end, and the controller's voltages are those of
    Python's controller fed, at each sample, the reading held since the step's start."""
    from test_controller_fmu import held_voltages
    from controllers.planner import default_move
    from controllers.ssp import simulate_slaves

    info = read_system(packages[1])
    H = info.stop_time / 500
    res = simulate_slaves(packages[1], info.stop_time - 0.5 * H, H)
    assert res["time"].size == 500
    # the controller's input over step i is the plant's encoder after step i - 1
    readings = np.concatenate([[0], res["plant.encoder"][:-1]])
    want = held_voltages(
        nominal, default_move(nominal, 1), res["time"] + H, readings, t_start=info.t_start
    )
    assert np.max(np.abs(res["controller.u"] - want)) <= 1e-9
    assert np.isfinite(res["plant.phi"]).all()
    # and FMPy's runner as it is, with its defaults (1 s, steps of 10 ms: 10 samples each)
    from fmpy.ssp.simulation import simulate_ssp

    out = simulate_ssp(str(packages[1]))
    assert np.isfinite(out["plant.phi"]).all() and out["time"].size == 100


def test_fmi3_package_runs_in_fmpy_equal_to_fmi2(packages, package3):
    """Plant 3.0 + controller 3.0, FMPy's FMU3Slave in simulate_ssp's loop: the 2.0 run
    (simulate_ssp itself) bit for bit.  The loop on the 2.0 package equals simulate_ssp too."""
    a, b, c = run_fmpy(packages[1]), run_fmpy(package3), run_fmpy(packages[1], slaves=True)
    assert read_system(package3).fmi_versions == {"plant": "3.0", "controller": "3.0"}
    assert b.tool == "FMPy slaves" and a.tool == "FMPy"
    assert np.array_equal(a.times, b.times) and set(a.values) == set(b.values)
    for k in a.values:
        assert np.array_equal(a.values[k], b.values[k]), k
        assert np.array_equal(a.values[k], c.values[k]), k
    m = compute_metrics(b.closed_loop())
    assert abs(m.final_counts) < 3


def test_libcosim_refuses_fmi3_clearly(package3):
    from dsd_fmu.errors import UserError

    with pytest.raises(UserError, match="FMI 2.0 FMUs only"):
        run_libcosim(package3)


@pytest.mark.slow  # a fixed-ratio drive's validation and its package in two tools
def test_fixed_ratio_drive_package_matches_validate(tmp_path, nominal):
    """A fixed-ratio drive (no crank, regime 1 only): the package plans the move ``dsd
    validate`` plans (``default_move``), and both tools reproduce validate's counts."""
    d = nominal.to_dict()
    d["geometry"] = {"K_G": 25.0, "K_D": 1.0}
    d["link"].pop("regime2")
    d["experiment"]["phi0"] = 0.0
    servo = type(nominal).from_dict(d)
    ssp = build_system(servo, tmp_path / "servo.ssp", regime=1)
    ref = validate(servo, regimes=(1,), robustness=False, monte_carlo=0).regimes[0]
    ref = ref.results["backstepping"]
    for runner in (run_fmpy, run_libcosim):
        cl = runner(ssp).closed_loop()
        n = min(len(cl.encoder), len(ref.encoder))
        assert np.array_equal(cl.encoder[:n], ref.encoder[:n]), runner.__name__
        assert abs(compute_metrics(cl).final_counts) < 1.0
