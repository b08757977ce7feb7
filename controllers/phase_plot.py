"""Phase-plane figure like the paper's Figs. 5-7: ``+-u_max`` trajectories, the switching
curve gamma = gamma+ U gamma- and the time-optimal path of a plan.

Each family member is a full constant-voltage trajectory through a rest point ``(phi_c, 0)``:
the part before the rest point is integrated backwards in time, the part after it forwards
(:func:`controllers.planner.integrate_arc`), so the friction sign is right on each side.
Solid: ``+u_max``; dashed: ``-u_max`` (the paper's convention).  The members through the
target are gamma+ (``+u_max``, lower half plane) and gamma- (``-u_max``, upper half plane).

Examples
--------
>>> from dsd_fmu.params import nominal
>>> fig = phase_plane_figure(nominal(), regime=2, n_family=3)
>>> [a.get_xlabel() for a in fig.axes]
['rotor angle phi (rad)']
"""

from __future__ import annotations

import numpy as np

from .planner import integrate_arc, plan
from .switching import switching_curve
from .trajectory import Trajectory

__all__ = ["phase_plane_figure", "constant_voltage_trajectory"]


def constant_voltage_trajectory(params, phi_c, u, phi_range, n=400):
    """``(phi, omega)`` of the trajectory under constant ``u`` through rest at ``phi_c``.

    It arrives at rest moving against ``u`` and leaves in the direction of ``u``; both parts
    stop at the ends of ``phi_range`` (or after 2 s).
    """
    lo, hi = phi_range
    d = 1.0 if u > 0 else -1.0
    # before the rest point it moves with sign -d (decelerated by u); after it, with sign d
    before = integrate_arc(
        params,
        phi_c,
        0.0,
        u,
        -d,
        stop_phi=lo if d < 0 else hi,
        stop_at_zero=False,
        backward=True,
        t_end=-2.0,
        rtol=1e-8,
        atol=1e-10,
    )
    after = integrate_arc(
        params,
        phi_c,
        0.0,
        u,
        d,
        stop_phi=hi if d > 0 else lo,
        stop_at_zero=False,
        t_end=2.0,
        rtol=1e-8,
        atol=1e-10,
    )
    yb = before(np.linspace(before.t1, 0.0, n))
    ya = after(np.linspace(0.0, after.t1, n))
    return np.concatenate([yb[0], ya[0]]), np.concatenate([yb[1], ya[1]])


def phase_plane_figure(
    params,
    regime=1,
    trajectory: Trajectory | None = None,
    *,
    u_max=None,
    n_family=7,
    ax=None,
    title=None,
    inset=True,
):
    """Phase-plane plot of a time-optimal move (matplotlib Figure).

    Parameters
    ----------
    params : DriveParams
    regime : the paper's move through this regime (used when ``trajectory`` is None).
    trajectory : a plan from :func:`controllers.planner.plan` / ``plan_move`` to draw.
    u_max : voltage bound of the families (default: the plan's).
    n_family : number of rest points of each ``+-u_max`` family across the move.
    ax : draw into this Axes instead of a new figure.
    title : axes title (default: regime and u_max).
    inset : add a zoom on the end of the move (switch point, gamma, target).
    """
    # a Figure without pyplot: no global backend state, works headless and in notebooks
    from matplotlib.figure import Figure

    tr = trajectory if trajectory is not None else plan(params, regime=regime, u_max=u_max)
    m = tr.meta
    u_max = m["u_max"] if u_max is None else float(u_max)
    phi0, phi1 = m["phi0"], m["phi_final"]
    lo, hi = min(phi0, phi1), max(phi0, phi1)
    pad = 0.1 * (hi - lo)
    rng = (lo - pad, hi + pad)
    if ax is None:
        fig = Figure(figsize=(10, 5.5), layout="constrained")
        ax = fig.subplots()
    else:
        fig = ax.figure
    w_peak = float(np.max(np.abs(tr.omega)))
    for k, phi_c in enumerate(np.linspace(rng[0], rng[1], n_family)):
        for u, style, color in ((u_max, "-", "tab:blue"), (-u_max, "--", "tab:red")):
            x, y = constant_voltage_trajectory(params, phi_c, u, rng)
            ax.plot(
                x,
                y,
                style,
                color=color,
                lw=0.8,
                alpha=0.6,
                label=(f"u = {u:+g} V" if k == 0 else None),
            )
    curve = switching_curve(params, m["phi_target"], u_max, phi_range=rng)
    ax.plot(*curve.minus, color="k", lw=2.2, label=r"$\gamma_-$ (reach target with $-u_{max}$)")
    ax.plot(*curve.plus, color="0.45", lw=2.2, label=r"$\gamma_+$ (reach target with $+u_{max}$)")
    ax.plot(
        tr.phi,
        tr.omega,
        color="tab:green",
        lw=2.5,
        alpha=0.9,
        label=f"optimal path {m['sequence']} V, T = {m['t_final']:.4f} s",
    )
    ps, ws = m["switch_state"]
    ax.plot(
        [ps], [ws], "o", color="tab:green", mec="k", label=f"switch at t = {m['t_switch']:.4f} s"
    )
    ax.plot([phi0], [0], "s", color="k", label="start")
    ax.plot([phi1], [0], "*", color="k", ms=12, label="target")
    ax.set_xlim(*rng)
    ax.set_ylim(-1.3 * w_peak, 1.3 * w_peak)
    ax.axhline(0, color="0.7", lw=0.6)
    ax.set_xlabel("rotor angle phi (rad)")
    ax.set_ylabel("rotor speed omega (rad/s)")
    reg = m.get("regime")
    ax.set_title(title or f"Time-optimal move, regime {reg}, u_max = {u_max:g} V")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    ax.grid(alpha=0.3)
    if inset:
        # the end of the move, where the switch happens, is a thin sliver at full scale
        ins = ax.inset_axes([0.36, 0.3, 0.28, 0.4])
        half = 1.5 * abs(phi1 - ps)
        for x, y, kw in (
            (*curve.minus, dict(color="k", lw=1.8)),
            (*curve.plus, dict(color="0.45", lw=1.8)),
            (tr.phi, tr.omega, dict(color="tab:green", lw=2.0)),
        ):
            ins.plot(x, y, **kw)
        ins.plot([ps], [ws], "o", color="tab:green", mec="k")
        ins.plot([phi1], [0], "*", color="k", ms=10)
        ins.set_xlim(phi1 - half, phi1 + half)
        ins.set_ylim(-1.2 * abs(ws), 1.2 * abs(ws))
        ins.axhline(0, color="0.7", lw=0.6)
        ins.set_title("near the target", fontsize=7)
        ins.tick_params(labelsize=6)
    return fig
