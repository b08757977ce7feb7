"""The backstepping controller as a closed-loop record's controller (``kind = "backstepping"``).

A plugin of :mod:`sysid.closed_loop` (the entry-point group ``dsd.loop_controllers`` of
``pyproject.toml``): sysid cannot import the controllers it identifies from, so it finds
this class by name.  With it the closed-loop output-error method (DIDIM) and the closed-loop
validation simulate a record as the project's controller ran it: the plant of the fitted
parameters, :class:`controllers.backstepping.Backstepping` built as it ran (its own model and
gains, the trajectory it tracked) reading the *simulated* encoder.

The rig file::

    [controller]
    kind = "backstepping"
    model = "controller_model.toml"     # the parameter file the controller ran with
    trajectory = "plans/moves.csv"      # the trajectory it tracked (dsd plan -o's CSV)
    governor = true                     # optional: Backstepping(governor=...), predict too
    [controller.trajectories]           # per log (file name): its own, overriding trajectory
    "run2.csv" = "plans/back.csv"
    "run3.csv" = { file = "plans/back.csv", start = 1.5 }

``model`` is a complete parameter file (:func:`dsd_fmu.params.load_params`): the
controller's model, its ``[backstepping]`` gains, ``experiment.u_supply`` (its clip) and
``experiment.sample_rate``; its encoder and sample rate must be the rig's.  A trajectory is
a file name or ``{file, start}``: ``start`` (s, default 0) is the time on the log's time
column at which the trajectory's ``t = 0`` falls (the controller's clock: ``step(t - start,
counts)``).  File names are relative to the rig file.  Why a trajectory file and not the
log's ``reference`` column: the controller feeds forward the planned speed and acceleration
at the middle of each sample (:class:`controllers.backstepping.ReferenceTable`), and a
bang-bang plan's acceleration jumps between samples; differentiating a logged position twice
cannot give that back, the planner's CSV is what the controller read.

The controller runs with :class:`~controllers.backstepping.Backstepping`'s defaults (the
shipped configuration: one-step prediction, governor, the causal Kalman filter) but for the
switches ``governor`` and ``predict`` the rig file states (true or false); it starts at
the log's first sample as at the start of a run (at rest: a log cut by ``from`` after the
controller started begins with its start-up transient).  A simulation from a later sample
``a`` first runs the controller on the logged counts before ``a`` (what it read on the rig),
so its filter and governor are in the state they had.  It reads the simulated angle as the
encoder gives it, in whole counts (``floor``; the record's encoder zero and cell centre
``off`` removed): the controller's logic at rest depends on whether a count changed, so an
unquantised angle (what the PD loop of :mod:`sysid.closed_loop` reads) would not be the
controller that ran.
"""

from __future__ import annotations

import math
from pathlib import Path

import numba
import numpy as np

from dsd_fmu.errors import DsdError
from dsd_fmu.params import load_params
from dsd_fmu.simulate import substep
from sysid.errors import IdentificationError

from .backstepping import Backstepping
from .trajectory import Trajectory

__all__ = ["BacksteppingLoop"]

_KEYS = ("model", "trajectory", "trajectories", "governor", "predict")
#: Switches of :class:`Backstepping` a rig file may state (default: the class's own).
_SWITCHES = ("governor", "predict")


@numba.njit(cache=True)
def _advance(phi, om, u, P, h, nsub):
    for _ in range(nsub):
        phi, om = substep(phi, om, u, 0.0, P, h)
    return phi, om


def _file(v, where: str, src: str, base: Path, what: str) -> str:
    if not isinstance(v, str) or not v.strip():
        raise IdentificationError(f"{src}: '{where}' must be a file name ({what}), got {v!r}")
    p = Path(v)
    p = p if p.is_absolute() else base / p
    if not p.is_file():
        raise IdentificationError(f"{src}: '{where}' = {v!r}: no such file {p} ({what})")
    return str(p)


def _trajectory(v, where: str, src: str, base: Path) -> dict:
    """A trajectory entry: a file name or ``{file, start}``, the file read once to check it."""
    what = "the trajectory the controller tracked, dsd plan -o's CSV"
    if isinstance(v, dict):
        bad = [k for k in v if k not in ("file", "start")]
        if bad:
            raise IdentificationError(
                f"{src}: unknown key '{bad[0]}' in '{where}' (known: file, start)"
            )
        if "file" not in v:
            raise IdentificationError(f"{src}: '{where}' needs file = \"TRAJECTORY.csv\"")
        start = v.get("start", 0.0)
        ok = isinstance(start, (int, float)) and not isinstance(start, bool)
        if not (ok and math.isfinite(start)):
            raise IdentificationError(
                f"{src}: '{where}.start' must be a time in s (the log time of the "
                f"trajectory's t = 0), got {start!r}"
            )
        path = _file(v["file"], f"{where}.file", src, base, what)
    else:
        path, start = _file(v, where, src, base, what), 0.0
    try:
        Trajectory.load(path)
    except DsdError as e:
        raise IdentificationError(f"{src}: '{where}': {e}") from None
    return {"file": path, "start": float(start)}


class BacksteppingLoop:
    """``kind = "backstepping"``: :class:`controllers.backstepping.Backstepping` in the loop
    (the :class:`sysid.closed_loop.LoopController` protocol; see the module docstring)."""

    needs_reference = False

    @classmethod
    def options(cls, table, source, base) -> dict:
        base = Path(base)
        for k in table:
            if k not in _KEYS:
                raise IdentificationError(
                    f"{source}: unknown key 'controller.{k}' for kind = \"backstepping\" "
                    f"(known: {', '.join(_KEYS)})"
                )
        if "model" not in table:
            raise IdentificationError(
                f"{source}: 'controller.model' is missing (kind = \"backstepping\" needs the "
                "parameter file the controller ran with: its model and gains)"
            )
        model = _file(
            table["model"],
            "controller.model",
            source,
            base,
            "the parameter file the controller ran with",
        )
        try:
            load_params(model)
        except DsdError as e:
            raise IdentificationError(f"{source}: 'controller.model': {e}") from None
        default = None
        if "trajectory" in table:
            default = _trajectory(table["trajectory"], "controller.trajectory", source, base)
        per = table.get("trajectories", {})
        if not isinstance(per, dict):
            raise IdentificationError(
                f"{source}: 'controller.trajectories' must be a table of log file names "
                '([controller.trajectories] "run1.csv" = "plan.csv")'
            )
        per = {
            name: _trajectory(v, f'controller.trajectories."{name}"', source, base)
            for name, v in per.items()
        }
        if default is None and not per:
            raise IdentificationError(
                f"{source}: 'controller.trajectory' is missing (kind = \"backstepping\" needs "
                'the trajectory the controller tracked: trajectory = "PLAN.csv", or '
                "[controller.trajectories] per log)"
            )
        switches = {}
        for k in _SWITCHES:
            if k in table:
                if not isinstance(table[k], bool):
                    raise IdentificationError(
                        f"{source}: 'controller.{k}' must be true or false, got {table[k]!r}"
                    )
                switches[k] = table[k]
        return {"model": model, "trajectory": default, "trajectories": per, **switches}

    def __init__(self, spec):
        o = spec.options
        self.model_path = o["model"]
        self.params = load_params(self.model_path)
        self.default = o.get("trajectory")
        self.per_log = dict(o.get("trajectories", {}))
        self.switches = {k: o[k] for k in _SWITCHES if k in o}
        self._traj: dict[str, Trajectory] = {}

    def entry(self, name: str) -> dict | None:
        """The trajectory entry (``file``, ``start``) of log ``name``."""
        return self.per_log.get(name, self.default)

    def trajectory(self, name: str) -> Trajectory:
        f = self.entry(name)["file"]
        if f not in self._traj:
            self._traj[f] = Trajectory.load(f)
        return self._traj[f]

    def check(self, rig, logs) -> None:
        src, p = rig.source, self.params
        if p.encoder.counts_per_rev != rig.counts_per_rev:
            raise IdentificationError(
                f"{src}: 'controller.model' {self.model_path} reads "
                f"{p.encoder.counts_per_rev} counts per revolution, the rig's [encoder] "
                f"{rig.counts_per_rev}: the controller ran on this rig's encoder"
            )
        rate = rig.known.get("experiment.sample_rate")
        if rate is not None and not math.isclose(p.experiment.sample_rate, rate, rel_tol=1e-9):
            raise IdentificationError(
                f"{src}: 'controller.model' {self.model_path} runs at "
                f"{p.experiment.sample_rate:g} Hz, the rig's experiment.sample_rate is {rate:g} Hz"
            )
        for lg in logs:
            if self.entry(lg.name) is None:
                raise IdentificationError(
                    f"{src}: no trajectory for the log {lg.name} ([controller] kind = "
                    '"backstepping" needs the reference each log tracked: '
                    f"'controller.trajectory' or 'controller.trajectories.\"{lg.name}\"')"
                )

    def _controller(self, rec, a: int) -> Backstepping:
        """The controller as it was at sample ``a`` of ``rec``: built (its reference table
        from the record's first sample on, so every sample is on its grid: the values are
        those of a table from t = 0, faster), then run on the logged counts before ``a``."""
        t = rec.t - self.entry(rec.name)["start"]
        c = Backstepping(self.params, self.trajectory(rec.name), t0=float(t[0]), **self.switches)
        if a > 0:
            counts = np.rint(rec.q[:a] / rec.count).astype(np.int64).tolist()
            tl = t[:a].tolist()
            for k in range(a):
                c.step(tl[k], counts[k])
        return c

    def simulate(self, P, u0, rec, a, b, delay, nsub):
        ctrl = self._controller(rec, a)
        t = (rec.t[a:b] - self.entry(rec.name)["start"]).tolist()
        steps = (rec.steps[a:b] / nsub).tolist()
        n = b - a
        phi, om, uc = np.empty(n), np.empty(n), np.empty(n)
        p, o = float(rec.est.phi[a]), float(rec.est.omega[a])
        off, q = float(rec.off), float(rec.count)
        ua_log = rec.u_applied
        step = ctrl.step
        for k in range(n):
            phi[k] = p
            om[k] = o
            u = step(t[k], math.floor((p - off) / q + 0.5))  # the encoder's whole count
            uc[k] = u
            if k + 1 < n:
                if k >= delay:
                    ua = uc[k - delay] + u0
                else:
                    ua = float(ua_log[min(a + k, len(ua_log) - 1)]) + u0
                p, o = _advance(p, o, ua, P, steps[k], nsub)
                if not (math.isfinite(p) and math.isfinite(o)):
                    phi[k + 1 :] = om[k + 1 :] = uc[k + 1 :] = math.nan
                    break
        return phi, om, uc
