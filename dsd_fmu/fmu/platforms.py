"""The platforms an FMU can carry a binary for: one table, everything else derived from it.

Each :class:`Platform` row holds the FMI 3.0 and FMI 2.0 names of its ``binaries/`` folder,
the GNU target triplet (its cross compiler is ``<triplet>-gcc``), the shared-library suffix,
the Debian package of the cross compiler, the link flags, and how a program built for it runs
on a Linux build machine (the tests' C master: directly, under wine, under qemu).

Examples
--------
>>> [p.folder(3) for p in PLATFORMS if p.package]
['x86_64-linux', 'x86_64-windows', 'aarch64-linux']
>>> by_name("win64").folder(3), by_name("x86_64-windows").suffix
('x86_64-windows', '.dll')
"""

from __future__ import annotations

import platform as _platform
import shutil
import sys
from dataclasses import dataclass

from ..errors import BuildError, UserError

__all__ = [
    "Platform",
    "PLATFORMS",
    "by_name",
    "host",
    "resolve",
    "compiler_for",
    "buildable",
]

#: Flags of an ELF shared library: position independent, every symbol resolved at link time
#: (a binary that needs libm says so: DT_NEEDED, so a master that links no libm loads it).
_ELF_FLAGS = ("-fPIC", "-Wl,-z,defs")
#: The Windows DLL needs no MinGW runtime DLL: libgcc and winpthread linked statically, so it
#: imports system DLLs only (KERNEL32, msvcrt); the FMI functions are its only exports
#: (``__declspec(dllexport)`` of the FMI headers).
_DLL_FLAGS = ("-static-libgcc", "-static")


@dataclass(frozen=True)
class Platform:
    """One target platform of an FMU binary.

    Attributes
    ----------
    fmi3 : the FMI 3.0 ``binaries/`` folder (``<arch>-<os>``), also the platform's name.
    fmi2 : the FMI 2.0 folder, or None where FMI 2.0 has no name for the platform.
    triplet : GNU target triplet; the cross compiler is ``<triplet>-gcc``.
    suffix : shared-library suffix.
    package : Debian package of the cross compiler (None: Debian has none, e.g. macOS).
    flags : compile and link flags of this platform (besides :data:`dsd_fmu.fmu.build.CFLAGS`).
    runner : command prefix that runs a program of this platform on a Linux x86_64 machine.
    runner_package : Debian package(s) of the runner.
    """

    fmi3: str
    fmi2: str | None
    triplet: str
    suffix: str
    package: str | None
    flags: tuple = ()
    runner: tuple = ()
    runner_package: str = ""

    @property
    def name(self) -> str:
        return self.fmi3

    def folder(self, fmi_version: int) -> str:
        """The ``binaries/`` folder of this platform in an FMI ``fmi_version`` FMU."""
        if fmi_version == 3:
            return self.fmi3
        if self.fmi2 is None:
            raise UserError(
                f"platform {self.fmi3}: FMI 2.0 has no binaries/ folder for it (its names are "
                f"{', '.join(_names(2))}); build it with --fmi 3"
            )
        return self.fmi2

    @property
    def is_windows(self) -> bool:
        return self.fmi3.endswith("-windows")


PLATFORMS = (
    Platform(
        "x86_64-linux", "linux64", "x86_64-linux-gnu", ".so", "gcc-x86-64-linux-gnu", _ELF_FLAGS
    ),
    Platform(
        "x86_64-windows",
        "win64",
        "x86_64-w64-mingw32",
        ".dll",
        "gcc-mingw-w64-x86-64",
        _DLL_FLAGS,
        ("wine",),
        "wine wine64",
    ),
    Platform(
        "aarch64-linux",
        None,
        "aarch64-linux-gnu",
        ".so",
        "gcc-aarch64-linux-gnu",
        _ELF_FLAGS,
        ("qemu-aarch64", "-L", "/usr/aarch64-linux-gnu"),  # Debian's libc6-arm64-cross root
        "qemu-user libc6-arm64-cross",
    ),
    Platform("x86_64-darwin", "darwin64", "x86_64-apple-darwin", ".dylib", None),
    # FMI 2.0 names one macOS folder for both architectures (as FMPy does on Apple silicon)
    Platform("aarch64-darwin", "darwin64", "aarch64-apple-darwin", ".dylib", None),
)


def _names(fmi_version: int | None = None) -> list[str]:
    if fmi_version == 2:
        return list(dict.fromkeys(p.fmi2 for p in PLATFORMS if p.fmi2))
    return [p.fmi3 for p in PLATFORMS]


def by_name(name: str) -> Platform:
    """The platform of a folder name, FMI 2.0 (``win64``) or FMI 3.0 (``x86_64-windows``);
    ``darwin64`` is this machine's on a Mac (either architecture)."""
    try:
        first = host()
    except BuildError:
        first = None
    for p in sorted(PLATFORMS, key=lambda p: p != first):
        if name in (p.fmi3, p.fmi2):
            return p
    raise UserError(
        f"unknown platform {name!r}: FMI 2.0 names {', '.join(_names(2))}; FMI 3.0 names "
        f"{', '.join(_names(3))}; or 'all' (every platform this machine can build)"
    )


def host() -> Platform:
    """The platform of this machine."""
    machine = _platform.machine().lower()
    arch = {"amd64": "x86_64", "x64": "x86_64", "arm64": "aarch64"}.get(machine, machine)
    if sys.platform.startswith("linux"):
        os_name = "linux"
    elif sys.platform == "darwin":
        os_name = "darwin"
    else:
        raise BuildError(f"building on {sys.platform} is not supported (Linux or macOS)")
    name = f"{arch}-{os_name}"
    for p in PLATFORMS:
        if p.fmi3 == name:
            return p
    raise BuildError(f"building on {name} is not supported (platforms: {', '.join(_names())})")


def _find_host_compiler(cc: str | None) -> str | None:
    import os

    for c in [cc] if cc else [c for c in (os.environ.get("CC"), "cc", "gcc") if c]:
        path = shutil.which(c)
        if path:
            return path
    return None


def compiler_for(p: Platform, cc: str | None = None) -> str:
    """Path of the C compiler that builds for ``p``: for this machine's platform ``cc``,
    ``$CC``, ``cc`` or ``gcc``; for another, its cross compiler ``<triplet>-gcc``.

    Raises
    ------
    BuildError
        If it is missing; the message names the Debian package to install.
    """
    if p == host():
        found = _find_host_compiler(cc)
        if found:
            return found
        tried = cc or ", ".join(c for c in ("$CC", "cc", "gcc"))
        raise BuildError(
            f"no C compiler found (tried {tried}); install gcc or set CC to a C99 compiler"
        )
    found = shutil.which(f"{p.triplet}-gcc")
    if found:
        return found
    if p.package is None:
        raise BuildError(
            f"platform {p.name}: no cross compiler for it in Debian; build its binary on that "
            "platform from the FMU's sources/ (docs/fmu.md, 'Platforms')"
        )
    raise BuildError(
        f"platform {p.name}: cross compiler {p.triplet}-gcc not found; install Debian's "
        f"{p.package} (apt-get install {p.package})"
    )


def buildable(fmi_version: int, cc: str | None = None) -> list[Platform]:
    """Every platform this machine can build for FMI ``fmi_version`` (this machine's first)."""
    out = []
    for p in sorted(PLATFORMS, key=lambda p: p != host()):
        if fmi_version == 2 and p.fmi2 is None:
            continue
        try:
            compiler_for(p, cc)
        except BuildError:
            continue
        out.append(p)
    return out


def resolve(names, fmi_version: int, cc: str | None = None) -> list[Platform]:
    """The platforms of ``names`` (None: this machine's; a name, a list of names, ``"all"``),
    each checked: its compiler is there and FMI ``fmi_version`` has a folder for it.

    Raises
    ------
    UserError
        For an unknown name, or a platform FMI ``fmi_version`` has no folder for.
    BuildError
        If a compiler is missing (naming the Debian package).
    """
    if names is None:
        names = [host().name]
    elif isinstance(names, str):
        names = [names]
    out: list[Platform] = []
    for name in names:
        found = buildable(fmi_version, cc) if name == "all" else [by_name(name)]
        for p in found:
            p.folder(fmi_version)  # FMI 2.0 has no folder for every platform
            compiler_for(p, cc)
            if p not in out:
                out.append(p)
    if not out:
        raise UserError("no platform given: name one, or 'all'")
    return out
