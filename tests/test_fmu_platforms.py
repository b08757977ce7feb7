"""FMUs for every platform (issue 21): the platform table, cross-built binaries (imports,
exports), the C test master run where each binary runs (the host, wine, qemu-aarch64), and
binaries rebuilt from ``sources/`` alone (by hand and by FMPy's CMake build).

Tools a test needs (cross compilers, wine, qemu, cmake) are installed by ``.ci/run``: a test
skips when one is missing only outside CI; with ``CI`` set it fails.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from dsd_cli.main import main
from dsd_fmu.errors import BuildError, UserError
from dsd_fmu.fmu import build_cached, build_fmu
from dsd_fmu.fmu.build import fmi_headers_dir
from dsd_fmu.fmu.drive import run_cosim
from dsd_fmu.fmu.platforms import PLATFORMS, buildable, by_name, compiler_for, host, resolve
from dsd_fmu.simulate import paper_bang_bang

MASTER_C = Path(__file__).with_name("cmaster") / "master.c"
LIBM_C = MASTER_C.with_name("libm.c")
#: Every platform Debian has a compiler for, per FMI version (the FMUs' binaries in CI).
TARGETS = {v: [p for p in PLATFORMS if p.package and (v == 3 or p.fmi2)] for v in (2, 3)}
#: DLLs every Windows has (the DLL may import these and nothing else).
SYSTEM_DLLS = {"kernel32.dll", "msvcrt.dll", "ucrtbase.dll", "user32.dll", "advapi32.dll"}
TOL = 1e-12  # rad: each platform's trajectory against the host's

# one xdist worker builds the cross binaries once (session fixtures are per worker)
pytestmark = pytest.mark.xdist_group("fmu_platforms")


def need(tool: str) -> str:
    """The path of ``tool``; a missing tool skips the test, or fails it in CI."""
    path = shutil.which(tool)
    if path:
        return path
    if os.environ.get("CI"):
        pytest.fail(f"{tool} is missing in CI (.ci/run installs it)")
    pytest.skip(f"{tool} not installed")


def need_platform(p) -> None:
    """Skip (fail in CI) unless this machine can build and run programs of ``p``."""
    if host().name != "x86_64-linux":
        pytest.skip("the runners (wine, qemu-aarch64) are set up for an x86_64 Linux host")
    if p != host():
        need(f"{p.triplet}-gcc")
    if p.runner:
        need(p.runner[0])
    for root in p.runner[p.runner.index("-L") + 1 :] if "-L" in p.runner else ():
        if not Path(root).is_dir():  # qemu's root of the target's C library
            if os.environ.get("CI"):
                pytest.fail(f"{root} is missing in CI ({p.runner_package})")
            pytest.skip(f"{root} missing: install {p.runner_package}")


# ---- the table (fast) ----


def test_folder_names_follow_the_standards():
    assert {p.fmi2 for p in PLATFORMS if p.fmi2} == {"linux64", "win64", "darwin64"}
    assert {p.folder(3) for p in TARGETS[3]} == {"x86_64-linux", "x86_64-windows", "aarch64-linux"}
    assert {p.folder(2) for p in TARGETS[2]} == {"linux64", "win64"}
    assert by_name("win64") is by_name("x86_64-windows")
    assert by_name("x86_64-windows").suffix == ".dll" and by_name("linux64").suffix == ".so"
    assert {p.package for p in TARGETS[3]} >= {"gcc-mingw-w64-x86-64", "gcc-aarch64-linux-gnu"}


def test_ci_installs_every_platform_s_packages():
    """.ci/run installs what the table names: the cross compilers and the runners."""
    ci = (Path(__file__).resolve().parents[1] / ".ci" / "run").read_text()
    installed: set = set()
    for line in re.findall(r"^want \S+ (.+)$", ci, re.M):
        installed |= set(line.split())
    for p in TARGETS[3]:
        wanted = {*p.runner_package.split(), *([p.package] if p != host() else [])}
        assert wanted <= installed, (p.name, wanted - installed)
    assert "cmake" in installed


def test_a_platform_fmi2_cannot_name_is_an_error():
    with pytest.raises(UserError, match="--fmi 3"):
        resolve(["aarch64-linux"], 2)
    with pytest.raises(UserError, match="unknown platform 'win32'.*linux64, win64"):
        resolve(["win32"], 2)


def test_a_missing_cross_compiler_names_the_debian_package(tmp_path, monkeypatch, nominal):
    """Only this machine's compiler on PATH: a cross platform fails before anything is
    written, naming the Debian package; ``all`` is then this machine's platform alone."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "cc").symlink_to(compiler_for(host()))
    monkeypatch.setenv("PATH", str(bin_dir))
    monkeypatch.delenv("CC", raising=False)
    for p in TARGETS[3]:
        if p != host():
            with pytest.raises(BuildError, match=f"apt-get install {p.package}"):
                build_fmu(nominal, tmp_path / "x.fmu", 3, platforms=[host().name, p.name])
    assert not (tmp_path / "x.fmu").exists()
    assert resolve("all", 3) == [host()]
    other = next(p for p in TARGETS[2] if p != host())
    out = tmp_path / "y.fmu"
    assert main(["fmu", "build", "--platform", other.fmi2, "-o", str(out), "--quiet"]) == 2
    assert not out.exists()


def test_cli_unknown_platform(tmp_path, capsys):
    out = tmp_path / "c.fmu"
    assert main(["fmu", "build-controller", "--platform", "win-arm", "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "unknown platform 'win-arm'" in err and "x86_64-windows" in err
    assert not out.exists()


# ---- the C master ----


def build_master(p, out_dir: Path) -> Path:
    """The test master compiled for platform ``p`` (it finds binaries/<p's folder>/)."""
    exe = out_dir / f"master-{p.name}{'.exe' if p.is_windows else ''}"
    if exe.exists():
        return exe
    defs = [f'-DFOLDER3="{p.fmi3}"', f'-DSUFFIX="{p.suffix}"']
    if p.fmi2:
        defs.append(f'-DFOLDER2="{p.fmi2}"')
    libs = ["-static"] if p.is_windows else ["-ldl"]
    cmd = [compiler_for(p), "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror"]
    cmd += ["-Wno-unused-parameter", f"-I{fmi_headers_dir()}", *defs, "-o", str(exe)]
    subprocess.run([*cmd, str(MASTER_C), *libs], check=True, capture_output=True, text=True)
    return exe


def fmu_args(prefix: str, root: Path, md) -> list[str]:
    ident = (md.coSimulation or md.modelExchange).modelIdentifier
    token = md.guid if md.fmiVersion == "2.0" else md.instantiationToken
    return [f"{prefix}={root.name}", f"{prefix}_id={ident}", f"{prefix}_token={token}"]


def run_master(exe, p, cwd: Path, plant: Path, *, controller=None, stop, dt=1e-3, profile=None):
    """Run the master for ``p`` in ``cwd`` on the extracted FMUs ``plant`` (and
    ``controller``); returns the rows ``time phi omega u encoder``."""
    md = read_model_description(str(plant))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmi = md.fmiVersion[0]
    args = [f"fmi={fmi}", *fmu_args("plant", plant, md), f"stop={stop!r}", f"dt={dt!r}"]
    args += [f"{n}={vr[n]}" for n in ("u", "phi", "omega", "encoder")]
    if profile is not None:
        args.append("profile=" + ",".join(f"{t!r}:{u!r}" for t, u in profile))
    if controller is not None:
        cmd = read_model_description(str(controller))
        cvr = {v.name: v.valueReference for v in cmd.modelVariables}
        args += fmu_args("controller", controller, cmd)
        args += [f"c_encoder={cvr['encoder']}", f"c_u={cvr['u']}"]
    exe_arg = exe.name if p.is_windows else str(exe)  # wine: a path relative to cwd
    assert exe.parent == cwd or not p.is_windows
    res = subprocess.run(
        [*p.runner, exe_arg, *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )
    if res.returncode != 0:
        raise RuntimeError(f"master for {p.name} failed ({res.returncode}): {res.stderr}")
    return np.loadtxt(res.stdout.splitlines(), ndmin=2)


def extract(fmu: Path, dst: Path) -> Path:
    shutil.rmtree(dst, ignore_errors=True)
    zipfile.ZipFile(fmu).extractall(dst)
    return dst


PAPER = [(0.0, 10.8), (1.165, -10.8)]  # eq. (23), regime 1 (dsd_fmu.simulate.paper_bang_bang)


def test_the_paper_profile_is_the_simulators():
    u, t_end = paper_bang_bang(1)
    assert list(zip(u.breakpoints, u(u.breakpoints))) == PAPER and t_end == 1.183


def test_host_master_links_libc_only_and_runs_the_paper_move(nominal, tmp_path):
    """The host master (libc and libdl, no libm) loads the FMU and gives FMPy's trajectory
    (the paper's move, its first 0.3 s)."""
    p = host()
    exe = build_master(p, tmp_path)
    if p.suffix == ".so":
        dyn = subprocess.run(["readelf", "-d", str(exe)], capture_output=True, text=True).stdout
        needed = set(re.findall(r"\(NEEDED\)\s+Shared library: \[(.+?)\]", dyn))
        assert needed and needed <= {"libc.so.6", "libdl.so.2"}, needed
    fmu = build_cached(nominal, 2)
    root = extract(fmu, tmp_path / "plant")
    rows = run_master(exe, p, tmp_path, root, stop=0.3, profile=PAPER)
    t = np.concatenate([[0.0], rows[:, 0]])
    ref = run_cosim(fmu, t, np.where(t < 1.165, 10.8, -10.8))
    assert rows.shape == (300, 5)
    assert np.max(np.abs(rows[:, 1] - ref.phi[1:])) < TOL
    assert np.array_equal(rows[:, 4], ref.encoder[1:]) and ref.phi[-1] - ref.phi[0] > 1.0


# ---- every FMU with every binary (slow: cross builds once per session) ----


@pytest.fixture(scope="session")
def systems(tmp_path_factory, nominal):
    """The SSP package (plant and controller FMU) of FMI 2.0 and 3.0 with every binary this
    machine can build, extracted: ``{fmi: {"ssp": path, "plant": dir, "controller": dir}}``."""
    from controllers.ssp import build_system

    base = tmp_path_factory.mktemp("platforms")
    out = {}
    for v in (2, 3):
        ssp = build_system(nominal, base / f"system{v}.ssp", fmi_version=v, platforms="all")
        d = base / f"fmi{v}"
        zipfile.ZipFile(ssp).extractall(d / "ssp")
        out[v] = {"ssp": ssp, "dir": d}
        for name, fmu in (("plant", "DualSmartDrive.fmu"), ("controller", "Controller.fmu")):
            out[v][f"{name}.fmu"] = d / "ssp" / "resources" / fmu
            out[v][name] = extract(out[v][f"{name}.fmu"], d / name)
    return out


@pytest.fixture(scope="session")
def wine_prefix(tmp_path_factory):
    """A fresh wine prefix for the session (its first start takes a while), quiet."""
    prefix = tmp_path_factory.mktemp("wine")
    old = {k: os.environ.get(k) for k in ("WINEPREFIX", "WINEDEBUG")}
    os.environ.update(WINEPREFIX=str(prefix), WINEDEBUG="-all")
    yield prefix
    if shutil.which("wineserver"):
        subprocess.run(["wineserver", "-k"], capture_output=True, timeout=60)
    for k, v in old.items():
        os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)


def binaries(root: Path) -> dict:
    return {f.parent.name: f for f in (root / "binaries").glob("*/*") if f.is_file()}


@pytest.mark.slow
@pytest.mark.parametrize("v", [2, 3])
def test_every_fmu_carries_every_buildable_platform_and_validates(systems, v):
    for p in TARGETS[v]:
        if p != host():
            need(f"{p.triplet}-gcc")
    want = {p.folder(v) for p in buildable(v)}
    assert want == {p.folder(v) for p in TARGETS[v]}
    for name in ("plant", "controller"):
        assert set(binaries(systems[v][name])) == want, name
        assert validate_fmu(str(systems[v][f"{name}.fmu"])) == [], name


def _objdump(p) -> str:
    return need(f"{p.triplet}-objdump")


@pytest.mark.slow
@pytest.mark.parametrize("v", [2, 3])
def test_the_dll_imports_system_dlls_only(systems, v):
    """Static libgcc and winpthread: no MinGW runtime DLL is needed next to the FMU."""
    p = by_name("x86_64-windows")
    need_platform(p)
    for name in ("plant", "controller"):
        dll = binaries(systems[v][name])[p.folder(v)]
        text = subprocess.run([_objdump(p), "-p", str(dll)], capture_output=True, text=True)
        dlls = {d.lower() for d in re.findall(r"DLL Name: (\S+)", text.stdout)}
        assert dlls and dlls <= SYSTEM_DLLS, (name, dlls)


def _standard_names(v: int) -> set[str]:
    """Every function the FMI standard's header declares (fmpy ships the headers)."""
    text = (fmi_headers_dir() / f"fmi{v}Functions.h").read_text()
    return set(re.findall(rf"FMI{v}_Export\s+fmi{v}\w+TYPE\s+(fmi{v}\w+)\s*;", text))


def exports(p, lib: Path) -> set[str]:
    if p.is_windows:
        text = subprocess.run([_objdump(p), "-p", str(lib)], capture_output=True, text=True)
        table = text.stdout.split("[Ordinal/Name Pointer] Table", 1)[1]
        return set(re.findall(r"^\s+\[\s*\d+\]\s+(\w+)\s*$", table, re.M))
    text = subprocess.run(["readelf", "--dyn-syms", "-W", str(lib)], capture_output=True)
    rows = [r.split() for r in text.stdout.decode().splitlines()]
    return {r[7] for r in rows if len(r) >= 8 and r[4] in ("GLOBAL", "WEAK") and r[6] != "UND"}


@pytest.mark.slow
@pytest.mark.parametrize("v", [2, 3])
def test_every_binary_exports_the_fmi_functions_only(systems, v):
    std = _standard_names(v)
    assert f"fmi{v}DoStep" in std and len(std) > 40
    for name in ("plant", "controller"):
        for folder, lib in binaries(systems[v][name]).items():
            p = by_name(folder)
            got = exports(p, lib)
            assert got == std, (name, folder, sorted(got ^ std))


_HOST_RUNS: dict = {}


def _host_run(systems, v, kind):
    """The host master's rows (once per session)."""
    if (v, kind) not in _HOST_RUNS:
        _HOST_RUNS[v, kind] = _run(systems, v, kind, host())
    return _HOST_RUNS[v, kind]


def _run(systems, v, kind, p):
    d = systems[v]["dir"]
    exe = build_master(p, d)
    if kind == "open":
        return run_master(exe, p, d, systems[v]["plant"], stop=1.183, profile=PAPER)
    from controllers.ssp import read_system

    stop = read_system(systems[v]["ssp"]).stop_time
    return run_master(
        exe, p, d, systems[v]["plant"], controller=systems[v]["controller"], stop=stop
    )


@pytest.mark.slow
@pytest.mark.parametrize("v", [2, 3])
def test_host_master_closed_loop_equals_fmpy(systems, v):
    """The master's closed loop is the SSP runners' loop: FMPy's slaves give the same bits."""
    from controllers.ssp import read_system, simulate_slaves

    info = read_system(systems[v]["ssp"])
    ref = simulate_slaves(systems[v]["ssp"], info.stop_time, info.step_size)
    rows = _host_run(systems, v, "closed")
    assert rows.shape[0] == ref["time"].size
    assert np.array_equal(rows[:, 1], ref["plant.phi"])
    # the master prints the voltage applied in the step, FMPy's row the one for the next
    assert np.array_equal(rows[1:, 3], ref["plant.u"][:-1]) and np.ptp(rows[:, 3]) > 10


CROSS = [(v, p.name) for v in (2, 3) for p in TARGETS[v] if p.runner]


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["open", "closed"])
@pytest.mark.parametrize(("v", "name"), CROSS)
def test_each_platform_runs_the_host_trajectory(systems, wine_prefix, v, name, kind):
    """The paper's move (open loop) and the closed loop, run by the master built for the
    platform (under wine / qemu-aarch64) on that platform's binaries: the host's rows."""
    p = by_name(name)
    need_platform(p)
    got, want = _run(systems, v, kind, p), _host_run(systems, v, kind)
    assert got.shape == want.shape
    dphi = float(np.max(np.abs(got[:, 1] - want[:, 1])))
    print(f"FMI {v} {name} {kind}: max |phi - phi_host| = {dphi:.3g} rad")
    assert dphi <= TOL and np.array_equal(got[:, 4], want[:, 4])
    assert np.max(np.abs(got[:, 3] - want[:, 3])) <= 1e-9  # the voltages


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted({p.name for p in TARGETS[3] if p.runner}))
def test_each_platform_s_libm_against_the_host_s(wine_prefix, tmp_path, name):
    """Why the trajectories can differ at all: sin, cos and atan2 of the platform's C library
    (glibc on ARM, mingw-w64's own, linked into the DLL, on Windows) on 100000 arguments."""
    p = by_name(name)
    need_platform(p)
    values = {}
    for q in (host(), p):
        exe = tmp_path / f"libm-{q.name}{'.exe' if q.is_windows else ''}"
        cmd = [compiler_for(q), "-std=c99", "-O2", "-o", str(exe), str(LIBM_C)]
        subprocess.run(cmd + (["-static"] if q.is_windows else ["-lm"]), check=True)
        arg = exe.name if q.is_windows else str(exe)
        out = subprocess.run([*q.runner, arg, "100000"], cwd=tmp_path, capture_output=True)
        rows = out.stdout.decode().split()
        values[q.name] = np.array([float.fromhex(x) for x in rows]).reshape(-1, 3)
    a, b = values[host().name], values[p.name]
    assert a.shape == b.shape == (100000, 3)
    ulps = np.abs(a - b) / np.spacing(np.abs(a))
    share = np.mean(a != b, axis=0)
    print(f"{name} libm vs host: differ in {share * 100} % of sin/cos/atan2, max {ulps.max(0)} ulp")
    assert np.all(ulps <= 8)  # a few ulp at most: the libms differ in their last bits


# ---- binaries rebuilt from sources/ alone ----


def description(root: Path, v: int) -> tuple[list[str], list[str]]:
    """(source files, libraries) of the FMU's build description (FMI 2.0: SourceFiles, no
    element for a library; FMI 3.0: sources/buildDescription.xml)."""
    if v == 2:
        md = ET.parse(root / "modelDescription.xml").getroot()
        return [f.get("name") for f in md.find("CoSimulation/SourceFiles")], []
    bd = ET.parse(root / "sources" / "buildDescription.xml").getroot()
    files = [f.get("name") for f in bd.iter("SourceFile")]
    return files, [lib.get("name") for lib in bd.iter("Library")]


def rebuild_tree(systems, v, tmp: Path) -> Path:
    """Both FMUs extracted into ``tmp`` without their binaries/."""
    for name in ("plant", "controller"):
        shutil.copytree(systems[v][name], tmp / name)
        shutil.rmtree(tmp / name / "binaries")
    return tmp


@pytest.mark.slow
@pytest.mark.parametrize("v", [2, 3])
def test_rebuilt_by_hand_from_the_description_loads_in_a_libc_master(systems, v, tmp_path):
    """gcc with the description's files and libraries (FMI 2.0: plus the documented -lm)."""
    p = host()
    rebuild_tree(systems, v, tmp_path)
    for name in ("plant", "controller"):
        root = tmp_path / name
        files, libs = description(root, v)
        assert libs == ([] if v == 2 else ["m"])
        libs = libs or ["m"]  # FMI 2.0: the one flag docs/fmu.md gives
        ident = read_model_description(str(root)).coSimulation.modelIdentifier
        lib = root / "binaries" / p.folder(v) / f"{ident}{p.suffix}"
        lib.parent.mkdir(parents=True)
        src = root / "sources"
        cmd = ["gcc", "-shared", "-fPIC", "-O2", f"-I{src}", "-o", str(lib)]
        cmd += [str(src / f) for f in files] + [f"-l{x}" for x in libs]
        subprocess.run(cmd, check=True, capture_output=True)
    exe = build_master(p, tmp_path)
    for kind in ("open", "closed"):
        if kind == "open":
            rows = run_master(exe, p, tmp_path, tmp_path / "plant", stop=1.183, profile=PAPER)
        else:
            from controllers.ssp import read_system

            stop = read_system(systems[v]["ssp"]).stop_time
            rows = run_master(
                exe, p, tmp_path, tmp_path / "plant", controller=tmp_path / "controller", stop=stop
            )
        want = _host_run(systems, v, kind)
        assert np.max(np.abs(rows[:, 1] - want[:, 1])) <= TOL, kind


def fmpy_build(root: Path, tmp: Path, cmake_options=None) -> None:
    """FMPy's CMake build of the extracted FMU ``root`` (an absolute path, as FMPy needs)."""
    from fmpy.build import build_platform_binary

    bdir = tmp / f"build-{root.name}-{len(list(tmp.glob('build-*')))}"
    bdir.mkdir()
    build_platform_binary(root.resolve(), build_dir=bdir, cmake_options=cmake_options)


#: The flag a user adds to FMPy's build (docs/fmu.md): libm at the end of the link line.
LIBM = {"CMAKE_C_STANDARD_LIBRARIES": "-lm"}


@pytest.mark.slow
@pytest.mark.parametrize("v", [2, 3])
def test_fmpy_build_leaves_libm_out_and_the_one_flag_fixes_it(systems, v, tmp_path):
    """FMPy 0.3.32's build_platform_binary links no libm, FMI 3.0's <Library name="m">
    notwithstanding: the master cannot load that binary.  With CMAKE_C_STANDARD_LIBRARIES=-lm
    both FMUs load and give the host's trajectories."""
    need("cmake")
    p = host()
    rebuild_tree(systems, v, tmp_path)
    exe = build_master(p, tmp_path)
    plant = tmp_path / "plant"
    fmpy_build(plant, tmp_path)
    with pytest.raises(RuntimeError, match=r"undefined symbol: (sin|sincos|atan2|cos)"):
        run_master(exe, p, tmp_path, plant, stop=0.01, profile=PAPER)
    shutil.rmtree(plant / "binaries")
    for name in ("plant", "controller"):
        fmpy_build(tmp_path / name, tmp_path, dict(LIBM))
    rows = run_master(exe, p, tmp_path, plant, stop=1.183, profile=PAPER)
    assert np.max(np.abs(rows[:, 1] - _host_run(systems, v, "open")[:, 1])) <= TOL
    from controllers.ssp import read_system

    stop = read_system(systems[v]["ssp"]).stop_time
    rows = run_master(exe, p, tmp_path, plant, controller=tmp_path / "controller", stop=stop)
    assert np.max(np.abs(rows[:, 1] - _host_run(systems, v, "closed")[:, 1])) <= TOL
