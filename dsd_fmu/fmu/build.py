"""Build the native Dual Smart Drive FMU (C compiled with the machine's compiler).

The C sources of :mod:`dsd_fmu.fmu` (``c/``), the generated ``config.h`` and the FMI standard
headers that fmpy ships (the Modelica Association's) are copied into the FMU's ``sources/``,
compiled into ``binaries/<platform>/DualSmartDrive.so`` (``.dll`` on Windows; this machine's
platform, or several: :mod:`dsd_fmu.fmu.platforms`) and zipped together with the generated
``modelDescription.xml``, ``documentation/index.html`` and, for FMI 3.0,
``sources/buildDescription.xml``.  The output file appears only when everything succeeded.

Examples
--------
>>> import tempfile, pathlib
>>> from dsd_fmu.params import nominal
>>> out = build_fmu(nominal(), pathlib.Path(tempfile.mkdtemp()) / "DualSmartDrive.fmu")
>>> out.name
'DualSmartDrive.fmu'
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
import zipfile
from dataclasses import dataclass
from pathlib import Path

from ..errors import BuildError, UserError
from ..io import atomic_path
from ..params import DriveParams
from .platforms import Platform, compiler_for, host, resolve
from .variables import MODEL_IDENTIFIER, c_header, variables
from .xml import LIBRARIES, SOURCE_FILES, build_description, documentation_html, model_description

__all__ = [
    "build_fmu",
    "build_cached",
    "find_compiler",
    "platform_folder",
    "fmi_headers_dir",
    "C_DIR",
    "CFLAGS",
    "LIBRARIES",
    "ModelSources",
    "package_fmu",
    "compile_sources",
]

#: Folder of the hand-written C sources (package data).
C_DIR = Path(__file__).with_name("c")
#: Compiler flags of every platform; ``-fvisibility=hidden`` exports only the FMI functions
#: (FMI2_Export/FMI3_Export).  Each platform adds its own (:mod:`dsd_fmu.fmu.platforms`).
CFLAGS = (
    "-shared",
    "-O2",
    "-std=c99",
    "-fvisibility=hidden",
    "-Wall",
    "-Wextra",
    "-Wno-unused-parameter",
)
_HEADERS = {
    2: ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"),
    3: ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h"),
}
_OWN_HEADERS = ("model.h", "drive.h")  # the shared plumbing's and the drive's terms


def fmi_headers_dir() -> Path:
    """The FMI standard headers shipped with fmpy (``fmpy/c-code``)."""
    import fmpy

    return Path(fmpy.__file__).parent / "c-code"


def find_compiler(cc: str | None = None) -> str:
    """Path of this machine's C compiler: ``cc`` argument, ``$CC``, then ``cc``, then ``gcc``.

    Raises
    ------
    BuildError
        If none is found (exit code 2 in the CLI).
    """
    return compiler_for(host(), cc)


def platform_folder(fmi_version: int, platform: Platform | None = None) -> tuple[str, str]:
    """``(binaries/ folder, shared-library suffix)`` of ``platform`` (default this machine's)
    in an FMI ``fmi_version`` FMU."""
    p = platform or host()
    return p.folder(fmi_version), p.suffix


@dataclass(frozen=True)
class ModelSources:
    """Everything that differs between the models of this package (Reference-FMUs style).

    The FMI plumbing (``instance.c``, ``cosimulation.c``, ``fmi2Functions.c``,
    ``fmi3Functions.c``, ``model.h``) and the drive's terms (``drive.h``) are shared and
    shipped with every model; a model brings its ``model.c``, its generated ``config.h``, its
    ``modelDescription.xml`` and documentation, and optionally more generated headers
    (e.g. the controller's reference table).
    """

    identifier: str
    model_c: Path
    config_h: str
    model_description: str
    documentation: str
    extra_headers: tuple = ()  # ((file name, text), ...) written into sources/


def _write_sources(dst: Path, ms: ModelSources, fmi_version: int) -> list[str]:
    dst.mkdir(parents=True)
    for name in SOURCE_FILES[fmi_version] + _OWN_HEADERS:
        src = ms.model_c if name == "model.c" else C_DIR / name
        shutil.copy2(src, dst / name)
    hdir = fmi_headers_dir()
    for name in _HEADERS[fmi_version]:
        if not (hdir / name).is_file():
            raise UserError(f"FMI header {name} not found in {hdir} (is fmpy installed?)")
        shutil.copy2(hdir / name, dst / name)
    (dst / "config.h").write_text(ms.config_h, encoding="utf-8")
    for name, text in ms.extra_headers:
        (dst / name).write_text(text, encoding="utf-8")
    if fmi_version == 3:
        (dst / "buildDescription.xml").write_text(
            build_description(ms.identifier), encoding="utf-8"
        )
    return list(SOURCE_FILES[fmi_version])


def compile_sources(
    sources: Path,
    out_lib: Path,
    fmi_version: int,
    cc: str | None = None,
    extra_flags=(),
    platform: Platform | None = None,
) -> None:
    """Compile the FMU's ``sources/`` folder into the shared library ``out_lib`` for
    ``platform`` (default this machine's; ``cc`` applies to this machine's only)."""
    p = platform or host()
    compiler = compiler_for(p, cc)
    out_lib.parent.mkdir(parents=True, exist_ok=True)
    cmd = [
        compiler,
        *CFLAGS,
        *p.flags,
        *extra_flags,
        f"-I{sources}",
        "-o",
        str(out_lib),
        *[str(sources / f) for f in SOURCE_FILES[fmi_version]],
        *[f"-l{lib}" for lib in LIBRARIES],
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise BuildError(
            f"compiling the FMU failed for {p.name} ({' '.join(cmd)}):\n{res.stderr.strip()}"
        )


def package_fmu(
    ms: ModelSources,
    output_path,
    fmi_version: int = 2,
    *,
    cc: str | None = None,
    extra_cflags=(),
    platforms=None,
) -> Path:
    """Write ``sources/``, compile for each of ``platforms`` (:func:`platforms.resolve`:
    None for this machine's, names, ``"all"``), and zip the FMU of model ``ms`` to
    ``output_path`` (atomically: the file appears only when everything succeeded)."""
    output_path = Path(output_path)
    targets = resolve(platforms, fmi_version, cc)  # fail early and clearly
    with tempfile.TemporaryDirectory(prefix="dsd_fmu_build_") as tmp:
        root = Path(tmp) / "fmu"
        src = root / "sources"
        _write_sources(src, ms, fmi_version)

        def compile_for(p):
            lib = root / "binaries" / p.folder(fmi_version) / f"{ms.identifier}{p.suffix}"
            compile_sources(src, lib, fmi_version, cc, extra_cflags, p)

        # the compilers run side by side (one per core); the first failure is raised
        with ThreadPoolExecutor(max_workers=min(len(targets), os.cpu_count() or 1)) as pool:
            for job in [pool.submit(compile_for, p) for p in targets]:
                job.result()
        (root / "modelDescription.xml").write_text(ms.model_description, encoding="utf-8")
        (root / "documentation").mkdir()
        (root / "documentation" / "index.html").write_text(ms.documentation, encoding="utf-8")
        with atomic_path(output_path) as tmp_out:
            with zipfile.ZipFile(tmp_out, "w", zipfile.ZIP_DEFLATED) as zf:
                for f in sorted(root.rglob("*")):
                    if f.is_file():
                        zf.write(f, f.relative_to(root).as_posix())
    return output_path


def build_fmu(
    params: DriveParams,
    output_path,
    fmi_version: int = 2,
    *,
    cc: str | None = None,
    extra_cflags=(),
    platforms=None,
) -> Path:
    """Build the native FMU for ``params`` and write it to ``output_path`` (atomically).

    Parameters
    ----------
    params : DriveParams
        Start values of the FMU's parameters (all stay settable before initialization).
    output_path : path of the ``.fmu`` to write.
    fmi_version : 2 (FMI 2.0, default) or 3 (FMI 3.0); both hold model exchange and
        co-simulation.
    cc : this machine's C compiler (default ``$CC``, ``cc``, ``gcc``); other platforms use
        their cross compilers.
    extra_cflags : more compiler flags (e.g. ``("-fsanitize=address", "-g")``).
    platforms : the binaries the FMU carries: None (default) for this machine's, a platform
        name (FMI 2.0 ``linux64``, ``win64``; FMI 3.0 ``x86_64-linux``, ``x86_64-windows``,
        ``aarch64-linux``), a list of names, or ``"all"`` (every platform this machine can
        build); see :mod:`dsd_fmu.fmu.platforms`.

    Returns
    -------
    Path of the written FMU.
    """
    if fmi_version not in (2, 3) or isinstance(fmi_version, bool):
        raise UserError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
    if not isinstance(params, DriveParams):
        raise TypeError(f"params must be a DriveParams, got {type(params).__name__}")
    vs = variables(params)
    ms = ModelSources(
        MODEL_IDENTIFIER,
        C_DIR / "model.c",
        c_header(vs, fmi_version),
        model_description(vs, fmi_version, params),
        documentation_html(vs, fmi_version),
    )
    return package_fmu(
        ms, output_path, fmi_version, cc=cc, extra_cflags=extra_cflags, platforms=platforms
    )


_CACHE: dict = {}
_CACHE_DIR: list = []


def build_cached(params: DriveParams, fmi_version: int = 2, extra_cflags=()) -> Path:
    """Like :func:`build_fmu` into a per-process temporary folder, built once per distinct
    parameter set, FMI version and flags (tests and loops: a build takes about a second)."""
    import atexit
    from .variables import instantiation_token

    key = (instantiation_token(variables(params), fmi_version), tuple(extra_cflags))
    if key not in _CACHE:
        if not _CACHE_DIR:
            d = tempfile.mkdtemp(prefix="dsd_fmu_cache_")
            _CACHE_DIR.append(d)
            atexit.register(shutil.rmtree, d, True)
        out = Path(_CACHE_DIR[0]) / f"{MODEL_IDENTIFIER}_{len(_CACHE)}_fmi{fmi_version}.fmu"
        _CACHE[key] = build_fmu(params, out, fmi_version, extra_cflags=extra_cflags)
    return _CACHE[key]
