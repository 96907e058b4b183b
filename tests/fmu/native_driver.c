/*
 * Test driver for the native runtime, linked directly with ph_unit.c and one unit_data.c
 * (no dynamic loading), so that it can run under AddressSanitizer and UBSan.
 *
 *   native_driver check N_STEPS   exercise every path (steps, bad input, states, cycles); exit 0 if all pass
 *   native_driver time N_STEPS    print the time of one fmi2DoStep with its I/O in microseconds
 *
 * Inputs are a fixed pseudo-random sequence; the value references of inputs and outputs are found
 * from the unit data (roles), so the driver works for every unit.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "fmi2Functions.h"
#include "ph_unit.h"

static int errors_logged = 0;
static char last_message[1024];

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                   fmi2String message, ...) {
    va_list ap;
    (void)env; (void)name; (void)category;
    va_start(ap, message);
    vsnprintf(last_message, sizeof last_message, message, ap);
    va_end(ap);
    if (status >= fmi2Error) errors_logged++;
}

static unsigned long rng_state = 12345u;
static double urand(void) {   /* deterministic, in [-1, 1) */
    rng_state = rng_state * 6364136223846793005ul + 1442695040888963407ul;
    return (double)((rng_state >> 11) & 0xFFFFFFFFFFFFFul) / (double)0x10000000000000ul * 2.0 - 1.0;
}

static int failures = 0;
#define EXPECT(cond, what)                                              \
    do {                                                                \
        if (!(cond)) {                                                  \
            fprintf(stderr, "FAIL %s (line %d): %s\n", what, __LINE__, last_message); \
            failures++;                                                 \
        }                                                               \
    } while (0)

static const fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};

static fmi2Component make(const char *name) {
    fmi2Component c = fmi2Instantiate(name, fmi2CoSimulation, PH_UNIT_DATA.guid, "", &callbacks, fmi2False, fmi2False);
    if (c == NULL) return NULL;
    if (fmi2SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) != fmi2OK) return NULL;
    if (fmi2EnterInitializationMode(c) != fmi2OK || fmi2ExitInitializationMode(c) != fmi2OK) return NULL;
    return c;
}

static int refs(int role, fmi2ValueReference *out) {
    int i, n = 0;
    for (i = 0; i < PH_UNIT_DATA.nvr; i++)
        if (PH_UNIT_DATA.vr_type[i] == PH_REAL && PH_UNIT_DATA.vr_role[i] == role) out[n++] = (fmi2ValueReference)i;
    return n;
}

int main(int argc, char **argv) {
    const int steps = argc > 2 ? atoi(argv[2]) : 1000;
    const double hs[4] = {0.01, 0.005, 0.02, 0.0137};
    fmi2ValueReference in[256], out[256];
    const int nin = refs(PH_INPUT, in), nout = refs(PH_OUTPUT, out);
    double u[256], y[256], y2[256], t = 0.0;
    fmi2Component c, c2;
    fmi2FMUstate s = NULL, s2 = NULL;
    int k, i;
    if (argc < 2) return 2;
    c = make("a");
    if (c == NULL) { fprintf(stderr, "instantiate failed: %s\n", last_message); return 1; }
    if (strcmp(argv[1], "time") == 0) {
        clock_t t0 = clock();
        for (k = 0; k < steps; k++) {
            for (i = 0; i < nin; i++) u[i] = 1e-3 * urand();
            fmi2SetReal(c, in, (size_t)nin, u);
            fmi2DoStep(c, t, 0.01, fmi2True);
            t += 0.01;
            fmi2GetReal(c, out, (size_t)nout, y);
        }
        printf("%.4f\n", (double)(clock() - t0) / CLOCKS_PER_SEC / steps * 1e6);
        fmi2FreeInstance(c);
        return 0;
    }
    /* random held steps with varying step sizes, rollback in the middle */
    for (k = 0; k < steps; k++) {
        const double h = hs[k % 4];
        for (i = 0; i < nin; i++) u[i] = urand();
        EXPECT(fmi2SetReal(c, in, (size_t)nin, u) == fmi2OK, "set inputs");
        if (k == steps / 2) {
            EXPECT(fmi2GetFMUstate(c, &s) == fmi2OK, "get state");
            EXPECT(fmi2DoStep(c, t, h, fmi2False) == fmi2OK, "step");
            EXPECT(fmi2GetReal(c, out, (size_t)nout, y) == fmi2OK, "get outputs");
            EXPECT(fmi2SetFMUstate(c, s) == fmi2OK, "set state");
        }
        EXPECT(fmi2DoStep(c, t, h, fmi2True) == fmi2OK, "step");
        t += h;
        EXPECT(fmi2GetReal(c, out, (size_t)nout, y2) == fmi2OK, "get outputs");
        if (k == steps / 2) EXPECT(memcmp(y, y2, sizeof(double) * (size_t)nout) == 0, "rollback bit-exact");
    }
    /* serialisation round trip */
    {
        size_t size = 0;
        fmi2Byte *buf;
        EXPECT(fmi2GetFMUstate(c, &s) == fmi2OK, "get state in place");
        EXPECT(fmi2SerializedFMUstateSize(c, s, &size) == fmi2OK && size > 0, "state size");
        buf = (fmi2Byte *)malloc(size);
        EXPECT(fmi2SerializeFMUstate(c, s, buf, size) == fmi2OK, "serialize");
        EXPECT(fmi2SerializeFMUstate(c, s, buf, size - 1) == fmi2Error, "serialize with a wrong size refused");
        EXPECT(fmi2DeSerializeFMUstate(c, buf, size - 8, &s2) == fmi2Error, "short state refused");
        buf[sizeof(unsigned int) * 2 + sizeof(unsigned long) + 3] ^= 0x5a;   /* corrupt the GUID */
        EXPECT(fmi2DeSerializeFMUstate(c, buf, size, &s2) == fmi2Error, "state of another build refused");
        buf[sizeof(unsigned int) * 2 + sizeof(unsigned long) + 3] ^= 0x5a;
        {   /* tampered states: checked field by field (phase, finite time and values) before acceptance */
            const size_t phase_at = 2 * sizeof(unsigned int) + sizeof(unsigned long) + 48 + 32;
            const size_t time_at = phase_at + 2 * sizeof(int), values_at = time_at + 5 * sizeof(double);   /* time, E_in, E_diss, H, E_ext */
            const double bad = strtod("nan", NULL);
            fmi2Byte *t2 = (fmi2Byte *)malloc(size);
            int phase = 3;   /* two phase bits at once: not a phase */
            memcpy(t2, buf, size);
            memcpy(t2 + phase_at, &phase, sizeof phase);
            EXPECT(fmi2DeSerializeFMUstate(c, t2, size, &s2) == fmi2Error, "state with an invalid phase refused");
            phase = 0;
            memcpy(t2 + phase_at, &phase, sizeof phase);
            EXPECT(fmi2DeSerializeFMUstate(c, t2, size, &s2) == fmi2Error, "state without a phase refused");
            memcpy(t2, buf, size);
            memcpy(t2 + values_at, &bad, sizeof bad);
            EXPECT(fmi2DeSerializeFMUstate(c, t2, size, &s2) == fmi2Error, "state with a NaN value refused");
            memcpy(t2, buf, size);
            memcpy(t2 + size - sizeof bad, &bad, sizeof bad);
            EXPECT(fmi2DeSerializeFMUstate(c, t2, size, &s2) == fmi2Error, "state with a NaN last value refused");
            memcpy(t2, buf, size);
            memcpy(t2 + time_at + sizeof(double), &bad, sizeof bad);   /* E_in */
            EXPECT(fmi2DeSerializeFMUstate(c, t2, size, &s2) == fmi2Error, "state with a NaN energy refused");
            memcpy(t2, buf, size);
            memcpy(t2 + values_at, &bad, sizeof bad);
            EXPECT(fmi2SetFMUstate(c, (fmi2FMUstate)t2) == fmi2Error, "tampered state refused by SetFMUstate");
            free(t2);
        }
        EXPECT(fmi2DeSerializeFMUstate(c, buf, size, &s2) == fmi2OK, "deserialize");
        c2 = make("b");
        EXPECT(c2 != NULL, "second instance");
        EXPECT(fmi2SetFMUstate(c2, s2) == fmi2OK, "state into the second instance");
        EXPECT(fmi2DoStep(c, t, 0.01, fmi2True) == fmi2OK && fmi2DoStep(c2, t, 0.01, fmi2True) == fmi2OK, "step both");
        fmi2GetReal(c, out, (size_t)nout, y);
        fmi2GetReal(c2, out, (size_t)nout, y2);
        EXPECT(memcmp(y, y2, sizeof(double) * (size_t)nout) == 0, "deserialised state steps bit-exact");
        t += 0.01;
        free(buf);
        fmi2FreeFMUstate(c2, &s2);
        fmi2FreeInstance(c2);
    }
    /* bad input: fmi2Error with a logged reason, state untouched */
    {
        const double nan = strtod("nan", NULL), inf = strtod("inf", NULL);
        int before;
        size_t size = 0;
        fmi2Byte *b0, *b1;
        fmi2FMUstate sb = NULL;
        fmi2GetReal(c, out, (size_t)nout, y);
        EXPECT(fmi2GetFMUstate(c, &sb) == fmi2OK && fmi2SerializedFMUstateSize(c, sb, &size) == fmi2OK, "state");
        b0 = (fmi2Byte *)malloc(size);
        b1 = (fmi2Byte *)malloc(size);
        EXPECT(fmi2SerializeFMUstate(c, sb, b0, size) == fmi2OK, "serialize before the refused calls");
        before = errors_logged;
        if (nin) EXPECT(fmi2SetReal(c, in, 1, &nan) == fmi2Error, "NaN input refused");
        if (nin) EXPECT(fmi2SetReal(c, in, 1, &inf) == fmi2Error, "infinite input refused");
        EXPECT(fmi2DoStep(c, t, 0.0, fmi2True) == fmi2Error, "zero step refused");
        EXPECT(fmi2DoStep(c, t, -0.01, fmi2True) == fmi2Error, "negative step refused");
        EXPECT(fmi2DoStep(c, t, nan, fmi2True) == fmi2Error, "NaN step refused");
        EXPECT(fmi2DoStep(c, t + 1.0, 0.01, fmi2True) == fmi2Error, "step not at the current time refused");
        EXPECT(fmi2EnterInitializationMode(c) == fmi2Error, "wrong call order refused");
        EXPECT(fmi2SetReal(c, out, 1, y) == fmi2Error, "setting an output refused");
        {
            fmi2ValueReference bad = 99999;
            EXPECT(fmi2GetReal(c, &bad, 1, y2) == fmi2Error, "unknown value reference refused");
        }
        if (nin) {
            double u0[256];
            fmi2GetReal(c, in, (size_t)nin, u0);
            for (i = 0; i < nin; i++) u[i] = 1e300;
            EXPECT(fmi2SetReal(c, in, (size_t)nin, u) == fmi2OK, "huge inputs accepted");
            EXPECT(fmi2DoStep(c, t, 1e10, fmi2True) == fmi2Error, "overflowing step refused");
            fmi2SetReal(c, in, (size_t)nin, u0);   /* the inputs as before: the whole state must be as before */
        }
        EXPECT(fmi2GetFMUstate(c, &sb) == fmi2OK && fmi2SerializeFMUstate(c, sb, b1, size) == fmi2OK,
               "serialize after the refused calls");
        EXPECT(memcmp(b0, b1, size) == 0, "whole state bit-exact after the refused calls (overflow included)");
        free(b0);
        free(b1);
        fmi2FreeFMUstate(c, &sb);
        EXPECT(errors_logged - before >= 7, "every refused call logged a reason");
        fmi2GetReal(c, out, (size_t)nout, y2);
        EXPECT(memcmp(y, y2, sizeof(double) * (size_t)nout) == 0, "state untouched by refused calls");
        EXPECT(fmi2DoStep(c, t, 0.01, fmi2True) == fmi2OK, "usable after refused calls");
    }
    fmi2FreeFMUstate(c, &s);
    EXPECT(fmi2Terminate(c) == fmi2OK, "terminate");
    EXPECT(fmi2DoStep(c, t, 0.01, fmi2True) == fmi2Error, "step after terminate refused");
    EXPECT(fmi2Reset(c) == fmi2OK, "reset");
    fmi2FreeInstance(c);
    /* instantiate/free cycles and a wrong GUID */
    for (k = 0; k < 1000; k++) {
        c = make("cycle");
        EXPECT(c != NULL, "cycle instantiate");
        if (c) { fmi2DoStep(c, 0.0, 0.01, fmi2True); fmi2FreeInstance(c); }
    }
    EXPECT(fmi2Instantiate("x", fmi2CoSimulation, "wrong-guid", "", &callbacks, fmi2False, fmi2False) == NULL,
           "wrong GUID refused");
    EXPECT(fmi2Instantiate("x", fmi2ModelExchange, PH_UNIT_DATA.guid, "", &callbacks, fmi2False, fmi2False) == NULL,
           "model exchange refused");
    /* freed and unknown instances: every call fmi2Error, a double free harmless (the registry of live instances) */
    c = make("freed");
    EXPECT(c != NULL, "instantiate before the free");
    fmi2FreeInstance(c);
    fmi2FreeInstance(c);   /* double free: nothing happens */
    EXPECT(fmi2DoStep(c, 0.0, 0.01, fmi2True) == fmi2Error, "step on a freed instance refused");
    EXPECT(fmi2GetReal(c, out, (size_t)nout, y) == fmi2Error, "get on a freed instance refused");
    EXPECT(fmi2SetReal(c, in, (size_t)nin, u) == fmi2Error || nin == 0, "set on a freed instance refused");
    EXPECT(fmi2GetFMUstate(c, &s) == fmi2Error, "state of a freed instance refused");
    EXPECT(fmi2Terminate(c) == fmi2Error && fmi2Reset(c) == fmi2Error, "terminate/reset of a freed instance refused");
    EXPECT(fmi2SetDebugLogging(c, fmi2True, 0, NULL) == fmi2Error, "logging of a freed instance refused");
    EXPECT(fmi2CancelStep(c) == fmi2Error, "cancel on a freed instance refused");
    EXPECT(fmi2DoStep((fmi2Component)&k, 0.0, 0.01, fmi2True) == fmi2Error, "unknown instance refused");
    fmi2FreeInstance((fmi2Component)&k);   /* unknown pointer: nothing happens */
    if (failures) { fprintf(stderr, "%d failures\n", failures); return 1; }
    printf("ok %s: %d steps, %d inputs, %d outputs\n", PH_UNIT_DATA.kind, steps, nin, nout);
    return 0;
}
