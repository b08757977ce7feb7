"""Any subset of ``[fixed]`` is identified or cleanly refused (issue 11, part 1).

Property-style: on exact states (the plant's own phi, omega, domega/dt and applied voltage, a
current column without noise) the inverse stage is exact, so for every subset of the motor
and link parameters, on a crank and a fixed-ratio drive, with and without current:

* it is refused exactly when the documented rule says so (no current, ``R_M`` not fixed, and
  not ``k_m``/``k_E`` fixed together with a fully fixed group), with an
  :class:`IdentificationError` naming the rig file;
* otherwise fixed values come back ``fixed`` and unchanged, the others equal the truth (or,
  only when the damping alone gives the scale, absorb the unknown viscous terms), lumped
  groups are reported as combinations whose sums are the true sums, and the identified
  parameter file has the true dynamics (its acceleration equals the plant's at every state).

The fast test takes a seeded sample of subsets (with the empty, full, one-parameter and
all-but-one sets); the slow one takes all 2^11 + 2^8.  A second part runs the whole
identification (output error too) on the issue's cases.
"""

import itertools

import numpy as np
import pytest

from dsd_fmu.dynamics import omega_dot
from sysid import identification as ident
from sysid.errors import IdentificationError
from sysid.kalman import KalmanEstimate
from sysid.logs import Log
from sysid.rig import FIXABLE, PartialParams, Rig
from sysid.synth import synth_log, true_params

KNOWN = ("geometry", "encoder", "experiment", "backstepping")


def _exact(fr, current, dur=2.5):
    p = true_params(fixed_ratio_KD=3.0 if fr else None)
    logs, states, us = [], [], []
    for seed, cur in ((1, current), (2, False)):
        df, tr = synth_log(p, seed, duration=dur, u_noise=0.0, i_noise=0.0, current=cur)
        u = tr["u_applied"]
        acc = omega_dot(tr["phi"], tr["omega"], u, p)
        z = np.zeros(len(u))
        logs.append(
            Log(
                f"s{seed}.csv",
                tr["t"],
                u,
                df.encoder.to_numpy(float),
                df.current.to_numpy() if cur else None,
            )
        )
        states.append(
            KalmanEstimate(
                tr["t"], tr["phi"], tr["omega"], acc, z, z, z + 1e-9, 0.0, True, 0.0, tr["phi"]
            )
        )
        us.append(u)
    known = PartialParams({k: v for k, v in p.items() if k.split(".")[0] in KNOWN})
    return p, ident.LogSet(logs, []), ident.SmoothedLogs(states, us), known


@pytest.fixture(
    scope="module",
    params=[(False, True), (False, False), (True, True), (True, False)],
    ids=["crank-current", "crank-no-current", "ratio-current", "ratio-no-current"],
)
def case(request):
    fr, current = request.param
    return (fr, current, *_exact(fr, current))


def _groups(fr):
    """The fully-fixed groups that give the scale (docs/sysid.md): a scaled parameter alone
    on a crank drive; J_M with J_1, or M_FR1, on a fixed-ratio drive."""
    if fr:
        return [{"motor.J_M", "link.regime1.J"}, {"link.regime1.M_FR"}]
    return [{k} for k in FIXABLE if k.startswith("link.") or k == "motor.J_M"]


def _expect_refusal(sub, fr, current):
    if current or "motor.R_M" in sub:
        return False
    k_known = bool({"motor.k_m", "motor.k_E"} & sub)
    visc = {"motor.b_M", "link.regime1.b"} if fr else {"motor.b_M"}
    full = any(g <= sub for g in _groups(fr)) or visc <= sub
    return not (k_known and full)


def _damping_only(sub, fr, current):
    """No current, R_M fixed, no k and no fully fixed group: the damping gives k."""
    return (
        not current
        and "motor.R_M" in sub
        and not {"motor.k_m", "motor.k_E"} & sub
        and not any(g <= sub for g in _groups(fr))
    )


def _check(sub, fr, current, p, logset, sm, known):
    truth = dict(p.items())
    sub = set(sub)
    rig = Rig(known, PartialParams({k: truth[k] for k in sub}), source="rig.toml")
    if _expect_refusal(sub, fr, current):
        with pytest.raises(IdentificationError, match=r"^rig.toml: .*motor.R_M"):
            ident.electrical_scale(logset, sm, rig)
        return "refused"
    sc = ident.electrical_scale(logset, sm, rig)
    inv = ident.inverse_stage(logset, sm, rig, sc, offset=False)
    phys = ident.to_physical(inv.result, sc, inv, rig, False)
    rows = {r["name"]: r for r in phys.table}
    assert set(rows) == {k for k in FIXABLE if not (fr and "regime2" in k)}, sub
    damping = _damping_only(sub, fr, current)
    for k, r in rows.items():
        if k in sub:
            assert r["status"] == "fixed" and r["estimate"] == truth[k], (sub, r)
            continue
        assert r["status"] in ("identified", "derived", "combination"), (sub, r)
        if r["status"] != "combination" and not damping:
            assert r["estimate"] == pytest.approx(truth[k], rel=1e-6), (sub, r)
    K = 66.0 * 3.0
    sums = {
        "J_M + J_1/(K_G K_D)^2": truth["motor.J_M"] + truth["link.regime1.J"] / K**2,
        "b_M + b_1/(K_G K_D)^2": truth["motor.b_M"] + truth["link.regime1.b"] / K**2,
    }
    for c in phys.combos:
        if c["expression"] in sums and not damping:
            assert c["estimate"] == pytest.approx(sums[c["expression"]], rel=1e-6), (sub, c)
    if fr and not {"motor.J_M", "link.regime1.J"} & sub:
        assert rows["motor.J_M"]["status"] == "combination"
        assert any(c["expression"] == "J_M + J_1/(K_G K_D)^2" for c in phys.combos)
    # the identified parameter file has the true dynamics
    est = rig.params_with(phys.values)
    for st, u in zip(sm.states, sm.voltages):
        a_true = omega_dot(st.phi, st.omega, u, p)
        a_est = omega_dot(st.phi, st.omega, u, est)
        assert np.max(np.abs(a_est - a_true)) < 1e-6 * np.max(np.abs(a_true)), sub
    return inv.plan.mode


def _subsets(fr, sample=None, seed=0):
    keys = [k for k in FIXABLE if not (fr and "regime2" in k)]
    every = [s for r in range(len(keys) + 1) for s in itertools.combinations(keys, r)]
    if sample is None:
        return every
    rng = np.random.default_rng(seed)
    edge = (
        [(), tuple(keys)] + [(k,) for k in keys] + [tuple(x for x in keys if x != k) for k in keys]
    )
    pick = rng.choice(len(every), size=sample, replace=False)
    return edge + [every[i] for i in pick]


def test_sampled_fixed_subsets(case):
    fr, current, *data = case
    modes = {_check(s, fr, current, *data) for s in _subsets(fr, sample=24)}
    assert "known" in modes
    if not current:
        assert {"refused", "tied"} <= modes


@pytest.mark.slow
def test_every_fixed_subset(case):
    fr, current, *data = case
    seen = {}
    for s in _subsets(fr):
        m = _check(s, fr, current, *data)
        seen[m] = seen.get(m, 0) + 1
    assert sum(seen.values()) == 2 ** (8 if fr else 11)
    if not current:
        assert set(seen) == {"known", "tied", "damping", "refused"}, seen


# ---- the whole identification on the cases ---------------------------------------
def _rig_file(tmp_path, p, fixed, offset=False):
    lines = []
    for sec in KNOWN:
        lines.append(f"[{sec}]")
        lines += [
            f"{k.split('.', 1)[1]} = {v!r}"
            for k, v in p.items()
            if k.startswith(sec) and not isinstance(v, str)
        ]
        lines += [
            f'{k.split(".", 1)[1]} = "{v}"'
            for k, v in p.items()
            if k.startswith(sec) and isinstance(v, str)
        ]
    lines.append("[fixed]")
    lines += [f"{k} = {dict(p.items())[k]!r}" for k in fixed]
    lines += ["[options]", "input_delay = 1", f"offset = {str(offset).lower()}"]
    (tmp_path / "rig.toml").write_text("\n".join(lines) + "\n")
    from sysid.rig import load_rig

    return load_rig(tmp_path / "rig.toml")


@pytest.fixture(scope="module")
def ratio_logs(tmp_path_factory):
    from sysid.synth import write_logs

    d = tmp_path_factory.mktemp("ratio")
    p = true_params(fixed_ratio_KD=3.0)
    return (
        p,
        d,
        write_logs(
            d, p, seeds=(61, 62), duration=6.0, currents=(False, False), offset_torque=0.003
        ),
    )


@pytest.mark.parametrize(
    "fixed",
    [
        ("motor.R_M", "motor.k_E", "motor.k_m", "motor.J_M"),  # 'a_M' is not in list
        ("motor.R_M", "motor.k_E", "motor.k_m", "motor.b_M"),  # KeyError: 'c_M'
        ("motor.R_M", "motor.k_m"),  # the Inteco case
        ("motor.R_M", "link.regime1.J"),  # the scale from the damping
        (
            "motor.R_M",
            "motor.k_E",
            "motor.k_m",
            "motor.b_M",
            "motor.J_M",
            "link.regime1.J",
            "link.regime1.b",
            "link.regime1.M_FR",
        ),  # nothing left but the offset
    ],
    ids=["J_M", "k_E-k_m-b_M", "R-k", "R-J_1", "all"],
)
def test_fixed_ratio_axis_with_offset(ratio_logs, tmp_path, fixed):
    """The ball-screw axis of the issue: a fixed-ratio drive without current, offset on, the
    motor constants from the datasheet; no traceback, fixed values held, the rest right."""
    p, _, paths = ratio_logs
    truth = dict(p.items())
    rig = _rig_file(tmp_path, p, fixed, offset=True)
    res = ident.identify(paths, rig, starts=1)
    t = res.to_pandas().set_index("name")
    for k in fixed:
        assert t.loc[k, "status"] == "fixed" and t.loc[k, "estimate"] == truth[k]
    K = 66.0 * 3.0
    S = truth["motor.J_M"] + truth["link.regime1.J"] / K**2
    est = res.params
    assert est.motor.J_M + est.regime1.J / K**2 == pytest.approx(S, rel=0.02)
    assert est.regime1.M_FR == pytest.approx(truth["link.regime1.M_FR"], rel=0.05)
    assert t.loc["offset.M_0", "estimate"] == pytest.approx(0.003, rel=0.1)
    if "motor.J_M" in fixed and "link.regime1.J" not in fixed:
        assert est.regime1.J == pytest.approx(truth["link.regime1.J"], rel=0.1)
    if not {"motor.J_M", "link.regime1.J"} & set(fixed):
        assert t.loc["motor.J_M", "status"] == t.loc["link.regime1.J", "status"] == "combination"


def test_crank_scale_from_a_fixed_inertia(tmp_path):
    """No current and no R_M: k_m and J_M from a datasheet give the scale (R_M derived)."""
    from sysid.synth import TRUE_VALUES, write_logs

    p = true_params()
    rig = _rig_file(tmp_path, p, ("motor.k_m", "motor.J_M"))
    res = ident.identify(
        write_logs(tmp_path, p, seeds=(71, 72), duration=8.0, currents=(False, False)),
        rig,
        starts=1,
    )
    t = res.to_pandas().set_index("name")
    assert t.loc["motor.R_M", "status"] == "derived" and "s_K" in res.oe.names
    for k in ("motor.R_M", "link.regime1.J", "link.regime2.J", "link.regime1.M_FR"):
        assert t.loc[k, "estimate"] == pytest.approx(TRUE_VALUES[k], rel=0.03), k
    assert (
        t.loc["motor.R_M", "ci95_low"] < TRUE_VALUES["motor.R_M"] < t.loc["motor.R_M", "ci95_high"]
    )
