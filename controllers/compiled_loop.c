/* The closed loop of controllers.compiled_loop in C: a small FMI 2.0 co-simulation master.
 *
 * It loads the plant FMU's and the controller FMU's binaries (dlopen), instantiates both,
 * sets their start values by value reference, and steps them at the control rate with no
 * Python per sample: at sample k the plant's outputs are read, the encoder reading (plus a
 * precomputed noise offset) goes to the controller, the controller's voltage of the step
 * before goes with the link torque to the plant, both do one step.  It knows nothing of the
 * controller's internals: only value references passed in by the caller (from the FMUs'
 * variable tables).  Without a controller the plant is fed a given voltage table (the open
 * loop).  The link torque is M_ext = a + b sin(beta) + (t >= t_on ? step : 0) + table[k]
 * (table optional), beta the plant's link angle at t_k.
 *
 * Built by controllers/compiled_loop.py with the system's C compiler into a shared library
 * called once per run through ctypes.
 */
#include <dlfcn.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2FunctionTypes.h"

/* One FMU instance to create: its binary, token, resources and start values. */
typedef struct {
    const char *library;  /* binaries/<platform>/<id>.so of the extracted FMU */
    const char *guid;
    const char *resources; /* file URI of the resources folder */
    const char *instance;
    int n_real;
    const unsigned int *real_vr;
    const double *real_value;
    int n_int;
    const unsigned int *int_vr;
    const int *int_value;
} dsd_slave_spec;

typedef struct {
    void *lib;
    fmi2Component c;
    fmi2InstantiateTYPE *instantiate;
    fmi2FreeInstanceTYPE *free_instance;
    fmi2SetupExperimentTYPE *setup;
    fmi2EnterInitializationModeTYPE *enter_init;
    fmi2ExitInitializationModeTYPE *exit_init;
    fmi2TerminateTYPE *terminate;
    fmi2SetRealTYPE *set_real;
    fmi2SetIntegerTYPE *set_integer;
    fmi2GetRealTYPE *get_real;
    fmi2GetIntegerTYPE *get_integer;
    fmi2DoStepTYPE *do_step;
} slave;

/* the last error of this thread's run (a run is one call; ctypes releases the GIL) */
static _Thread_local char *err_buf;
static _Thread_local int err_len;

static void say(const char *fmt, ...) {
    if (!err_buf || err_len <= 0 || err_buf[0]) return; /* keep the first message */
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(err_buf, (size_t)err_len, fmt, ap);
    va_end(ap);
}

static void logger(fmi2ComponentEnvironment env, fmi2String instance, fmi2Status status,
                   fmi2String category, fmi2String message, ...) {
    (void)env;
    (void)category;
    if (status < fmi2Warning || !message) return;
    char text[512];
    va_list ap;
    va_start(ap, message);
    vsnprintf(text, sizeof text, message, ap);
    va_end(ap);
    say("%s: %s", instance ? instance : "FMU", text);
}

static const fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};

#define SYM(field, name)                                                     \
    do {                                                                     \
        *(void **)(&s->field) = dlsym(s->lib, name);                         \
        if (!s->field) {                                                     \
            say("%s: no symbol %s", spec->library, name);                    \
            return -1;                                                       \
        }                                                                    \
    } while (0)

static int open_slave(slave *s, const dsd_slave_spec *spec) {
    memset(s, 0, sizeof *s);
    s->lib = dlopen(spec->library, RTLD_NOW | RTLD_LOCAL);
    if (!s->lib) {
        say("cannot load %s: %s", spec->library, dlerror());
        return -1;
    }
    SYM(instantiate, "fmi2Instantiate");
    SYM(free_instance, "fmi2FreeInstance");
    SYM(setup, "fmi2SetupExperiment");
    SYM(enter_init, "fmi2EnterInitializationMode");
    SYM(exit_init, "fmi2ExitInitializationMode");
    SYM(terminate, "fmi2Terminate");
    SYM(set_real, "fmi2SetReal");
    SYM(set_integer, "fmi2SetInteger");
    SYM(get_real, "fmi2GetReal");
    SYM(get_integer, "fmi2GetInteger");
    SYM(do_step, "fmi2DoStep");
    s->c = s->instantiate(spec->instance, fmi2CoSimulation, spec->guid, spec->resources,
                          &callbacks, fmi2False, fmi2False);
    if (!s->c) {
        say("%s: fmi2Instantiate failed", spec->instance);
        return -1;
    }
    if (s->setup(s->c, fmi2False, 0.0, 0.0, fmi2False, 0.0) > fmi2Warning) return -1;
    if (spec->n_real &&
        s->set_real(s->c, spec->real_vr, (size_t)spec->n_real, spec->real_value) > fmi2Warning)
        return -2; /* a start value refused (the FMU's message names it) */
    if (spec->n_int &&
        s->set_integer(s->c, spec->int_vr, (size_t)spec->n_int, spec->int_value) > fmi2Warning)
        return -2;
    if (s->enter_init(s->c) > fmi2Warning || s->exit_init(s->c) > fmi2Warning) return -1;
    return 0;
}

static void close_slave(slave *s) {
    if (s->c) {
        s->terminate(s->c);
        s->free_instance(s->c);
    }
    /* the library stays loaded: dlopen counts references, and FMPy or the next run may
       hold the same binary */
    if (s->lib) dlclose(s->lib);
    memset(s, 0, sizeof *s);
}

/* Plant value references: inputs u, M_ext; outputs phi, omega, beta, beta_dot, i; encoder. */
enum { P_U, P_MEXT, P_PHI, P_OMEGA, P_BETA, P_BETA_DOT, P_I, P_ENC, N_PLANT_VR };
/* Controller value references: input encoder; outputs u, saturated (Integer), phi_hat,
   omega_hat, V2, lag. */
enum { C_ENC, C_U, C_SAT, C_PHI_HAT, C_OMEGA_HAT, C_V2, C_LAG, N_CTL_VR };
/* Columns of the result, one row per sample k = 0..n. */
enum { O_PHI, O_OMEGA, O_BETA, O_BETA_DOT, O_I, O_U, O_MEXT, O_PHI_HAT, O_OMEGA_HAT, O_V2,
       O_LAG, N_COLS };

#define CHECK(call)                                \
    do {                                           \
        if ((call) > fmi2Warning) {                \
            say("%s failed at sample %d", #call, k); \
            rc = -3;                               \
            goto done;                             \
        }                                          \
    } while (0)

/* Run the closed loop over samples k = 0..n (n plant steps of dt).
 *
 * ctl == NULL: open loop, u_table[k] (k < n) is the voltage of [t_k, t_k+1).  Otherwise the
 * controller FMU is stepped on its own clock t_start + k dt (ctl_t_start = pre_steps dt):
 * pre_steps - 1 steps before the first reading (ignored by it), one step at reference sample
 * -1 with the first reading (its output is u_0), then one step per sample fed the reading of
 * that sample (its output is the voltage of the next sample).  noise[k] (counts) is added to
 * the reading the controller gets.  Returns 0, or < 0 with a message in err.
 */
int dsd_closed_loop(const dsd_slave_spec *plant_spec, const dsd_slave_spec *ctl_spec,
                    const unsigned int *pvr, const unsigned int *cvr, double dt, int n,
                    int pre_steps, const int *noise, const double *u_table, const double *load,
                    const double *m_table, double *out, int *enc_out, int *sat_out, char *err,
                    int errlen) {
    slave plant, ctl;
    int rc = 0, k = 0;
    err_buf = err;
    err_len = errlen;
    if (err && errlen > 0) err[0] = 0;
    memset(&ctl, 0, sizeof ctl);
    if ((rc = open_slave(&plant, plant_spec)) != 0) {
        close_slave(&plant);
        return rc;
    }
    if (ctl_spec && (rc = open_slave(&ctl, ctl_spec)) != 0) goto done;

    const double a = load[0], b = load[1], t_on = load[2], step = load[3];
    const fmi2ValueReference out_vr[5] = {pvr[P_PHI], pvr[P_OMEGA], pvr[P_BETA],
                                          pvr[P_BETA_DOT], pvr[P_I]};
    const fmi2ValueReference in_vr[2] = {pvr[P_U], pvr[P_MEXT]};
    const fmi2ValueReference enc_vr = pvr[P_ENC];
    const fmi2ValueReference cin_vr = ctl_spec ? cvr[C_ENC] : 0;
    const fmi2ValueReference creal_vr[5] = {
        ctl_spec ? cvr[C_U] : 0, ctl_spec ? cvr[C_PHI_HAT] : 0, ctl_spec ? cvr[C_OMEGA_HAT] : 0,
        ctl_spec ? cvr[C_V2] : 0, ctl_spec ? cvr[C_LAG] : 0};
    const fmi2ValueReference csat_vr = ctl_spec ? cvr[C_SAT] : 0;
    double y[5], cy[5] = {0.0, NAN, NAN, NAN, 0.0}, u = 0.0, in[2];
    fmi2Integer enc = 0, reading, sat = 0;

    if (ctl_spec) {
        CHECK(plant.get_integer(plant.c, &enc_vr, 1, &enc));
        reading = enc + noise[0];
        for (int j = 0; j < pre_steps; j++) {
            CHECK(ctl.set_integer(ctl.c, &cin_vr, 1, &reading));
            CHECK(ctl.do_step(ctl.c, j * dt, dt, fmi2True));
        }
        CHECK(ctl.get_real(ctl.c, creal_vr, 5, cy));
        CHECK(ctl.get_integer(ctl.c, &csat_vr, 1, &sat));
        u = cy[0]; /* u_0 */
    }
    for (k = 0; k <= n; k++) {
        const double t = k * dt;
        double *row = out + (size_t)k * N_COLS;
        CHECK(plant.get_real(plant.c, out_vr, 5, y));
        CHECK(plant.get_integer(plant.c, &enc_vr, 1, &enc));
        double m = a + (b != 0.0 ? b * sin(y[2]) : 0.0) + (t >= t_on ? step : 0.0);
        if (m_table) m += m_table[k];
        enc_out[k] = enc;
        row[O_PHI] = y[0];
        row[O_OMEGA] = y[1];
        row[O_BETA] = y[2];
        row[O_BETA_DOT] = y[3];
        row[O_I] = y[4];
        row[O_MEXT] = m;
        if (k == n) {
            u = 0.0;
        } else if (!ctl_spec) {
            u = u_table[k];
        }
        row[O_U] = u;
        sat_out[k] = ctl_spec ? (int)sat : 0;
        if (k < n) {
            in[0] = u;
            in[1] = m;
            CHECK(plant.set_real(plant.c, in_vr, 2, in));
            CHECK(plant.do_step(plant.c, t, dt, fmi2True));
        }
        if (ctl_spec && k == n) {
            /* no controller step at the last sample: its diagnostics stay those of the
               sample before (as run_closed_loop logs them) */
            sat_out[k] = k ? sat_out[k - 1] : sat_out[k];
            for (int c = O_PHI_HAT; c <= O_LAG; c++) row[c] = k ? row[c - N_COLS] : NAN;
        } else if (ctl_spec) {
            /* the controller reads the encoder at t_k (its clock: t_start + t_k) */
            reading = enc + noise[k];
            CHECK(ctl.set_integer(ctl.c, &cin_vr, 1, &reading));
            CHECK(ctl.do_step(ctl.c, (pre_steps + k) * dt, dt, fmi2True));
            CHECK(ctl.get_real(ctl.c, creal_vr, 5, cy));
            CHECK(ctl.get_integer(ctl.c, &csat_vr, 1, &sat));
            u = cy[0]; /* the voltage of [t_k+1, t_k+2) */
            /* the diagnostics of reading k */
            row[O_PHI_HAT] = cy[1];
            row[O_OMEGA_HAT] = cy[2];
            row[O_V2] = cy[3];
            row[O_LAG] = cy[4];
        } else {
            row[O_PHI_HAT] = row[O_OMEGA_HAT] = row[O_V2] = NAN;
            row[O_LAG] = 0.0;
        }
    }
done:
    if (ctl_spec) close_slave(&ctl);
    close_slave(&plant);
    err_buf = NULL;
    return rc;
}
