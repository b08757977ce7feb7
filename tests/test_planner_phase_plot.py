"""The phase-plane figure (paper Figs. 5-7) draws what it says it draws."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from controllers.phase_plot import constant_voltage_trajectory, phase_plane_figure  # noqa: E402
from controllers.planner import plan  # noqa: E402
from dsd_fmu.dynamics import omega_dot  # noqa: E402


def test_figure_contains_curve_plan_and_families(nominal):
    tr = plan(nominal, regime=2)
    fig = phase_plane_figure(nominal, trajectory=tr, n_family=3)
    ax = fig.axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    opt = next(v for k, v in lines.items() if k.startswith("optimal path"))
    np.testing.assert_array_equal(opt.get_xdata(), tr.phi)
    gm = next(v for k, v in lines.items() if k.startswith(r"$\gamma_-$"))
    gp = next(v for k, v in lines.items() if k.startswith(r"$\gamma_+$"))
    # regime 2 moves backwards: the plan ends on gamma+ (omega < 0, decelerated by +u_max)
    assert np.all(gp.get_ydata()[1:] < 0) and np.all(gm.get_ydata()[:-1] > 0)
    solid = [ln for ln in ax.get_lines() if ln.get_linestyle() == "-" and ln.get_alpha() == 0.6]
    dashed = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
    assert len(solid) == len(dashed) == 3
    sw = next(v for k, v in lines.items() if k.startswith("switch at"))
    assert sw.get_xdata()[0] == pytest.approx(tr.meta["switch_state"][0])


@pytest.mark.parametrize("u", [10.8, -10.8])
def test_constant_voltage_trajectory_through_rest(nominal, u):
    """Through rest at phi_c it arrives moving against u and leaves along u; far from the
    rest point it settles at the steady speed (the paper's lines x2 = +-c1)."""
    x, y = constant_voltage_trajectory(nominal, 0.0, u, (-100.0, 100.0))
    rest = np.flatnonzero(y == 0.0)  # the rest point ends one part, starts the other
    assert rest.size == 2 and rest[1] == rest[0] + 1
    assert np.all(np.abs(x[rest]) < 1e-9)
    d = np.sign(u)
    assert np.all(np.sign(y[: rest[0]]) == -d) and np.all(np.sign(y[rest[1] + 1 :]) == d)
    acc0 = abs(float(omega_dot(0.0, d * 1e-300, u, nominal)))
    acc_end = abs(float(omega_dot(x[-1], y[-1], u, nominal)))
    assert acc_end < 1e-2 * acc0  # quasi-steady: the link terms still vary with phi
