"""Shared fixtures: the nominal parameters, and one pipeline run on the sample data that the
slow tests of its output share (it takes half a minute).

The suite runs on two processes (pytest-xdist, ``-n 2 --dist loadgroup`` in the README's test
command): every test that reads ``pipeline_out`` goes to the same one, so the run is made
once."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

# one BLAS thread per test process (set before numpy loads; the subprocesses inherit it): the
# suite runs a process per core (pytest-xdist), and OpenBLAS's own threads on top would
# oversubscribe the cores, its idle threads spinning while they wait
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
# and report figures drawn inline, for the same reason (the cores are the test processes');
# tests/test_render.py starts its own workers
os.environ.setdefault("DSD_RENDER_WORKERS", "0")

import pytest  # noqa: E402  (after the BLAS setting above)

from dsd_fmu.params import nominal as _nominal  # noqa: E402


@pytest.fixture(scope="session")
def nominal():
    """The shipped nominal parameter set."""
    return _nominal()


@pytest.fixture(scope="session")
def servo(nominal):
    """A fixed-ratio servo like the Inteco rig's identified model (data/inteco): 25:1 gear,
    100 Hz, 4096 counts per motor turn, dry friction 0.29 N m at the output (0.59 V), planned
    at the full supply."""
    return servo_like(nominal)


def servo_like(nominal, sample_rate=100.0, ppr=1024, u_max=12.0):
    """The servo of the fixture :func:`servo` at another rate, encoder or planning voltage."""
    from dsd_fmu.params import DriveParams

    d = nominal.to_dict()
    del d["geometry"]["lam"]
    del d["link"]["regime2"]
    d["geometry"].update(K_G=25.0, K_D=1.0)
    d["motor"].update(J_M=1.5e-3, k_m=0.053, k_E=0.053, R_M=2.71, b_M=2.46e-4)
    d["link"]["regime1"].update(J=1e-6, b=0.0, M_FR=0.2877)
    d["encoder"].update(ppr=ppr, decoding=4)
    d["experiment"].update(phi0=0.0, u_max=u_max, u_supply=12.0, sample_rate=sample_rate)
    return DriveParams.from_dict(d)


@pytest.fixture
def frictionless(nominal):
    """Nominal drive with every friction term zero (motor and link)."""
    return nominal.with_values(
        {
            "motor.b_M": 0.0,
            "link.regime1.b": 0.0,
            "link.regime1.M_FR": 0.0,
            "link.regime2.b": 0.0,
            "link.regime2.M_FR": 0.0,
        }
    )


DATA = Path(__file__).resolve().parents[1] / "data"


def pytest_collection_modifyitems(config, items):
    # one xdist worker for the readers of the shared pipeline run (a session fixture is
    # per worker: two would run it twice)
    for item in items:
        if "pipeline_out" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("pipeline_out"))


PIPELINE_DRAWS = 20


@pytest.fixture(scope="session")
def pipeline_out(tmp_path_factory) -> Path:
    """``dsd pipeline data -o OUT --monte-carlo 20``, run once as a person runs it (the
    package's command, in a fresh directory): the README's pipeline example, which
    ``test_readme_commands`` reads from here instead of running it again; the tests only read
    OUT.  20 plants drawn from
    the identified covariance: enough for a 95 % band (their extremes)."""
    base = tmp_path_factory.mktemp("pipeline")
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "dsd_cli",
            "pipeline",
            str(DATA),
            "-o",
            str(base / "out"),
            "--monte-carlo",
            str(PIPELINE_DRAWS),
            "--quiet",
        ],
        check=True,
        env=env,
        cwd=base,
        timeout=900,
    )
    return base / "out"
