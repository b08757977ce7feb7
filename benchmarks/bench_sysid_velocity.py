"""Speed estimate from a quantized encoder: RTS smoother and causal Kalman filter against
differencing the counts, RMS error against the true speed on the same logs (printed ratio).

Run: ``.venv/bin/python benchmarks/bench_sysid_velocity.py``.  The logs are the sample rig's
(``sysid.synth``): 20 s at 1 kHz, 8000 counts/rev, seeds 1..3.
"""

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sysid.kalman import EncoderKalman, filter_log, smooth_log  # noqa: E402
from sysid.synth import synth_log, true_params  # noqa: E402

CPR = 8000
Q = 2 * np.pi / CPR


def rms(e):
    return float(np.sqrt(np.mean(e**2)))


def main():
    p = true_params()
    print(
        f"{'seed':>4} {'diff':>9} {'central':>9} {'KF':>9} {'RTS':>9} "
        f"{'diff/RTS':>9} {'diff/KF':>8}   (RMS speed error, rad/s)"
    )
    ratios = []
    for seed in (1, 2, 3):
        df, tr = synth_log(p, seed, duration=20.0)
        t, c, w = df.time.to_numpy(), df.encoder.to_numpy(), tr["omega"]
        diff = np.diff(c) * Q / np.diff(t)  # backward difference, sample k
        central = np.gradient(c * Q, t)
        kf = filter_log(t, c, CPR)
        s = smooth_log(t, c, CPR)
        e = [
            rms(diff - w[1:]),
            rms(central[1:-1] - w[1:-1]),
            rms(kf.omega[1:] - w[1:]),
            rms(s.omega[1:] - w[1:]),
        ]
        ratios.append(e[0] / e[3])
        print(
            f"{seed:4d} {e[0]:9.4f} {e[1]:9.4f} {e[2]:9.4f} {e[3]:9.4f} {e[0] / e[3]:9.1f} "
            f"{e[0] / e[2]:8.1f}"
        )
    print(
        f"RTS smoother vs backward differencing: {min(ratios):.1f}x to {max(ratios):.1f}x "
        f"smaller RMS error (goal >= 10x)"
    )
    kf = EncoderKalman(CPR)
    kf.step(0)
    n = 20000
    t0 = time.perf_counter()
    for k in range(n):
        kf.step(k // 3)
    print(f"EncoderKalman.step: {1e6 * (time.perf_counter() - t0) / n:.1f} us per sample")


if __name__ == "__main__":
    main()
