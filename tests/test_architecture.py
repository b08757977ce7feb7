"""The structure the project promises: one direction of imports, one parameter table, a
library API at package level.  The import graph here is our own, from the AST (lazy imports
inside functions included), independent of the import-linter contract CI also runs."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: lowest first: a package may import only itself and the packages before it
LAYERS = ("dsd_fmu", "sysid", "controllers", "dsd_cli")


def _modules():
    mods = {}
    for pkg in LAYERS:
        for f in (ROOT / pkg).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return mods


def _imports(name, path, mods):
    """Modules of ours that ``name`` imports anywhere in its body (resolved to modules)."""
    out = set()
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = name.split(".")
                keep = len(parts) - node.level + (1 if is_pkg else 0)
                base = ".".join(parts[:keep] + ([base] if base else []))
            targets = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in mods:
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


@pytest.fixture(scope="module")
def graph():
    mods = _modules()
    return {m: _imports(m, f, mods) for m, f in mods.items()}


def test_imports_run_one_way(graph):
    bad = []
    for m, targets in graph.items():
        rank = LAYERS.index(m.split(".")[0])
        for t in targets:
            if LAYERS.index(t.split(".")[0]) > rank:
                bad.append(f"{m} -> {t}")
    assert not bad, "upward imports:\n" + "\n".join(sorted(bad))


def test_nothing_imports_the_cli(graph):
    bad = [
        f"{m} -> {t}"
        for m, ts in graph.items()
        for t in ts
        if t.startswith("dsd_cli") and not m.startswith("dsd_cli")
    ]
    assert not bad


def test_no_import_cycle(graph):
    # a package's __init__ re-exporting its own submodules is not a cycle of interest
    edges = {m: {t for t in ts if not t.startswith(m + ".")} for m, ts in graph.items()}
    state, stack = {}, []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in edges[m]:
            if state.get(t) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(t) :] + [t]))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m)


def test_the_checker_sees_an_upward_import(tmp_path):
    """The graph above is not vacuous: a lazy upward import inside a function is found."""
    mods = {"dsd_fmu.x": tmp_path / "x.py", "controllers.planner": tmp_path / "p.py"}
    mods["dsd_fmu.x"].write_text("def f():\n    from controllers.planner import plan\n")
    assert _imports("dsd_fmu.x", mods["dsd_fmu.x"], mods) == {"controllers.planner"}


@pytest.mark.parametrize(
    "pkg, names",
    [
        ("dsd_fmu", ["DriveParams", "load_params", "nominal", "build_fmu", "simulate", "DsdError"]),
        ("sysid", ["load_rig", "identify", "Identification", "IdentificationError"]),
        (
            "controllers",
            [
                "plan",
                "Trajectory",
                "PlanningError",
                "validate",
                "ValidationResult",
                "run_pipeline",
                "PipelineResult",
            ],
        ),
    ],
)
def test_library_api_at_package_level(pkg, names):
    mod = importlib.import_module(pkg)
    for n in names:
        assert n in mod.__all__, n
        assert getattr(mod, n) is not None
    for n in mod.__all__:  # every advertised name resolves
        getattr(mod, n)


def test_one_error_base_class():
    from controllers import PlanningError
    from dsd_fmu.errors import BuildError, DsdError, ParamError, UserError
    from sysid import IdentificationError

    for e in (BuildError, ParamError, UserError, IdentificationError, PlanningError):
        assert issubclass(e, DsdError)


def test_fmu_names_and_kernel_slots_come_from_fields(nominal):
    """The plant FMU's parameters, the kernels' vector and FIELDS are one table."""
    from dsd_fmu.dynamics import IDX
    from dsd_fmu.fmu.variables import parameter_values, params_from_values, variables
    from dsd_fmu.params import KERNEL_FIELDS

    vs = [v for v in variables(nominal) if v.source in {f.path for f in KERNEL_FIELDS}]
    assert [(v.name, v.source) for v in vs] == [(f.fmu, f.path) for f in KERNEL_FIELDS]
    P = nominal.vector()
    for f in KERNEL_FIELDS:
        if f.path != "geometry.K_D":  # a crank drive: nan in the kernels, 0 in the FMU
            assert P[IDX[f.path]] == parameter_values(nominal)[f.fmu] == nominal.get(f.path)
    other = nominal.with_values({"motor.R_M": 3.0, "link.regime2.M_FR": 0.4})
    assert params_from_values(parameter_values(other), nominal) == other
