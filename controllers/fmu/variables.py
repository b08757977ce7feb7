"""The variable table of the controller FMU (one :class:`~dsd_fmu.fmu.variables.Variable` row
per variable), and the generated C headers: ``config.h`` through the shared
:func:`dsd_fmu.fmu.variables.c_header`, and ``reference.h``, the planned reference sampled on
the controller's half-sample grid (the arrays of :class:`controllers.backstepping.ReferenceTable`,
written with every bit: ``repr`` of each double).

Examples
--------
>>> from dsd_fmu.params import nominal
>>> vs = controller_variables(nominal())
>>> [v.name for v in vs if v.causality == "input"]
['encoder', 'phi']
>>> by_name(vs)["k1"].start
50.0
"""

from __future__ import annotations

import math

import numpy as np

from dsd_fmu.params import DriveParams
from dsd_fmu.fmu.variables import (
    BIG,
    Variable,
    by_name,
    c_header,
    instantiation_token,
    parameter_rows,
)

from ..adaptation import N_ADAPT

__all__ = [
    "CONTROLLER_IDENTIFIER",
    "controller_variables",
    "controller_header",
    "controller_token",
    "reference_header",
    "N_INTERNAL",
    "by_name",
    "DEFAULT_T_START_SAMPLES",
]

CONTROLLER_IDENTIFIER = "DualSmartDriveController"
#: Internal values kept in ModelData.X (Kalman state and covariance, the voltages of the
#: one-sample delay, flags, the number of sample instants run); the order is the enum of
#: controllers/fmu/model.c.
INTERNAL = (
    "x0",
    "x1",
    "x2",
    "p00",
    "p01",
    "p02",
    "p11",
    "p12",
    "p22",
    "u_now",
    "u_next",
    "sat_now",
    "sat_next",
    "started",
    "instants",
    "lag",
    "path_speed",
    *(f"S{k}" for k in range(N_ADAPT)),  # the estimator (controllers.adaptation.ADAPT_STATE)
    "g_phi",
    "g_om",
    "noise_var",  # encoder noise at rest (Backstepping.noise_var, noisy) and the gains used
    "noisy",
    "k1_eff",
    "k2_eff",
    *("nz0", "nz1", "nz2", "nv", "nn"),  # the readings' noise (InputKalman.noise)
)
N_INTERNAL = len(INTERNAL)
#: Default start of the move in samples after the start of the simulation.  The sample before
#: the start is the controller's first reading (the drive at rest); one more sample in front
#: lets masters that start every connection at 0 (FMPy's SSP runner) deliver a real reading.
DEFAULT_T_START_SAMPLES = 2


def controller_variables(
    params: DriveParams,
    *,
    jerk_psd: float | None = None,
    omega_eps: float | None = None,
    t_start: float | None = None,
    rest_deadband: float | None = None,
) -> tuple[Variable, ...]:
    """All variables of the controller FMU for the model ``params`` (value references 0..n-1)."""
    from ..backstepping import (
        CONTROL_JERK_PSD,
        default_omega_eps,
        default_rest_deadband,
        sampled_gains,
    )

    dt = 1.0 / params.experiment.sample_rate
    rows: list[Variable] = []

    def add(name, type_, causality, variability, unit, description, **kw):
        rows.append(
            Variable(name, len(rows), type_, causality, variability, unit, description, **kw)
        )

    def tunable(name, unit, description, start, lo):
        add(name, "Real", "parameter", "tunable", unit, description, start=float(start), min=lo,
            max=BIG, initial="exact")  # fmt: skip

    add("time", "Real", "independent", "continuous", "s", "simulation time")
    add(
        "encoder",
        "Integer",
        "input",
        "discrete",
        None,
        "encoder reading (counts, floor(phi counts_per_rev / 2 pi)) at the communication point",
        start=0,
        min=-2147483647,
        max=2147483647,
    )
    add(
        "phi",
        "Real",
        "input",
        "discrete",
        "rad",
        "rotor angle, read instead of the encoder when input_phi = 1 (quantised inside the "
        "controller as floor(phi counts_per_rev / 2 pi))",
        start=0.0,
        min=-1e9,
        max=1e9,
    )
    add(
        "u",
        "Real",
        "output",
        "discrete",
        "V",
        "motor voltage for the coming sample [t, t + sample period) (saturated to u_supply)",
        initial="calculated",
    )
    add(
        "u_unsat",
        "Real",
        "output",
        "discrete",
        "V",
        "u before the saturation",
        initial="calculated",
    )
    add(
        "saturated",
        "Integer",
        "output",
        "discrete",
        None,
        "1 where the saturation clipped u",
        initial="calculated",
    )
    for name, desc in (
        ("phi_hat", "Kalman estimate of phi at the last reading"),
        ("omega_hat", "Kalman estimate of omega at the last reading"),
        ("phi_d", "reference angle at the last reading"),
        ("omega_d", "reference speed at the last reading"),
        ("e1", "phi_hat - phi_d at the last reading"),
        ("z2", "omega_hat - omega_d + k1 e1 at the last reading"),
        ("V2", "e1^2/2 + kappa z2^2/2 at the last reading"),
    ):
        unit = {
            "phi_hat": "rad",
            "phi_d": "rad",
            "e1": "rad",
            "omega_hat": "rad/s",
            "omega_d": "rad/s",
            "z2": "rad/s",
        }.get(name)
        add(name, "Real", "output", "discrete", unit, desc, initial="calculated")
    g = params.backstepping
    k1, k2 = sampled_gains(g.k1, g.k2, g.kappa, dt)  # as Backstepping: stable when sampled
    for name, val, desc in (
        (
            "k1",
            k1,
            "backstepping gain k1 (1/s; the rig's, scaled down where the sampled loop "
            "would be unstable: controllers.law.sampled_gains)",
        ),
        ("k2", k2, "backstepping gain k2 (1/s; scaled with k1)"),
        ("kappa", g.kappa, "backstepping weight kappa"),
    ):
        add(
            name,
            "Real",
            "parameter",
            "tunable",
            None,
            desc,
            start=float(val),
            min=1e-12,
            max=BIG,
            initial="exact",
        )
    add(
        "u_supply",
        "Real",
        "parameter",
        "tunable",
        "V",
        "saturation of the voltage",
        start=float(params.experiment.u_supply),
        min=1e-12,
        max=BIG,
        initial="exact",
    )
    add(
        "omega_eps",
        "Real",
        "parameter",
        "tunable",
        "rad/s",
        "width of the friction-sign smoothing tanh(omega/omega_eps); 0: exact sign",
        start=float(default_omega_eps(params) if omega_eps is None else omega_eps),
        min=0.0,
        max=BIG,
        initial="exact",
    )
    add(
        "jerk_psd",
        "Real",
        "parameter",
        "fixed",
        None,
        "white-jerk density of the Kalman speed estimator of the PD law (law 1; rad^2/s^5)",
        start=float(CONTROL_JERK_PSD if jerk_psd is None else jerk_psd),
        min=1e-12,
        max=BIG,
        initial="exact",
    )
    add(
        "predict",
        "Integer",
        "parameter",
        "fixed",
        None,
        "1: compensate the one-sample delay by a model prediction, 0: no prediction",
        start=1,
        min=0,
        max=1,
        initial="exact",
    )
    add(
        "input_phi",
        "Integer",
        "parameter",
        "fixed",
        None,
        "0: read the input encoder (counts), 1: read the input phi and quantise it",
        start=0,
        min=0,
        max=1,
        initial="exact",
    )
    add(
        "t_start",
        "Real",
        "parameter",
        "fixed",
        "s",
        "time of the start of the move (reference time 0); the reading one sample before it "
        "is the first (drive at rest); u = 0 before",
        start=float(DEFAULT_T_START_SAMPLES * dt if t_start is None else t_start),
        min=dt,
        max=1e6,
        initial="exact",
    )
    # the controller's model of the drive (fixed: the reference was planned on it)
    for kw in parameter_rows(params, variability="fixed", prefix="controller model: "):
        add(**kw)
    add(
        "counts_per_rev",
        "Integer",
        "parameter",
        "fixed",
        None,
        "encoder counts per motor revolution",
        start=int(params.encoder.counts_per_rev),
        min=1,
        max=100_000_000,
        initial="exact",
        source="encoder.counts_per_rev",
    )
    # the reference governor (controllers.governor), last: the rows above keep their numbers
    from ..governor import DEFAULT_RECOVERY

    add(
        "governor",
        "Integer",
        "parameter",
        "fixed",
        None,
        "1: slow the reference along its path when the demand would exceed u_supply (the "
        "reference governor), 0: only clip",
        start=1,
        min=0,
        max=1,
        initial="exact",
    )
    add(
        "recovery",
        "Real",
        "parameter",
        "tunable",
        None,
        "fastest return of the governor's path speed to 1 (1/s)",
        start=float(DEFAULT_RECOVERY),
        min=1e-12,
        max=BIG,
        initial="exact",
    )
    add(
        "lag",
        "Real",
        "output",
        "discrete",
        "s",
        "time of the plan the governor has given up (the move ends that much later)",
        initial="calculated",
    )
    add(
        "path_speed",
        "Real",
        "output",
        "discrete",
        None,
        "the governor's path speed ds/dt of the reference (1: the plan's own pace)",
        initial="calculated",
    )
    # the stiction at rest (controllers.law.friction_sign), last: as above
    add(
        "rest_deadband",
        "Real",
        "parameter",
        "tunable",
        "rad",
        "at rest and |e1| above it the law compensates the dry friction in the direction of "
        "the error (and the prediction holds the drive up to the stiction); 0: off",
        start=float(default_rest_deadband(params) if rest_deadband is None else rest_deadband),
        min=0.0,
        max=BIG,
        initial="exact",
    )
    # the adapted model and the stopping look-ahead (controllers.backstepping), last
    from .. import backstepping as bs
    from ..adaptation import ADAPT_BOUNDS, ADAPT_PRIOR, load_reference

    q = 2.0 * math.pi / params.encoder.counts_per_rev
    for name, type_, unit, val, lo, desc in (
        (
            "adapt",
            "Integer",
            None,
            1,
            0,
            "1: estimate the plant's inertia, motor-constant and friction scales and its link "
            "load while the reference moves (least squares) and use them, 0: the model",
        ),
        (
            "adapt_prior",
            "Real",
            None,
            ADAPT_PRIOR[0],
            0.0,
            "prior weight of the torque and back-EMF factors (toward the model's)",
        ),
        (
            "adapt_prior_friction",
            "Real",
            None,
            ADAPT_PRIOR[1],
            0.0,
            "prior weight of the friction factor",
        ),
        (
            "adapt_prior_load",
            "Real",
            None,
            ADAPT_PRIOR[2],
            0.0,
            "prior weight of the link load (toward none), per volt of holding voltage squared",
        ),
        (
            "adapt_load_ref",
            "Real",
            "N.m",
            load_reference(np.append(params.vector(), 0.0)),
            1e-12,
            "the link torque 1 V holds at the drive's best ratio: the load's unit for its prior "
            "and its bound (u_supply of them)",
        ),
        ("adapt_min", "Real", None, ADAPT_BOUNDS[0], 1e-12, "lower bound of each factor"),
        ("adapt_max", "Real", None, ADAPT_BOUNDS[1], 1e-12, "upper bound of each factor"),
        (
            "u_brake",
            "Real",
            "V",
            bs.BRAKE_FRACTION * params.experiment.u_supply,
            0.0,
            "braking voltage of the stopping look-ahead (the governor's and the stop guard's); "
            "0: off",
        ),
        (
            "guard_tol",
            "Real",
            "rad",
            bs.GUARD_TOL_COUNTS * q,
            0.0,
            "the stop guard acts where the drive would stop more than this past the target",
        ),
        (
            "guard_land",
            "Real",
            "rad",
            bs.GUARD_LAND_COUNTS * q,
            0.0,
            "the stop guard lands the "
            "drive on the braking curve that ends this far short of the target",
        ),
        (
            "guard_speed",
            "Real",
            None,
            bs.GUARD_SPEED,
            0.0,
            "the stop guard acts above this many omega_eps of speed",
        ),
    ):
        kw = dict(min=lo, max=1 if type_ == "Integer" else BIG)
        add(name, type_, "parameter", "fixed", unit, desc, start=val, initial="exact", **kw)
    # the gains at rest under encoder noise (Backstepping.step), last: as above
    for name, unit, val, lo, desc in (
        (
            "rest_noise",
            "rad",
            bs.REST_NOISE_COUNTS * q,
            0.0,
            "rms residual of the readings against the model's one-step prediction above which "
            "the readings at rest are taken as noisy",
        ),
        (
            "rest_gain",
            None,
            bs.REST_GAIN,
            1e-12,
            "the gains at rest under encoder noise, a fraction of k1, k2 (where the drive "
            "floats: its dry friction below the linear feedback of one count)",
        ),
        ("noise_time", "s", bs.NOISE_TIME, 1e-12, "time constant of that rms"),
    ):
        tunable(name, unit, desc, val, lo)
    # the second law (controllers.pid.PDFeedForward), last: as above
    add(
        "law",
        "Integer",
        "parameter",
        "fixed",
        None,
        "0: backstepping; 1: PD + feed-forward (Kp, Kd on the Kalman estimate plus the planned "
        "voltage; governor as above, without the stopping look-ahead), as controllers.pid",
        start=0,
        min=0,
        max=1,
        initial="exact",
    )
    for name, unit, desc in (
        ("Kp", "V/rad", "PD + feed-forward: proportional gain (dsd validate sets tune_pd's)"),
        ("Kd", "V.s/rad", "PD + feed-forward: derivative gain (dsd validate sets tune_pd's)"),
    ):
        tunable(name, unit, desc, 0.0, 0.0)
    # the backstepping law's input-aware speed filter (controllers.speed_filter), last: as above
    from ..adaptation import rest_load_gain
    from ..speed_filter import dist_density, speed_density

    for name, unit, val, desc in (
        (
            "q_omega",
            None,
            speed_density(dt, 2.0 * math.pi / params.encoder.counts_per_rev),
            "speed random-walk density of the input-aware Kalman filter (rad^2/s^3; law 0)",
        ),
        (
            "q_dist",
            None,
            dist_density(dt, 2.0 * math.pi / params.encoder.counts_per_rev),
            "density of its disturbance's random walk (rad^2/s^5; law 0)",
        ),
        (
            "rest_load_gain",
            None,
            rest_load_gain(np.append(params.vector(), 0.0), k1, k2, g.kappa),
            "gain of the load's integral action at rest (controllers.adaptation.rest_load_step;"
            " 0: off)",
        ),
        (
            "adapt_brake",
            "V",
            params.experiment.u_supply,
            "braking voltage at which the estimator's two readings (a torque error or a load) "
            "are compared, the weaker braking kept (controllers.adaptation._least_favourable; "
            "0: the prior's reading alone)",
        ),
    ):
        add(name, "Real", "parameter", "fixed", unit, desc, start=float(val), min=0.0, max=BIG,
            initial="exact")  # fmt: skip
    return tuple(rows)


def controller_token(vs, reference_h: str, fmi_version: int = 2) -> str:
    """Instantiation token of the table *and* the reference (two moves, two tokens)."""
    import hashlib

    return instantiation_token((vs, hashlib.sha1(reference_h.encode()).hexdigest()), fmi_version)


def controller_header(vs, reference_h: str, fmi_version: int = 2) -> str:
    """``config.h`` of the controller (no states, no event indicators, co-simulation only)."""
    return c_header(
        vs,
        fmi_version,
        model_identifier=CONTROLLER_IDENTIFIER,
        states=(),
        derivatives=(),
        event_indicators=(),
        knowns=(),
        n_modes=1,
        n_internal=N_INTERNAL,
        model_exchange=False,
        token=controller_token(vs, reference_h, fmi_version),
    )


def _c_list(xs) -> str:
    out, line = [], []
    for x in xs:
        x = float(x)
        if not math.isfinite(x):
            raise ValueError(f"non-finite value {x} in the reference table")
        line.append(repr(x))
        if len(line) == 4:
            out.append("    " + ", ".join(line) + ",")
            line = []
    if line:
        out.append("    " + ", ".join(line) + ",")
    return "\n".join(out)


def reference_header(table, sample_period: float, feed_forward) -> str:
    """``reference.h``: the arrays of a :class:`controllers.backstepping.ReferenceTable`
    (phi_d, omega_d and the central mean acceleration on the grid ``j * sample_period / 2``)
    and the PD's feed-forward, the mean planned voltage per sample
    (:func:`controllers.closed_loop.sample_means`, zero after its end)."""
    phi, om, acc = table.arrays
    n = len(phi)
    return "\n".join(
        [
            "/* Generated by controllers.fmu from the planned trajectory: do not edit.",
            " * Samples j = 0..REF_N-1 at reference time j * REF_H (half the sample period). */",
            "#ifndef DSD_REFERENCE_H",
            "#define DSD_REFERENCE_H",
            "",
            f"#define REF_N {n}",
            f"#define SAMPLE_PERIOD {float(sample_period)!r}",
            f"#define REF_H {0.5 * float(sample_period)!r}",
            "/* first sample from which the reference rests to the end (ReferenceTable.j_end) */",
            f"#define REF_REST {int(table.j_end)}",
            "",
            "static const double REF_PHI[REF_N] = {",
            _c_list(phi),
            "};",
            "static const double REF_OMEGA[REF_N] = {",
            _c_list(om),
            "};",
            "static const double REF_ACC[REF_N] = {",
            _c_list(acc),
            "};",
            "/* mean planned voltage over sample k = 0..REF_NU-1 (PD + feed-forward) */",
            f"#define REF_NU {len(feed_forward)}",
            "static const double REF_U[REF_NU] = {",
            _c_list(feed_forward),
            "};",
            "",
            "#endif",
            "",
        ]
    )
