"""The closed-loop benchmark of docs/sysid.md: what each method gives against the truth.

A fixed-ratio axis (the sample motor, K_G K_D = 198, a load as heavy as the rotor) under the
PD position loop of ``sysid.synth.CLOSED_LOOP_RIG`` (kp = 60 1/s, kv = 0.12 V s/rad,
``average2`` speed, +-10 V, one-sample delay, quantised 8000-count encoder), an offset
torque of 2 mN m; moves of random length and speed, a third of them fast enough to saturate.
Two 20 s records fitted, a third held out.  Cases (``sysid.synth.Effects``):

* ``right``: the plant is the model (rigid, Coulomb stick/slip);
* ``flex``: a flexible load (half the inertia, 40 Hz, damping 0.05) and dry friction +-15 %
  asymmetric (forward 1.15 M_FR, backward 0.85 M_FR);
* ``flex+gain``: as ``flex``, and the drive applies 1.03 x the commanded voltage;
* ``soft``: a softer load (60 % of the inertia, 15 Hz, damping 0.03), friction as ``flex``.

Printed per case and method (inverse LS, output error, DIDIM) the error of the inertia
``J_M + J_1/(K_G K_D)^2``, the link viscous ``b_1``, the dry friction ``M_FR1`` and the offset
against the truth, the held-out scores (the loop simulated with the declared controller:
its voltage, which decides; the open-loop segment-wise error, shown), which one is reported
(``*``: the closed-loop criterion could not tell it from another, DIDIM preferred), and the
closed-loop validation on the held-out record.  With a gain error every physical value the
logs give is the truth divided by the gain (the motor constants are fixed): the column
``/gain`` is the error against that.

Run: ``.venv/bin/python benchmarks/bench_sysid_closed_loop.py`` (about 30 s).
"""

import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sysid.identification import identify  # noqa: E402
from sysid.rig import load_rig  # noqa: E402
from sysid.synth import CLOSED_LOOP_RIG, Effects, closed_loop_log, closed_loop_truth  # noqa: E402

M0 = 0.002
CASES = {
    "right": None,
    "flex": Effects(gain=1.0),
    "flex+gain": Effects(),
    "soft": Effects(gain=1.0, resonance_hz=15.0, damping=0.03, load_share=0.6),
}


def run_case(name, effects, d):
    p = closed_loop_truth()
    paths = []
    for s in (1, 2, 3):
        closed_loop_log(p, s, duration=20.0, effects=effects, offset_torque=M0).to_csv(
            d / f"{name}{s}.csv", index=False
        )
        paths.append(d / f"{name}{s}.csv")
    (d / "rig.toml").write_text(CLOSED_LOOP_RIG)
    t0 = time.perf_counter()
    res = identify(paths[:2], load_rig(d / "rig.toml"), starts=1, validate_paths=paths[2:])
    wall = time.perf_counter() - t0
    K2 = (66.0 * 3.0) ** 2
    gain = effects.gain if effects is not None else 1.0
    truth = {
        "J": p.motor.J_M + p.regime1.J / K2,
        "b_1": p.regime1.b,
        "M_FR": p.regime1.M_FR,
        "M_0": M0,
    }
    t = res.to_pandas().set_index("name")
    rows = []
    for m in ("inverse", "output_error", "didim"):
        est = {
            "J": t.loc["motor.J_M", f"{m}_estimate"]
            + t.loc["link.regime1.J", f"{m}_estimate"] / K2,
            "b_1": t.loc["link.regime1.b", f"{m}_estimate"],
            "M_FR": t.loc["link.regime1.M_FR", f"{m}_estimate"],
            "M_0": t.loc["offset.M_0", f"{m}_estimate"],
        }
        err = {k: 100 * (est[k] / truth[k] - 1) for k in truth}
        seen = {k: 100 * (est[k] * gain / truth[k] - 1) for k in ("J", "M_FR")}
        crit = {c.key: c.scores[m] for c in res.choice.criteria}
        rows.append((m, err, seen, crit))
    v = res.validation[0]
    return res, rows, wall, v


def main():
    print(
        "| case | method | J | b_1 | M_FR1 | M_0 | J /gain | M_FR /gain | held-out loop "
        "voltage (V) | held-out open-loop segments (counts) | reported |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    notes = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, eff in CASES.items():
            d = Path(tmp) / name
            d.mkdir()
            res, rows, wall, v = run_case(name, eff, d)
            for m, err, seen, score in rows:
                tied = "" if res.choice.distinguishable else "*"
                mark = f"**yes**{tied}" if m == res.choice.method else ""
                print(
                    f"| {name} | {m} | {err['J']:+.2f} % | {err['b_1']:+.0f} % | "
                    f"{err['M_FR']:+.2f} % | {err['M_0']:+.1f} % | {seen['J']:+.2f} % | "
                    f"{seen['M_FR']:+.2f} % | {score['closed_loop_voltage']:.3g} | "
                    f"{score['open_loop_segments']:.3g} | {mark} |"
                )
            notes.append(
                f"{name}: {wall:.1f} s; held-out record in closed loop: position "
                f"fit {v.closed_loop_fit_position:.2f} %, voltage fit "
                f"{v.closed_loop_fit_voltage:.1f} % (RMS "
                f"{v.closed_loop_rms_voltage:.3f} V); over 0.5 s segments "
                f"{v.fit_percent_segments:.2f} %"
            )
    print()
    for n in notes:
        print(n)


if __name__ == "__main__":
    main()
