/*
 * A minimal FMI 2.0 co-simulation importer, as a C tool would be (tests/fmu/test_importers.py).
 *
 *   fmi_host BINARY RESOURCE_DIR GUID STEPS H IN_VR IN_VALUE OUT_VR...
 *
 * dlopen's the FMU binary (no libpython, no LD_PRELOAD), instantiates it with the resource folder,
 * sets input IN_VR to IN_VALUE, takes STEPS steps of size H, prints "OUT v1 v2 ..." (the OUT_VRs,
 * %.17g), terminates, frees and unloads the FMU, and exits 0; any failing call prints its status
 * and exits 1.  Log messages go to stderr as "[status] category: message".
 */
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                   fmi2String message, ...) {
    va_list ap;
    (void)env;
    fprintf(stderr, "[%d] %s %s: ", (int)status, name ? name : "?", category ? category : "");
    va_start(ap, message);
    vfprintf(stderr, message, ap);
    va_end(ap);
    fputc('\n', stderr);
}

#define LOAD(T, f)                                                     \
    T f = (T)(size_t)dlsym(lib, #f);                                   \
    if (f == NULL) {                                                   \
        fprintf(stderr, "missing symbol %s\n", #f);                    \
        return 1;                                                      \
    }

#define CALL(x)                                                        \
    do {                                                               \
        fmi2Status s_ = (x);                                           \
        if (s_ != fmi2OK) {                                            \
            fprintf(stderr, "%s returned %d\n", #x, (int)s_);           \
            return 1;                                                  \
        }                                                              \
    } while (0)

int main(int argc, char **argv) {
    void *lib;
    char uri[4200];
    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c;
    fmi2ValueReference in_vr, out_vr[64];
    fmi2Real in_value, out[64], t = 0.0, h;
    int steps, nout, i;
    if (argc < 9) {
        fprintf(stderr, "usage: %s BINARY RESOURCE_DIR GUID STEPS H IN_VR IN_VALUE OUT_VR...\n", argv[0]);
        return 2;
    }
    lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    if (lib == NULL) {
        fprintf(stderr, "dlopen failed: %s\n", dlerror());
        return 1;
    }
    {
        LOAD(fmi2InstantiateTYPE *, fmi2Instantiate);
        LOAD(fmi2SetupExperimentTYPE *, fmi2SetupExperiment);
        LOAD(fmi2EnterInitializationModeTYPE *, fmi2EnterInitializationMode);
        LOAD(fmi2ExitInitializationModeTYPE *, fmi2ExitInitializationMode);
        LOAD(fmi2SetRealTYPE *, fmi2SetReal);
        LOAD(fmi2GetRealTYPE *, fmi2GetReal);
        LOAD(fmi2DoStepTYPE *, fmi2DoStep);
        LOAD(fmi2TerminateTYPE *, fmi2Terminate);
        LOAD(fmi2FreeInstanceTYPE *, fmi2FreeInstance);
        snprintf(uri, sizeof uri, "file://%s", argv[2]);
        steps = atoi(argv[4]);
        h = atof(argv[5]);
        in_vr = (fmi2ValueReference)strtoul(argv[6], NULL, 10);
        in_value = atof(argv[7]);
        nout = argc - 8 > 64 ? 64 : argc - 8;
        for (i = 0; i < nout; i++) out_vr[i] = (fmi2ValueReference)strtoul(argv[8 + i], NULL, 10);
        c = fmi2Instantiate("host", fmi2CoSimulation, argv[3], uri, &cb, fmi2False, fmi2False);
        if (c == NULL) {
            fprintf(stderr, "fmi2Instantiate returned NULL\n");
            return 1;
        }
        CALL(fmi2SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0));
        CALL(fmi2EnterInitializationMode(c));
        CALL(fmi2ExitInitializationMode(c));
        CALL(fmi2SetReal(c, &in_vr, 1, &in_value));
        for (i = 0; i < steps; i++) {
            CALL(fmi2DoStep(c, t, h, fmi2True));
            t += h;
        }
        CALL(fmi2GetReal(c, out_vr, (size_t)nout, out));
        printf("OUT");
        for (i = 0; i < nout; i++) printf(" %.17g", out[i]);
        printf("\n");
        CALL(fmi2Terminate(c));
        fmi2FreeInstance(c);
    }
    dlclose(lib);
    return 0;
}
