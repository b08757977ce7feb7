"""Closed-loop records of the project's own controller (issue 11): ``[controller] kind =
"backstepping"``.

The records are made here by running :class:`controllers.backstepping.Backstepping` (built
from a controller model 10-30 % off the truth, as a rig's first model is) against the Python
plant of the true fixed-ratio axis (:class:`controllers.closed_loop.PythonPlant`, stick/slip
dry friction, quantised encoder) while it tracks planned moves; the rig file names the model
file and each log's trajectory.  Checked against the simulated truth: the plugin's loop
(:mod:`controllers.didim_loop`, found by sysid through its entry point) reproduces the run,
DIDIM recovers the inertia and the dry friction, the held-out record simulated in closed
loop fits; without the plugin registered, and on bad input, a clear error naming file and
key."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from controllers.backstepping import Backstepping
from controllers.closed_loop import PythonPlant, run_closed_loop
from controllers.planner import plan_move
from dsd_cli.main import main
from dsd_fmu.params import load_params, save_params
from sysid import closed_loop
from sysid.errors import IdentificationError
from sysid.identification import identify, read_logs, smooth_logs
from sysid.model import theta_of
from sysid.rig import load_rig
from sysid.synth import CLOSED_LOOP_RIG, closed_loop_truth

K2 = (66.0 * 3.0) ** 2  # (K_G K_D)^2: the link's inertia at the motor shaft
#: The runs: rest-to-rest moves planned by ``dsd plan`` (target rad, u_max V), one per log
#: (the controller tracks one planned move); the last is held out.
MOVES = [(20.0, 6.0), (-15.0, 9.0), (10.0, 4.0), (-25.0, 7.0), (30.0, 9.5), (-20.0, 5.0)]
SETTLE = 0.4  # s logged after the move's end
LEAD = 0.2  # s logged at rest before the move starts: the trajectory's t = 0 at 0.2 s
START = 0.5  # the second log's time column starts at 0.5 s: its trajectory's t = 0 at 0.7 s

RIG = CLOSED_LOOP_RIG.split("[controller]")[0].replace("input_delay = 1", "input_delay = 0") + (
    """[controller]
kind = "backstepping"
model = "controller_model.toml"
governor = false
trajectory = { file = "plans/move1.csv", start = 0.2 }
[controller.trajectories]
"bs2.csv" = { file = "plans/move2.csv", start = 0.7 }
"bs3.csv" = { file = "plans/move3.csv", start = 0.2 }
"bs4.csv" = { file = "plans/move4.csv", start = 0.2 }
"bs5.csv" = { file = "plans/move5.csv", start = 0.2 }
"bs6.csv" = { file = "plans/move6.csv", start = 0.2 }
"""
)


def controller_model(p):
    """The model the controller ran with: the truth 10-30 % off."""
    m, r = p.motor, p.regime1
    return p.with_values(
        {
            "motor.J_M": 1.15 * m.J_M,
            "link.regime1.J": 0.9 * r.J,
            "link.regime1.b": 1.3 * r.b,
            "link.regime1.M_FR": 0.8 * r.M_FR,
        }
    )


class Delayed:
    """The controller started ``lead`` s before the trajectory's t = 0 (its clock, as
    :meth:`Backstepping.step` reads it, runs from ``-lead``)."""

    def __init__(self, c, lead):
        self.c, self.lead, self.name = c, lead, c.name

    def step(self, t, counts):
        u = self.c.step(t - self.lead, counts)
        self.saturated, self.phi_hat, self.omega_hat = (
            self.c.saturated,
            self.c.phi_hat,
            self.c.omega_hat,
        )
        return u


def write_rig(d: Path):
    """The truth, the rig directory (rig, model, plans, logs ``bs1..5.csv``) and the runs:
    each move planned on the controller's model (as ``dsd plan --params
    controller_model.toml --to X --u-max U -o plans/moveN.csv`` does), run by the
    backstepping controller against the true plant, logged."""
    p = closed_loop_truth()
    model = controller_model(p)
    (d / "plans").mkdir(exist_ok=True)
    save_params(model, d / "controller_model.toml")
    runs = []
    for s, (target, u_max) in enumerate(MOVES, 1):
        tr = plan_move(model, 0.0, target, u_max)
        tr.save(d / "plans" / f"move{s}.csv")
        c = Backstepping(model, tr, governor=False)
        r = run_closed_loop(
            Delayed(c, LEAD), PythonPlant(p), tr, model, t_end=LEAD + tr.t_final + SETTLE
        )
        k = len(r.t) - 1  # the last sample has no voltage
        shift = START if s == 2 else 0.0
        pd.DataFrame(
            {"time": r.t[:k] + shift, "voltage": r.u[:k], "encoder": r.encoder[:k]}
        ).to_csv(d / f"bs{s}.csv", index=False)
        runs.append(r)
    (d / "rig.toml").write_text(RIG)
    return p, [d / f"bs{s}.csv" for s in range(1, len(MOVES) + 1)], runs


@pytest.fixture(scope="module")
def rig_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("bs")
    p, paths, runs = write_rig(d)
    return d, p, paths, runs


def true_theta(p, names):
    """The per-volt values of the truth as a fixed-ratio fit has them (rotor and load one
    inertia, the viscous terms one)."""
    th = theta_of(p)
    g2 = 1.0 / p.geometry.K_D**2
    full = {"a_M": th["a_M"] + th["a_J1"] * g2, "c_M": th["c_M"] + th["c_b1"] * g2}
    full.update({"c_F1": th["c_F1"], "a_J1": 0.0, "c_b1": 0.0, "u0": 0.0})
    assert set(names) <= set(full)
    return full


def test_the_loop_simulated_is_the_run(rig_dir):
    """The plugin's loop with the true parameters from the smoothed start reproduces the
    recorded run (the real controller against the real plant): angle and voltage, from the
    start and from the middle of a record (the controller's history replayed from the logged
    counts)."""
    d, p, paths, runs = rig_dir
    rig = load_rig(d / "rig.toml")
    assert rig.controller.kind == "backstepping"
    logset = read_logs(paths, rig=rig)
    sm = smooth_logs(logset, rig)
    recs = closed_loop.records(logset.logs, sm.states, sm.voltages, rig)
    assert all(r.ref is None for r in recs)  # no reference column needed
    th = true_theta(p, ["a_M", "c_M", "c_F1"])
    P0 = rig.template().vector()
    for rec, run in zip(recs, runs):
        n = len(rec.t)
        phi, om, u = closed_loop.simulate_record(th, P0, rec, rig.controller, 0)
        # against the true states of the run (the angle in the encoder's frame)
        e_phi = (phi - run.phi[:n]) / rec.count
        assert np.sqrt(np.mean(e_phi**2)) < 10.0  # counts: where it rests in stiction differs
        moving = np.abs(run.omega[:n]) > 20.0
        assert np.sqrt(np.mean((om - run.omega[:n])[moving] ** 2)) < 0.02 * np.sqrt(
            np.mean(run.omega[:n][moving] ** 2)
        )
        assert np.sqrt(np.mean((u - rec.u_logged) ** 2)) < 0.25  # V, of up to 12 V
        a = int(np.argmax(np.abs(run.omega[:n])))  # mid-move, at full speed
        phi2, _, u2 = closed_loop.simulate_record(th, P0, rec, rig.controller, 0, a, n)
        assert abs(phi2[0] - run.phi[a]) < 3 * rec.count
        assert np.sqrt(np.mean((u2 - rec.u_logged[a:]) ** 2)) < 0.25
        # the controller replayed on the logged counts gives the logged voltage (the time stamps
        # as the CSV holds them)
        assert u2[0] == pytest.approx(rec.u_logged[a], abs=1e-6)


@pytest.fixture(scope="module")
def identified(rig_dir):
    d, p, paths, _ = rig_dir
    return p, identify(paths[:-1], load_rig(d / "rig.toml"), starts=1, validate_paths=paths[-1:])


def _errors(res, p, method):
    t = res.to_pandas().set_index("name")
    J = (
        t.loc["motor.J_M", f"{method}_estimate"]
        + t.loc["link.regime1.J", f"{method}_estimate"] / K2
    )
    return {
        "J": J / (p.motor.J_M + p.regime1.J / K2) - 1,
        "M_FR": t.loc["link.regime1.M_FR", f"{method}_estimate"] / p.regime1.M_FR - 1,
    }


@pytest.mark.slow  # DIDIM's identification of the backstepping records (the benchmark's case)
def test_didim_with_backstepping_recovers_the_truth(identified):
    """DIDIM (the loop simulated with the declared backstepping controller, its own model
    10-30 % off) recovers the true inertia and dry friction; so does the reported estimate;
    the held-out record simulated in closed loop fits."""
    p, res = identified
    assert set(res.choice.scores) == {"inverse", "output_error", "didim"}
    err = _errors(res, p, "didim")
    assert abs(err["J"]) < 0.01 and abs(err["M_FR"]) < 0.03, err
    rep = _errors(res, p, res.choice.method)
    assert abs(rep["J"]) < 0.01 and abs(rep["M_FR"]) < 0.03, (res.choice.method, rep)
    t = res.to_pandas().set_index("name")
    row = t.loc["link.regime1.M_FR"]
    assert (
        row["didim_ci95_low"] < p.regime1.M_FR < row["didim_ci95_high"] or abs(err["M_FR"]) < 0.005
    )
    assert abs(t.loc["offset.M_0", "didim_estimate"]) < 0.01 * p.regime1.M_FR / 3.0
    v = res.validation[0]
    assert v.closed_loop_fit_position > 99.5 and v.closed_loop_fit_voltage > 80.0, v
    ident = res.params.identification
    assert ident["choice"]["method"] == res.choice.method
    assert {"inverse", "output_error", "didim"} <= set(ident["link"]["regime1"]["M_FR"])


@pytest.mark.slow  # the whole identification with DIDIM through the command
def test_cli_identifies_from_backstepping_records(rig_dir, tmp_path, capsys):
    d, p, paths, _ = rig_dir
    out = tmp_path / "identified.toml"
    rc = main(
        ["identify", *map(str, paths[:-1]), "--rig", str(d / "rig.toml"), "-o", str(out)]
        + ["--starts", "1", "--quiet"]
    )
    assert rc == 0, capsys.readouterr().err
    q = load_params(out)
    J = q.motor.J_M + q.regime1.J / K2
    assert J == pytest.approx(p.motor.J_M + p.regime1.J / K2, rel=0.01)
    assert q.regime1.M_FR == pytest.approx(p.regime1.M_FR, rel=0.03)
    assert q.identification["choice"]["method"] in ("output_error", "didim")


def test_sysid_without_the_plugin_names_the_kind(rig_dir, monkeypatch, tmp_path, capsys):
    """With no plugin registered (sysid alone: nothing in the entry-point group), a rig
    declaring kind = "backstepping" is refused naming the kind, the group and what is
    available; exit code 2 from the CLI, nothing written."""
    d, _, paths, _ = rig_dir
    monkeypatch.setattr(closed_loop.metadata, "entry_points", lambda **kw: [])
    monkeypatch.setattr(closed_loop, "_LOOPS", {})
    assert closed_loop.loop_kinds() == ["pd"]
    with pytest.raises(IdentificationError) as e:
        load_rig(d / "rig.toml")
    msg = str(e.value)
    assert str(d / "rig.toml") in msg and "'backstepping'" in msg
    assert "dsd.loop_controllers" in msg and "must be one of 'pd'" in msg
    out = tmp_path / "o.toml"
    rc = main(["identify", str(paths[0]), "--rig", str(d / "rig.toml"), "-o", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists() and "backstepping" in err


def test_the_plugin_is_found_by_its_entry_point():
    assert "backstepping" in closed_loop.loop_kinds()
    from controllers.didim_loop import BacksteppingLoop

    assert closed_loop.loop_kind("backstepping") is BacksteppingLoop


def _fails(d, capsys, rig_text, logs, *match):
    (d / "bad.toml").write_text(rig_text)
    out = d / "out.toml"
    rc = main(
        ["identify", *map(str, logs), "--rig", str(d / "bad.toml"), "-o", str(out), "--quiet"]
    )
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists(), err
    assert err.startswith("dsd: error: ") and err.count("\n") == 1, err
    assert str(d / "bad.toml") in err, err
    for m in match:
        assert m in err, err


def test_bad_input_names_file_and_key(rig_dir, capsys):
    d, _, paths, _ = rig_dir
    logs = paths[:1]
    _fails(
        d,
        capsys,
        RIG.replace('model = "controller_model.toml"\n', ""),
        logs,
        "'controller.model' is missing",
    )
    _fails(
        d,
        capsys,
        RIG.replace("controller_model.toml", "nope.toml"),
        logs,
        "'controller.model'",
        "nope.toml",
        "no such file",
    )
    bad = load_params(d / "controller_model.toml")
    (d / "bad_model.toml").write_text(
        (d / "controller_model.toml")
        .read_text()
        .replace(f"k1 = {bad.backstepping.k1!r}", "k1 = -1.0")
    )
    _fails(
        d,
        capsys,
        RIG.replace("controller_model.toml", "bad_model.toml"),
        logs,
        "'controller.model'",
        "k1",
    )
    _fails(
        d,
        capsys,
        RIG.replace("plans/move1.csv", "plans/none.csv"),
        logs,
        "controller.trajectory",
        "none.csv",
    )
    _fails(
        d,
        capsys,
        RIG.replace('"plans/move3.csv"', '"plans/x.csv"'),
        logs,
        'controller.trajectories."bs3.csv"',
        "x.csv",
    )
    _fails(
        d,
        capsys,
        RIG.replace("start = 0.7", "begin = 0.7"),
        logs,
        "unknown key 'begin'",
        'controller.trajectories."bs2.csv"',
    )
    _fails(
        d,
        capsys,
        RIG.replace("start = 0.7", 'start = "late"'),
        logs,
        'controller.trajectories."bs2.csv".start',
    )
    _fails(
        d,
        capsys,
        RIG.replace('kind = "backstepping"', 'kind = "backstepping"\nkp = 60.0'),
        logs,
        "unknown key 'controller.kp'",
        "model, trajectory, trajectories",
    )
    _fails(
        d,
        capsys,
        RIG.replace('kind = "backstepping"', 'kind = "backsteping"'),
        logs,
        "'controller.kind' must be one of 'pd', 'backstepping'",
        "got 'backsteping'",
    )
    # no trajectory at all, or none for a log
    no_traj = RIG.split("trajectory =")[0]
    _fails(d, capsys, no_traj, logs, "'controller.trajectory' is missing")
    only3 = no_traj + '[controller.trajectories]\n"bs3.csv" = "plans/move3.csv"\n'
    _fails(
        d,
        capsys,
        only3,
        logs,
        "no trajectory for the log bs1.csv",
        'controller.trajectories."bs1.csv"',
    )
    # a trajectory that is not one
    (d / "plans" / "broken.csv").write_text("time,phi\n0,1\n")
    _fails(
        d,
        capsys,
        RIG.replace("plans/move1.csv", "plans/broken.csv"),
        logs,
        "controller.trajectory",
        "missing trajectory columns",
    )
    # the controller's model on another encoder than the rig's
    other = d / "other_encoder.toml"
    other.write_text((d / "controller_model.toml").read_text().replace("ppr = 2000", "ppr = 1000"))
    _fails(
        d,
        capsys,
        RIG.replace("controller_model.toml", "other_encoder.toml"),
        logs,
        "'controller.model'",
        "counts per revolution",
    )


def test_trajectory_time_offset_matters(rig_dir):
    """The second log's time column starts at 0.5 s and its move 0.2 s later: with its
    ``start`` (0.7 s) the loop reproduces it, with the others' (0.2 s) it does not (so
    ``start`` is used, and needed)."""
    d, p, paths, _ = rig_dir
    th = true_theta(p, ["a_M", "c_M", "c_F1"])
    rms = {}
    for start in (START + LEAD, LEAD):
        (d / f"rig_{start}.toml").write_text(RIG.replace("start = 0.7", f"start = {start}"))
        rig = load_rig(d / f"rig_{start}.toml")
        logset = read_logs(paths[1:2], rig=rig)
        sm = smooth_logs(logset, rig)
        recs = closed_loop.records(logset.logs, sm.states, sm.voltages, rig)
        rms[start] = closed_loop.closed_loop_rms(
            th, rig.template().vector(), recs, rig.controller, 0
        )[1]  # counts
    assert rms[START + LEAD] < 2.0 and rms[LEAD] > 100.0, rms


def measure(offset=True, governor=False):
    """The errors against the truth of every method (the docs/sysid.md table): ``python
    tests/test_sysid_backstepping_records.py [--no-offset] [--governor]``."""
    import tempfile
    import time

    global RIG
    rig_text = RIG
    if not offset:
        RIG = RIG.replace("offset = true", "offset = false")
    if governor:
        RIG = RIG.replace("governor = false\n", "")
    real = Backstepping.__init__
    Backstepping.__init__ = lambda self, *a, **k: real(self, *a, **{**k, "governor": governor})
    try:
        d = Path(tempfile.mkdtemp())
        p, paths, _ = write_rig(d)
        t0 = time.perf_counter()
        res = identify(paths[:-1], load_rig(d / "rig.toml"), starts=1, validate_paths=paths[-1:])
        wall = time.perf_counter() - t0
    finally:
        RIG = rig_text
        Backstepping.__init__ = real
    t = res.to_pandas().set_index("name")
    print(f"offset {offset}, governor {governor}: {wall:.1f} s, reported {res.choice.method}")
    print(f"  {res.choice.reason}")
    print(
        "| method | J | M_FR1 | b_1 | held-out loop voltage (V) | held-out open-loop segments "
        "(counts) |\n|---|---|---|---|---|---|"
    )
    crit = {c.key: c.scores for c in res.choice.criteria}
    for m in ("inverse", "output_error", "didim"):
        err = _errors(res, p, m)
        b = t.loc["link.regime1.b", f"{m}_estimate"] / p.regime1.b - 1
        print(
            f"| {m} | {100 * err['J']:+.3f} % | {100 * err['M_FR']:+.2f} % | {100 * b:+.0f} % "
            f"| {crit['closed_loop_voltage'][m]:.3g} | {crit['open_loop_segments'][m]:.3g} |"
        )
    v = res.validation[0]
    print(
        f"held-out {v.name} in closed loop: position fit {v.closed_loop_fit_position:.3f} %, "
        f"voltage fit {v.closed_loop_fit_voltage:.1f} % (RMS {v.closed_loop_rms_voltage:.3g} V)"
    )


if __name__ == "__main__":
    import sys

    measure(offset="--no-offset" not in sys.argv, governor="--governor" in sys.argv)
