"""Issue 19's "any sample rate from 100 Hz to 1 kHz, any encoder from about 1000 to 10 000
counts per revolution": one fixed-ratio servo (the Inteco-like drive of the conftest: 25:1
gear, 0.59 V of dry friction, planned at 10.8 V of a 12 V supply) at every combination of
four rates and three encoders, the controller built as ``dsd validate`` builds it, against
the plant as modelled, a heavier and stickier plant and three loads.  The band is the noisy
one of the issue, |final| <= 1 count 0.6 s (or 60 samples) after the plan, in every case;
and no overshoot past 8 counts, except for a constant load along the motion, which is held
only to no runaway (< 100 counts): at 100 Hz with 4096 / 10 000 counts it overshoots 32 / 68
counts, the fixed ratio's case where the readings cannot tell the load from a stronger
motor before the switch (docs/control.md, "Why 100 % of the families is out of reach").
The controller before issue 19's speed filter and integral action at rest failed the final
band at 100 Hz (the leg's weight 13-29 counts short) and overshot 5-51 counts at the other
rates, diverging at 500 Hz with 1000 counts."""

import math

import pytest

from controllers import Backstepping
from controllers.closed_loop import PythonPlant, run_closed_loop
from controllers.loads import parse
from controllers.metrics import compute_metrics
from controllers.planner import default_move
from conftest import servo_like


@pytest.mark.slow  # 60 closed loops, about 10 s
@pytest.mark.parametrize("rate", [100.0, 250.0, 500.0, 1000.0])
@pytest.mark.parametrize("ppr", [250, 1024, 2500])
def test_any_rate_and_encoder_ends_within_a_count(nominal, rate, ppr):
    s = servo_like(nominal, rate, ppr, u_max=10.8)
    tr = default_move(s, 1)
    heavy = s.with_values(
        {"motor.J_M": 1.3 * s.motor.J_M, "link.regime1.M_FR": 1.4 * s.regime1.M_FR}
    )
    cases = [("model", s, None), ("heavier, stickier", heavy, None)]
    cases += [("leg 0.8 V", s, "leg:0.8V"), ("constant 0.8 V against", s, "constant:0.8V")]
    cases += [("constant 0.8 V along", s, "constant:-0.8V")]
    for name, plant, load in cases:
        m_ext = 0.0 if load is None else parse(load).bind(plant, tr)
        r = run_closed_loop(
            Backstepping(s, tr),
            PythonPlant(plant),
            tr,
            s,
            m_ext=m_ext,
            t_end=tr.t_final + max(0.6, 60.0 / rate),
        )
        m = compute_metrics(r)
        assert abs(m.final_counts) <= 1.0, (name, m.final_counts)
        bound = 100.0 if name.endswith("along") else 8.0
        assert m.overshoot_counts <= bound, (name, m.overshoot_counts)
        assert math.isfinite(m.u_peak) and m.u_peak <= s.experiment.u_supply + 1e-12
