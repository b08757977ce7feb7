"""Building the native FMU: validation, contents, the one variable table, CLI, rebuild."""

from __future__ import annotations

import re
import shutil
import zipfile

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.validation import validate_fmu

from dsd_cli.main import main
from dsd_fmu.fmu import build_cached, build_fmu, variables
from dsd_fmu.fmu.build import C_DIR, compile_sources, platform_folder
from dsd_fmu.fmu.drive import run_cosim
from dsd_fmu.fmu.variables import c_header
from dsd_fmu.params import FIELDS

FMI = [2, 3]


@pytest.mark.parametrize("fmi", FMI)
def test_validate_fmu_reports_no_problem(nominal, fmi):
    assert validate_fmu(str(build_cached(nominal, fmi))) == []


@pytest.mark.parametrize("fmi", FMI)
def test_archive_contents(nominal, fmi):
    folder, suffix = platform_folder(fmi)
    names = set(zipfile.ZipFile(build_cached(nominal, fmi)).namelist())
    assert f"binaries/{folder}/DualSmartDrive{suffix}" in names
    assert {
        "modelDescription.xml",
        "documentation/index.html",
        "sources/model.c",
        "sources/instance.c",
        "sources/cosimulation.c",
        f"sources/fmi{fmi}Functions.c",
        "sources/config.h",
        "sources/model.h",
        "sources/drive.h",
        f"sources/fmi{fmi}Functions.h",
    } <= names
    assert ("sources/buildDescription.xml" in names) == (fmi == 3)
    doc = zipfile.ZipFile(build_cached(nominal, fmi)).read("documentation/index.html").decode()
    assert "J_M + J_Gi g^2" in doc and "counts_per_rev" in doc


@pytest.mark.parametrize("fmi", FMI)
def test_xml_and_header_come_from_one_table(nominal, fmi):
    """Every value reference of modelDescription.xml equals the enum of config.h."""
    fmu = build_cached(nominal, fmi)
    md = read_model_description(str(fmu))
    header = zipfile.ZipFile(fmu).read("sources/config.h").decode()
    enum = {m[0]: int(m[1]) for m in re.findall(r"vr_(\w+) = (\d+),", header)}
    xml_vrs = {
        v.name.replace("(", "_").replace(")", ""): v.valueReference for v in md.modelVariables
    }
    if fmi == 2:
        assert enum.pop("time") == 0  # FMI 2.0 lists no independent variable
    assert enum == xml_vrs
    assert header == c_header(variables(nominal), fmi)
    # the required interface names
    names = {v.name for v in md.modelVariables}
    assert {
        "u",
        "M_ext",
        "phi",
        "omega",
        "alpha",
        "beta",
        "beta_dot",
        "g",
        "K_D",
        "regime",
        "i",
        "encoder",
        "K_G",
        "lam",
        "J_M",
        "k_m",
        "k_E",
        "R_M",
        "b_M",
        "J_1",
        "b_1",
        "M_FR_1",
        "J_2",
        "b_2",
        "M_FR_2",
        "counts_per_rev",
        "phi_start",
        "omega_start",
    } <= names


def _code(text):
    """C source without its comments."""
    return re.sub(r"/\*.*?\*/", " ", text, flags=re.S)


def config_macros_unused(sources: dict) -> list:
    """Macros and tables of ``sources['config.h']`` that no other shipped source mentions."""
    config = sources["config.h"]
    names = set(re.findall(r"^#define (\w+)", config, re.M)) - {"DSD_CONFIG_H"}
    names |= set(re.findall(r"^static const [\w ]+? (\w+)\[", config, re.M))
    users = [_code(t) for n, t in sources.items() if n != "config.h"]
    return sorted(n for n in names if not any(re.search(rf"\b{n}\b", t) for t in users))


@pytest.mark.parametrize("fmi", FMI)
def test_every_config_macro_is_used(nominal, fmi):
    with zipfile.ZipFile(build_cached(nominal, fmi)) as zf:
        sources = {
            n[len("sources/") :]: zf.read(n).decode()
            for n in zf.namelist()
            if n.startswith("sources/")
            and n.endswith((".c", ".h"))
            and not re.match(r"sources/fmi\d\w*\.h$", n)
        }  # not the standard's
    assert config_macros_unused(sources) == []


PLUMBING = ("instance.c", "cosimulation.c", "fmi2Functions.c", "fmi3Functions.c", "model.h")


def test_the_plumbing_never_mentions_the_physics():
    """Shared C files name no variable of a model and evaluate no kinematics."""
    for name in PLUMBING:
        code = _code((C_DIR / name).read_text())
        assert not re.search(r"\bvr_(?!time\b)\w+", code), name  # time: every model's
        assert not re.search(r"\b(sin|cos|atan2|tanh)\(", code), name


def test_the_drive_terms_and_the_stepping_are_written_once():
    """drive.h holds the drive's terms for both models; cosimulation.c the integrator."""
    from controllers.fmu import MODEL_C

    models = {
        "plant": _code((C_DIR / "model.c").read_text()),
        "controller": _code(MODEL_C.read_text()),
    }
    drive = _code((C_DIR / "drive.h").read_text())
    for name, code in models.items():
        assert '#include "drive.h"' in code, name
        # no kinematics or drive coefficients of their own
        assert not re.search(r"\b(sin|cos|atan2)\(|K_G\s*\*\s*\w*K_G|lam\s*\*\s*\w*lam", code), name
        # no integrator and no step of their own (cosimulation.c steps every model)
        assert not re.search(r"\b(rk4|doStep|locate)\b", code), name
    assert re.search(r"J\[r\] / \(d->K_G \* d->K_G\)", drive)
    assert "rk4(" in _code((C_DIR / "cosimulation.c").read_text())


@pytest.mark.parametrize("fmi", FMI)
def test_default_experiment_has_no_stop_time(nominal, fmi):
    """The plant has no end of its own, so no stopTime (the paper's 1.183 s belonged to one
    move); a host uses its default: FMPy simulates 1 s, both interfaces."""
    fmu = build_cached(nominal, fmi)
    de = read_model_description(str(fmu)).defaultExperiment
    assert de.stopTime is None and float(de.startTime) == 0.0
    assert float(de.stepSize) == 1.0 / nominal.experiment.sample_rate
    for kind in ("CoSimulation", "ModelExchange"):
        res = simulate_fmu(str(fmu), fmi_type=kind, output=["phi", "omega"])
        assert res["time"][-1] == pytest.approx(1.0)
        assert np.all(res["omega"] == 0.0)  # no voltage: the drive stays at rest


def test_parameter_rows_follow_the_parameter_table(nominal):
    """Units, bounds and start values of parameters are derived from params.FIELDS."""
    fields = {f.path: f for f in FIELDS}
    for v in variables(nominal):
        if v.source in fields and fields[v.source].rule in ("pos", "nonneg", "gt1", "nonzero"):
            f = fields[v.source]
            assert f.description in v.description
            if f.rule in ("pos", "gt1"):
                assert v.min > (1 if f.rule == "gt1" else 0)
            if v.name not in ("K_D_fixed",):
                assert v.start == pytest.approx(float(nominal.get(v.source)))
    start = {v.name: v.start for v in variables(nominal)}
    assert start["counts_per_rev"] == 8000 and start["phi_start"] == nominal.phi0


def test_parameters_of_the_file_are_start_values(nominal, tmp_path):
    p = nominal.with_values({"motor.R_M": 3.0, "encoder.ppr": 500})
    md = read_model_description(str(build_fmu(p, tmp_path / "p.fmu")))
    start = {v.name: v.start for v in md.modelVariables}
    assert float(start["R_M"]) == 3.0 and int(start["counts_per_rev"]) == 2000


def test_cli_build_and_info(nominal, tmp_path, capsys):
    out = tmp_path / "D3.fmu"
    assert main(["fmu", "build", "--fmi", "3", "--quiet", "-o", str(out)]) == 0
    assert validate_fmu(str(out)) == []
    assert main(["fmu", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "FMI 3.0" in text and re.search(r"^encoder\s+12\s+output", text, re.M)


def test_cli_missing_compiler_is_a_clear_error(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # no cc, no gcc
    monkeypatch.delenv("CC", raising=False)
    out = tmp_path / "x.fmu"
    assert main(["fmu", "build", "-o", str(out)]) == 2
    assert "no C compiler found" in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_cli_bad_params_file(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[geometry]\nK_G = -1\n")
    assert main(["fmu", "build", "--params", str(bad), "-o", str(tmp_path / "y.fmu")]) == 2
    assert "geometry" in capsys.readouterr().err
    assert not (tmp_path / "y.fmu").exists()


def test_cli_info_of_a_non_fmu(tmp_path, capsys):
    f = tmp_path / "a.fmu"
    f.write_text("not a zip")
    assert main(["fmu", "info", str(f)]) == 2
    assert "not an FMU" in capsys.readouterr().err


@pytest.mark.parametrize("fmi", FMI)
def test_rebuild_from_the_shipped_sources(nominal, fmi, tmp_path):
    """sources/ is self-contained: compiling it alone gives a binary that runs identically."""
    fmu = build_cached(nominal, fmi)
    root = tmp_path / "fmu"
    zipfile.ZipFile(fmu).extractall(root)
    folder, suffix = platform_folder(fmi)
    lib = root / "binaries" / folder / f"DualSmartDrive{suffix}"
    lib.unlink()
    compile_sources(root / "sources", lib, fmi)
    rebuilt = tmp_path / "rebuilt.fmu"
    with zipfile.ZipFile(rebuilt, "w") as zf:
        for f in root.rglob("*"):
            if f.is_file():
                zf.write(f, f.relative_to(root).as_posix())
    t = np.arange(0, 0.05, 1e-3)
    u = np.full(t.size, 10.8)
    a, b = run_cosim(fmu, t, u), run_cosim(rebuilt, t, u)
    assert np.array_equal(a.phi, b.phi) and a.phi[-1] > a.phi[0]


def test_fixed_ratio_drive_builds(nominal, tmp_path):
    d = nominal.to_dict()
    del d["geometry"]["lam"]
    d["geometry"]["K_D"] = 2.0
    d["experiment"]["phi0"] = 0.0
    del d["link"]["regime2"]
    from dsd_fmu.params import DriveParams

    p = DriveParams.from_dict(d)
    fmu = build_fmu(p, tmp_path / "fixed.fmu")
    assert validate_fmu(str(fmu)) == []
    start = {v.name: v.start for v in read_model_description(str(fmu)).modelVariables}
    assert float(start["K_D_fixed"]) == 2.0


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake not installed")
@pytest.mark.parametrize("fmi", FMI)
def test_fmpy_rebuilds_the_binary_from_the_description(nominal, fmi, tmp_path):
    """An independent tool (FMPy's CMake build, which reads SourceFiles in 2.0 and
    buildDescription.xml in 3.0) rebuilds a working binary from the FMU alone."""
    from fmpy.build import build_platform_binary

    fmu = build_cached(nominal, fmi)
    root = tmp_path / "fmu"
    zipfile.ZipFile(fmu).extractall(root)
    shutil.rmtree(root / "binaries")
    (tmp_path / "build").mkdir()
    build_platform_binary(root, build_dir=tmp_path / "build")
    rebuilt = tmp_path / "rebuilt.fmu"
    with zipfile.ZipFile(rebuilt, "w") as zf:
        for f in root.rglob("*"):
            if f.is_file():
                zf.write(f, f.relative_to(root).as_posix())
    t = np.arange(0, 0.2, 1e-3)
    u = np.where(t < 0.1, 10.8, -10.8)
    a, b = run_cosim(fmu, t, u), run_cosim(rebuilt, t, u)
    assert np.max(np.abs(a.phi - b.phi)) < 1e-9 and a.phi[-1] - a.phi[0] > 1.0
