/* The drive's terms, written once for the C models of the package (the plant FMU and the
 * controller FMU's model of the plant).
 *
 * Finite form of the reading notes (g = 1/K_D), regime i:
 *
 *   M = J_M + J_Gi g^2
 *   A = K_Mb u - (K_Ma + b_Gi g^2) omega - J_Gi g (dg/dalpha) omega^2 / K_G + g M_ext / K_G
 *   F = M_FRGi |g|                       so that  M domega/dt = A - F sign(omega)
 *
 * J_Gi = J_i/K_G^2, b_Gi = b_i/K_G^2, M_FRGi = M_FR_i/K_G, K_Mb = k_m/R_M,
 * K_Ma = b_M + k_E k_m/R_M; alpha = phi/K_G, g = (1 + lam cos a) / (1 + lam^2 + 2 lam cos a),
 * dg/dalpha = -lam (lam^2 - 1) sin a / (1 + lam^2 + 2 lam cos a)^2, regime 1 where
 * z = 1 + lam cos a >= 0.  A fixed-ratio drive (K_D_fixed != 0) has g = 1/K_D_fixed, dg = 0,
 * regime 1 only.
 *
 * Every expression is the one of dsd_fmu.dynamics.terms / kin_nb and dsd_fmu.kinematics,
 * operation for operation (no reassociation, no contraction into FMAs: GCC in -std=c99, clang
 * by the pragma below), so C and Python give the same bits.  What depends on the parameters
 * only is evaluated once in driveSet(): the same operations on the same operands as Python's
 * per-call ones, hence the same values.
 *
 * Include after model.h: the parameters are read by their value references, which have the
 * same names (dsd_fmu.params.KERNEL_FIELDS) in every model's variable table.
 */
#ifndef DSD_DRIVE_H
#define DSD_DRIVE_H

#include <math.h>
#include <string.h>

#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF    /* clang contracts a * b + c by default (GCC -std=c99 does not) */
#endif

/* The drive of a parameter set: doubles only, so that it can live in ModelInstance.derived. */
typedef struct {
    double K_G, lam, K_D_fixed;     /* K_D_fixed == 0: crank-slider (lam), else fixed ratio */
    double g_fixed;                 /* 1/K_D_fixed */
    double lam2p1, lam2x, c_dg;     /* 1 + lam^2, 2 lam, -lam (lam^2 - 1) */
    double J_M, K_Mb, K_Ma;
    double JG[3], bG[3], FG[3];     /* per regime (index 1, 2) */
    double m_ext;                   /* a controller's load estimate (N m; the plant: 0) */
} Drive;

/* The drive of the parameter values R[] (indexed by value reference). */
static inline void driveSet(Drive *d, const double R[]) {
    d->K_G = R[vr_K_G];
    d->lam = R[vr_lam];
    d->K_D_fixed = R[vr_K_D_fixed];
    const int crank = d->K_D_fixed == 0.0;
    d->g_fixed = crank ? 0.0 : 1.0 / d->K_D_fixed;
    d->lam2p1 = 1.0 + d->lam * d->lam;
    d->lam2x = 2.0 * d->lam;
    d->c_dg = -d->lam * (d->lam * d->lam - 1.0);
    d->m_ext = 0.0;
    d->J_M = R[vr_J_M];
    d->K_Mb = R[vr_k_m] / R[vr_R_M];
    d->K_Ma = R[vr_b_M] + R[vr_k_E] * R[vr_k_m] / R[vr_R_M];
    const double J[3] = {0.0, R[vr_J_1], R[vr_J_2]}, b[3] = {0.0, R[vr_b_1], R[vr_b_2]},
                 MFR[3] = {0.0, R[vr_M_FR_1], R[vr_M_FR_2]};
    for (int i = 0; i <= 2; i++) {
        const int r = crank || i == 0 ? i : 1;     /* a fixed-ratio drive has regime 1 only */
        d->JG[i] = J[r] / (d->K_G * d->K_G);
        d->bG[i] = b[r] / (d->K_G * d->K_G);
        d->FG[i] = MFR[r] / d->K_G;
    }
}

static inline int driveIsCrank(const Drive *d) { return d->K_D_fixed == 0.0; }

/* Crank angle alpha = phi / K_G. */
static inline double driveAlpha(const Drive *d, double phi) { return phi / d->K_G; }

static inline int driveRegime(double z) { return z >= 0.0 ? 1 : 2; }

/* g = 1/K_D, dg/dalpha and the regime indicator z = 1 + lam cos(alpha) (1 for a fixed ratio)
 * at rotor angle phi. */
static inline void driveKinematics(const Drive *d, double phi, double *g, double *dg,
                                   double *z) {
    if (!driveIsCrank(d)) {
        *g = d->g_fixed;
        *dg = 0.0;
        *z = 1.0;
        return;
    }
    const double a = phi / d->K_G, c = cos(a);
    const double den = d->lam2p1 + d->lam2x * c;
    *z = 1.0 + d->lam * c;
    *g = *z / den;
    *dg = d->c_dg * sin(a) / (den * den);
}

/* dz/dalpha = -lam sin(alpha) of the regime indicator (crank drive): which way it crosses. */
static inline double driveDzDalpha(const Drive *d, double phi) {
    return -d->lam * sin(phi / d->K_G);
}

/* Link angle beta = atan(sin a / (lam + cos a)) (alpha / K_D_fixed for a fixed ratio). */
static inline double driveBeta(const Drive *d, double phi) {
    const double a = phi / d->K_G;
    return driveIsCrank(d) ? atan2(sin(a), d->lam + cos(a)) : a / d->K_D_fixed;
}

/* Effective inertia M, drive torque A and dry-friction magnitude F at the motor shaft. */
static inline void driveTerms(const Drive *d, double g, double dg, double omega, double u,
                              double m_ext, int regime, double *M, double *A, double *F) {
    const int r = regime == 2 ? 2 : 1;
    const double JG = d->JG[r], bG = d->bG[r];
    *M = d->J_M + JG * g * g;
    *A = (d->K_Mb * u - (d->K_Ma + bG * g * g) * omega - JG * g * dg * omega * omega / d->K_G
          + g * m_ext / d->K_G);
    *F = d->FG[r] * fabs(g);
}

/* ---- an instance's drive, kept in ModelInstance.derived ----
 * Derived once per parameter set, with the last kinematics evaluated: the co-simulation
 * stepping evaluates them twice at the same angle at every substep boundary (event indicators
 * at the end, the first RK4 stage of the next substep), and the copy gives the same bits. */
typedef struct {
    Drive d;
    double phi, g, dg, z;           /* the last kinematics (phi = NaN: none yet) */
} DriveCache;

/* compile-time check (C99): the cache fits in the room the instance has for it */
typedef char drive_cache_fits[sizeof(DriveCache) <= sizeof(((ModelInstance *)0)->derived)
                              ? 1 : -1];

static inline DriveCache *driveCache(ModelInstance *comp) {
    DriveCache *c = (DriveCache *)(void *)comp->derived;
    if (!comp->derivedValid) {
        driveSet(&c->d, comp->d.R);
        c->phi = c->g = c->dg = c->z = NAN;      /* what the kinematics give at phi = NaN */
        comp->derivedValid = 1;
    }
    return c;
}

static inline void driveKinematicsCached(DriveCache *c, double phi, double *g, double *dg,
                                         double *z) {
    if (memcmp(&phi, &c->phi, sizeof phi) != 0) {   /* the same bits (-0.0 is not 0.0) */
        driveKinematics(&c->d, phi, &c->g, &c->dg, &c->z);
        c->phi = phi;
    }
    *g = c->g;
    *dg = c->dg;
    *z = c->z;
}

#endif
