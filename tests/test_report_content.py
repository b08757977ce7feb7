"""What the report pages say, without a browser: bands and flags of the validation checks, the
identification verdict, the sweep's spread without weak or combined values, figure sizes."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pandas as pd

from controllers.metrics import Metrics
from controllers.report import bands, checks, metric_header
from controllers.results import RegimeRuns, ValidationResult
from dsd_fmu.plotstyle import eng, figure_html, new_figure
from sysid.report import verdict
from sysid.sweep import SweepResult, spread_table


def _metrics(name, final, rms_phi=1e-3, rms_beta=1e-4, sat=0.0):
    return Metrics(
        controller=name,
        rms_phi=rms_phi,
        max_phi=2 * rms_phi,
        rms_beta_deg=rms_beta,
        max_beta_deg=2 * rms_beta,
        final_phi=0.0,
        final_counts=final,
        final_beta_deg=0.0,
        t_within_count=1.0,
        u_peak=11.0,
        u_rms=9.0,
        t_saturated=sat,
        V2_max=1.0,
        V2_final=1e-4,
        V2_monotone=0.9,
        V2_floor=0.34,
    )


def _validation():
    traj = SimpleNamespace(meta={"phi0": -145.4, "phi_final": 145.4})
    rr = RegimeRuns(
        1,
        traj,
        results={},
        metrics={
            "backstepping": _metrics("backstepping", 0.12),
            "pd_ff": _metrics("pd_ff", 0.1),
            "open_loop": _metrics("open_loop", 14.1),
        },
    )
    rob = pd.DataFrame(
        [
            {
                "regime": 1,
                "case": "inertia -20%",
                "controller": "backstepping",
                "final_counts": 0.1,
                "rms_phi": 0.05,
                "rms_beta_deg": 0.002,
                "t_saturated": 0.0,
            },
            {
                "regime": 1,
                "case": "motor constant +20%",
                "controller": "backstepping",
                "final_counts": -1.64,
                "rms_phi": 10.5,
                "rms_beta_deg": 2.6,
                "t_saturated": 1.29,
            },
            {
                "regime": 1,
                "case": "motor constant +20%",
                "controller": "open_loop",
                "final_counts": -6e4,
                "rms_phi": 31.0,
                "rms_beta_deg": 7.0,
                "t_saturated": 0.0,
            },
        ]
    )
    mc = pd.DataFrame(
        [
            {
                "regime": 1,
                "sample": i,
                "controller": "backstepping",
                "final_counts": 0.1,
                "rms_phi": 6.5 if i == 3 else 0.2,
                "rms_beta_deg": 0.1,
            }
            for i in range(4)
        ]
    )
    return ValidationResult("t", "m", "p", "b", [rr], robustness=rob, monte_carlo=mc, mc_seed=0)


def test_bands_and_checks_flag_every_run_outside():
    v = _validation()
    b = bands(v.regimes[0])
    assert b["final_counts"] == 1.0 and b["rms_beta_deg"] == 0.5
    assert math.isclose(b["rms_phi"], 0.01 * 290.8)
    items = checks(v)
    text = " ".join(t for _, t in items)
    bad = [t for k, t in items if k == "bad"]
    # the robustness case outside its band, in words, with the numbers and the saturation
    assert any("motor constant +20%" in t and "10.5 rad" in t and "saturated" in t for t in bad)
    # the Monte-Carlo plant with RMS 6.5 rad is flagged, not averaged away
    assert any("Monte-Carlo" in t and "1 of 4 plants outside" in t and "6.5" in t for t in bad)
    # the open loop: outside as expected, said once per family, not as a failure
    assert [k for k, t in items if "open loop" in t and "Robustness" in t] == ["weak"]
    assert "within the bands in 1 of 2 cases" in text
    assert metric_header("final_counts") == "final error (counts)"


def test_identification_verdict_in_words():
    s = {
        "held_out": [
            {
                "name": "v.csv",
                "fit_percent_position": 99.99,
                "fit_percent_speed": 99.9,
                "rms_counts": 13.0,
            }
        ],
        "status": {"identified": ["a"], "weak": ["link.regime1.b"], "combination": ["motor.b_M"]},
        "combinations": [
            {"expression": "K_Ma = b_M + k_E k_m/R_M", "estimate": 9.2e-4, "unit": "N m s/rad"}
        ],
        "residual": [
            {
                "log": "r.csv",
                "rms_counts": 8.6,
                "band": 0.014,
                "t_inside_ms": 326.0,
                "t_1e_ms": 192.0,
                "white": False,
                "max_lag_ms": 500.0,
                "outside": 0.97,
                "after": 0.19,
            }
        ],
        "segment_s": 0.5,
        "quantisation_rms_counts": 0.29,
    }
    items = dict((t.split(" ")[0], (k, t)) for k, t in verdict(s))
    text = " ".join(t for _, t in verdict(s))
    assert "99.990 %" in text and "v.csv" in text
    assert "link.regime1.b" in text and "motor.b_M" in text and "K_Ma" in text
    assert "not white" in text and "326 ms" in text
    assert items["Residual"][0] == "weak"


def test_sweep_spread_leaves_out_weak_and_combined_values():
    def run(log, bm, status):
        return {
            "log": log,
            "table": [
                {
                    "name": "link.regime1.J",
                    "estimate": 0.12 + 0.001 * len(log),
                    "std_error": 1e-3,
                    "ci95_low": 0.11,
                    "ci95_high": 0.13,
                    "status": "identified",
                },
                {
                    "name": "motor.b_M",
                    "estimate": bm,
                    "std_error": 1e-7,
                    "ci95_low": bm,
                    "ci95_high": bm,
                    "status": status,
                },
            ],
            "params_toml": "",
            "timing": {},
        }

    res = SweepResult(
        [
            run("a.csv", 2e-6, "identified"),
            run("bb.csv", 0.0, "combination"),
            run("ccc.csv", 1.8e-6, "identified"),
        ],
        "serial",
    )
    sp = spread_table(res).set_index("name")
    assert sp.loc["motor.b_M", "n"] == 2
    assert math.isclose(sp.loc["motor.b_M", "mean"], 1.9e-6)
    assert "bb.csv (combination)" in sp.loc["motor.b_M", "excluded"]
    assert sp.loc["link.regime1.J", "n"] == 3 and sp.loc["link.regime1.J", "excluded"] == ""
    # counted as before, b_M = 0 would give a relative spread near 0.6
    assert sp.loc["motor.b_M", "rel_std"] < 0.1


def test_figures_are_2x_and_at_least_1000_px():
    fig, ax = new_figure()
    ax.plot([0, 1], [0, 1])
    ax.set_xlabel("t (s)")
    h = figure_html(fig, "a figure")
    w = int(h.split('width="')[1].split('"')[0])
    assert 2 * w >= 1000 and "data:image/png;base64," in h
    assert eng(1.5992997e-05) == "15.99e-6" and eng(0.046001) == "0.046"


def test_v2_below_its_floor_throughout_is_said_so_not_nan():
    """V2 never above the quantisation floor (a run that tracks within a count): the check
    says so instead of "nan %" of the steps; otherwise it gives the fraction."""
    v = _validation()
    text = " ".join(t for _, t in checks(v))
    assert "V2 non-increasing on 90.0 %" in text
    m = v.regimes[0].metrics["backstepping"]
    v.regimes[0].metrics["backstepping"] = m.__class__(**{**m.__dict__, "V2_monotone": math.nan})
    text = " ".join(t for _, t in checks(v))
    assert "nan %" not in text and "V2 below the quantisation floor (0.34) or saturated" in text
