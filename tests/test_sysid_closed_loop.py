"""Closed-loop records (issue 11, part 2): a position loop ran while the logs were recorded.

The records come from :func:`sysid.synth.closed_loop_log`: a fixed-ratio axis under the PD
loop the rig file declares (quantised encoder, ``average2`` speed, one-sample delay,
clipping at ``u_limit``), on the model itself or on a plant with what the model lacks
(a flexible load, asymmetric dry friction).  Checked: the records obey the declared law (an
independent evaluation of it on the logged counts), the inverse, output-error and DIDIM
estimates all reported with intervals, the reported one chosen by held-out prediction and
right where the model is, never worse than the inverse estimate where it is not, and bad
input refused naming file and key."""

import html
import math

import numpy as np
import pytest

from dsd_cli.main import main
from dsd_fmu.plotstyle import eng
from sysid.closed_loop import pd_voltage
from sysid.identification import identify
from sysid.rig import ControllerSpec, load_rig
from sysid.synth import CLOSED_LOOP_RIG, Effects, closed_loop_log, closed_loop_truth

M0 = 0.002
K2 = (66.0 * 3.0) ** 2


def _logs(d, effects=None, n=3, duration=12.0, seeds=None, disturbance=0.0):
    p = closed_loop_truth()
    paths = []
    for s in seeds or range(1, n + 1):
        closed_loop_log(
            p, s, duration=duration, effects=effects, offset_torque=M0, disturbance=disturbance
        ).to_csv(d / f"cl{s}.csv", index=False)
        paths.append(d / f"cl{s}.csv")
    (d / "rig.toml").write_text(CLOSED_LOOP_RIG)
    return p, paths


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


def test_records_obey_the_declared_law(tmp_path):
    """The logged voltage is the stated PD law of the logged counts and reference (evaluated
    here sample by sample, independently of the generator), clipped part of the time."""
    p, paths = _logs(tmp_path, n=1, duration=6.0)
    import pandas as pd

    df = pd.read_csv(paths[0])
    spec = ControllerSpec("pd", kp=60.0, kv=0.12, u_limit=10.0)
    q = 2 * math.pi / 8000
    c, r, u = df.encoder.to_numpy() * q, df.reference.to_numpy() * q, df.voltage.to_numpy()
    law = [
        pd_voltage(spec, r[k], c[k], c[max(k - 1, 0)], c[max(k - 2, 0)], 1e-3)
        for k in range(len(u))
    ]
    np.testing.assert_allclose(law[2:], u[2:], atol=2e-3)  # the reference rounded
    assert 0.002 < np.mean(np.abs(u) >= 10.0 - 1e-9) < 0.1  # saturating part of the time


@pytest.fixture(scope="module")
def right(tmp_path_factory):
    d = tmp_path_factory.mktemp("right")
    p, paths = _logs(d)
    return p, identify(paths[:2], load_rig(d / "rig.toml"), starts=1, validate_paths=paths[2:])


def test_model_right_reported_within_1_and_3_percent(right):
    p, res = right
    # judged in closed loop: the output error and DIDIM predict the loop equally well (within
    # the folds' noise), so DIDIM, which models the loop, is reported
    c = res.choice
    assert c.method == "didim" and c.decided_by == "closed_loop_voltage", c.reason
    assert set(c.scores) == {"inverse", "output_error", "didim"}
    assert "held-out closed loop" in c.criterion and c.unit == "V"
    assert not c.distinguishable and "cannot tell" in c.reason and "models the loop" in c.reason
    assert c.scores["inverse"] > c.scores["didim"]  # the inverse estimate's bias shows
    err = _errors(res, p, res.choice.method)
    assert abs(err["J"]) < 0.01 and abs(err["M_FR"]) < 0.03, err
    # DIDIM itself (the zero-order-hold regressor, the offset inside the simulated loop)
    err = _errors(res, p, "didim")
    assert abs(err["J"]) < 0.002 and abs(err["M_FR"]) < 0.01, err
    t = res.to_pandas().set_index("name")
    assert t.loc["offset.M_0", "estimate"] == pytest.approx(M0, rel=0.03)
    assert t.loc["motor.J_M", "status"] == "combination"  # rotor + load, one inertia
    for m in ("inverse", "output_error", "didim"):  # every method, intervals
        row = t.loc["link.regime1.M_FR"]
        assert row[f"{m}_ci95_low"] < row[f"{m}_estimate"] < row[f"{m}_ci95_high"], m
    ident = res.params.identification
    assert ident["choice"]["method"] == res.choice.method
    assert set(ident["link"]["regime1"]["M_FR"]) >= {"inverse", "output_error", "didim"}
    v = res.validation[0]
    assert v.closed_loop_fit_position > 99.0 and v.closed_loop_fit_voltage > 80.0
    assert "closed_loop_fit_percent_voltage" in ident["validation"]["cl3_csv"]


def test_model_lacks_flexibility_and_asymmetric_friction(tmp_path):
    """A flexible load (40 Hz) and +-15 % asymmetric dry friction: the reported estimate
    predicts the held-out loop no worse than any other, and its inertia is no further from
    the truth than the inverse estimate's.  (Its dry friction may be: DIDIM, which the
    closed-loop criterion reports here, trades it against the missing mode, -12 % against
    the inverse's +9 %; the criterion cannot see that, and the old open-loop one was noise.)"""
    p, paths = _logs(tmp_path, effects=Effects(gain=1.0))
    res = identify(paths[:2], load_rig(tmp_path / "rig.toml"), starts=1)
    c = res.choice
    assert c.decided_by == "closed_loop_voltage"
    assert c.scores[c.method] == min(c.scores.values()) or not c.distinguishable
    rep, inv = _errors(res, p, c.method), _errors(res, p, "inverse")
    assert abs(rep["J"]) <= abs(inv["J"]) + 1e-3, (rep, inv)


@pytest.fixture(scope="module")
def drifting(tmp_path_factory):
    """A PD loop on a plant that drifts in open loop: the drive adds an unmeasured 0.01 V
    (RMS, low-passed at 2 Hz) to the command, which the loop rejects and an open-loop
    simulation from the logged command does not see."""
    d = tmp_path_factory.mktemp("drifting")
    p, paths = _logs(d, seeds=(11, 12), disturbance=0.01)
    return p, identify(paths, load_rig(d / "rig.toml"), starts=1)


def test_closed_loop_record_is_judged_in_closed_loop(drifting):
    """The reported estimate is DIDIM's, within 1 % of the truth (inertia and dry friction),
    chosen by the held-out loop simulated with the declared controller; the open-loop
    segment-wise error is shown, not used: it drifts to many times the closed-loop error."""
    p, res = drifting
    c = res.choice
    assert c.method == "didim" and c.closed_loop and c.decided_by == "closed_loop_voltage"
    err = _errors(res, p, "didim")
    assert abs(err["J"]) < 0.01 and abs(err["M_FR"]) < 0.01, err
    # what is reported is DIDIM's, in the table and the parameter file
    t = res.to_pandas().set_index("name")
    assert (t["estimate"] == t["didim_estimate"]).all()
    crit = {k.key: k for k in c.criteria}
    assert list(crit) == ["closed_loop_voltage", "closed_loop_encoder", "open_loop_segments"]
    for m in ("inverse", "output_error", "didim"):
        assert crit["open_loop_segments"].scores[m] > 4 * crit["closed_loop_encoder"].scores[m]
        assert all(np.isfinite(k.std_errors[m]) and k.std_errors[m] > 0 for k in c.criteria)
    ident = res.params.identification["choice"]
    assert ident["method"] == "didim" and ident["decided_by"] == "closed_loop_voltage"
    assert ident["record"] == "closed loop"
    assert set(ident["criteria"]["open_loop_segments"]["scores"]) == set(c.scores)
    assert ident["distinguishable"] == c.distinguishable


def _fails(tmp_path, capsys, rig_text, logs, *match):
    (tmp_path / "bad.toml").write_text(rig_text)
    out = tmp_path / "out.toml"
    rc = main(
        [
            "identify",
            *map(str, logs),
            "--rig",
            str(tmp_path / "bad.toml"),
            "-o",
            str(out),
            "--quiet",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists(), err
    assert err.startswith("dsd: error: ") and err.count("\n") == 1
    for m in match:
        assert m in err, err


def test_bad_controller_input(tmp_path, capsys):
    p, paths = _logs(tmp_path, n=1, duration=3.0)
    rig = str(tmp_path / "bad.toml")
    text = CLOSED_LOOP_RIG
    _fails(
        tmp_path,
        capsys,
        text.replace('kind = "pd"', 'kind = "pid"'),
        paths,
        rig,
        "'controller.kind' must be one of 'pd'",
        "got 'pid'",
    )
    _fails(
        tmp_path,
        capsys,
        text.replace('kind = "pd"', 'kind = "backstepping"'),
        paths,
        rig,
        "unknown key 'controller.kp' for kind = \"backstepping\"",
    )
    _fails(
        tmp_path, capsys, text.replace("kp = 60.0\n", ""), paths, rig, "'controller.kp' is missing"
    )
    _fails(
        tmp_path,
        capsys,
        text.replace("kv = 0.12", "kv = -0.12"),
        paths,
        rig,
        "'controller.kv' must be a number > 0",
    )
    _fails(
        tmp_path,
        capsys,
        text.replace('speed = "average2"', 'speed = "kalman"'),
        paths,
        rig,
        "'controller.speed'",
    )
    _fails(tmp_path, capsys, text + "ki = 3.0\n", paths, rig, "unknown key 'controller.ki'")
    import pandas as pd

    pd.read_csv(paths[0]).drop(columns=["reference"]).to_csv(tmp_path / "noref.csv", index=False)
    _fails(
        tmp_path,
        capsys,
        text,
        [tmp_path / "noref.csv"],
        "noref.csv",
        "missing column 'reference'",
        "declares the [controller]",
    )


def test_the_page_shows_every_criterion_with_every_method(drifting):
    """The identification page: a table of every held-out criterion (columns) with every
    method's score and standard error (rows), the deciding criterion marked and whether it
    could tell the methods apart."""
    from sysid.report import render_html

    _, res = drifting
    page = render_html(res)
    c = res.choice
    head = page.index("Estimates by method")
    table = page[head : page.index("</table>", head)]
    for k in c.criteria:
        assert html.escape(k.label) in table
        for v in k.scores.values():
            assert eng(v, 4) in table
    assert table.count("[decided]") == 1 and f"{html.escape(c.criterion)} [decided]" in table
    assert table.count("<tr>") == 1 + 3  # the header and one row per method
    told = "could <b>not</b> tell them apart" in page
    assert told == (not c.distinguishable) and "closed-loop record" in page
