"""Campaigns of independent runs on Dask: a local cluster, a distributed scheduler, or serial.

A :class:`Campaign` is where the many independent runs of one command execute (the
robustness and Monte-Carlo runs of ``dsd validate``, the per-log identifications of ``dsd
sweep identify``):

* default: a :class:`distributed.LocalCluster` with 2 single-threaded worker processes,
  started once for the command (lazily, on the first :meth:`Campaign.map`) and closed at its
  end, its scratch space in a temporary directory removed with it;
* ``scheduler="tcp://host:8786"``: a running distributed scheduler (only the client is
  closed at the end; the cluster belongs to whoever started it);
* ``scheduler="none"`` (or ``serial=True``): in this process, no Dask; the reference the
  parallel runs are checked against.

:meth:`Campaign.map` sends one shared ``context`` (the model, the reference trajectories,
the FMU's bytes...) to every worker once (``scatter(broadcast=True)``), maps
``fn(context, item)`` over the items, shows a progress callback per finished run
(``distributed.as_completed``) and returns the results **in item order**. Randomness must
come from the items (:func:`spawn_seeds`: one ``SeedSequence`` child per run), never from
the worker or the order of completion: then the parallel result equals the serial one bit
for bit.

Files reach the workers as bytes (:func:`worker_file`): that works on a local cluster and
on machines that do not share the client's file system alike. Per-worker objects (an
extracted FMU) are cached by :func:`worker_cached` and released by :meth:`Campaign.close`.

Examples
--------
>>> def square(ctx, x):
...     return ctx["k"] * x * x
>>> with Campaign(serial=True) as c:
...     c.map(square, [1, 2, 3], context={"k": 2})
[2, 8, 18]
"""

from __future__ import annotations

import hashlib
import logging
import shutil
import sys
import tempfile
import threading
import uuid
import warnings
from pathlib import Path

import numpy as np

from dsd_fmu.io import UserError

__all__ = [
    "Campaign",
    "spawn_seeds",
    "worker_file",
    "worker_cached",
    "release_worker",
    "LOCAL_WORKERS",
    "SERIAL_NAMES",
]

#: Workers of the default local cluster (the machine has 2 cores).
LOCAL_WORKERS = 2
#: Wall time to start the default local cluster and get the first results back (s): the fork
#: server importing the runs' modules (:data:`PRELOAD`), the scheduler, the workers, the
#: context sent to them, each worker's first (compiled-code loading) run.  Measured on 2 cores:
#: ``dsd validate``'s default campaign took 4.6 s serial and 7.9 s on the cluster, whose runs
#: took 2.3 s each worker: 5.6 s of start-up (2.5-4 s before the first run,
#: ``benchmarks/bench_dask_sweep.py``).  A campaign whose runs are estimated to take less than
#: this plus their share on the workers runs serial instead (:meth:`Campaign.map` with
#: ``cost``).
LOCAL_STARTUP = 5.5

SERIAL_NAMES = ("none", "serial")
#: How long ``--scheduler ADDRESS`` waits for the scheduler before it names the address (s).
CONNECT_TIMEOUT = "5s"


def spawn_seeds(entropy, n):
    """``n`` independent seeds for ``n`` runs: ``numpy.random.SeedSequence(entropy).spawn(n)``.

    Run ``i`` draws from ``numpy.random.default_rng(seeds[i])`` whichever worker runs it
    and whenever: the campaign's random numbers depend on the seed only.

    >>> a = np.random.default_rng(spawn_seeds(7, 3)[2]).normal()
    >>> b = np.random.default_rng(spawn_seeds(7, 3)[2]).normal()
    >>> a == b
    True
    """
    return np.random.SeedSequence(entropy).spawn(int(n))


class Campaign:
    """Where the runs of one command execute; see the module docstring.

    Parameters
    ----------
    scheduler : None (a local cluster), ``"none"`` / ``"serial"`` (in-process), or the
        address of a distributed scheduler (``tcp://host:8786``).
    serial : run in this process (same as ``scheduler="none"``).
    n_workers : workers of the local cluster (default 2).
    say : callable ``say(line)`` for status lines (cluster start), or None.
    preload : names of the modules the runs need, imported once by the local cluster's fork
        server before it forks the workers (they then start warm; see :func:`_start_method`).
    auto : the default local cluster only where it is faster than serial for the runs at
        hand (:meth:`choose`, when :meth:`map` gets their ``cost``); False: always.
    """

    def __init__(
        self,
        scheduler=None,
        *,
        serial=False,
        n_workers=LOCAL_WORKERS,
        say=None,
        preload=(),
        auto=True,
    ):
        if scheduler is not None and str(scheduler).strip().lower() in SERIAL_NAMES:
            serial, scheduler = True, None
        if n_workers < 1:
            raise UserError(f"--workers must be >= 1, got {n_workers}")
        self.serial = bool(serial)
        self.scheduler = scheduler
        self.n_workers = int(n_workers)
        self._say = say or (lambda line: None)
        self._client = None
        self._cluster = None
        self._scratch = None
        self._used = False
        self._token = uuid.uuid4().hex
        self.preload = tuple(preload)
        self.auto = bool(auto)
        #: The path the last :meth:`map` took and why (for the progress and the metrics).
        self.path = None

    # ---- life cycle ---------------------------------------------------------------------
    @property
    def where(self) -> str:
        """Human-readable place of the runs (for reports)."""
        if self.serial:
            return "serial (in-process, no Dask)"
        if self.path is not None:
            return self.path
        if self.scheduler:
            return f"Dask scheduler {self.scheduler}"
        return f"local Dask cluster ({self.n_workers} worker processes)"

    @property
    def client(self):
        """The Dask client (started on first use); None when serial."""
        if self.serial:
            return None
        if self._client is None:
            self._start()
        return self._client

    def _start(self):
        import dask
        from distributed import Client, LocalCluster

        if self.scheduler:
            try:
                self._client = Client(self.scheduler, timeout=CONNECT_TIMEOUT, set_as_default=False)
            except (OSError, TimeoutError, ValueError) as e:
                raise UserError(f"--scheduler {self.scheduler}: cannot connect: {e}") from None
            return
        self._say(f"starting a local Dask cluster ({self.n_workers} worker processes)")
        # the workers' logs silenced: a failing run's error comes back to the caller (and
        # is printed once, as ``dsd: error: ...``); their scratch space (spill files, the
        # FMUs they extract) in a directory of ours: removed at close whatever they left
        self._scratch = tempfile.mkdtemp(prefix="dsd_dask_")
        try:
            with (
                dask.config.set(
                    {
                        "distributed.worker.multiprocessing-method": _start_method(self.preload),
                        # the scheduler's and nannies' lock files too
                        "temporary-directory": self._scratch,
                    }
                ),
                warnings.catch_warnings(),
            ):
                # without a dashboard the scheduler still serves its HTTP routes, on 8787 or
                # on a free port with a warning when another cluster holds 8787
                warnings.filterwarnings("ignore", message="Port .* is already in use")
                self._cluster = LocalCluster(
                    n_workers=self.n_workers,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    local_directory=self._scratch,
                    silence_logs=logging.CRITICAL,
                )
            self._client = Client(self._cluster, set_as_default=False)
        except BaseException:
            self.close()
            raise

    def close(self):
        """Release the workers' cached objects, close the client and a local cluster."""
        try:
            if self._client is not None:
                try:
                    self._client.run(release_worker, self._token)
                except Exception:  # a worker gone already: its files went with it
                    pass
                self._client.close()
            if self._cluster is not None:
                self._cluster.close()
                _stop_fork_server()
        finally:
            self._client = self._cluster = None
            if self._used:  # serial runs (chosen or asked for) cached in this process
                release_worker(self._token)
            if self._scratch is not None:
                shutil.rmtree(self._scratch, ignore_errors=True)
                self._scratch = None

    def __enter__(self):
        if self.scheduler:
            _ = self.client  # a wrong address fails now, before any work
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- mapping ------------------------------------------------------------------------
    def choose(self, n: int, cost: float | None) -> bool:
        """Whether ``n`` runs estimated at ``cost`` s in all (in this process) go to the
        workers: always on a scheduler given, never when serial; on the default local cluster
        (not started yet) only when ``LOCAL_STARTUP + cost / workers`` beats ``cost``.  The
        choice and its reason are kept in :attr:`path` and said."""
        if self.serial or self.scheduler or not self.auto or cost is None or self._client:
            return not self.serial
        parallel = LOCAL_STARTUP + cost / self.n_workers
        if cost <= parallel:
            self.path = (
                f"serial in this process: {n} runs estimated at {cost:.1f} s, under the "
                f"local cluster's {LOCAL_STARTUP:g} s start-up + {cost / self.n_workers:.1f} s "
                f"on {self.n_workers} workers"
            )
            self._say(self.path)
            return False
        self.path = (
            f"local Dask cluster ({self.n_workers} worker processes): {n} runs estimated at "
            f"{cost:.1f} s serial, {parallel:.1f} s with its {LOCAL_STARTUP:g} s start-up"
        )
        self._say(self.path)
        return True

    def map(
        self, fn, items, *, context=None, progress=None, labels=None, batch=None, cost=None
    ) -> list:
        """``[fn(context, item) for item in items]``, on the workers, in item order.

        Parameters
        ----------
        fn : picklable top-level function ``fn(context, item)``.
        items : the runs (each picklable, small: shared data belongs in ``context``).
        context : shared data, sent to each worker once.
        progress : callable ``progress(label)`` called as each run finishes, or None.
        labels : one label per item for ``progress`` (default ``"run i"``).
        batch : runs per Dask task (default: 8 tasks per worker).
        cost : estimated seconds of all the runs in this process (e.g. timed on a few of
            them); with it the default local cluster is started only where it is faster
            (:meth:`choose`).

        The first run that raises cancels the others and its exception is raised here.
        """
        items = list(items)
        if labels is None:
            labels = [f"run {i + 1}" for i in range(len(items))]
        tick = progress or (lambda label: None)
        self._used = True
        if not items:
            return []
        if not self.choose(len(items), cost):
            out = []
            prev, _RUNNING.token = _token(), self._token
            try:
                for it, lab in zip(items, labels):
                    out.append(fn(context, it))
                    tick(lab)
            finally:
                _RUNNING.token = prev
            return out
        from distributed import as_completed

        client = self.client
        if batch is None:
            # runs of tens of ms: one Dask task each would spend a few ms of the client's
            # and scheduler's CPU per run on 2 shared cores; 8 batches per worker keep the
            # load balanced and the progress moving
            workers = max(1, sum(client.nthreads().values()))
            batch = max(1, -(-len(items) // (8 * workers)))
        chunks = [list(range(i, min(i + batch, len(items)))) for i in range(0, len(items), batch)]
        # the context as one future under a key of its own: a dict scattered as it is puts each
        # value under its dict key ("models", "data"...), which two campaigns on one scheduler
        # share, and one's cancel at its end took the other's runs' input away ("lost
        # dependencies", seen in CI)
        (ctx,) = client.scatter([context], broadcast=True, hash=False)
        futs = client.map(
            _apply_batch,
            [[items[i] for i in c] for c in chunks],
            fn=fn,
            context=ctx,
            token=self._token,
            pure=False,
        )
        index = {f.key: k for k, f in enumerate(futs)}
        out = [None] * len(items)
        try:
            for f in as_completed(futs, loop=client.loop):
                k = index[f.key]
                for i, r in zip(chunks[k], f.result()):  # re-raises a run's exception
                    out[i] = r
                    tick(labels[i])
        except BaseException:
            client.cancel(futs)
            raise
        finally:
            client.cancel(ctx)
        return out


def _start_method(preload=()) -> str:
    """How the local workers start: from a fork server where there is one, unless the Dask
    config asks for another method than its default ``spawn``.

    Spawned workers import the runs' modules again: 3.4 s of CPU each for ``dsd validate``'s
    (python-control, matplotlib, numba caches), measured 12.8 s against 1.3 s of wall time for
    a 9-run campaign on the shared 2 cores.  Forking this process directly is fast but unsafe:
    it is multi-threaded (Dask's event loop, numba, tqdm), and a child forked while another
    thread holds a lock hangs for ever (seen once in the test suite).  A fork server is a fresh
    single-threaded process that imports those modules once (:data:`PRELOAD` and the
    campaign's own ``preload``); workers forked from it start in milliseconds with them
    imported.
    """
    import multiprocessing

    import dask

    method = dask.config.get("distributed.worker.multiprocessing-method", "spawn")
    if method == "spawn" and "forkserver" in multiprocessing.get_all_start_methods():
        _preload_fork_server([*PRELOAD, *preload])
        return "forkserver"
    return method


#: Modules the fork server imports before it forks workers, whatever the runs are (a campaign
#: adds its own with ``preload``).
PRELOAD = ["distributed", "numpy", "pandas", "scipy", "numba", "fmpy", "fmpy.fmi2"]


def _stop_fork_server() -> None:
    """Stop the fork server with the cluster: no process of ours outlives the command."""
    import multiprocessing.forkserver as fs

    stop = getattr(fs._forkserver, "_stop", None)  # private, present in CPython 3.8-3.13
    if stop is not None:
        stop()


def _preload_fork_server(modules) -> None:
    import multiprocessing

    import dask
    import distributed.utils as du

    # distributed sets its own preload list the first time it makes a forkserver context:
    # let it, then replace the list with ours (which includes it), before the server starts
    with dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"}):
        du.get_mp_context()
    multiprocessing.get_context("forkserver").set_forkserver_preload(list(modules))


# ---- worker side ------------------------------------------------------------------------
# Per process (a Dask worker, or this one when serial), per campaign: a shared cluster may
# serve several commands at once, each releases only what its own runs cached.
_LOCK = threading.RLock()
_CACHE = {}  # (campaign token, key) -> object
_FILES_DIRS = {}  # campaign token -> directory of its worker files
_RUNNING = threading.local()  # the campaign token of the batch this thread runs


def _apply_batch(items, fn, context, token):
    _RUNNING.token = token
    try:
        return [fn(context, it) for it in items]
    finally:
        _RUNNING.token = None


def _token():
    return getattr(_RUNNING, "token", None)


def _files_dir(token) -> Path:
    with _LOCK:
        if token not in _FILES_DIRS:
            base = None
            # on a Dask worker: its own local directory (removed with the worker).  A process
            # that never imported distributed is no worker: not importing it here saves the
            # serial campaigns its 0.4 s
            dist = sys.modules.get("distributed")
            if dist is not None:
                try:
                    base = dist.get_worker().local_directory
                except ValueError:
                    pass
            _FILES_DIRS[token] = Path(tempfile.mkdtemp(prefix="dsd_files_", dir=base))
        return _FILES_DIRS[token]


def worker_file(name: str, data: bytes) -> Path:
    """A local file holding ``data`` on this worker (written once per content), named
    ``name`` inside a directory of its own: how an FMU or a log reaches a worker that does not
    share the client's file system."""
    digest = hashlib.sha256(data).hexdigest()[:16]
    token = _token()

    def make():
        d = _files_dir(token) / digest
        d.mkdir(exist_ok=True)
        p = d / Path(name).name
        p.write_bytes(data)
        return p

    return worker_cached(("file", digest, name), make)


def worker_cached(key, make):
    """``make()`` once per worker process, campaign and ``key`` (closed by
    :func:`release_worker` at the campaign's end)."""
    k = (_token(), key)
    with _LOCK:
        if k not in _CACHE:
            _CACHE[k] = make()
        return _CACHE[k]


def release_worker(token=None) -> int:
    """Close the objects cached for campaign ``token`` and remove its worker files in this
    process; their number."""
    with _LOCK:
        keys = [k for k in _CACHE if k[0] == token]
        objs = [_CACHE.pop(k) for k in keys]
        d = _FILES_DIRS.pop(token, None)
    for obj in objs:
        close = getattr(obj, "close", None)
        if callable(close):
            try:
                close()
            except Exception:
                pass
    if d is not None:
        shutil.rmtree(d, ignore_errors=True)
    return len(keys)


# ---- command line -----------------------------------------------------------------------
