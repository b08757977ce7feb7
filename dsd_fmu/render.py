"""Report figures rendered by worker processes while the command goes on (issue 22).

Rendering (matplotlib's draw and the PNG encoding) is most of a report's time, and it runs one
figure after another on one core.  Inside ``with dsd_fmu.plotstyle.rendering():``,
:func:`dsd_fmu.plotstyle.figure_html` pickles the figure it is given, hands the pickle to a
pool of worker processes and returns a marker in its place; :func:`dsd_fmu.plotstyle.page`
puts each rendered ``<figure>`` where its marker stands, waiting for those not yet done.
Meanwhile the command builds its next figure or computes on.  Outside such a block (a library
call, a test) every figure renders inline, as before.  The bytes are the same either way: a
figure's pickle renders as the figure does (``tests/test_render.py``).  This module holds the
pool and the markers; :mod:`dsd_fmu.plotstyle` says how a figure is drawn.

Why each choice, in one line:

* **processes, spawned**: matplotlib holds the GIL while it draws, and a fresh interpreter
  inherits no thread or lock of this one (a fork of a multi-threaded process can hang);
* **a worker that fails** leaves its figure to this process, rendered inline from the same
  pickle: a page is never short of a figure, and a figure that cannot render raises here;
* ``DSD_RENDER_WORKERS``: the number of workers (default: the CPUs this process may use, at
  most :data:`MAX_WORKERS`; 0 renders inline).

Examples
--------
>>> with rendering(bytes, workers=0) as r:   # no workers: the block renders inline
...     r is None
True
"""

from __future__ import annotations

import contextlib
import os
import pickle
import re
from concurrent.futures import TimeoutError
from concurrent.futures.process import BrokenProcessPool

__all__ = ["MAX_WORKERS", "Renderer", "rendering", "active", "resolve", "default_workers"]

#: Most worker processes a command starts (each imports matplotlib: about 0.4 s of CPU).
MAX_WORKERS = 4
#: How often a wait for a figure checks that the pool still has a live worker (s).
POLL = 1.0
#: A figure's place in a page while it renders (its number in the renderer).
_MARKER = re.compile(r"<!--dsd-figure (\d+)-->")
_ACTIVE: Renderer | None = None


def default_workers() -> int:
    """``DSD_RENDER_WORKERS`` if set, else the CPUs this process may use (at most
    :data:`MAX_WORKERS`); one CPU renders inline (a worker would only take turns with us)."""
    env = os.environ.get("DSD_RENDER_WORKERS", "").strip()
    if env:
        try:
            return max(0, int(env))
        except ValueError:
            raise ValueError(
                f"DSD_RENDER_WORKERS must be a whole number of worker processes, got {env!r}"
            ) from None
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return min(cpus, MAX_WORKERS) if cpus > 1 else 0


def _render(draw, data: bytes) -> bytes:
    return draw(pickle.loads(data))


class Renderer:
    """The figures of one command: a process pool, and per figure its pickle and future.

    Parameters
    ----------
    workers : number of worker processes.
    draw : ``draw(fig) -> bytes``, a module-level function (a worker imports it by name).
    warm : run by each worker as it starts (imports, style), or None.

    Attributes
    ----------
    figures : per marker number, ``[future, pickle, caption, alt, src]``.
    token : a name of this renderer, unique (an HTML memo made in its block is its own).
    """

    def __init__(self, workers: int, draw, warm=None):
        import multiprocessing
        import uuid
        from concurrent.futures import ProcessPoolExecutor

        self.workers = int(workers)
        self.draw = draw
        self.figures = []
        self.token = uuid.uuid4().hex  # names this renderer's markers (a memo can check it)
        self._pool = ProcessPoolExecutor(
            self.workers, mp_context=multiprocessing.get_context("spawn"), initializer=warm
        )
        for _ in range(self.workers):  # start every worker now: they warm while we compute
            self._pool.submit(int)

    def submit(self, fig) -> int:
        """Pickle ``fig`` and start its rendering; its number."""
        data = pickle.dumps(fig, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            fut = self._pool.submit(_render, self.draw, data)
        except BrokenProcessPool:  # a worker died: the rest render here (see png)
            fut = None
        self.figures.append([fut, data, None, None, None])
        return len(self.figures) - 1

    def marker(self, fig, caption: str, alt, src) -> str:
        """Start ``fig`` rendering and return its marker for a page."""
        k = self.submit(fig)
        self.figures[k][2:] = [caption, alt, src]
        return f"<!--dsd-figure {k}-->"

    def png(self, k: int) -> bytes:
        """Figure ``k``'s PNG, waiting for its worker (inline if the worker failed or the pool
        has no live worker left to run it)."""
        fut, data = self.figures[k][:2]
        while fut is not None:
            try:
                return fut.result(timeout=POLL)
            except TimeoutError:
                if not self.healthy():
                    break
            except Exception:  # a dead or failed worker: render here, where errors surface
                break
        return _render(self.draw, data)

    def healthy(self) -> bool:
        """The pool can still run work: not marked broken, a worker alive.  (A task submitted
        while a dead worker is being noticed can be left pending for ever: CPython's
        ProcessPoolExecutor marks itself broken outside the lock ``submit`` takes.)"""
        pool = self._pool
        procs = getattr(pool, "_processes", None) or {}
        return not getattr(pool, "_broken", False) and any(p.is_alive() for p in procs.values())

    def close(self) -> None:
        self._pool.shutdown(wait=self.healthy(), cancel_futures=True)


def active() -> Renderer | None:
    """The renderer of the running :func:`rendering` block, or None (render inline)."""
    return _ACTIVE


@contextlib.contextmanager
def rendering(draw, warm=None, workers: int | None = None):
    """Render figures with ``draw`` in ``workers`` processes inside the block (default
    :func:`default_workers`); yields the :class:`Renderer`, or None where it renders inline
    (no workers, or a block already running).  :func:`dsd_fmu.plotstyle.rendering` is this
    with the report style's ``draw`` and ``warm``."""
    global _ACTIVE
    n = default_workers() if workers is None else int(workers)
    if n < 1 or _ACTIVE is not None:
        yield None
        return
    _ACTIVE = r = Renderer(n, draw, warm)
    try:
        yield r
    finally:
        _ACTIVE = None
        r.close()


def resolve(text: str, element) -> str:
    """``text`` with every figure marker replaced by ``element(png, caption, alt, src)``."""
    r = _ACTIVE
    if r is None or "<!--dsd-figure " not in text:
        return text

    def one(m):
        k = int(m.group(1))
        return element(r.png(k), *r.figures[k][2:])

    return _MARKER.sub(one, text)
