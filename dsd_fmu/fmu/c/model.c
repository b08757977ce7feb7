/* Physics of the Dual Smart Drive: DC motor + gearbox + crank-slider (one file).
 *
 * The drive's terms M (effective inertia), A (drive torque) and F (dry-friction magnitude)
 * at the motor shaft are those of drive.h (finite form, g = 1/K_D, the arithmetic of
 * dsd_fmu.dynamics.terms):  M domega/dt = A - F s,  dphi/dt = omega.
 *
 * Modes (hybrid model): the regime (which link parameters act) and the slip direction
 * s in {+1, -1, 0}.  s = 0 is stiction: the drive is at rest and stays there while
 * |A| <= F (static = kinetic friction); it breaks away in the direction of A otherwise.
 * Modes change only at events: located zero crossings inside a co-simulation step, or the
 * event indicators z_regime = 1 + lam cos(alpha) and z_speed (s omega while slipping, F - |A|
 * while stuck) in model exchange.
 */
#include <math.h>

#include "model.h"
#include "drive.h"

/* the two modes of ModelData.mode: link regime (1, 2) and slip direction (+1, -1, 0 stuck) */
enum { M_REGIME = 0, M_SLIP = 1 };

#define R(name) (comp->d.R[vr_##name])
#define I(name) (comp->d.I[vr_##name])

#define K_D_CAP 1e12        /* |K_D| reported at the extreme positions, where it is infinite */
#define Z_TOL 1e-10         /* band around the regime boundary decided by the motion */
#define OMEGA_TOL 1e-8      /* rad/s: a speed this close to zero at an ME event is a stop */
#define MAX_EVENTS_PER_SUBSTEP 16
#define MAX_SUBSTEPS 100000000.0

static const double TWO_PI = 6.283185307179586476925286766559;

void setStartValues(ModelInstance *comp) {
    /* the variable table's start values are already in place (instance.c) */
    R(phi) = R(phi_start);
    R(omega) = R(omega_start);
    comp->d.mode[M_REGIME] = 1;
    comp->d.mode[M_SLIP] = 0;
    comp->d.initialized = 0;
    comp->dirty = 1;
}

void applyStartStates(ModelInstance *comp) {
    R(phi) = R(phi_start);
    R(omega) = R(omega_start);
}

int validModes(const ModelData *d) {
    return (d->mode[M_REGIME] == 1 || d->mode[M_REGIME] == 2) &&
           d->mode[M_SLIP] >= -1 && d->mode[M_SLIP] <= 1;
}

Status checkParameters(ModelInstance *comp) {
    if (R(K_D_fixed) == 0.0 && !(R(lam) > 1.0)) {
        logMessage(comp, Error, LOG_STATUS_ERROR,
                   "lam = %g: a crank drive (K_D_fixed = 0) needs lam > 1", R(lam));
        return Error;
    }
    if (I(counts_per_rev) < 1) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "counts_per_rev = %d must be >= 1",
                   (int)I(counts_per_rev));
        return Error;
    }
    return OK;
}

/* Drive torque A and friction F of the drive at rest at phi, in the given regime. */
static void atRest(ModelInstance *comp, DriveCache *c, double phi, int regime, double *A,
                   double *F) {
    double g, dg, z, M;
    driveKinematicsCached(c, phi, &g, &dg, &z);
    driveTerms(&c->d, g, dg, 0.0, R(u), R(M_ext), regime, &M, A, F);
}

/* Stick/slip decision at rest: 0 while |A| <= F, else the direction of A. */
static int breakaway(ModelInstance *comp, DriveCache *c, double phi, int regime) {
    double A, F;
    atRest(comp, c, phi, regime, &A, &F);
    if (fabs(A) <= F) return 0;
    return A > 0.0 ? 1 : -1;
}

/* Regime at phi; inside the band |z| <= Z_TOL the direction of motion decides (the crank is
 * crossing the boundary), so an event located just before the boundary flips the mode too. */
static int regimeAt(DriveCache *c, double phi, double direction) {
    double g, dg, z;
    if (!driveIsCrank(&c->d)) return 1;
    driveKinematicsCached(c, phi, &g, &dg, &z);
    if (fabs(z) <= Z_TOL && direction != 0.0) {
        const double dz = driveDzDalpha(&c->d, phi) * direction;   /* sign of dz/dt */
        if (dz != 0.0) return dz > 0.0 ? 1 : 2;
    }
    return driveRegime(z);
}

void initializeModes(ModelInstance *comp) {
    DriveCache *c = driveCache(comp);
    R(phi) = R(phi_start);
    R(omega) = R(omega_start);
    const double dir = R(omega) > 0.0 ? 1.0 : (R(omega) < 0.0 ? -1.0 : 0.0);
    comp->d.mode[M_REGIME] = regimeAt(c, R(phi), dir);
    comp->d.mode[M_SLIP] = R(omega) != 0.0 ? (int)dir
                                           : breakaway(comp, c, R(phi), comp->d.mode[M_REGIME]);
    if (comp->d.mode[M_SLIP] != 0 && R(omega) == 0.0)      /* breakaway at the boundary */
        comp->d.mode[M_REGIME] = regimeAt(c, R(phi), comp->d.mode[M_SLIP]);
    comp->d.initialized = 1;
    comp->dirty = 1;
}

/* The encoder count floor(phi counts_per_rev / 2 pi), or an error if it is no Int32. */
static Status encoderCount(ModelInstance *comp, int32_t *count) {
    const double counts = floor(R(phi) * (double)I(counts_per_rev) / TWO_PI);
    if (!(counts >= -2147483648.0 && counts <= 2147483647.0)) {
        logMessage(comp, Error, LOG_STATUS_ERROR,
                   "encoder count %g is outside the Int32 range (phi = %g rad)", counts, R(phi));
        return Error;
    }
    *count = (int32_t)counts;
    return OK;
}

/* Outputs, derivatives and event indicators from the states, inputs and modes. */
Status calculateValues(ModelInstance *comp) {
    double g, dg, z, M, A, F;
    DriveCache *c = driveCache(comp);
    const Drive *d = &c->d;
    const double phi = R(phi), omega = R(omega);
    driveKinematicsCached(c, phi, &g, &dg, &z);
    R(alpha) = driveAlpha(d, phi);
    R(g) = g;
    R(K_D) = fabs(g) > 1.0 / K_D_CAP ? 1.0 / g : (g >= 0.0 ? K_D_CAP : -K_D_CAP);
    R(beta) = driveBeta(d, phi);
    R(beta_dot) = g * omega / R(K_G);
    R(i) = (R(u) - R(k_E) * omega) / R(R_M);
    I(regime) = comp->d.mode[M_REGIME];
    driveTerms(d, g, dg, omega, R(u), R(M_ext), comp->d.mode[M_REGIME], &M, &A, &F);
    const int s = comp->d.mode[M_SLIP];
    R(der_phi) = s == 0 ? 0.0 : omega;
    R(der_omega) = s == 0 ? 0.0 : (A - F * s) / M;
    R(z_regime) = z;
    R(z_speed) = s == 0 ? F - fabs(A) : s * omega;
    comp->dirty = 0;
    for (int k = 0; k < N_VARIABLES; k++) {
        if (VARIABLES[k].type == T_REAL && !isfinite(comp->d.R[k])) {
            logMessage(comp, Error, LOG_STATUS_ERROR,
                       "%s is not finite at t = %.17g (phi = %g, omega = %g)", VARIABLES[k].name,
                       comp->d.time, phi, omega);
            return Error;
        }
    }
    return encoderCount(comp, &I(encoder));
}

void getDerivatives(ModelInstance *comp, double dx[]) {
    const int s = comp->d.mode[M_SLIP];
    if (s == 0) {               /* stuck: at rest, and it stays at rest */
        dx[0] = dx[1] = 0.0;
        return;
    }
    double g, dg, z, M, A, F;
    DriveCache *c = driveCache(comp);
    driveKinematicsCached(c, R(phi), &g, &dg, &z);
    driveTerms(&c->d, g, dg, R(omega), R(u), R(M_ext), comp->d.mode[M_REGIME], &M, &A, &F);
    dx[0] = R(omega);
    dx[1] = (A - F * s) / M;
}

void getEventIndicators(ModelInstance *comp, double z[]) {
    DriveCache *c = driveCache(comp);
    double g, dg;
    driveKinematicsCached(c, R(phi), &g, &dg, &z[0]);   /* the next RK4 stage starts here */
    if (comp->d.mode[M_SLIP] == 0) {
        double A, F;
        atRest(comp, c, R(phi), comp->d.mode[M_REGIME], &A, &F);
        z[1] = F - fabs(A);
    } else {
        z[1] = comp->d.mode[M_SLIP] * R(omega);
    }
}

/* Model exchange event: speed zero crossing (stop, then stick or reverse), breakaway of a
 * stuck drive (after an input or parameter change), regime boundary. */
Status eventUpdate(ModelInstance *comp) {
    const int oldRegime = comp->d.mode[M_REGIME], oldSlip = comp->d.mode[M_SLIP];
    DriveCache *c = driveCache(comp);
    comp->valuesOfContinuousStatesChanged = 0;
    comp->nominalsOfContinuousStatesChanged = 0;
    if (comp->d.mode[M_SLIP] != 0 && comp->d.mode[M_SLIP] * R(omega) <= OMEGA_TOL) {
        if (R(omega) != 0.0) comp->valuesOfContinuousStatesChanged = 1;
        R(omega) = 0.0;
        comp->d.mode[M_SLIP] = 0;
    }
    const double dir = R(omega) != 0.0 ? (R(omega) > 0 ? 1.0 : -1.0) : (double)comp->d.mode[M_SLIP];
    comp->d.mode[M_REGIME] = regimeAt(c, R(phi), dir);
    if (comp->d.mode[M_SLIP] == 0) {
        comp->d.mode[M_SLIP] = breakaway(comp, c, R(phi), comp->d.mode[M_REGIME]);
        if (comp->d.mode[M_SLIP] != 0)
            comp->d.mode[M_REGIME] = regimeAt(c, R(phi), comp->d.mode[M_SLIP]);
    }
    if (comp->d.mode[M_REGIME] != oldRegime || comp->d.mode[M_SLIP] != oldSlip) {
        comp->d.nEvents++;
        logMessage(comp, OK, LOG_EVENTS,
                   "t = %.17g: regime %d -> %d, slip %d -> %d (phi = %.17g, omega = %g)",
                   comp->d.time, oldRegime, comp->d.mode[M_REGIME], oldSlip,
                   comp->d.mode[M_SLIP], R(phi), R(omega));
    }
    comp->dirty = 1;
    return OK;
}

/* ---- co-simulation: RK4 substeps with located events ---- */
static double acceleration(ModelInstance *comp, DriveCache *c, double phi, double om,
                           int regime, int s) {
    double g, dg, z, M, A, F;
    driveKinematicsCached(c, phi, &g, &dg, &z);
    driveTerms(&c->d, g, dg, om, R(u), R(M_ext), regime, &M, &A, &F);
    return (A - F * s) / M;
}

static void rk4(ModelInstance *comp, DriveCache *c, double phi, double om, int regime, int s,
                double h, double *phi1, double *om1) {
    const double k1p = om, k1o = acceleration(comp, c, phi, om, regime, s);
    const double k2p = om + 0.5 * h * k1o;
    const double k2o = acceleration(comp, c, phi + 0.5 * h * k1p, om + 0.5 * h * k1o, regime, s);
    const double k3p = om + 0.5 * h * k2o;
    const double k3o = acceleration(comp, c, phi + 0.5 * h * k2p, om + 0.5 * h * k2o, regime, s);
    const double k4p = om + h * k3o;
    const double k4o = acceleration(comp, c, phi + h * k3p, om + h * k3o, regime, s);
    *phi1 = phi + h / 6.0 * (k1p + 2.0 * k2p + 2.0 * k3p + k4p);
    *om1 = om + h / 6.0 * (k1o + 2.0 * k2o + 2.0 * k3o + k4o);
}

/* Signed distance to an event after a step of theta*h: > 0 before it, <= 0 at or past it. */
typedef enum { EV_SPEED, EV_REGIME } EventKind;

static double eventValue(DriveCache *c, EventKind kind, double phi, double om, int regime,
                         int s) {
    if (kind == EV_SPEED) return s * om;
    double g, dg, z;
    driveKinematicsCached(c, phi, &g, &dg, &z);
    return regime == 1 ? z : -z;
}

/* Illinois (modified regula falsi) on theta in [0, 1]; returns the end of the final bracket,
 * where the event has happened, located to 1e-14 s. */
static double locate(ModelInstance *comp, DriveCache *c, EventKind kind, double phi, double om,
                     int regime, int s, double h, double f1) {
    double lo = 0.0, hi = 1.0, flo = eventValue(c, kind, phi, om, regime, s), fhi = f1;
    if (flo <= 0.0) return 0.0;
    int side = 0;
    for (int it = 0; it < 100 && (hi - lo) * h > 1e-14; it++) {
        double th = (lo * fhi - hi * flo) / (fhi - flo);
        if (!(th > lo && th < hi)) th = 0.5 * (lo + hi);
        double p, o;
        rk4(comp, c, phi, om, regime, s, th * h, &p, &o);
        const double f = eventValue(c, kind, p, o, regime, s);
        if (f <= 0.0) {
            hi = th; fhi = f;
            if (side == -1) flo *= 0.5;
            side = -1;
        } else {
            lo = th; flo = f;
            if (side == 1) fhi *= 0.5;
            side = 1;
        }
    }
    return hi;
}

static void advance(ModelInstance *comp, DriveCache *c, double h) {
    double phi = R(phi), om = R(omega);
    int regime = comp->d.mode[M_REGIME], s = comp->d.mode[M_SLIP];
    double rem = h;
    for (int events = 0; rem > 0.0; events++) {
        if (s == 0) {
            s = breakaway(comp, c, phi, regime);
            if (s == 0) { om = 0.0; break; }          /* stuck for the rest of the substep */
            regime = regimeAt(c, phi, s);
        }
        double p1, o1;
        rk4(comp, c, phi, om, regime, s, rem, &p1, &o1);
        if (events >= MAX_EVENTS_PER_SUBSTEP) { phi = p1; om = o1; break; }
        const double fs = eventValue(c, EV_SPEED, p1, o1, regime, s);
        const double fr = driveIsCrank(&c->d) ? eventValue(c, EV_REGIME, p1, o1, regime, s) : 1.0;
        if (fs > 0.0 && fr > 0.0) { phi = p1; om = o1; break; }
        const double ts = fs <= 0.0 ? locate(comp, c, EV_SPEED, phi, om, regime, s, rem, fs) : 2.0;
        const double tr = fr <= 0.0 ? locate(comp, c, EV_REGIME, phi, om, regime, s, rem, fr) : 2.0;
        const double th = ts < tr ? ts : tr;
        rk4(comp, c, phi, om, regime, s, th * rem, &p1, &o1);
        phi = p1; om = o1;
        rem -= th * rem;
        const int oldRegime = regime, oldSlip = s;
        if (tr <= th) regime = regime == 1 ? 2 : 1;
        if (ts <= th) { om = 0.0; s = breakaway(comp, c, phi, regime); }
        comp->d.nEvents++;
        logMessage(comp, OK, LOG_EVENTS,
                   "t = %.17g: regime %d -> %d, slip %d -> %d (phi = %.17g)",
                   comp->d.time + (h - rem), oldRegime, regime, oldSlip, s, phi);
    }
    R(phi) = phi;
    R(omega) = om;
    comp->d.mode[M_REGIME] = regime;
    comp->d.mode[M_SLIP] = s;
}

/* One communication step of length h with inputs held: n equal substeps <= cs_max_step. */
Status doStep(ModelInstance *comp, double h) {
    const double n = ceil(h / R(cs_max_step) * (1.0 - 1e-12));
    if (n > MAX_SUBSTEPS) {
        logMessage(comp, Error, LOG_STATUS_ERROR,
                   "communication step %g s needs %g substeps of cs_max_step = %g s (limit %g)",
                   h, n, R(cs_max_step), MAX_SUBSTEPS);
        return Error;
    }
    const long ns = n < 1.0 ? 1 : (long)n;
    const double hs = h / (double)ns;
    const double t0 = comp->d.time;
    DriveCache *c = driveCache(comp);
    for (long j = 0; j < ns; j++) {
        comp->d.time = t0 + j * hs;
        advance(comp, c, hs);
        if (!isfinite(R(phi)) || !isfinite(R(omega))) {
            logMessage(comp, Error, LOG_STATUS_ERROR,
                       "the state became non-finite at t = %.17g (check the parameters)",
                       comp->d.time);
            return Error;
        }
    }
    /* the one output that can fail for a finite state: the Int32 encoder count */
    int32_t count;
    const Status s = encoderCount(comp, &count);
    comp->dirty = 1;
    return s;
}

/* ---- directional derivatives: the unknowns as functions of (phi, omega, u, M_ext) with the
 * modes frozen (the derivative of the current smooth branch) ---- */
int isDifferentiableUnknown(unsigned int vr) {
    switch (vr) {
    case vr_phi: case vr_omega: case vr_alpha: case vr_beta: case vr_beta_dot: case vr_g:
    case vr_K_D: case vr_i: case vr_der_phi: case vr_der_omega: case vr_z_regime:
        return 1;
    default:
        return 0;
    }
}

Status evaluateUnknowns(ModelInstance *comp, const double k[], const unsigned int vr[],
                        size_t n, double out[]) {
    const double phi = k[0], omega = k[1], u = k[2], m = k[3];
    double g, dg, z, M, A, F;
    const Drive *d = &driveCache(comp)->d;
    driveKinematics(d, phi, &g, &dg, &z);
    const int s = comp->d.mode[M_SLIP];
    for (size_t j = 0; j < n; j++) {
        switch (vr[j]) {
        case vr_phi: out[j] = phi; break;
        case vr_omega: out[j] = omega; break;
        case vr_alpha: out[j] = driveAlpha(d, phi); break;
        case vr_beta: out[j] = driveBeta(d, phi); break;
        case vr_beta_dot: out[j] = g * omega / R(K_G); break;
        case vr_g: out[j] = g; break;
        case vr_K_D: out[j] = 1.0 / g; break;
        case vr_i: out[j] = (u - R(k_E) * omega) / R(R_M); break;
        case vr_der_phi: out[j] = s == 0 ? 0.0 : omega; break;
        case vr_der_omega:
            driveTerms(d, g, dg, omega, u, m, comp->d.mode[M_REGIME], &M, &A, &F);
            out[j] = s == 0 ? 0.0 : (A - F * s) / M;
            break;
        case vr_z_regime: out[j] = z; break;
        default: return Error;
        }
    }
    return OK;
}
