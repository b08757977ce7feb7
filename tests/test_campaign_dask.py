"""Campaigns on Dask: a real LocalCluster (2 worker processes) and a scheduler address give
the same numbers as the serial run, files travel as bytes, errors come back, nothing is left
behind."""

import json
import multiprocessing.util
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import psutil
import pytest

from controllers.campaign import Campaign, release_worker, spawn_seeds, worker_file
from controllers.validation import CONTROLLERS, VARIANTS, n_runs, validate
from dsd_cli.main import main
from dsd_fmu.io import UserError
from dsd_fmu.params import nominal


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory):
    """A cluster this test module starts itself, reached by its address only (workers
    forked like the command's own: spawned ones would spend 8 s importing on 2 busy cores)."""
    import dask
    from distributed import LocalCluster

    d = tmp_path_factory.mktemp("dask")
    with (
        dask.config.set(
            {"temporary-directory": str(d), "distributed.worker.multiprocessing-method": "fork"}
        ),
        LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            local_directory=str(d),
        ) as cluster,
    ):
        yield cluster.scheduler_address


def _children():
    return [
        p
        for p in psutil.Process().children(recursive=True)
        if "resource_tracker" not in " ".join(p.cmdline())
    ]


def test_seeds_do_not_depend_on_the_order():
    a = [np.random.default_rng(s).normal(size=3) for s in spawn_seeds([5, 2002], 4)]
    b = [np.random.default_rng(s).normal(size=3) for s in reversed(spawn_seeds([5, 2002], 4))]
    assert all(np.array_equal(x, y) for x, y in zip(a, reversed(b)))
    assert not np.array_equal(a[0], a[1])


@pytest.mark.slow  # a cluster of worker processes: seconds to start on 2 cores
def test_local_cluster_equals_serial_and_leaves_nothing(monkeypatch):
    """Monte-Carlo rows bit-identical serial vs a LocalCluster of 2 processes; after the
    command no worker process and no file in the temporary directory remain."""
    # a short directory of the system's own: the fork server started here keeps its socket
    # in it for the rest of the process (AF_UNIX paths are limited to 107 bytes, and
    # pytest-xdist's tmp_path is longer), removed at exit
    tmp = Path(tempfile.mkdtemp(prefix="dsd_t_"))
    # removed after multiprocessing's own exit finalizer (priority -100) has removed its
    # directory in it: an atexit hook runs first, and the finalizer then fails on a gone path
    multiprocessing.util.Finalize(None, shutil.rmtree, args=(tmp, True), exitpriority=-200)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    p = nominal()
    kw = dict(regimes=(2,), backend="python", monte_carlo=3, robustness=False, seed=11)
    ref = validate(p, campaign=Campaign(serial=True), **kw).monte_carlo
    before = set(_children())
    with Campaign() as c:
        assert len(c.client.nthreads()) == 2
        scratch = c._scratch
        pids = {
            w["pid"] if "pid" in w else None for w in c.client.scheduler_info()["workers"].values()
        }
        got = validate(p, campaign=c, **kw).monte_carlo
    pd.testing.assert_frame_equal(ref, got, check_exact=True)
    assert len(ref) == 9 and ref["final_counts"].notna().all()
    # different plants per sample: the open loop misses by different amounts
    ol = ref[ref.controller == "open_loop"]["final_counts"].to_numpy()
    assert len(set(ol)) == 3
    assert not os.path.exists(scratch) and scratch.startswith(str(tmp))
    # multiprocessing's own per-process directory (the fork server's socket) goes at exit
    assert [q for q in tmp.iterdir() if not q.name.startswith("pymp-")] == []
    assert set(_children()) <= before and not [q for q in pids if q and psutil.pid_exists(q)]


@pytest.mark.slow  # a cluster of worker processes: seconds to start on 2 cores
def test_cli_scheduler_address_equals_serial_through_the_fmu(tmp_path, scheduler):
    """``dsd validate --scheduler ADDRESS`` (the FMU sent to the workers as bytes) against
    ``--serial``: identical Monte-Carlo and robustness tables and metrics.json numbers."""
    outs = {}
    for how, extra in (("serial", ["--serial"]), ("dask", ["--scheduler", scheduler])):
        out = tmp_path / how
        assert (
            main(
                [
                    "validate",
                    "--regime",
                    "2",
                    "--monte-carlo",
                    "2",
                    "--seed",
                    "4",
                    "--quiet",
                    "-o",
                    str(out),
                    *extra,
                ]
            )
            == 0
        )
        outs[how] = out
    a, b = (json.loads((outs[k] / "metrics.json").read_text()) for k in ("serial", "dask"))
    assert a == b and "FMU" in a["backend"]
    for f in ("monte_carlo.csv", "robustness.csv"):
        x = pd.read_csv(outs["serial"] / "logs" / f)
        y = pd.read_csv(outs["dask"] / "logs" / f)
        pd.testing.assert_frame_equal(x, y, check_exact=True)
    assert len(pd.read_csv(outs["dask"] / "logs" / "robustness.csv")) == 10 * len(
        CONTROLLERS + VARIANTS
    )
    assert "Dask scheduler tcp://" in (outs["dask"] / "report.html").read_text()


@pytest.mark.slow  # a cluster of worker processes: seconds to start on 2 cores
def test_files_reach_the_workers_as_bytes(scheduler):
    data = os.urandom(4096)
    with Campaign(scheduler) as c:
        got = c.map(_read_back, [1, 2, 3, 4], context={"data": data})
        local = c.client.run(lambda dask_worker: dask_worker.local_directory)
    assert all(g[0] == data for g in got)
    # written under the worker's own directory, once per worker and content
    assert all(any(path.startswith(d) for d in local.values()) for _, path in got)
    assert len({path for _, path in got}) <= 2


@pytest.mark.slow  # a cluster of worker processes: seconds to start on 2 cores
def test_campaigns_sharing_a_cluster_release_only_their_own(scheduler):
    with Campaign(scheduler) as a:
        pa = a.map(_read_back, [1, 2], context={"data": b"A"})
        with Campaign(scheduler) as b:
            pb = b.map(_read_back, [1, 2], context={"data": b"A"})
        assert not any(os.path.exists(p) for _, p in pb)  # b's files gone with b
        assert all(os.path.exists(p) for _, p in pa)  # a's still there
        assert a.map(_read_back, [3], context={"data": b"A"})[0][0] == b"A"
    assert not any(os.path.exists(p) for _, p in pa)


@pytest.mark.slow  # a cluster of worker processes: seconds to start on 2 cores
def test_a_context_is_held_under_a_key_of_its_own(scheduler):
    """The shared data reaches the workers under a key no other campaign can hold: scattered
    as a dict, each value sat under its dict key ("data" here), and two campaigns on one
    scheduler shared it: the one that finished cancelled it under the other's runs (CI's
    "lost dependencies" in the test above)."""
    with Campaign(scheduler) as a:
        keys = a.map(_held_keys, [1, 2], context={"data": b"A"}, batch=1)
    assert all(keys) and not any("data" in k for k in keys), keys


def _held_keys(ctx, i):
    from distributed import get_worker

    assert ctx == {"data": b"A"}
    return sorted(str(k) for k in get_worker().data)


def _read_back(ctx, i):
    p = worker_file("blob.bin", ctx["data"])
    return p.read_bytes(), str(p)


@pytest.mark.slow  # a cluster of worker processes: seconds to start on 2 cores
def test_progress_ticks_each_run_once(scheduler):
    seen = []
    with Campaign(scheduler) as c:
        got = c.map(
            _fail_at_3, [0, 1, 2, 4, 5], progress=seen.append, batch=2, labels=list("abcde")
        )
    assert got == [0, 2, 4, 8, 10] and sorted(seen) == list("abcde")


@pytest.mark.slow  # a cluster of worker processes: seconds to start on 2 cores
def test_a_failing_run_raises_its_error(scheduler):
    with Campaign(scheduler) as c:
        with pytest.raises(UserError, match="run 3 is bad"):
            c.map(_fail_at_3, range(6), batch=1)
        assert c.map(_fail_at_3, [0, 1]) == [0, 2]  # the client still works


def _fail_at_3(ctx, i):
    if i == 3:
        raise UserError("run 3 is bad")
    return 2 * i


def test_serial_map_and_release(tmp_path):
    with Campaign(scheduler="none") as c:
        assert c.serial
        got = c.map(_read_back, [1, 2], context={"data": b"abc"})
    assert [g[0] for g in got] == [b"abc", b"abc"]
    assert not os.path.exists(got[0][1])  # removed at close
    assert release_worker() == 0


@pytest.mark.slow  # a cluster of worker processes: seconds to start on 2 cores
def test_progress_bar_on_stderr_and_quiet(tmp_path, capsys, scheduler):
    argv = [
        "validate",
        "--regime",
        "2",
        "--monte-carlo",
        "1",
        "--no-robustness",
        "--backend",
        "python",
        "--scheduler",
        scheduler,
    ]
    assert main(argv + ["-o", str(tmp_path / "a")]) == 0
    cap = capsys.readouterr()
    # a tqdm bar of the runs (and the FMU tick) on stderr, nothing on stdout
    assert "validate:" in cap.err and f"/{n_runs(1, False, 1)} [" in cap.err and cap.out == ""
    assert main(argv + ["--quiet", "-o", str(tmp_path / "b")]) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and cap.out == ""


@pytest.mark.parametrize(
    "argv,msg",
    [
        (["--scheduler", "tcp://127.0.0.1:9"], "--scheduler tcp://127.0.0.1:9: cannot connect"),
        (["--serial", "--scheduler", "tcp://127.0.0.1:9"], "exclude each other"),
        (["--workers", "0"], "--workers must be >= 1"),
    ],
)
def test_bad_campaign_options(tmp_path, capsys, monkeypatch, argv, msg):
    # nothing listens on port 9: refused at once, but distributed retries until its timeout
    monkeypatch.setattr("controllers.campaign.CONNECT_TIMEOUT", "1s")
    out = tmp_path / "val"
    assert main(["validate", "--backend", "python", "--quiet", *argv, "-o", str(out)]) == 2
    assert msg in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_larger_campaign_both_regimes_through_the_fmu():
    """dsd validate's default campaign (robustness and 20 Monte-Carlo plants, both regimes,
    the FMU), through the library (the command's own path to the cluster is
    ``test_cli_scheduler_address_equals_serial_through_the_fmu``; no report is rendered): the
    local cluster's tables equal the serial ones bit for bit."""
    res = {}
    # auto=False (as --workers 2): the cluster even where the serial path would be faster
    for how, camp in (
        ("serial", Campaign(serial=True)),
        ("dask", Campaign(n_workers=2, auto=False, preload=("controllers.validation",))),
    ):
        with camp:
            res[how] = validate(nominal(), monte_carlo=20, seed=9, campaign=camp)
    a, b = res["serial"], res["dask"]
    assert "local Dask cluster" in b.notes[-1] and "serial" in a.notes[-1]
    for x, y in (
        (a.all_robustness(), b.all_robustness()),
        (a.all_monte_carlo(), b.all_monte_carlo()),
    ):
        pd.testing.assert_frame_equal(x, y, check_exact=True)
    assert len(b.all_monte_carlo()) == 2 * 20 * len(CONTROLLERS + VARIANTS)
    assert a.to_json() == b.to_json()


def _square(ctx, x):
    return ctx * x * x


def test_local_cluster_only_where_it_is_faster():
    """The default local cluster is chosen against serial from the runs' estimated cost: short
    campaigns run in this process (no cluster started) and say why; long ones, an explicit
    worker count (auto=False) and a scheduler go to Dask; --serial never does."""
    from controllers.campaign import LOCAL_STARTUP

    said = []
    with Campaign(say=said.append) as c:
        assert c.map(_square, [1, 2, 3], context=2, cost=0.01) == [2, 8, 18]
        assert c._cluster is None and c._client is None
        assert c.where.startswith("serial in this process: 3 runs") and said == [c.where]
        assert c.choose(100, 10 * LOCAL_STARTUP) and "local Dask cluster" in c.where
        assert not c.choose(100, 1.5 * LOCAL_STARTUP)  # start-up + 0.75 of it > 1.5 of it
    assert Campaign(auto=False).choose(3, 0.01)
    assert Campaign("tcp://127.0.0.1:1").choose(3, 0.01)
    assert not Campaign(serial=True).choose(3, 1e3)
    assert Campaign().choose(3, None)  # no estimate: the cluster, as before


_SERIAL_PROBE = """
import json, sys
from controllers.campaign import Campaign, worker_file
with Campaign(serial=True) as c:
    got = c.map(lambda ctx, i: worker_file("b.bin", ctx["d"]).read_bytes(), [1, 2], context={"d": b"x"})
print(json.dumps({"got": [g.decode() for g in got], "modules": sorted(sys.modules)}))
"""


def test_a_serial_campaign_loads_no_dask():
    """A campaign run in this process (what ``dsd validate`` picks for its default runs) never
    imports Dask: ``worker_file`` asks whether it is on a worker only where ``distributed`` is
    loaded (importing it to ask cost the serial path 0.4 s of its 7)."""
    import json
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _SERIAL_PROBE], capture_output=True, text=True, check=True
    ).stdout
    res = json.loads(out.strip().splitlines()[-1])
    assert res["got"] == ["x", "x"]
    top = {m.split(".")[0] for m in res["modules"]}
    assert "distributed" not in top and "dask" not in top
