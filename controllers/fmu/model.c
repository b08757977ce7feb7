/* The backstepping tracking controller of the Dual Smart Drive as a co-simulation model.
 *
 * The same equations as the Python controller, each written in the arithmetic order of its
 * Python home (controllers/backstepping.py: Backstepping.step, _step_kernel; controllers/law.py:
 * backstepping_law, _predict, _rk2; controllers/adaptation.py: adapt_step; controllers/
 * governor.py, stopping.py; controllers/speed_filter.py: InputKalman.step, input_step;
 * sysid/kalman.py: EncoderKalman.step, predict_update, correct, _fill_model;
 * dsd_fmu/dynamics.py: terms_nb, through drive.h), so that fed the same readings it gives the
 * same voltages bit for bit (tests/test_controller_fmu.py: measured 0.0 V, tolerance 1e-9 V;
 * against Backstepping with its reference governor, idle or not):
 *
 *   reading c at t_k -> Kalman filter (state phi, omega, d; the adapted model's step under
 *   the voltage held over the last sample plus the disturbance d; cell-centre measurement;
 *   the PD law's: phi, omega, acc, white jerk) -> (phi_hat, omega_hat);  e1 = phi_hat - phi_d,  z2 = omega_hat - omega_d
 *   + k1 e1,  V2 = e1^2/2 + kappa z2^2/2;  state predicted 1.5 samples ahead (RK2, model
 *   under the voltage already committed);  u = (-e1/kappa + domega_d - k1 (omega - omega_d)
 *   - f(x) - k2 z2) / K(x) there (finite form: f = (A(u=0) - F tanh(omega/omega_eps)) / M,
 *   K = K_Mb / M, with M, A, F of the shared drive.h), clipped to +-u_supply.  The model is
 *   the adapted one (adaptStep: least-squares scales of inertia, motor constant and friction
 *   and a link load while the reference moves), the friction sign at rest points where the
 *   error asks
 *   (frictionSign), and the governor's stopping look-ahead (stopRate, stopGuard) keeps the
 *   reference and the drive able to stop at the target braking at u_brake.
 *
 * Timing (one-sample computation delay, as the rig and `dsd validate`): the controller samples
 * at its own instants t_k = t_start + k dt, whatever the master's step: doStep(t, h) runs the
 * instants in [t, t + h) with the input held at its value at t (eventUpdate), and leaves in u
 * the voltage held at t + h.  With h = dt on the grid that is one reading at t_k and the
 * voltage of [t_k+1, t_k+2).  Reference time tau = t - t_start.  The sample at tau = -dt is
 * the first reading (drive at rest): it gives the voltage of [0, dt) (law at the first
 * reading, fixed-point passes) and of [dt, 2 dt); before it the output is 0 V.  A sampled
 * model without continuous states: no derivatives, event indicators or directional
 * derivatives (config.h: NX = NZ = 0).
 */
#include <math.h>

#include "model.h"
#include "drive.h"
#include "reference.h"

#define R(name) (comp->d.R[vr_##name])
#define I(name) (comp->d.I[vr_##name])
#define X(name) (comp->d.X[X_##name])

/* the order of controllers.fmu.variables.INTERNAL */
enum { X_x0, X_x1, X_x2, X_p00, X_p01, X_p02, X_p11, X_p12, X_p22, X_u_now, X_u_next,
       X_sat_now, X_sat_next, X_started, X_instants, X_lag, X_path_speed,
       X_S0, X_g_phi = X_S0 + 36, X_g_om, X_noise_var, X_noisy,
       X_k1_eff, X_k2_eff, X_nz0, X_nz1, X_nz2, X_nv, X_nn };
/* the estimator's state (controllers.adaptation.ADAPT_STATE, 36 values from X_S0): the
 * regressors' single and double integrals, the normal equations of the five unknowns, b,
 * phi0, the start angle's offset, the estimates */
#define S(k) (comp->d.X[X_S0 + (k)])
enum { S_A = 10, S_B = 25, S_PHI0 = 30, S_DELTA = 31, S_EST = 32, N_UNKNOWN = 5 };
#define OFFSET_PRIOR 1.0   /* controllers.adaptation.OFFSET_PRIOR */

#define GRID_TOL 1e-6        /* samples: a time this close to a sample instant is at it */
#define MAX_SAMPLES_PER_STEP 1e8   /* sample instants one communication step may hold */
#define OMEGA_VAR0 1e2       /* initial variances of the Kalman filter (EncoderKalman) */
#define ACC_VAR0 1e6
#define INPUT_OMEGA_VAR0 1e-2  /* ... of the input-aware one (controllers.speed_filter) */
#define INPUT_DIST_VAR0 1e2
#define NOISE_SAMPLES 50.0   /* controllers.speed_filter.NOISE_SAMPLES, NOISE_CLIP */
#define NOISE_CLIP 3.0

static const double PI = 3.141592653589793;

void setStartValues(ModelInstance *comp) {
    /* the variable table's start values are already in place (instance.c) */
    for (int k = 0; k < N_INTERNAL; k++) comp->d.X[k] = 0.0;
    X(path_speed) = 1.0;                /* the reference governor idle: the plan's pace */
    S(S_EST) = S(S_EST + 1) = S(S_EST + 2) = 1.0;   /* the estimates start at the model */
    X(g_phi) = X(g_om) = NAN;
    comp->d.mode[0] = 0;
    comp->d.initialized = 0;
    R(phi_d) = REF_PHI[0];
    comp->dirty = 1;
}

int validModes(const ModelData *d) {
    const double n = d->X[X_instants];
    return d->mode[0] == 0 && (d->X[X_started] == 0.0 || d->X[X_started] == 1.0) &&
           n >= 0.0 && n < 9e15 && n == floor(n) && (n >= 1.0) == (d->X[X_started] == 1.0);
}

Status checkParameters(ModelInstance *comp) {
    if (R(K_D_fixed) == 0.0 && !(R(lam) > 1.0)) {
        logMessage(comp, Error, LOG_STATUS_ERROR,
                   "lam = %g: a crank drive (K_D_fixed = 0) needs lam > 1", R(lam));
        return Error;
    }
    return OK;
}

void initializeModes(ModelInstance *comp) {
    for (int k = 0; k < N_INTERNAL; k++) comp->d.X[k] = 0.0;
    X(path_speed) = 1.0;
    S(S_EST) = S(S_EST + 1) = S(S_EST + 2) = 1.0;
    X(g_phi) = X(g_om) = NAN;
    R(lag) = 0.0;
    R(path_speed) = 1.0;
    R(u) = R(u_unsat) = 0.0;
    I(saturated) = 0;
    R(phi_hat) = R(omega_hat) = R(e1) = R(z2) = R(V2) = 0.0;
    R(phi_d) = REF_PHI[0];
    R(omega_d) = REF_OMEGA[0];
    comp->d.initialized = 1;
}

/* The outputs are computed by doStep (a sampled controller): nothing to do when read. */
Status calculateValues(ModelInstance *comp) {
    comp->dirty = 0;
    return OK;
}

/* The controller's model of the drive (dsd_fmu.dynamics.terms_nb): the regime follows from
 * the crank angle; m_ext the link torque. */
static void termsAt(const Drive *m, double phi, double omega, double u, double m_ext,
                    double *M, double *A, double *F) {
    double g, dg, z;
    driveKinematics(m, phi, &g, &dg, &z);
    driveTerms(m, g, dg, omega, u, m_ext, driveRegime(z), M, A, F);
}

/* ... without a link torque */
static void terms(const Drive *m, double phi, double omega, double u, double *M, double *A,
                  double *F) {
    termsAt(m, phi, omega, u, 0.0, M, A, F);
}

/* The sign of the dry friction the law compensates (controllers.law.friction_sign):
 * tanh(omega/omega_eps) moving; at rest the rest of it in the direction the error asks for,
 * outside the deadband |e1| <= e_rest. */
static double frictionSign(double om, double e1, double eps, double e_rest) {
    double t;
    if (eps > 0.0) t = tanh(om / eps);
    else t = om > 0.0 ? 1.0 : (om < 0.0 ? -1.0 : 0.0);
    if (e_rest > 0.0) {
        if (e1 > e_rest) t = t + (1.0 - fabs(t)) * -1.0;
        else if (e1 < -e_rest) t = t + (1.0 - fabs(t)) * 1.0;
    }
    return t;
}

/* Unsaturated eq. (21) in the finite form (controllers.law.backstepping_law). */
static double law(const Drive *m, const ModelInstance *comp, double phi, double om,
                  double phi_d, double om_d, double dom_d) {
    double M, A0, F;
    termsAt(m, phi, om, 0.0, m->m_ext, &M, &A0, &F);
    const double eps = R(omega_eps), k1 = X(k1_eff), k2 = X(k2_eff), kappa = R(kappa);
    const double e1 = phi - phi_d;
    const double s = frictionSign(om, e1, eps, R(rest_deadband));
    const double f = (A0 - F * s) / M;
    const double K = m->K_Mb / M;
    const double z2 = om - om_d + k1 * e1;
    return (-e1 / kappa + dom_d - k1 * (om - om_d) - f - k2 * z2) / K;
}

/* Model acceleration (controllers.law._accel); stick > 0: at rest the rest of the friction
 * sign holds the drive up to stick times the dry friction, clip(A/F, -stick, stick) (stick =
 * 1: the model's stiction, as the law compensates it at rest). */
static double accel(const Drive *m, double phi, double om, double u, double eps,
                    double stick) {
    double M, A, F;
    termsAt(m, phi, om, u, m->m_ext, &M, &A, &F);
    double t = tanh(om / eps);
    if (stick > 0.0 && F > 0.0) {
        const double c = A / F;
        t = t + (1.0 - fabs(t)) * (c > stick ? stick : (c < -stick ? -stick : c));
    }
    return (A - F * t) / M;
}

static void rk2(const Drive *m, double *phi, double *om, double u, double h, double eps,
                double stick) {
    const double a1 = accel(m, *phi, *om, u, eps, stick);
    const double pm = *phi + 0.5 * h * *om, omm = *om + 0.5 * h * a1;
    const double a2 = accel(m, pm, omm, u, eps, stick);
    *phi = *phi + h * omm;
    *om = *om + h * a2;
}

/* Model state after h_a under u_a, then h_b under u_b (controllers.law._predict). */
static void predict(const Drive *m, const ModelInstance *comp, double *phi, double *om,
                    double u_a, double h_a, double u_b, double h_b, double eps) {
    const double stick = R(rest_deadband) > 0.0 ? 1.0 : 0.0;
    eps = eps > 0.0 ? eps : 1e-9;
    if (h_a > 0.0) rk2(m, phi, om, u_a, h_a, eps, stick);
    if (h_b > 0.0) rk2(m, phi, om, u_b, h_b, eps, stick);
}

static int refIndex(long j) { return j < 0 ? 0 : (j >= REF_N ? REF_N - 1 : (int)j); }

static double clip(double u, double lim, int *sat) {
    *sat = u > lim || u < -lim;
    return u > lim ? lim : (u < -lim ? -lim : u);
}

/* ---- the causal Kalman filters of the speed: the white-jerk one of the PD law
 * (sysid.kalman.EncoderKalman.step) and the input-aware one of the backstepping law
 * (controllers.speed_filter.InputKalman.step) ----
 * kalmanCorrect is sysid.kalman.correct, the recursion both share, in its arithmetic order so
 * the bits are the same: sums left to right, F P F' + Q starting from Q, the gain from the
 * column Pp[:, 0] of the full prediction, P -= K Pp[0, :], then P symmetrised by averaging
 * (kept as its upper triangle).  The prior mean xp comes from the caller. */
static void kalmanCorrect(ModelInstance *comp, const double xp[3], double Q[3][3],
                          double z, double Rm, double dt, double *phi, double *om) {
    const double F[3][3] = {{1.0, dt, 0.5 * dt * dt}, {0.0, 1.0, dt}, {0.0, 0.0, 1.0}};
    const double P[3][3] = {{X(p00), X(p01), X(p02)}, {X(p01), X(p11), X(p12)},
                            {X(p02), X(p12), X(p22)}};
    double FP[3][3], Pp[3][3], K[3], xn[3], Pn[3][3];
    for (int i = 0; i < 3; i++) {                   /* F P */
        for (int j = 0; j < 3; j++) {
            double s = 0.0;
            for (int m = 0; m < 3; m++) s += F[i][m] * P[m][j];
            FP[i][j] = s;
        }
    }
    for (int i = 0; i < 3; i++) {                   /* P = F P F' + Q, from Q */
        for (int j = 0; j < 3; j++) {
            double s = Q[i][j];
            for (int m = 0; m < 3; m++) s += FP[i][m] * F[j][m];
            Pp[i][j] = s;
        }
    }
    const double S = Pp[0][0] + Rm;
    const double r = z - xp[0];
    for (int i = 0; i < 3; i++) {                   /* K = P H' / S (column 0), x += K r */
        K[i] = Pp[i][0] / S;
        xn[i] = xp[i] + K[i] * r;
    }
    for (int i = 0; i < 3; i++)                     /* P -= K H P */
        for (int j = 0; j < 3; j++) Pn[i][j] = Pp[i][j] - K[i] * Pp[0][j];
    for (int i = 0; i < 3; i++) {                   /* symmetric to rounding: the average */
        for (int j = i + 1; j < 3; j++) {
            const double a = 0.5 * (Pn[i][j] + Pn[j][i]);
            Pn[i][j] = a;
            Pn[j][i] = a;
        }
    }
    X(x0) = xn[0]; X(x1) = xn[1]; X(x2) = xn[2];
    X(p00) = Pn[0][0]; X(p01) = Pn[0][1]; X(p02) = Pn[0][2];
    X(p11) = Pn[1][1]; X(p12) = Pn[1][2]; X(p22) = Pn[2][2];
    *phi = xn[0]; *om = xn[1];
}

/* The first reading: the angle at its cell centre, the drive at rest, the given variances of
 * the second and third state; returns 1 (nothing to predict) or 0 (started before). */
static int kalmanStart(ModelInstance *comp, double z, double var1, double var2, double *phi,
                       double *om) {
    if (X(started) != 0.0) return 0;
    const double q = 2.0 * PI / (double)I(counts_per_rev);
    X(x0) = z; X(x1) = 0.0; X(x2) = 0.0;
    X(p00) = pow(q, 2.0) / 12.0; X(p01) = 0.0; X(p02) = 0.0;
    X(p11) = var1; X(p12) = 0.0; X(p22) = var2;
    X(started) = 1.0;
    *phi = X(x0); *om = X(x1);
    return 1;
}

/* the white-jerk filter: x = F x, Q of sysid.kalman._fill_model */
static void kalman(ModelInstance *comp, int32_t counts, double dt, double *phi, double *om) {
    const double z = ((double)counts + 0.5) * (2.0 * PI / (double)I(counts_per_rev));
    if (kalmanStart(comp, z, OMEGA_VAR0, ACC_VAR0, phi, om)) return;
    const double jerk = R(jerk_psd), d2 = dt * dt, d3 = d2 * dt;
    const double F[3][3] = {{1.0, dt, 0.5 * d2}, {0.0, 1.0, dt}, {0.0, 0.0, 1.0}};
    double Q[3][3];
    Q[0][0] = jerk * d3 * d2 / 20.0;
    Q[0][1] = Q[1][0] = jerk * d2 * d2 / 8.0;
    Q[0][2] = Q[2][0] = jerk * d3 / 6.0;
    Q[1][1] = jerk * d3 / 3.0;
    Q[1][2] = Q[2][1] = jerk * d2 / 2.0;
    Q[2][2] = jerk * dt;
    const double x[3] = {X(x0), X(x1), X(x2)};
    double xp[3];
    for (int i = 0; i < 3; i++) {
        double s = 0.0;
        for (int j = 0; j < 3; j++) s += F[i][j] * x[j];
        xp[i] = s;
    }
    kalmanCorrect(comp, xp, Q, z, pow(2.0 * PI / (double)I(counts_per_rev), 2.0) / 12.0, dt,
                  phi, om);
}

/* the readings' noise (controllers.speed_filter.noise_step): the mean square of their third
 * difference over NOISE_SAMPLES, each square held to NOISE_CLIP^2 times it, at least
 * 20 r0 / NOISE_CLIP^2;
 * R = max(r0, v / 20) */
static double noiseStep(ModelInstance *comp, double z, double r0) {
    if (X(nn) >= 3.0) {
        const double d3 = z - 3.0 * X(nz2) + 3.0 * X(nz1) - X(nz0);
        const double v = X(nv);
        const double c = NOISE_CLIP * NOISE_CLIP * v;
        const double w = v + ((d3 * d3 < c ? d3 * d3 : c) - v) / NOISE_SAMPLES;
        const double lo = 20.0 * r0 / (NOISE_CLIP * NOISE_CLIP);  /* the clip's floor */
        X(nv) = w > lo ? w : lo;
    } else {
        X(nv) = 20.0 * r0;
        X(nn) += 1.0;
    }
    X(nz0) = X(nz1); X(nz1) = X(nz2); X(nz2) = z;
    return r0 > X(nv) / 20.0 ? r0 : X(nv) / 20.0;
}

/* the input-aware filter (controllers.speed_filter.input_step): the mean advanced by the
 * model m (the adapted drive before this sample's estimator step) under the voltage u held
 * over the sample, plus the disturbance x2; Q = diag(0, q_omega dt, q_dist dt) */
static void kalmanInput(ModelInstance *comp, const Drive *m, int32_t counts, double dt,
                        double u, double *phi, double *om) {
    const double q = 2.0 * PI / (double)I(counts_per_rev);
    const double z = ((double)counts + 0.5) * q;
    const double Rm = noiseStep(comp, z, q * q / 12.0);
    if (kalmanStart(comp, z, INPUT_OMEGA_VAR0, INPUT_DIST_VAR0, phi, om)) return;
    const double eps = R(omega_eps) > 0.0 ? R(omega_eps) : 1e-9;
    double p = X(x0), o = X(x1);
    rk2(m, &p, &o, u, dt, eps, 0.0);
    const double d = X(x2);
    const double xp[3] = {p + 0.5 * d * dt * dt, o + d * dt, d};
    double Q[3][3] = {{0.0, 0.0, 0.0}, {0.0, R(q_omega) * dt, 0.0},
                      {0.0, 0.0, R(q_dist) * dt}};
    kalmanCorrect(comp, xp, Q, z, Rm, dt, phi, om);
}

/* ---- the reference governor (controllers/governor.py, governed_law of
 * controllers/backstepping.py), in their arithmetic order ----
 * The reference is the plan slowed along its path: path time s = tau - lag, path speed
 * r = ds/dt in [0, 1], phi_r = phi_d(s), omega_r = r omega_d(s), domega_r = r^2 domega_d(s)
 * + (r - r_prev)/dt omega_d(s).  The law's demand is then a quadratic in r; the governor takes
 * the largest r (at most r_prev + recovery dt) whose demand fits u_supply.  Idle (lag == 0,
 * r == 1) until a demand would exceed the supply: the voltages of the law alone. */
#define GOV_TOL 1e-9         /* V: controllers.governor.FEASIBLE_TOL */

static double govHermite(double s, double h, double y0, double y1, double d0, double d1) {
    const double s2 = s * s;
    const double s3 = s2 * s;
    return ((2.0 * s3 - 3.0 * s2 + 1.0) * y0 + (s3 - 2.0 * s2 + s) * h * d0
            + (-2.0 * s3 + 3.0 * s2) * y1 + (s3 - s2) * h * d1);
}

/* (phi_d, omega_d, acc) at the fractional half-sample index x (governor.table_at) */
static void govTableAt(double x, double h, double *phi, double *om, double *acc) {
    if (x <= 0.0) {
        *phi = REF_PHI[0]; *om = REF_OMEGA[0]; *acc = REF_ACC[0];
        return;
    }
    if (x >= (double)(REF_N - 1)) {
        *phi = REF_PHI[REF_N - 1]; *om = REF_OMEGA[REF_N - 1]; *acc = REF_ACC[REF_N - 1];
        return;
    }
    const int j = (int)floor(x);
    const double s = x - (double)j;
    *phi = govHermite(s, h, REF_PHI[j], REF_PHI[j + 1], REF_OMEGA[j], REF_OMEGA[j + 1]);
    *om = govHermite(s, h, REF_OMEGA[j], REF_OMEGA[j + 1], REF_ACC[j], REF_ACC[j + 1]);
    *acc = (1.0 - s) * REF_ACC[j] + s * REF_ACC[j + 1];
}

static double govViolation(double a2, double a1, double a0, double r, double lim) {
    const double u = (a2 * r + a1) * r + a0;
    const double v = fabs(u) - lim;
    return v < 0.0 ? 0.0 : v;
}

/* real roots of a2 r^2 + a1 r + c = 0 (NAN where there is none) */
static void govRoots(double a2, double a1, double c, double *r1, double *r2) {
    *r1 = *r2 = NAN;
    if (a2 == 0.0) {
        if (a1 != 0.0) *r1 = -c / a1;
        return;
    }
    const double disc = a1 * a1 - 4.0 * a2 * c;
    if (disc < 0.0) return;
    const double sq = sqrt(disc);
    const double q = a1 >= 0.0 ? -0.5 * (a1 + sq) : -0.5 * (a1 - sq);
    if (q == 0.0) {
        *r1 = 0.0;
        return;
    }
    *r1 = q / a2;
    *r2 = c / q;
}

/* the largest r in [lo, hi] with |u(r)| <= lim, -1 if none (governor._largest_feasible) */
static double govLargestFeasible(double a2, double a1, double a0, double lim, double lo,
                                 double hi) {
    if (govViolation(a2, a1, a0, hi, lim) <= GOV_TOL) return hi;
    double best = -1.0;
    const double cs[2] = {a0 - lim, a0 + lim};
    for (int i = 0; i < 2; i++) {
        double rr[2];
        govRoots(a2, a1, cs[i], &rr[0], &rr[1]);
        for (int k = 0; k < 2; k++) {
            const double r = rr[k];
            if (r == r && lo <= r && r <= hi && r > best &&
                govViolation(a2, a1, a0, r, lim) <= GOV_TOL)
                best = r;
        }
    }
    if (best < 0.0 && govViolation(a2, a1, a0, lo, lim) <= GOV_TOL) best = lo;
    return best;
}

/* governor.max_feasible_rate: the path speed, and through *ok whether its demand fits */
static double govMaxFeasibleRate(double a2, double a1, double a0, double lim, double r_cap,
                                 int *ok) {
    const double r = govLargestFeasible(a2, a1, a0, lim, 0.0, r_cap);
    *ok = r >= 0.0;
    if (*ok) return r;
    double best = r_cap, vb = govViolation(a2, a1, a0, r_cap, lim);
    const double v0 = govViolation(a2, a1, a0, 0.0, lim);
    if (v0 < vb) { best = 0.0; vb = v0; }
    if (a2 != 0.0) {
        const double rv = -a1 / (2.0 * a2);
        if (0.0 < rv && rv < r_cap) {
            const double vv = govViolation(a2, a1, a0, rv, lim);
            if (vv < vb) { best = rv; vb = vv; }
        }
    }
    return best;
}

/* (phi_r, omega_r) of the (governed) reference at half-sample index jc */
static void govReferenceNow(const ModelInstance *comp, int jc, double *pd, double *od) {
    const double lag = X(lag), r = X(path_speed), dt = SAMPLE_PERIOD;
    if (lag == 0.0 && r == 1.0) {
        *pd = REF_PHI[jc];
        *od = REF_OMEGA[jc];
        return;
    }
    double acc;
    govTableAt((double)jc - lag / (0.5 * dt), 0.5 * dt, pd, od, &acc);
    *od = r * *od;
}

/* Eq. (21) at (phi, om) against the governed reference at half-sample index x of the plan's
 * time axis; advances the governor's lag and path speed; *ok: the demand fits the supply. */
static double governedLaw(const Drive *m, ModelInstance *comp, double phi, double om,
                          double x, double r_stop, int *ok) {
    const double dt = SAMPLE_PERIOD, h = 0.5 * dt;
    const double lag = X(lag), r_prev = X(path_speed);
    const double k1 = X(k1_eff), k2 = X(k2_eff), lim = R(u_supply);
    double pd, od, ad, M, A, F;
    govTableAt(x - lag / h, h, &pd, &od, &ad);
    terms(m, phi, om, 0.0, &M, &A, &F);
    const double K = m->K_Mb / M;
    const double a0 = law(m, comp, phi, om, pd, 0.0, -r_prev * od / dt);
    const double a2 = ad / K;
    const double a1 = od * (1.0 / dt + k1 + k2) / K;
    const double rc = r_prev + R(recovery) * dt;
    double cap = rc < 1.0 ? rc : 1.0;
    cap = r_stop < cap ? r_stop : cap;          /* the stopping look-ahead (stop_rate) */
    const double r = govMaxFeasibleRate(a2, a1, a0, lim, cap, ok);
    const double u = law(m, comp, phi, om, pd, r * od, r * r * ad + (r - r_prev) * od / dt);
    X(path_speed) = r;
    X(lag) = lag + (1.0 - r) * dt;
    return u;
}

/* ---- the adapted model (controllers.adaptation.adapt_step) ----
 * The plant is the model with every inertia scaled by s_J, the motor constant by s_k, every
 * friction by s_F and a link load L: domega/dt = alpha w_u + beta w_e + gamma w_f + lam w_l
 * + w_c, alpha = s_k/s_J, beta = s_k^2/s_J, gamma = s_F/s_J, lam = L/s_J.  Integrated twice
 * from the first reading the angle is linear in them; least squares over the samples while
 * the reference moves (the dry friction against the move's direction), with a prior, each
 * estimate projected onto its box. */
static double adaptClip(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* A x = b, A symmetric positive definite N_UNKNOWN x N_UNKNOWN
 * (controllers.adaptation._solve_spd: Cholesky, the same loop order) */
static void solveSpdN(double A[N_UNKNOWN][N_UNKNOWN], const double b[N_UNKNOWN],
                      double x[N_UNKNOWN], int n) {
    double L[N_UNKNOWN][N_UNKNOWN] = {{0.0}}, y[N_UNKNOWN];
    for (int i = 0; i < n; i++)
        for (int j = 0; j <= i; j++) {
            double s = A[i][j];
            for (int k = 0; k < j; k++) s -= L[i][k] * L[j][k];
            L[i][j] = i == j ? sqrt(s) : s / L[j][j];
        }
    for (int i = 0; i < n; i++) {
        double s = b[i];
        for (int k = 0; k < i; k++) s -= L[i][k] * y[k];
        y[i] = s / L[i][i];
    }
    for (int i = n - 1; i >= 0; i--) {
        double s = y[i];
        for (int k = i + 1; k < n; k++) s -= L[k][i] * x[k];
        x[i] = s / L[i][i];
    }
}

static void solveSpd(double A[N_UNKNOWN][N_UNKNOWN], const double b[N_UNKNOWN],
                     double x[N_UNKNOWN]) {
    solveSpdN(A, b, x, N_UNKNOWN);
}

/* The model's regressors (w_u, w_e, w_f, w_l, w_c) at (phi, om) under u, the dry friction
 * against the move's direction sgn (controllers.adaptation._regressors) */
static void regressors(const Drive *m0, const ModelInstance *comp, double phi, double om,
                       double u, double sgn, double w[5]) {
    double M, Ap, F, Mn, An, Fn, M1, A1, F1, M0, A0, F0;
    terms(m0, phi, om, 0.0, &M, &Ap, &F);
    terms(m0, phi, -om, 0.0, &Mn, &An, &Fn);
    termsAt(m0, phi, 0.0, 0.0, 1.0, &M1, &A1, &F1);
    terms(m0, phi, 0.0, 0.0, &M0, &A0, &F0);
    const double Kb = R(k_m) / R(R_M);
    const double ke = Kb * R(k_E);
    w[0] = Kb * u / M;
    w[1] = -ke * om / M;
    w[2] = (0.5 * (Ap - An) + ke * om - F * sgn) / M;
    w[3] = (A1 - A0) / M;
    w[4] = 0.5 * (Ap + An) / M;
}

/* The least squares of the sums in the state plus the prior of weights pk (torque and
 * back-EMF), pf (friction), pl (load), the offset held in its cell
 * (controllers.adaptation._normal_equations, _solve_offset_in_cell) */
static void adaptSolve(const ModelInstance *comp, double pk, double pf, double pl,
                       double th[N_UNKNOWN]) {
    double A[N_UNKNOWN][N_UNKNOWN], b[N_UNKNOWN];
    int k = S_A;
    for (int i = 0; i < N_UNKNOWN; i++)
        for (int j = i; j < N_UNKNOWN; j++) {
            A[i][j] = S(k);
            A[j][i] = S(k);
            k++;
        }
    for (int i = 0; i < N_UNKNOWN; i++) b[i] = S(S_B + i);
    const double pw[N_UNKNOWN] = {pk, pk, pf, pl, OFFSET_PRIOR};
    for (int i = 0; i < N_UNKNOWN; i++) A[i][i] += pw[i];
    b[0] += pw[0];
    b[1] += pw[1];
    b[2] += pw[2];
    solveSpd(A, b, th);
    const double d_max = PI / (double)I(counts_per_rev);
    if (!(fabs(th[4]) <= d_max)) {
        const double d = th[4] > 0.0 ? d_max : -d_max;
        double A4[N_UNKNOWN][N_UNKNOWN] = {{0.0}}, b4[N_UNKNOWN] = {0.0}, t4[N_UNKNOWN];
        for (int i = 0; i < 4; i++) {
            b4[i] = b[i] - A[i][4] * d;
            for (int j = 0; j < 4; j++) A4[i][j] = A[i][j];
        }
        solveSpdN(A4, b4, t4, 4);
        for (int i = 0; i < 4; i++) th[i] = t4[i];
        th[4] = d;
    }
}

static void adaptStep(const Drive *m0, ModelInstance *comp, double phi_prev, double phi_now,
                      double om_prev, double om_now, double u_prev, double z, double dt) {
    /* the regressors' mean over the sample (its middle angle, the angle's advance as the
     * speed) and their slope (the two estimates): controllers.adaptation._integrate */
    const double sgn = REF_PHI[REF_N - 1] >= REF_PHI[0] ? 1.0 : -1.0;  /* the move's way */
    double w[5], w0[5], w1[5];
    regressors(m0, comp, 0.5 * (phi_prev + phi_now), (phi_now - phi_prev) / dt, u_prev, sgn, w);
    regressors(m0, comp, phi_prev, om_prev, u_prev, sgn, w0);
    regressors(m0, comp, phi_now, om_now, u_prev, sgn, w1);
    const double h2 = 0.5 * dt * dt, h12 = dt * dt / 12.0;
    for (int i = 0; i < 5; i++) {
        S(5 + i) += S(i) * dt + w[i] * h2 - (w1[i] - w0[i]) * h12;
        S(i) += w[i] * dt;
    }
    const double y = z - S(S_PHI0) - S(9);
    const double x[N_UNKNOWN] = {S(5), S(6), S(7), S(8), 1.0};  /* the last: the offset */
    int k = S_A;
    for (int i = 0; i < N_UNKNOWN; i++) {
        S(S_B + i) += x[i] * y;
        for (int j = i; j < N_UNKNOWN; j++) S(k++) += x[i] * x[j];
    }
    /* the least favourable of the two readings (controllers.adaptation._least_favourable):
     * the prior as given, and the torque's and the load's weights swapped */
    const double ref = R(adapt_load_ref), pk = R(adapt_prior), pl = R(adapt_prior_load);
    const double pf = R(adapt_prior_friction);
    double th[N_UNKNOWN], th2[N_UNKNOWN];
    adaptSolve(comp, pk, pf, pl / (ref * ref), th);
    const double ub = R(adapt_brake);
    if (ub > 0.0) {
        adaptSolve(comp, pl, pf, pk / (ref * ref), th2);
        double wb[5], a1 = 0.0, a2 = 0.0;
        regressors(m0, comp, phi_now, om_now, -sgn * ub, sgn, wb);
        for (int i = 0; i < 4; i++) {
            a1 += wb[i] * th[i];
            a2 += wb[i] * th2[i];
        }
        if (sgn * a2 > sgn * a1)
            for (int i = 0; i < N_UNKNOWN; i++) th[i] = th2[i];
    }
    S(S_DELTA) = th[4];
    const double lo = R(adapt_min), hi = R(adapt_max), l_max = R(u_supply) * ref;
    S(S_EST) = adaptClip(th[0], lo, hi);
    S(S_EST + 1) = adaptClip(th[1], lo, hi);
    S(S_EST + 2) = adaptClip(th[2], lo, hi);
    S(S_EST + 3) = adaptClip(th[3], -l_max, l_max);
}

/* The load's tuning function at rest (controllers.adaptation.rest_load_step): lam +=
 * dt gain kappa w_l z2, z2 = omega + k1 e1, outside the deadband; projected onto the load's
 * bound.  The integral action at rest. */
static void restLoad(const Drive *m0, ModelInstance *comp, double phi, double om, double e1,
                     double dt) {
    if (!(fabs(e1) > R(rest_deadband))) return;
    double M, A0, F0, M1, A1, F1;
    terms(m0, phi, 0.0, 0.0, &M, &A0, &F0);
    termsAt(m0, phi, 0.0, 0.0, 1.0, &M1, &A1, &F1);
    const double z2 = om + R(k1) * e1;
    const double l_max = R(u_supply) * R(adapt_load_ref);
    S(S_EST + 3) = adaptClip(S(S_EST + 3) + dt * R(rest_load_gain) * R(kappa) *
                             ((A1 - A0) / M) * z2, -l_max, l_max);
}

/* The drive of the adapted model: the parameters scaled as adapt_step scales P, its load. */
static void adaptedDrive(const ModelInstance *comp, Drive *d) {
    double Rs[N_VARIABLES];
    for (int i = 0; i < N_VARIABLES; i++) Rs[i] = comp->d.R[i];
    const double al = S(S_EST), be = S(S_EST + 1), ga = S(S_EST + 2), la = S(S_EST + 3);
    const double sk = be / al;
    const double sj = sk / al;
    const double sf = ga * sj;
    Rs[vr_J_M] = comp->d.R[vr_J_M] * sj;
    Rs[vr_J_1] = comp->d.R[vr_J_1] * sj;
    Rs[vr_J_2] = comp->d.R[vr_J_2] * sj;
    Rs[vr_k_m] = comp->d.R[vr_k_m] * sk;
    Rs[vr_k_E] = comp->d.R[vr_k_E] * sk;
    Rs[vr_b_M] = comp->d.R[vr_b_M] * sf;
    Rs[vr_b_1] = comp->d.R[vr_b_1] * sf;
    Rs[vr_M_FR_1] = comp->d.R[vr_M_FR_1] * sf;
    Rs[vr_b_2] = comp->d.R[vr_b_2] * sf;
    Rs[vr_M_FR_2] = comp->d.R[vr_M_FR_2] * sf;
    driveSet(d, Rs);
    d->m_ext = la * sj;
}

/* ---- the stopping look-ahead (controllers.stopping: _stop_distance, stop_rate,
 * _overrun, stop_guard, _guard_states) ---- */
#define GUARD_BISECTIONS 40  /* controllers.backstepping.GUARD_BISECTIONS */

/* distance along sgn the model needs to stop from (phi, om) braking at -sgn u_b */
static double stopDistance(const Drive *m, double phi, double om, double sgn, double u_b,
                           double eps, double h) {
    const double phi0 = phi;
    for (long k = 0; k < 100000; k++) {
        if (sgn * om <= 0.0) break;
        double p1 = phi, o1 = om;
        rk2(m, &p1, &o1, -sgn * u_b, h, eps, 0.0);
        if (sgn * o1 <= 0.0) {
            const double a = (om - o1) / h;
            phi = phi + 0.5 * om * om / a;
            break;
        }
        phi = p1;
        om = o1;
    }
    return sgn * (phi - phi0);
}

static double refSign(void) { return REF_PHI[REF_N - 1] >= REF_PHI[0] ? 1.0 : -1.0; }

/* the largest path speed <= 1 at which the reference at half-sample index x can still stop
 * at the target braking at u_b (stop_rate) */
static double stopRate(const Drive *m, double x, double h, double eps, double u_b,
                       double tol) {
    if (u_b <= 0.0) return 1.0;
    const double target = REF_PHI[REF_N - 1], sgn = refSign();
    double pd, od, ad;
    govTableAt(x, h, &pd, &od, &ad);
    const double d = sgn * (target - pd);
    if (sgn * od <= 0.0) return 1.0;
    eps = eps > 0.0 ? eps : 1e-9;
    const double D = stopDistance(m, pd, od, sgn, u_b, eps, 2.0 * h);
    if (D <= d) return 1.0;
    if (d + tol <= 0.0) return 0.0;
    double r = sqrt((d + tol) / (D + tol));
    for (int k = 0; k < 2; k++) {
        const double Dr = stopDistance(m, pd, r * od, sgn, u_b, eps, 2.0 * h);
        if (Dr <= 0.0) break;
        const double v = r * sqrt((d + tol) / (Dr + tol));
        r = v < 1.0 ? v : 1.0;
    }
    return r;
}

static double overrun(const Drive *m, double phi, double om, double u, double sgn,
                      double target, double u_b, double eps, double dt) {
    double p2 = phi, o2 = om;
    rk2(m, &p2, &o2, u, dt, eps, 0.0);
    return stopDistance(m, p2, o2, sgn, u_b, eps, dt) - sgn * (target - p2);
}

/* the voltage for the next sample with the drive still able to stop at the target
 * (stop_guard); *guarded: it lowered u */
static double stopGuard(const Drive *m, const ModelInstance *comp, double phi, double om,
                        double phi2, double om2, double u, int *guarded) {
    const double dt = SAMPLE_PERIOD, lim = R(u_supply), u_b = R(u_brake);
    const double tol = R(guard_tol), om_min = R(guard_speed) * R(omega_eps);
    const double land = R(guard_land);
    *guarded = 0;
    if (u_b <= 0.0) return u;
    const double target = REF_PHI[REF_N - 1], sgn = refSign();
    if (sgn * om <= om_min || !(sgn * om2 > om_min)) return u;
    double eps = R(omega_eps);
    eps = eps > 0.0 ? eps : 1e-9;
    if (overrun(m, phi, om, u, sgn, target, u_b, eps, dt) <= tol) return u;
    if (overrun(m, phi2, om2, u, sgn, target, u_b, eps, dt) <= tol) return u;
    *guarded = 1;
    double lo = -sgn * lim;
    if (overrun(m, phi, om, lo, sgn, target, u_b, eps, dt) >= -land) return lo;
    double hi = u;
    for (int k = 0; k < GUARD_BISECTIONS; k++) {
        const double mid = 0.5 * (lo + hi);
        if (overrun(m, phi, om, mid, sgn, target, u_b, eps, dt) > -land) hi = mid;
        else lo = mid;
    }
    return lo;
}

/* ---- the second law, law = 1: PD + feed-forward (controllers.pid.PDFeedForward), in its
 * arithmetic order ----
 * u = u_ff + Kp (phi_d - phi) + Kd (omega_d - omega) on the Kalman estimate, the reference at
 * the reading, u_ff the mean planned voltage over the sample the voltage is held; governed,
 * the model inverted along the governed reference (the planned voltage holds only at the
 * plan's speed) and the path speed from the quadratic demand. */
static double pdLaw(const ModelInstance *comp, double phi, double om, long j_meas,
                    long j_apply) {
    const int jj = refIndex(2 * j_meas);
    const double ff = j_apply >= 0 && j_apply < REF_NU ? REF_U[j_apply] : 0.0;
    return ff + R(Kp) * (REF_PHI[jj] - phi) + R(Kd) * (REF_OMEGA[jj] - om);
}

static double pdGovernedLaw(const Drive *m, ModelInstance *comp, double phi, double om,
                            long j, int *ok) {
    const double dt = SAMPLE_PERIOD, h = 0.5 * dt, r_prev = X(path_speed), lim = R(u_supply);
    const double x = ((double)j * dt) / h - X(lag) / h;
    double pd, od, ad, pa, oa, aa, M, A1, F, Mm, Am, Fm;
    govTableAt(x, h, &pd, &od, &ad);
    const double fb = R(Kp) * (pd - phi) + R(Kd) * (r_prev * od - om);
    govTableAt(x + 3.0, h, &pa, &oa, &aa);     /* t + 1.5 dt on the path */
    terms(m, pa, oa, 0.0, &M, &A1, &F);
    terms(m, pa, -oa, 0.0, &Mm, &Am, &Fm);
    const double lin = 0.5 * (A1 - Am), quad = 0.5 * (A1 + Am);
    const double s = tanh(oa / R(omega_eps));
    const double Kb = m->K_Mb;
    const double a2 = (M * aa - quad) / Kb;
    const double a1 = (M * oa / dt - lin) / Kb;
    const double a0 = (-M * r_prev * oa / dt + F * s) / Kb + fb;
    const double rc = r_prev + R(recovery) * dt;
    const double r = govMaxFeasibleRate(a2, a1, a0, lim, rc < 1.0 ? rc : 1.0, ok);
    const double u = (a2 * r + a1) * r + a0;
    X(path_speed) = r;
    X(lag) = X(lag) + (1.0 - r) * dt;
    return u;
}

/* One sample of PDFeedForward.step at reference time j * dt with reading c. */
static void samplePD(ModelInstance *comp, long j, int32_t c) {
    const double dt = SAMPLE_PERIOD, lim = R(u_supply);
    const int first = X(started) == 0.0;
    double phi, om;
    int sat, ok;
    kalman(comp, c, dt, &phi, &om);
    R(phi_hat) = phi;
    R(omega_hat) = om;
    if (first) {
        X(u_now) = clip(pdLaw(comp, phi, om, j, j), lim, &sat);
        X(sat_now) = sat;
    } else {
        X(u_now) = X(u_next);
        X(sat_now) = X(sat_next);
    }
    double pd, od;
    govReferenceNow(comp, refIndex(2 * j), &pd, &od);
    R(phi_d) = pd;
    R(omega_d) = od;
    R(e1) = phi - pd;
    R(z2) = 0.0;                                /* no Lyapunov function: 0, as V2 */
    R(V2) = 0.0;
    int done = 0;
    if (X(lag) == 0.0 && X(path_speed) == 1.0) {
        const double uu = pdLaw(comp, phi, om, j, j + 1);
        R(u_unsat) = uu;
        X(u_next) = clip(uu, lim, &sat);
        X(sat_next) = sat;
        done = !(I(governor) && sat);
    }
    if (!done) {
        const double uu = pdGovernedLaw(&driveCache(comp)->d, comp, phi, om, j, &ok);
        R(u_unsat) = uu;
        X(u_next) = clip(uu, lim, &sat);
        X(sat_next) = !ok;
    }
    R(lag) = X(lag);
    R(path_speed) = X(path_speed);
}

/* The estimate of sample j (Backstepping.step, _estimate): the speed filter on the model
 * adapted up to the last sample, then the estimator on this reading (its start angle at the
 * first, the least squares while the reference moves, the load's tuning function once it
 * rests).  Returns the reading's cell centre z; whether the reference rests in *rests. */
static double estimateSample(ModelInstance *comp, long j, int32_t c, double *phi, double *om,
                             int *rests) {
    const Drive *m0 = &driveCache(comp)->d;
    const double dt = SAMPLE_PERIOD;
    const int first = X(started) == 0.0;
    const double phi_prev = R(phi_hat), om_prev = R(omega_hat);
    {
        Drive mf;
        adaptedDrive(comp, &mf);
        kalmanInput(comp, &mf, c, dt, X(u_now), phi, om);
    }
    R(phi_hat) = *phi;
    R(omega_hat) = *om;
    const double z = ((double)c + 0.5) * (2.0 * PI / (double)I(counts_per_rev));
    /* the (governed) reference rests from REF_REST on */
    *rests = (double)(2 * j) - X(lag) / (0.5 * dt) >= (double)REF_REST;
    if (first) {
        S(S_PHI0) = z;
    } else if (I(adapt) && *rests) {
        restLoad(m0, comp, *phi, *om, *phi - REF_PHI[REF_N - 1], dt);
    } else if (I(adapt)) {
        adaptStep(m0, comp, phi_prev, *phi, om_prev, *om, X(u_now), z, dt);
    }
    return z;
}

/* Encoder noise at rest (Backstepping._rest_gains): the rms residual of the readings against
 * the model's prediction of this sample from the last estimate (g_phi); above rest_noise,
 * where the drive floats (its dry friction below the linear feedback of one count), the
 * gains drop to rest_gain of the tracking gains until the reference moves again. */
static void restGains(ModelInstance *comp, const Drive *m, double phi, double z, int rests) {
    const double dt = SAMPLE_PERIOD;
    if (!rests) {
        X(noisy) = 0.0;
    } else if (X(noisy) == 0.0 && sqrt(X(noise_var)) > R(rest_noise)) {
        double M, A, F;
        terms(m, phi, 0.0, 0.0, &M, &A, &F);
        const double k_lin = 1.0 / R(kappa) + R(k1) * R(k2);
        X(noisy) = !(F > 2.0 * R(rest_deadband) * k_lin * M);
    }
    if (X(g_phi) == X(g_phi)) {
        const double res = z - X(g_phi);
        const double na = dt / R(noise_time) < 1.0 ? dt / R(noise_time) : 1.0;
        X(noise_var) += (res * res - X(noise_var)) * na;
    }
    const double g = X(noisy) != 0.0 ? R(rest_gain) : 1.0;
    X(k1_eff) = R(k1) * g;
    X(k2_eff) = R(k2) * g;
}

/* The voltage of [0, dt) (Backstepping._first_voltage): computed one sample earlier from the
 * same reading, evaluated at the middle of its sample, which depends on itself: a fixed
 * point. */
static void firstVoltage(ModelInstance *comp, const Drive *m, double phi, double om, long jn) {
    const int pred = I(predict) != 0;
    double u = 0.0, uu = 0.0;
    int sat = 0;
    for (int it = 0; it < (pred ? 3 : 1); it++) {
        double pm = phi, omm = om;
        predict(m, comp, &pm, &omm, 0.0, 0.0, u, pred ? 0.5 * SAMPLE_PERIOD : 0.0,
                R(omega_eps));
        const int jj = refIndex(jn + (pred ? 1 : 0));
        uu = law(m, comp, pm, omm, REF_PHI[jj], REF_OMEGA[jj], REF_ACC[jj]);
        u = clip(uu, R(u_supply), &sat);
    }
    X(u_now) = u;
    X(sat_now) = sat;
}

/* The errors of this reading against the governed reference now (the outputs phi_d,
 * omega_d, e1, z2, V2). */
static void errorsNow(ModelInstance *comp, double phi, double om, long jn) {
    double pd, od;
    govReferenceNow(comp, refIndex(jn), &pd, &od);
    const double e1 = phi - pd;
    const double z2 = om - od + X(k1_eff) * e1;
    R(phi_d) = pd;
    R(omega_d) = od;
    R(e1) = e1;
    R(z2) = z2;
    R(V2) = 0.5 * e1 * e1 + 0.5 * R(kappa) * z2 * z2;
}

/* u_next, the saturated law for the next sample (_step_kernel after the errors): the state
 * predicted to the middle of the next sample, the governor's stop rate, the law on the table
 * while the governor is idle and the demand fits, the governed law otherwise, the stop guard
 * on either; g[4] the stop guard's states (_guard_states). */
static void nextVoltage(ModelInstance *comp, const Drive *m, double phi, double om, long jn,
                        const double g[4]) {
    const double dt = SAMPLE_PERIOD, eps = R(omega_eps), lim = R(u_supply);
    int jl = refIndex(jn), sat, ok, guarded;
    if (I(predict) != 0) {
        predict(m, comp, &phi, &om, X(u_now), dt, X(u_now), 0.5 * dt, eps);
        jl = refIndex(jn + 3);
    }
    double r_stop = 1.0;
    if (I(governor))
        r_stop = stopRate(m, (double)jl - X(lag) / (0.5 * dt), 0.5 * dt, eps, R(u_brake),
                          R(guard_tol));
    double uu;
    int idle_fits = 0;
    if (X(lag) == 0.0 && X(path_speed) == 1.0) {
        uu = law(m, comp, phi, om, REF_PHI[jl], REF_OMEGA[jl], REF_ACC[jl]);
        idle_fits = !I(governor) || (uu >= -lim && uu <= lim && r_stop >= 1.0);
    }
    if (idle_fits) {
        X(u_next) = clip(uu, lim, &sat);
        X(sat_next) = sat;
    } else {
        uu = governedLaw(m, comp, phi, om, (double)jl, r_stop, &ok);
        X(u_next) = clip(uu, lim, &sat);
        X(sat_next) = !ok;
    }
    R(u_unsat) = uu;
    if (I(governor)) {
        const double ug = stopGuard(m, comp, g[0], g[1], g[2], g[3], X(u_next), &guarded);
        if (guarded) {
            X(u_next) = ug;
            X(sat_next) = 1.0;
        }
    }
    R(lag) = X(lag);
    R(path_speed) = X(path_speed);
}

/* One sample of Backstepping.step at reference time tau = j * dt (j >= 0) with reading c:
 * returns through the outputs the voltage computed for the next sample. */
static void sample(ModelInstance *comp, long j, int32_t c) {
    if (I(law) == 1) {
        samplePD(comp, j, c);
        return;
    }
    const double dt = SAMPLE_PERIOD, eps = R(omega_eps);
    const int first = X(started) == 0.0;
    double phi, om;
    int rests;
    const double z = estimateSample(comp, j, c, &phi, &om, &rests);
    Drive ma;
    adaptedDrive(comp, &ma);
    const Drive *m = &ma;
    restGains(comp, m, phi, z, rests);
    const long jn = 2 * j;
    if (first) {
        firstVoltage(comp, m, phi, om, jn);
    } else {
        X(u_now) = X(u_next);
        X(sat_now) = X(sat_next);
    }
    errorsNow(comp, phi, om, jn);
    /* the model state at the start of the next sample from this estimate and from the last
     * one (_guard_states) */
    const double eg = eps > 0.0 ? eps : 1e-9;
    double g[4] = {phi, om, NAN, NAN};
    rk2(m, &g[0], &g[1], X(u_now), dt, eg, 0.0);
    if (X(g_phi) == X(g_phi)) {
        g[2] = X(g_phi);
        g[3] = X(g_om);
        rk2(m, &g[2], &g[3], X(u_now), dt, eg, 0.0);
    }
    X(g_phi) = g[0];
    X(g_om) = g[1];
    nextVoltage(comp, m, phi, om, jn, g);
}

/* The reading for the samples of this step: the input at its start. */
static Status reading(ModelInstance *comp, int32_t *c) {
    *c = I(encoder);
    if (I(input_phi)) {                 /* the encoder model of the plant, on the input phi */
        const double counts = floor(R(phi) * (double)I(counts_per_rev) / (2.0 * PI));
        if (!(counts >= -2147483648.0 && counts <= 2147483647.0)) {
            logMessage(comp, Error, LOG_STATUS_ERROR, "phi = %g rad gives a count outside "
                       "the Int32 range", R(phi));
            return Error;
        }
        *c = (int32_t)counts;
    }
    return OK;
}

/* The communication step [t, t + h) (the event at its start; any h > 0).  The sample
 * instants are t_k = t_start + k dt, k >= -1: k = -1 is the first reading (drive at rest),
 * giving the voltages of [t_0, t_1) and [t_1, t_2); k = 0 reads nothing (its voltage was
 * computed at k = -1); k >= 1 is the reading at reference time k dt, giving the voltage of
 * [t_k+1, t_k+2).  Every instant in [t, t + h) runs, in order, with the input held at its
 * value at t (a step covering several instants is a zero-order hold of the reading); a step
 * with no instant in it (shorter than dt, or a last step of a few ulps) only advances time.
 * A time within GRID_TOL samples of an instant is at it (masters' rounding of time).  At the
 * end, u is the voltage held at t + h: 0 V before t_0. */
Status eventUpdate(ModelInstance *comp) {
    const double dt = SAMPLE_PERIOD, t = comp->d.time, h = comp->communicationStepSize;
    const double x0 = (t - R(t_start)) / dt, x1 = (t + h - R(t_start)) / dt;
    long next = (long)X(instants) - 1;            /* the next instant to run */
    const double last = ceil(x1 - GRID_TOL) - 1.0;  /* the last instant before t + h */
    if (next == -1 && x0 > -1.0 + GRID_TOL) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "t = %.17g s: the controller missed its "
                   "first reading at t_start - %g s = %.17g s (start the simulation before it)",
                   t, dt, R(t_start) - dt);
        return Error;
    }
    const int sampled = last >= (double)next;
    if (sampled) {
        if (last - (double)next + 1.0 > MAX_SAMPLES_PER_STEP) {
            logMessage(comp, Error, LOG_STATUS_ERROR, "communication step %g s holds %g "
                       "samples of %g s (limit %g)", h, last - (double)next + 1.0, dt,
                       MAX_SAMPLES_PER_STEP);
            return Error;
        }
        int32_t c;
        if (reading(comp, &c) >= Error) return Error;
        for (; (double)next <= last; next++) {
            if (next == -1) sample(comp, 0, c);     /* first reading */
            else if (next >= 1) sample(comp, next, c);
        }
        X(instants) = (double)(next + 1);
    }
    /* the voltage held at t + h: next - 1 is the last instant run */
    if (next <= -1 || (next == 0 && x1 < -GRID_TOL)) {
        R(u) = 0.0;                                 /* before t_0 */
        I(saturated) = 0;
        if (next <= -1) R(u_unsat) = 0.0;
    } else if (next >= 1 && x1 >= (double)next - GRID_TOL) {
        R(u) = X(u_next);                           /* at t_next: the voltage from there */
        I(saturated) = X(sat_next) != 0.0;
    } else {
        R(u) = X(u_now);                            /* inside [t_next-1, t_next) */
        I(saturated) = X(sat_now) != 0.0;
    }
    if (!sampled) return OK;
    for (int i = 0; i < N_VARIABLES; i++) {
        if (VARIABLES[i].type == T_REAL && !isfinite(comp->d.R[i])) {
            logMessage(comp, Error, LOG_STATUS_ERROR, "%s is not finite at t = %.17g (reading "
                       "%d)", VARIABLES[i].name, comp->d.time, (int)I(encoder));
            return Error;
        }
    }
    return OK;
}
