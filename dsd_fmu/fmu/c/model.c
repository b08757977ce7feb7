/* Physics of the Dual Smart Drive: DC motor + gearbox + crank-slider (one file).
 *
 * The drive's terms M (effective inertia), A (drive torque) and F (dry-friction magnitude)
 * at the motor shaft are those of drive.h (finite form, g = 1/K_D, the arithmetic of
 * dsd_fmu.dynamics.terms):  M domega/dt = A - F s,  dphi/dt = omega.
 *
 * Modes (hybrid model): the regime (which link parameters act) and the slip direction
 * s in {+1, -1, 0}.  s = 0 is stiction: the drive is at rest and stays there while
 * |A| <= F (static = kinetic friction); it breaks away in the direction of A otherwise.
 * Modes change only in eventUpdate, at the zero crossings of the event indicators
 * z_regime = 1 + lam cos(alpha) and z_speed (s omega while slipping, F - |A| while stuck),
 * which the host locates in model exchange and the shared stepping (cosimulation.c) in
 * co-simulation, and at every communication point, where the inputs may have jumped.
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
#define OMEGA_TOL 1e-8      /* rad/s: a speed this close to zero at an event is a stop */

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

/* An event: speed zero crossing (stop, then stick or reverse), breakaway of a stuck drive
 * (after an input or parameter change), regime boundary. */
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

/* After an integrator step: the one output that can fail for a finite state is the Int32
 * encoder count (a step that would make it overflow fails). */
Status completedIntegratorStep(ModelInstance *comp) {
    int32_t count;
    return encoderCount(comp, &count);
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
