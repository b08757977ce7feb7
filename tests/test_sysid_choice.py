"""What is reported (issue 11, part 2): the estimate that predicts held-out data best.

Checked against independent computations: the one-step leave-out estimate of the output
error against an actual refit without the fold (scipy's least squares on the other folds'
rows), the inverse's leave-out against a fresh LS on the kept rows, and the report holding
the chosen method's values (table, parameter file, simulation)."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from sysid.choice import Criterion, choose, decide, fold_rows, held_out_rms, prefer
from sysid.identification import identify
from sysid.rig import load_rig
from sysid.synth import RIG_TOML, true_params, write_logs


@pytest.fixture(scope="module")
def res(tmp_path_factory):
    d = tmp_path_factory.mktemp("choice")
    (d / "rig.toml").write_text(RIG_TOML)
    paths = write_logs(d, true_params(), seeds=(1401, 1402), duration=6.0)
    return identify(paths, load_rig(d / "rig.toml"), starts=1)


def test_leave_out_step_matches_a_refit(res):
    """The output error's estimate without fold 0, one Gauss-Newton step from the optimum,
    against least squares run to convergence on the other folds' rows."""
    oe, r = res.oe, res.oe.residual
    keep = np.setdiff1d(np.arange(sum(len(u) for u in r.voltages)), fold_rows(r, oe.folds[0]))
    fit = least_squares(
        lambda x: r(x)[keep],
        oe.x,
        jac=lambda x: r.jacobian(x)[keep],
        bounds=(r.lb, r.ub),
        x_scale="jac",
        xtol=1e-10,
        ftol=1e-12,
    )
    step, refit = oe.fold_x[0], fit.x
    sd = np.sqrt(np.diag(oe.cov)) / r.scale
    assert np.all(np.abs(step - refit) < 0.2 * sd + 1e-9), (step - refit) / sd
    assert np.max(np.abs(step - oe.x) / sd) > 0.05  # the fold does move the estimate


def test_inverse_leave_out_is_the_ls_without_the_rows(res):
    inv = res.inverse
    drop = inv.row_log == 0
    sw = np.sqrt(inv.weights[~drop])
    th = np.linalg.lstsq(inv.Phi[~drop] * sw[:, None], inv.y[~drop] * sw, rcond=None)[0]
    got = inv.without(drop)
    np.testing.assert_allclose([got[n] for n in inv.names], th, rtol=1e-9)


def test_the_report_holds_the_chosen_estimate(res):
    c = res.choice
    assert c.method == "output_error" and c.scores["output_error"] < c.scores["inverse"]
    t = res.to_pandas().set_index("name")
    np.testing.assert_array_equal(t["estimate"], t[f"{c.method}_estimate"])
    assert res.reported == res.oe.theta
    ident = res.params.identification
    assert ident["choice"]["method"] == c.method and "predicts" in ident["choice"]["reason"]
    assert (
        ident["link"]["regime1"]["J"]["inverse"]["estimate"]
        == t.loc["link.regime1.J", "inverse_estimate"]
    )


def test_a_refinement_that_predicts_worse_is_not_reported():
    assert choose({"inverse": 2.0, "output_error": 2.5, "didim": 3.0}).method == "inverse"
    assert choose({"inverse": 2.0, "output_error": 2.0}).method == "inverse"  # a tie
    assert choose({"inverse": 2.0, "output_error": float("nan")}).method == "inverse"
    c = choose({"inverse": 2.0, "output_error": 1.0, "didim": 1.5}, unit="counts")
    assert c.method == "output_error" and "1 counts against 2 for inverse LS" in c.reason


def test_an_open_loop_record_is_chosen_as_before(res):
    """No controller declared: one criterion, the held-out segment-wise simulation error,
    and the lowest score wins, exactly as the rule before closed-loop records were judged in
    closed loop (recomputed here with the pooled :func:`held_out_rms` from each method's
    fold estimates)."""
    c, oe, r, inv = res.choice, res.oe, res.oe.residual, res.inverse
    assert not c.closed_loop and c.decided_by == "open_loop_segments" and len(c.criteria) == 1
    off = np.cumsum([0] + [len(a) for a in r.seg_starts])[:-1]
    seg = off[inv.row_log] + inv.row_k // np.asarray(r.seg_len)[inv.row_log]
    xs = [r.x0(inv.without(np.isin(seg, f))) for f in oe.folds]
    old = {
        "inverse": held_out_rms(r, xs, oe.folds),
        "output_error": held_out_rms(r, oe.fold_x, oe.folds),
    }
    assert c.method == choose(old).method == "output_error"
    for m, v in old.items():
        assert c.scores[m] == pytest.approx(v, rel=1e-12)
    se = c.criteria[0].std_errors
    assert all(np.isfinite(v) and v > 0 for v in se.values())
    assert res.params.identification["choice"]["record"] == "open loop"


def test_within_the_noise_the_data_decide():
    """Scores within two standard errors of their fold-to-fold spread: DIDIM on a
    closed-loop record, the lowest on an open-loop one; told apart: the lowest on both."""
    tied = {"inverse": [1.0, 2.0, 1.5, 3.0], "didim": [1.1, 2.2, 1.4, 3.3]}
    clear = {"inverse": [1.0, 2.0, 1.5, 3.0], "didim": [1.2, 2.3, 1.7, 3.4]}
    for folds, closed, method, apart in (
        (tied, True, "didim", False),
        (tied, False, "inverse", False),
        (clear, True, "inverse", True),
        (clear, False, "inverse", True),
    ):
        c = decide(Criterion("k", "a criterion", "V", folds), closed)
        assert (c.method, c.distinguishable) == (method, apart), (folds, closed, c.reason)
        assert ("cannot tell" in c.reason) == (not apart)
    # a candidate that diverged on a fold is told apart; one fold has no spread to judge by
    inf = Criterion("k", "k", "V", {"inverse": [1.0, float("inf")], "didim": [1.1, 1.2]})
    assert inf.separated("inverse", "didim") and decide(inf, True).method == "didim"
    # better on each of 6 folds: told apart, however wild the spread (a diverging simulation)
    wild = [1e67, 2e3, 5e8, 1e3, 7e9, 1e4]
    sign = Criterion("k", "k", "counts", {"inverse": wild, "output_error": [150.0] * 6})
    assert sign.separated("inverse", "output_error") and decide(sign, False).distinguishable
    assert not Criterion("k", "k", "c", {"a": wild[:4], "b": [150.0] * 4}).separated("a", "b")
    one = Criterion("k", "k", "V", {"inverse": [1.0], "didim": [1.1]})
    assert not one.separated("inverse", "didim") and decide(one, True).method == "didim"
    assert prefer("output_error", ["inverse"], closed_loop=True) == "output_error"
    with pytest.raises(ValueError, match="the same folds"):
        Criterion("k", "k", "V", {"inverse": [1.0, 2.0], "didim": [1.1]})
