/* Co-simulation stepping shared by every model of the package (Reference-FMUs'
 * cosimulation.c): it calls the model's eventUpdate and, for a model with continuous states,
 * getDerivatives, getEventIndicators and completedIntegratorStep; no physics here.
 *
 * A communication step from t to t + h, inputs held:
 *  1. t is an event: the inputs may have jumped there (canInterpolateInputs = false), so the
 *     model's eventUpdate runs first (a sampled model samples, a model with modes re-decides
 *     them under the new inputs, as a model-exchange host does at an input step);
 *  2. continuous states (NX > 0): n = ceil(h / max solver step) equal RK4 substeps, so the
 *     accuracy does not depend on h.  An event indicator that changes sign over a substep is
 *     located (Illinois on the fraction of the substep, to 1e-14 s), the substep stops there,
 *     eventUpdate runs and the substep goes on from the event with the new modes;
 *  3. completedIntegratorStep: the model may refuse the states reached (an error).
 * The FMU's time is the host's communication point plus h, so it cannot drift; a failed step
 * leaves the last valid state (never a NaN).
 */
#include <math.h>
#include <string.h>

#include "model.h"

#if NX > 0
#ifndef MAX_SOLVER_STEP_VR
#error "a model with continuous states needs a max-solver-step parameter (config.h)"
#endif

#define MAX_SUBSTEPS 100000000.0
#define MAX_EVENTS_PER_SUBSTEP 16   /* then the substep is taken as it is (chattering guard) */
#define LOCATE_TOL 1e-14            /* s: width of the bracket around an event */

static void setStates(ModelInstance *comp, const double x[]) {
    for (int k = 0; k < NX; k++) comp->d.R[STATE_VRS[k]] = x[k];
}

static void getStates(const ModelInstance *comp, double x[]) {
    for (int k = 0; k < NX; k++) x[k] = comp->d.R[STATE_VRS[k]];
}

/* One RK4 step of length h from the states x0 at time t, modes held; leaves the instance at
 * the result (time t + h) and returns it in x1. */
static void rk4(ModelInstance *comp, const double x0[], double t, double h, double x1[]) {
    double k1[NX], k2[NX], k3[NX], k4[NX], x[NX];
    comp->d.time = t;
    setStates(comp, x0);
    getDerivatives(comp, k1);
    for (int k = 0; k < NX; k++) x[k] = x0[k] + 0.5 * h * k1[k];
    comp->d.time = t + 0.5 * h;
    setStates(comp, x);
    getDerivatives(comp, k2);
    for (int k = 0; k < NX; k++) x[k] = x0[k] + 0.5 * h * k2[k];
    setStates(comp, x);
    getDerivatives(comp, k3);
    for (int k = 0; k < NX; k++) x[k] = x0[k] + h * k3[k];
    comp->d.time = t + h;
    setStates(comp, x);
    getDerivatives(comp, k4);
    for (int k = 0; k < NX; k++)
        x1[k] = x0[k] + h / 6.0 * (k1[k] + 2.0 * k2[k] + 2.0 * k3[k] + k4[k]);
    setStates(comp, x1);
}

#if NZ > 0
/* An indicator crossed zero between zPre and z: from > 0 to <= 0, or from < 0 to >= 0 (an
 * indicator exactly 0 at the start has no side yet: the event that put it there is done). */
static int crossed(double zPre, double z) {
    return zPre > 0.0 ? z <= 0.0 : (zPre < 0.0 && z >= 0.0);
}

/* Illinois (modified regula falsi) on the fraction theta of the substep for indicator i,
 * signed to be > 0 before the crossing; returns the end of the final bracket, where the
 * crossing has happened. */
static double locate(ModelInstance *comp, const double x0[], double t, double h, int i,
                     double zPre, double zEnd) {
    const double sign = zPre > 0.0 ? 1.0 : -1.0;
    double lo = 0.0, hi = 1.0, flo = sign * zPre, fhi = sign * zEnd;
    double x[NX], z[NZ];
    int side = 0;
    for (int it = 0; it < 100 && (hi - lo) * h > LOCATE_TOL; it++) {
        double th = (lo * fhi - hi * flo) / (fhi - flo);
        if (!(th > lo && th < hi)) th = 0.5 * (lo + hi);
        rk4(comp, x0, t, th * h, x);
        getEventIndicators(comp, z);
        const double f = sign * z[i];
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
#endif

/* One substep of length h from time t; zPre holds the event indicators at its start and is
 * left holding those at its end. */
static Status substep(ModelInstance *comp, double t, double h, double zPre[]) {
    double x0[NX], x1[NX];
    getStates(comp, x0);
#if NZ > 0
    double z[NZ];
    for (int events = 0;; events++) {
        rk4(comp, x0, t, h, x1);
        getEventIndicators(comp, z);
        double th = 2.0;
        if (events < MAX_EVENTS_PER_SUBSTEP) {
            for (int i = 0; i < NZ; i++) {
                if (crossed(zPre[i], z[i])) {
                    const double ti = locate(comp, x0, t, h, i, zPre[i], z[i]);
                    if (ti < th) th = ti;
                }
            }
        }
        if (th > 1.0) {                 /* no event: the substep is done */
            memcpy(zPre, z, sizeof z);
            return OK;
        }
        rk4(comp, x0, t, th * h, x1);   /* to the first event, and handle it there */
        t += th * h;
        h -= th * h;
        const Status s = eventUpdate(comp);
        if (s >= Error) return s;
        getEventIndicators(comp, zPre);
        if (!(h > 0.0)) return OK;
        getStates(comp, x0);            /* the event may have changed a state */
    }
#else
    (void)zPre;
    rk4(comp, x0, t, h, x1);
    return OK;
#endif
}

/* The continuous part of a communication step: equal substeps <= the max solver step. */
static Status integrate(ModelInstance *comp, double t0, double h) {
    const double hmax = comp->d.R[MAX_SOLVER_STEP_VR];
    const double n = ceil(h / hmax * (1.0 - 1e-12));
    if (n > MAX_SUBSTEPS) {
        logMessage(comp, Error, LOG_STATUS_ERROR,
                   "communication step %g s needs %g substeps of %s = %g s (limit %g)", h, n,
                   VARIABLES[MAX_SOLVER_STEP_VR].name, hmax, MAX_SUBSTEPS);
        return Error;
    }
    const long ns = n < 1.0 ? 1 : (long)n;
    const double hs = h / (double)ns;
    double z[NZ > 0 ? NZ : 1];
#if NZ > 0
    getEventIndicators(comp, z);
#endif
    for (long j = 0; j < ns; j++) {
        const double t = t0 + j * hs;
        Status s = substep(comp, t, hs, z);
        if (s >= Error) return s;
        for (int k = 0; k < NX; k++) {
            if (!isfinite(comp->d.R[STATE_VRS[k]])) {
                logMessage(comp, Error, LOG_STATUS_ERROR, "the state became non-finite at "
                           "t = %.17g (check the parameters)", t);
                return Error;
            }
        }
    }
    return completedIntegratorStep(comp);   /* the host's integrator step is the whole step */
}
#endif

Status doStepChecked(ModelInstance *comp, double t, double h) {
    if (invalidState(comp, "doStep", StepMode)) return Error;
    if (!isfinite(t) || !isfinite(h) || !(h > 0.0)) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "doStep: currentCommunicationPoint = %g and "
                   "communicationStepSize = %g must be finite, the step > 0", t, h);
        return fail(comp, Error);
    }
    const double tol = 1e-9 * (1.0 + fabs(comp->d.time));
    if (fabs(t - comp->d.time) > tol) {
        logMessage(comp, Error, LOG_STATUS_ERROR, "doStep: currentCommunicationPoint = %.17g "
                   "differs from the FMU's time %.17g", t, comp->d.time);
        return fail(comp, Error);
    }
    ModelData saved;      /* a failed step leaves the last valid state, never a NaN */
    memcpy(&saved, &comp->d, sizeof saved);
    comp->d.time = t;
    comp->communicationStepSize = h;
    Status s = eventUpdate(comp);
#if NX > 0
    if (s < Error) s = integrate(comp, t, h);
#endif
    if (s >= Error) {
        memcpy(&comp->d, &saved, sizeof saved);
        return fail(comp, s);
    }
    comp->d.time = t + h;   /* the host's communication points: no drift */
    comp->d.nSteps++;
    comp->dirty = 1;        /* outputs are computed when they are read */
    return s;
}
