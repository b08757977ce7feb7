/* A minimal FMI co-simulation master for the tests (tests/test_fmu_platforms.py).
 *
 * It links nothing but the C library (and libdl): it loads each FMU's binary from its
 * platform folder, binaries/<FOLDER2 or FOLDER3>/<id><SUFFIX> (compile-time macros of the
 * platform it is built for), with dlopen or LoadLibrary, and steps it with a fixed step,
 * its time advanced by addition while time < stop (as controllers.ssp.simulate_slaves).
 *
 *   master fmi=2|3 plant=DIR plant_id=ID plant_token=T stop=S dt=H
 *          u=VR phi=VR omega=VR encoder=VR profile=T0:U0,T1:U1,...      (open loop)
 *   master ... controller=DIR controller_id=ID controller_token=T c_encoder=VR c_u=VR
 *                                                                      (closed loop)
 *
 * Open loop: the plant's input u is the profile's value at the step's start (piecewise
 * constant).  Closed loop: plant and controller step in parallel (Jacobi), each reading the
 * other's outputs of the previous step (plant.encoder -> controller.encoder, controller.u ->
 * plant.u; every connection starts at 0), as the SSP runners do.  Each step prints
 * "time phi omega u encoder" (after the step; %.17g, so every bit comes back).
 */
#if defined(_WIN32)
#define __USE_MINGW_ANSI_STDIO 1 /* C99 printf: %.17g round-trips */
#include <windows.h>
#define SEP "\\"
typedef HMODULE Lib;
static Lib lib_open(const char *path) { return LoadLibraryA(path); }
static void *lib_sym(Lib lib, const char *name) { return (void *)GetProcAddress(lib, name); }
static void lib_close(Lib lib) { FreeLibrary(lib); }
static const char *lib_error(void) { return "LoadLibrary failed"; }
#else
#include <dlfcn.h>
#define SEP "/"
typedef void *Lib;
static Lib lib_open(const char *path) { return dlopen(path, RTLD_NOW | RTLD_LOCAL); }
static void *lib_sym(Lib lib, const char *name) { return dlsym(lib, name); }
static void lib_close(Lib lib) { dlclose(lib); }
static const char *lib_error(void) { return dlerror(); }
#endif

#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2FunctionTypes.h"
#include "fmi3FunctionTypes.h"

#ifndef FOLDER2
#define FOLDER2 "" /* FMI 2.0 has no folder for this platform */
#endif

/* ---- command line: key=value ---- */
static int g_argc;
static char **g_argv;

static const char *arg(const char *key, int required) {
    size_t n = strlen(key);
    for (int i = 1; i < g_argc; i++)
        if (strncmp(g_argv[i], key, n) == 0 && g_argv[i][n] == '=') return g_argv[i] + n + 1;
    if (required) {
        fprintf(stderr, "master: missing argument %s=...\n", key);
        exit(2);
    }
    return NULL;
}

static unsigned vr_of(const char *key) { return (unsigned)strtoul(arg(key, 1), NULL, 10); }

static void die(const char *what, const char *name) {
    fprintf(stderr, "master: %s failed (%s)\n", what, name);
    exit(1);
}

/* ---- one FMU: its library and instance behind a few calls for both FMI versions ---- */
typedef struct {
    int fmi;
    const char *name;
    Lib lib;
    void *inst;
    fmi2CallbackFunctions cb2;
    /* FMI 2.0 */
    fmi2InstantiateTYPE *instantiate2;
    fmi2SetupExperimentTYPE *setup2;
    fmi2EnterInitializationModeTYPE *enter2;
    fmi2ExitInitializationModeTYPE *exit2;
    fmi2SetRealTYPE *setReal;
    fmi2GetRealTYPE *getReal;
    fmi2SetIntegerTYPE *setInteger;
    fmi2GetIntegerTYPE *getInteger;
    fmi2DoStepTYPE *doStep2;
    fmi2TerminateTYPE *terminate2;
    fmi2FreeInstanceTYPE *free2;
    /* FMI 3.0 */
    fmi3InstantiateCoSimulationTYPE *instantiate3;
    fmi3EnterInitializationModeTYPE *enter3;
    fmi3ExitInitializationModeTYPE *exit3;
    fmi3SetFloat64TYPE *setFloat64;
    fmi3GetFloat64TYPE *getFloat64;
    fmi3SetInt32TYPE *setInt32;
    fmi3GetInt32TYPE *getInt32;
    fmi3DoStepTYPE *doStep3;
    fmi3TerminateTYPE *terminate3;
    fmi3FreeInstanceTYPE *free3;
} Fmu;

static void logger2(fmi2ComponentEnvironment env, fmi2String instance, fmi2Status status,
                    fmi2String category, fmi2String message, ...) {
    va_list ap;
    va_start(ap, message);
    fprintf(stderr, "[%s %s %d] ", instance ? instance : "?", category ? category : "",
            (int)status);
    vfprintf(stderr, message, ap);
    fputc('\n', stderr);
    va_end(ap);
}

static void logger3(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category,
                    fmi3String message) {
    fprintf(stderr, "[%s %d] %s\n", category ? category : "", (int)status, message);
}

static void *sym(Fmu *f, const char *name) {
    void *p = lib_sym(f->lib, name);
    if (!p) die("looking up the FMI function", name);
    return p;
}

static void fmu_open(Fmu *f, int fmi, const char *name, const char *dir, const char *id,
                     const char *token) {
    char path[4096];
    const char *folder = fmi == 2 ? FOLDER2 : FOLDER3;
    if (!folder[0]) die("finding an FMI 2.0 folder for this platform", FOLDER3);
    snprintf(path, sizeof path, "%s" SEP "binaries" SEP "%s" SEP "%s%s", dir, folder, id, SUFFIX);
    memset(f, 0, sizeof *f);
    f->fmi = fmi;
    f->name = name;
    f->lib = lib_open(path);
    if (!f->lib) {
        fprintf(stderr, "master: cannot load %s: %s\n", path, lib_error());
        exit(1);
    }
    if (fmi == 2) {
        f->instantiate2 = (fmi2InstantiateTYPE *)sym(f, "fmi2Instantiate");
        f->setup2 = (fmi2SetupExperimentTYPE *)sym(f, "fmi2SetupExperiment");
        f->enter2 = (fmi2EnterInitializationModeTYPE *)sym(f, "fmi2EnterInitializationMode");
        f->exit2 = (fmi2ExitInitializationModeTYPE *)sym(f, "fmi2ExitInitializationMode");
        f->setReal = (fmi2SetRealTYPE *)sym(f, "fmi2SetReal");
        f->getReal = (fmi2GetRealTYPE *)sym(f, "fmi2GetReal");
        f->setInteger = (fmi2SetIntegerTYPE *)sym(f, "fmi2SetInteger");
        f->getInteger = (fmi2GetIntegerTYPE *)sym(f, "fmi2GetInteger");
        f->doStep2 = (fmi2DoStepTYPE *)sym(f, "fmi2DoStep");
        f->terminate2 = (fmi2TerminateTYPE *)sym(f, "fmi2Terminate");
        f->free2 = (fmi2FreeInstanceTYPE *)sym(f, "fmi2FreeInstance");
        f->cb2.logger = logger2;
        f->cb2.allocateMemory = calloc;
        f->cb2.freeMemory = free;
        f->inst = f->instantiate2(name, fmi2CoSimulation, token, "file:///", &f->cb2, fmi2False,
                                  fmi2False);
        if (!f->inst) die("fmi2Instantiate", name);
        if (f->setup2(f->inst, fmi2False, 0.0, 0.0, fmi2False, 0.0) > fmi2Warning ||
            f->enter2(f->inst) > fmi2Warning || f->exit2(f->inst) > fmi2Warning)
            die("initialization", name);
    } else {
        f->instantiate3 = (fmi3InstantiateCoSimulationTYPE *)sym(f, "fmi3InstantiateCoSimulation");
        f->enter3 = (fmi3EnterInitializationModeTYPE *)sym(f, "fmi3EnterInitializationMode");
        f->exit3 = (fmi3ExitInitializationModeTYPE *)sym(f, "fmi3ExitInitializationMode");
        f->setFloat64 = (fmi3SetFloat64TYPE *)sym(f, "fmi3SetFloat64");
        f->getFloat64 = (fmi3GetFloat64TYPE *)sym(f, "fmi3GetFloat64");
        f->setInt32 = (fmi3SetInt32TYPE *)sym(f, "fmi3SetInt32");
        f->getInt32 = (fmi3GetInt32TYPE *)sym(f, "fmi3GetInt32");
        f->doStep3 = (fmi3DoStepTYPE *)sym(f, "fmi3DoStep");
        f->terminate3 = (fmi3TerminateTYPE *)sym(f, "fmi3Terminate");
        f->free3 = (fmi3FreeInstanceTYPE *)sym(f, "fmi3FreeInstance");
        f->inst = f->instantiate3(name, token, NULL, fmi3False, fmi3False, fmi3False, fmi3False,
                                  NULL, 0, NULL, logger3, NULL);
        if (!f->inst) die("fmi3InstantiateCoSimulation", name);
        if (f->enter3(f->inst, fmi3False, 0.0, 0.0, fmi3False, 0.0) > fmi3Warning ||
            f->exit3(f->inst) > fmi3Warning)
            die("initialization", name);
    }
}

static void set_real(Fmu *f, unsigned vr, double x) {
    int bad = f->fmi == 2 ? f->setReal(f->inst, &vr, 1, &x) > fmi2Warning
                          : f->setFloat64(f->inst, &vr, 1, &x, 1) > fmi3Warning;
    if (bad) die("setting a real", f->name);
}

static double get_real(Fmu *f, unsigned vr) {
    double x = 0.0;
    int bad = f->fmi == 2 ? f->getReal(f->inst, &vr, 1, &x) > fmi2Warning
                          : f->getFloat64(f->inst, &vr, 1, &x, 1) > fmi3Warning;
    if (bad) die("getting a real", f->name);
    return x;
}

static void set_int(Fmu *f, unsigned vr, int x) {
    fmi2Integer a = x;
    fmi3Int32 b = x;
    int bad = f->fmi == 2 ? f->setInteger(f->inst, &vr, 1, &a) > fmi2Warning
                          : f->setInt32(f->inst, &vr, 1, &b, 1) > fmi3Warning;
    if (bad) die("setting an integer", f->name);
}

static int get_int(Fmu *f, unsigned vr) {
    fmi2Integer a = 0;
    fmi3Int32 b = 0;
    int bad = f->fmi == 2 ? f->getInteger(f->inst, &vr, 1, &a) > fmi2Warning
                          : f->getInt32(f->inst, &vr, 1, &b, 1) > fmi3Warning;
    if (bad) die("getting an integer", f->name);
    return f->fmi == 2 ? (int)a : (int)b;
}

static void do_step(Fmu *f, double t, double h) {
    int bad;
    if (f->fmi == 2) {
        bad = f->doStep2(f->inst, t, h, fmi2True) > fmi2Warning;
    } else {
        fmi3Boolean event = fmi3False, terminate = fmi3False, early = fmi3False;
        fmi3Float64 last = t;
        bad = f->doStep3(f->inst, t, h, fmi3True, &event, &terminate, &early, &last) >
              fmi3Warning;
    }
    if (bad) die("doStep", f->name);
}

static void fmu_close(Fmu *f) {
    if (f->fmi == 2) {
        f->terminate2(f->inst);
        f->free2(f->inst);
    } else {
        f->terminate3(f->inst);
        f->free3(f->inst);
    }
    lib_close(f->lib);
}

/* the profile's value at time t: that of the last breakpoint at or before t */
static double profile_at(const char *profile, double t) {
    double u = 0.0;
    const char *p = profile;
    while (p && *p) {
        char *end;
        double tb = strtod(p, &end);
        if (*end != ':') die("reading profile=T:U,... (a colon)", profile);
        double ub = strtod(end + 1, &end);
        if (tb <= t) u = ub;
        p = *end == ',' ? end + 1 : NULL;
    }
    return u;
}

int main(int argc, char **argv) {
    g_argc = argc;
    g_argv = argv;
    int fmi = atoi(arg("fmi", 1));
    if (fmi != 2 && fmi != 3) die("reading fmi=2|3", arg("fmi", 1));
    double stop = strtod(arg("stop", 1), NULL), h = strtod(arg("dt", 1), NULL);
    unsigned vr_u = vr_of("u"), vr_phi = vr_of("phi"), vr_omega = vr_of("omega");
    unsigned vr_enc = vr_of("encoder");
    const char *profile = arg("profile", 0);
    int closed = arg("controller", 0) != NULL;
    Fmu plant, ctl;
    fmu_open(&plant, fmi, "plant", arg("plant", 1), arg("plant_id", 1), arg("plant_token", 1));
    if (closed)
        fmu_open(&ctl, fmi, "controller", arg("controller", 1), arg("controller_id", 1),
                 arg("controller_token", 1));
    unsigned vr_cenc = closed ? vr_of("c_encoder") : 0, vr_cu = closed ? vr_of("c_u") : 0;
    double time = 0.0, u_in = 0.0; /* the connections' values: plant.u ... */
    int enc_in = 0;                /* ... and controller.encoder */
    while (time < stop) {
        double u_out = 0.0;
        if (closed) {
            set_int(&ctl, vr_cenc, enc_in);
            do_step(&ctl, time, h);
            u_out = get_real(&ctl, vr_cu);
        } else {
            u_in = profile_at(profile, time);
        }
        set_real(&plant, vr_u, u_in);
        do_step(&plant, time, h);
        double phi = get_real(&plant, vr_phi), omega = get_real(&plant, vr_omega);
        int enc = get_int(&plant, vr_enc);
        printf("%.17g %.17g %.17g %.17g %d\n", time + h, phi, omega, u_in, enc);
        if (closed) {
            enc_in = enc;
            u_in = u_out;
        }
        time += h;
    }
    fmu_close(&plant);
    if (closed) fmu_close(&ctl);
    return 0;
}
