/*
 * FMI 2.0 co-simulation binary of the suite's Python units (the "pythonfmu" backend).
 *
 * The unit itself is a Python class (fmus/slave_base.py, pythonfmu's Fmi2Slave API) bundled in the
 * FMU's resources.  This file is the whole native side: it replaces pythonfmu's C++ export library,
 * whose exit-time finaliser releases a static shared_ptr a second time after the C++ static
 * destructors already ran (a use-after-free in finalizePythonInterpreter that aborts the host at exit
 * in a timing-dependent fraction of runs).  This runtime has no static destructor, no finaliser and
 * no thread: an interpreter it starts is never finalised (the process exit reclaims it), and an
 * interpreter it finds in the host is only borrowed (PyGILState_Ensure / Release around every call).
 *
 * Loading (fmi2Instantiate, in this order; every failure returns NULL after one logged line that
 * names what is missing):
 *   1. resources/fmu_runtime.txt, written by the builder: the model identifier, the GUID, the CPython
 *      version, interpreter, libpython and sys.path the FMU was built with;
 *   2. the Python C API: the host's own interpreter when the process already runs Python (its version
 *      must be the recorded one), otherwise the recorded libpython (then its soname), dlopen'ed with
 *      RTLD_GLOBAL so that extension modules (numpy) resolve against it; no LD_PRELOAD, no PATH;
 *   3. an interpreter started here is given the recorded executable as program name (so it finds
 *      its standard library and virtual environment) and the recorded sys.path first;
 *   4. fmu_bootstrap.create() (resources/fmu_bootstrap.py) checks that numpy and scipy import,
 *      imports the unit's class and instantiates it.
 * Every Python call goes through fmu_bootstrap.call(), which returns (status, value, messages);
 * the messages are passed to the FMI logger, an exception becomes fmi2Error with its text logged.
 *
 * Only the stable C API is used, through dlsym, so the file needs no Python headers and the binary
 * has no undefined symbol besides libc's.  C99; SPDX-License-Identifier: MIT
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <wchar.h>

#include "fmi2Functions.h"

#define PR_MSG 1024
#define PR_MAX_PATHS 64
#define PR_LINE 4096


typedef struct PyObj PyObj;          /* opaque PyObject */
typedef long pr_ssize;               /* Py_ssize_t on the LP64 platforms this runtime is built for */

/* the C API functions this runtime calls (all in the stable ABI) */
static struct {
    int ready;
    int own;                         /* 1: the interpreter was started here */
    int (*IsInitialized)(void);
    void (*InitializeEx)(int);
    void (*SetProgramName)(const wchar_t *);
    wchar_t *(*DecodeLocale)(const char *, size_t *);
    void *(*EvalSaveThread)(void);
    int (*GILEnsure)(void);
    void (*GILRelease)(int);
    const char *(*GetVersion)(void);
    PyObj *(*ImportModule)(const char *);
    PyObj *(*GetAttrString)(PyObj *, const char *);
    PyObj *(*CallObject)(PyObj *, PyObj *);
    PyObj *(*TupleNew)(pr_ssize);
    int (*TupleSetItem)(PyObj *, pr_ssize, PyObj *);
    PyObj *(*TupleGetItem)(PyObj *, pr_ssize);
    PyObj *(*ListNew)(pr_ssize);
    int (*ListSetItem)(PyObj *, pr_ssize, PyObj *);
    PyObj *(*ListGetItem)(PyObj *, pr_ssize);
    pr_ssize (*ListSize)(PyObj *);
    int (*ListInsert)(PyObj *, pr_ssize, PyObj *);
    PyObj *(*UnicodeFromString)(const char *);
    const char *(*UnicodeAsUTF8AndSize)(PyObj *, pr_ssize *);
    PyObj *(*LongFromLong)(long);
    long (*LongAsLong)(PyObj *);
    PyObj *(*FloatFromDouble)(double);
    double (*FloatAsDouble)(PyObj *);
    PyObj *(*BoolFromLong)(long);
    PyObj *(*BytesFromStringAndSize)(const char *, pr_ssize);
    int (*BytesAsStringAndSize)(PyObj *, char **, pr_ssize *);
    PyObj *(*ErrOccurred)(void);
    void (*ErrFetch)(PyObj **, PyObj **, PyObj **);
    void (*ErrClear)(void);
    PyObj *(*ObjectStr)(PyObj *);
    void (*IncRef)(PyObj *);
    void (*DecRef)(PyObj *);
    PyObj *(*SysGetObject)(const char *);
    PyObj *None;
    PyObj *bridge_create, *bridge_call;
} py;

/* what the builder recorded (resources/fmu_runtime.txt) */
typedef struct {
    char identifier[128], guid[128], version[32], executable[PR_LINE], libpython[PR_LINE], soname[256];
    char *paths[PR_MAX_PATHS];
    int npaths;
} prRecord;

typedef struct {
    fmi2CallbackLogger logger;
    fmi2ComponentEnvironment env;
    char *name;
    char *resources;
    char identifier[128];            /* model identifier (one binary may serve several FMUs of the suite) */
    int visible, logging;
    PyObj *slave;
    PyObj *strings;                  /* the last fmi2GetString result (keeps its UTF-8 buffers alive) */
    PyObj *paths;                    /* the recorded sys.path (for fmi2Reset) */
} prInstance;

/* ----------------------------------------------------------------- logging */
/* bounded formatting: a long path is cut, never overflows */
static void format_to(char *buf, size_t n, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, n, fmt, ap);
    va_end(ap);
}

static void logv(fmi2CallbackLogger logger, fmi2ComponentEnvironment env, const char *name, fmi2Status status,
                 const char *category, const char *fmt, va_list ap) {
    char msg[PR_MSG], esc[2 * PR_MSG];
    size_t i, j;
    if (logger == NULL) return;
    vsnprintf(msg, sizeof msg, fmt, ap);
    /* passed as the format string: escape '%' so both formatting and plain loggers show it */
    for (i = 0, j = 0; msg[i] != '\0' && j + 2 < sizeof esc; i++) {
        esc[j++] = msg[i];
        if (msg[i] == '%') esc[j++] = '%';
    }
    esc[j] = '\0';
    logger(env, name ? name : "?", status, category, esc);
}

/* a message of the unit, passed on as it is (the logger's format string, '%' escaped) */
static void logText(const prInstance *inst, fmi2Status status, const char *category, const char *text) {
    char esc[2 * PR_MSG];
    size_t i, j;
    if (inst->logger == NULL) return;
    for (i = 0, j = 0; text[i] != '\0' && j + 2 < sizeof esc; i++) {
        esc[j++] = text[i];
        if (text[i] == '%') esc[j++] = '%';
    }
    esc[j] = '\0';
    inst->logger(inst->env, inst->name, status, category, esc);
}

static void logError(const prInstance *inst, const char *fmt, ...) {
    va_list ap;
    if (inst == NULL) return;
    va_start(ap, fmt);
    logv(inst->logger, inst->env, inst->name, fmi2Error, "logStatusError", fmt, ap);
    va_end(ap);
}

static void logInstantiate(const fmi2CallbackFunctions *f, const char *name, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    logv(f->logger, f->componentEnvironment, name, fmi2Error, "logStatusError", fmt, ap);
    va_end(ap);
}

/* -------------------------------------------------------- the C API itself */
#define SYM(field, name)                                                            \
    do {                                                                            \
        *(void **)(&py.field) = dlsym(lib, name);                                   \
        if (py.field == NULL) {                                                     \
            format_to(why, nwhy, "the Python C API function %s is missing", name);   \
            return 0;                                                               \
        }                                                                           \
    } while (0)

static int bind_api(void *lib, char *why, size_t nwhy) {
    SYM(IsInitialized, "Py_IsInitialized");
    SYM(InitializeEx, "Py_InitializeEx");
    SYM(DecodeLocale, "Py_DecodeLocale");
    SYM(EvalSaveThread, "PyEval_SaveThread");
    SYM(GILEnsure, "PyGILState_Ensure");
    SYM(GILRelease, "PyGILState_Release");
    SYM(GetVersion, "Py_GetVersion");
    SYM(ImportModule, "PyImport_ImportModule");
    SYM(GetAttrString, "PyObject_GetAttrString");
    SYM(CallObject, "PyObject_CallObject");
    SYM(TupleNew, "PyTuple_New");
    SYM(TupleSetItem, "PyTuple_SetItem");
    SYM(TupleGetItem, "PyTuple_GetItem");
    SYM(ListNew, "PyList_New");
    SYM(ListSetItem, "PyList_SetItem");
    SYM(ListGetItem, "PyList_GetItem");
    SYM(ListSize, "PyList_Size");
    SYM(ListInsert, "PyList_Insert");
    SYM(UnicodeFromString, "PyUnicode_FromString");
    SYM(UnicodeAsUTF8AndSize, "PyUnicode_AsUTF8AndSize");
    SYM(LongFromLong, "PyLong_FromLong");
    SYM(LongAsLong, "PyLong_AsLong");
    SYM(FloatFromDouble, "PyFloat_FromDouble");
    SYM(FloatAsDouble, "PyFloat_AsDouble");
    SYM(BoolFromLong, "PyBool_FromLong");
    SYM(BytesFromStringAndSize, "PyBytes_FromStringAndSize");
    SYM(BytesAsStringAndSize, "PyBytes_AsStringAndSize");
    SYM(ErrOccurred, "PyErr_Occurred");
    SYM(ErrFetch, "PyErr_Fetch");
    SYM(ErrClear, "PyErr_Clear");
    SYM(ObjectStr, "PyObject_Str");
    SYM(IncRef, "Py_IncRef");
    SYM(DecRef, "Py_DecRef");
    SYM(SysGetObject, "PySys_GetObject");
    SYM(None, "_Py_NoneStruct");
    *(void **)(&py.SetProgramName) = dlsym(lib, "Py_SetProgramName");   /* optional (deprecated in 3.11) */
    return 1;
}

/* "3.11.7 (main, ...)" starts with the recorded "3.11" followed by '.' */
static int version_matches(const char *have, const char *want) {
    size_t n = strlen(want);
    return strncmp(have, want, n) == 0 && (have[n] == '.' || have[n] == ' ' || have[n] == '\0');
}

/* the text of the pending Python exception (cleared); "" if none */
static void exception_text(char *out, size_t n) {
    PyObj *t = NULL, *v = NULL, *tb = NULL, *s;
    const char *u;
    out[0] = '\0';
    if (py.ErrOccurred() == NULL) return;
    py.ErrFetch(&t, &v, &tb);
    s = py.ObjectStr(v != NULL ? v : t);
    if (s != NULL) {
        u = py.UnicodeAsUTF8AndSize(s, NULL);
        format_to(out, n, "%s", u ? u : "?");
        py.DecRef(s);
    }
    py.ErrClear();
    if (t) py.DecRef(t);
    if (v) py.DecRef(v);
    if (tb) py.DecRef(tb);
}

/* Bind the C API (host interpreter or recorded libpython), start an interpreter if needed, import
 * the bridge.  Called with the process-wide loader lock held by the caller's sequencing (FMI
 * instantiation of the first instance); returns 0 with the reason in why. */
static int load_python(const prRecord *rec, const char *resources, char *why, size_t nwhy) {
    void *lib = NULL;
    int gil;
    PyObj *mod, *path, *res;
    if (py.ready) return 1;
    if (dlsym(RTLD_DEFAULT, "Py_IsInitialized") != NULL) {
        lib = RTLD_DEFAULT;                 /* the host process has the C API: use it */
    } else {
        lib = rec->libpython[0] ? dlopen(rec->libpython, RTLD_NOW | RTLD_GLOBAL) : NULL;
        if (lib == NULL && rec->soname[0]) lib = dlopen(rec->soname, RTLD_NOW | RTLD_GLOBAL);
        if (lib == NULL) {
            const char *err = dlerror();
            format_to(why, nwhy, "cannot load libpython of CPython %s: tried %s and %s (%s); this FMU needs the "
                     "interpreter it was built with (%s, with numpy and scipy) on this host",
                     rec->version, rec->libpython[0] ? rec->libpython : "(no shared libpython recorded)",
                     rec->soname[0] ? rec->soname : "(no soname)", err ? err : "not found", rec->executable);
            return 0;
        }
    }
    if (!bind_api(lib, why, nwhy)) return 0;
    if (!py.IsInitialized()) {
        if (py.SetProgramName != NULL && rec->executable[0]) {
            static wchar_t *program = NULL;  /* must outlive the interpreter: kept for the process */
            if (program == NULL) program = py.DecodeLocale(rec->executable, NULL);
            if (program != NULL) py.SetProgramName(program);
        }
        py.InitializeEx(0);                  /* no signal handlers: the host keeps its own */
        if (!py.IsInitialized()) {
            format_to(why, nwhy, "Py_InitializeEx failed for %s", rec->executable);
            return 0;
        }
        py.own = 1;
        py.EvalSaveThread();                 /* release the GIL; every call takes it with PyGILState_Ensure */
    }
    if (!version_matches(py.GetVersion(), rec->version)) {
        format_to(why, nwhy, "the host process runs CPython %.20s, this FMU was built for CPython %s (%s); load it "
                 "in a process without Python or with that version", py.GetVersion(), rec->version,
                 rec->executable);
        return 0;
    }
    gil = py.GILEnsure();
    /* the bridge lives in the resources folder: put it first on sys.path (once) and import it */
    path = py.SysGetObject("path");          /* borrowed */
    res = py.UnicodeFromString(resources);
    if (path == NULL || res == NULL || py.ListInsert(path, 0, res) != 0) {
        if (res) py.DecRef(res);
        exception_text(why, nwhy);
        py.GILRelease(gil);
        return 0;
    }
    py.DecRef(res);
    mod = py.ImportModule("fmu_bootstrap");
    if (mod != NULL) {
        py.bridge_create = py.GetAttrString(mod, "create");
        py.bridge_call = py.GetAttrString(mod, "call");
        py.DecRef(mod);
    }
    if (py.bridge_create == NULL || py.bridge_call == NULL) {
        char text[PR_MSG];
        exception_text(text, sizeof text);
        format_to(why, nwhy, "cannot import fmu_bootstrap from %s: %s", resources, text);
        py.GILRelease(gil);
        return 0;
    }
    py.GILRelease(gil);
    py.ready = 1;
    return 1;
}

/* ------------------------------------------------------ recorded settings */
static int uri_to_path(const char *uri, char *out, size_t n) {
    size_t j = 0;
    const char *p = uri;
    if (strncmp(p, "file://", 7) == 0) {
        p += 7;
        if (strncmp(p, "localhost/", 10) == 0) p += 9;
    } else if (strncmp(p, "file:", 5) == 0) {
        p += 5;
    }
    for (; *p && j + 1 < n; p++) {
        if (p[0] == '%' && p[1] && p[2]) {
            char hex[3] = {p[1], p[2], 0};
            out[j++] = (char)strtol(hex, NULL, 16);
            p += 2;
        } else {
            out[j++] = *p;
        }
    }
    out[j] = '\0';
    while (j > 1 && out[j - 1] == '/') out[--j] = '\0';
    return j > 0;
}

static void record_free(prRecord *rec) {
    int i;
    for (i = 0; i < rec->npaths; i++) free(rec->paths[i]);
    rec->npaths = 0;
}

static int read_record(const char *resources, prRecord *rec, char *why, size_t nwhy) {
    char file[PR_LINE + 32], line[PR_LINE];
    FILE *f;
    memset(rec, 0, sizeof *rec);
    format_to(file, sizeof file, "%s/fmu_runtime.txt", resources);
    f = fopen(file, "r");
    if (f == NULL) {
        format_to(why, nwhy, "cannot read %s (the FMU's resources are incomplete or the resource location is wrong)",
                 file);
        return 0;
    }
    while (fgets(line, sizeof line, f) != NULL) {
        char *eq = strchr(line, '='), *val;
        size_t len = strlen(line);
        while (len > 0 && (line[len - 1] == '\n' || line[len - 1] == '\r')) line[--len] = '\0';
        if (line[0] == '#' || eq == NULL) continue;
        *eq = '\0';
        val = eq + 1;
#define KEY(k) else if (strcmp(line, #k) == 0) format_to(rec->k, sizeof rec->k, "%s", val)
        if (0) {}
        KEY(identifier); KEY(guid); KEY(version); KEY(executable); KEY(libpython); KEY(soname);
        else if (strcmp(line, "path") == 0 && rec->npaths < PR_MAX_PATHS) {
            rec->paths[rec->npaths] = (char *)malloc(strlen(val) + 1);
            if (rec->paths[rec->npaths] != NULL) strcpy(rec->paths[rec->npaths++], val);
        }
#undef KEY
    }
    fclose(f);
    if (!rec->version[0] || !rec->identifier[0]) {
        format_to(why, nwhy, "%s does not name the Python version and model identifier", file);
        record_free(rec);
        return 0;
    }
    return 1;
}

/* ------------------------------------------------------------- the bridge */
/* Call fmu_bootstrap.call(slave, method, args) (args stolen).  Logs the unit's messages; *value gets
 * a new reference to the result when value != NULL.  Caller holds the GIL. */
static fmi2Status invoke(prInstance *inst, const char *method, PyObj *args, PyObj **value) {
    PyObj *t, *r, *msgs;
    fmi2Status status = fmi2Error;
    pr_ssize i, n;
    if (value) *value = NULL;
    if (args == NULL) args = py.TupleNew(0);
    t = py.TupleNew(3);
    if (t == NULL || args == NULL) {
        if (args) py.DecRef(args);
        if (t) py.DecRef(t);
        py.ErrClear();
        logError(inst, "%s: out of memory in the Python runtime.", method);
        return fmi2Error;
    }
    py.IncRef(inst->slave);
    py.TupleSetItem(t, 0, inst->slave);
    py.TupleSetItem(t, 1, py.UnicodeFromString(method));
    py.TupleSetItem(t, 2, args);
    r = py.CallObject(py.bridge_call, t);
    py.DecRef(t);
    if (r == NULL) {
        char text[PR_MSG];
        exception_text(text, sizeof text);
        logError(inst, "%s: the Python runtime failed: %s", method, text);
        return fmi2Error;
    }
    status = (fmi2Status)py.LongAsLong(py.TupleGetItem(r, 0));
    msgs = py.TupleGetItem(r, 2);
    n = py.ListSize(msgs);
    for (i = 0; i < n; i++) {
        PyObj *m = py.ListGetItem(msgs, i);
        const long st = py.LongAsLong(py.TupleGetItem(m, 0));
        const char *cat = py.UnicodeAsUTF8AndSize(py.TupleGetItem(m, 1), NULL);
        const char *text = py.UnicodeAsUTF8AndSize(py.TupleGetItem(m, 2), NULL);
        if (st > fmi2OK || inst->logging) logText(inst, (fmi2Status)st, cat ? cat : "logAll", text ? text : "");
    }
    if (value) {
        *value = py.TupleGetItem(r, 1);
        py.IncRef(*value);
    }
    py.DecRef(r);
    py.ErrClear();
    return status;
}

static PyObj *vr_list(const fmi2ValueReference vr[], size_t n) {
    PyObj *l = py.ListNew((pr_ssize)n);
    size_t i;
    if (l == NULL) return NULL;
    for (i = 0; i < n; i++) py.ListSetItem(l, (pr_ssize)i, py.LongFromLong((long)vr[i]));
    return l;
}

static PyObj *args2(PyObj *a, PyObj *b) {
    PyObj *t = py.TupleNew(b ? 2 : 1);
    py.TupleSetItem(t, 0, a);
    if (b) py.TupleSetItem(t, 1, b);
    return t;
}

#define CHECK_INSTANCE(F)                                                   \
    prInstance *inst = (prInstance *)c;                                     \
    if (inst == NULL || inst->slave == NULL) return fmi2Error;              \
    if (!py.IsInitialized()) {                                              \
        logError(inst, "fmi2" #F ": the host's Python interpreter has been finalised."); \
        return fmi2Error;                                                   \
    }

#define CHECK_NOT_NULL(F, p)                                                \
    if ((p) == NULL) {                                                      \
        logError(inst, "fmi2" #F ": argument " #p " must not be NULL.");    \
        return fmi2Error;                                                   \
    }

/* a call with no argument and no result */
static fmi2Status simple(fmi2Component c, const char *method) {
    CHECK_INSTANCE(simple);
    {
        const int gil = py.GILEnsure();
        const fmi2Status s = invoke(inst, method, NULL, NULL);
        py.GILRelease(gil);
        return s;
    }
}

/* --------------------------------------------------------------- life cycle */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

static PyObj *create_slave(prInstance *inst, const char *identifier, char *why, size_t nwhy) {
    PyObj *t = py.TupleNew(6), *slave;
    py.TupleSetItem(t, 0, py.UnicodeFromString(inst->resources));
    py.TupleSetItem(t, 1, py.UnicodeFromString(identifier));
    py.TupleSetItem(t, 2, py.UnicodeFromString(inst->name));
    py.TupleSetItem(t, 3, py.BoolFromLong(inst->visible));
    py.IncRef(inst->paths);
    py.TupleSetItem(t, 4, inst->paths);
    py.TupleSetItem(t, 5, py.BoolFromLong(py.own));
    slave = py.CallObject(py.bridge_create, t);
    py.DecRef(t);
    if (slave == NULL) exception_text(why, nwhy);
    return slave;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    char resources[PR_LINE], why[PR_MSG];
    prRecord rec;
    prInstance *inst;
    int gil, i;
    if (functions == NULL || functions->logger == NULL) return NULL;   /* nowhere to report anything */
    if (instanceName == NULL || instanceName[0] == '\0') {
        logInstantiate(functions, instanceName, "fmi2Instantiate: instanceName must be a non-empty string.");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        logInstantiate(functions, instanceName, "fmi2Instantiate: this FMU supports co-simulation only.");
        return NULL;
    }
    if (fmuResourceLocation == NULL || !uri_to_path(fmuResourceLocation, resources, sizeof resources)) {
        logInstantiate(functions, instanceName, "fmi2Instantiate: fmuResourceLocation is missing; this FMU needs "
                       "its resources folder (the unit's Python code and fmu_runtime.txt).");
        return NULL;
    }
    if (!read_record(resources, &rec, why, sizeof why)) {
        logInstantiate(functions, instanceName, "fmi2Instantiate: %s", why);
        return NULL;
    }
    if (rec.guid[0] && (fmuGUID == NULL || strcmp(fmuGUID, rec.guid) != 0)) {
        logInstantiate(functions, instanceName, "fmi2Instantiate: expected GUID %s but was %s.", rec.guid,
                       fmuGUID ? fmuGUID : "NULL");
        record_free(&rec);
        return NULL;
    }
    if (!load_python(&rec, resources, why, sizeof why)) {
        logInstantiate(functions, instanceName, "fmi2Instantiate: %s", why);
        record_free(&rec);
        return NULL;
    }
    inst = (prInstance *)calloc(1, sizeof *inst);
    if (inst == NULL) {
        record_free(&rec);
        logInstantiate(functions, instanceName, "fmi2Instantiate: out of memory.");
        return NULL;
    }
    inst->logger = functions->logger;
    inst->env = functions->componentEnvironment;
    inst->name = (char *)malloc(strlen(instanceName) + 1);
    inst->resources = (char *)malloc(strlen(resources) + 1);
    if (inst->name == NULL || inst->resources == NULL) {
        free(inst->name);
        free(inst->resources);
        free(inst);
        record_free(&rec);
        logInstantiate(functions, instanceName, "fmi2Instantiate: out of memory.");
        return NULL;
    }
    strcpy(inst->name, instanceName);
    strcpy(inst->resources, resources);
    inst->visible = visible != fmi2False;
    inst->logging = loggingOn != fmi2False;
    format_to(inst->identifier, sizeof inst->identifier, "%s", rec.identifier);
    gil = py.GILEnsure();
    inst->paths = py.ListNew(0);
    for (i = 0; i < rec.npaths; i++) {
        PyObj *s = py.UnicodeFromString(rec.paths[i]);
        py.ListInsert(inst->paths, i, s);
        py.DecRef(s);
    }
    record_free(&rec);
    inst->slave = create_slave(inst, inst->identifier, why, sizeof why);
    py.GILRelease(gil);
    if (inst->slave == NULL) {
        logInstantiate(functions, instanceName, "fmi2Instantiate: %s", why);
        gil = py.GILEnsure();
        py.DecRef(inst->paths);
        py.GILRelease(gil);
        free(inst->name);
        free(inst->resources);
        free(inst);
        return NULL;
    }
    return inst;
}

void fmi2FreeInstance(fmi2Component c) {
    prInstance *inst = (prInstance *)c;
    int gil;
    if (inst == NULL) return;
    if (py.IsInitialized()) {            /* a Python host that already finalised its interpreter owns nothing */
        gil = py.GILEnsure();
        if (inst->slave) py.DecRef(inst->slave);
        if (inst->strings) py.DecRef(inst->strings);
        if (inst->paths) py.DecRef(inst->paths);
        py.GILRelease(gil);
    }
    free(inst->name);
    free(inst->resources);
    free(inst);
}

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    CHECK_INSTANCE(SetDebugLogging);
    if (nCategories > 0 && categories == NULL) {
        logError(inst, "fmi2SetDebugLogging: categories must not be NULL when nCategories = %lu.",
                 (unsigned long)nCategories);
        return fmi2Error;
    }
    inst->logging = loggingOn != fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    CHECK_INSTANCE(SetupExperiment);
    {
        const int gil = py.GILEnsure();
        PyObj *t = py.TupleNew(3);
        fmi2Status s;
        PyObj *none = py.None;
        py.TupleSetItem(t, 0, py.FloatFromDouble(startTime));
        if (stopTimeDefined) py.TupleSetItem(t, 1, py.FloatFromDouble(stopTime));
        else { py.IncRef(none); py.TupleSetItem(t, 1, none); }
        if (toleranceDefined) py.TupleSetItem(t, 2, py.FloatFromDouble(tolerance));
        else { py.IncRef(none); py.TupleSetItem(t, 2, none); }
        s = invoke(inst, "setup_experiment", t, NULL);
        py.GILRelease(gil);
        return s;
    }
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { return simple(c, "enter_initialization_mode"); }

fmi2Status fmi2ExitInitializationMode(fmi2Component c) { return simple(c, "exit_initialization_mode"); }

fmi2Status fmi2Terminate(fmi2Component c) { return simple(c, "terminate"); }

fmi2Status fmi2Reset(fmi2Component c) {
    CHECK_INSTANCE(Reset);
    {
        char why[PR_MSG];
        const int gil = py.GILEnsure();
        PyObj *fresh = create_slave(inst, inst->identifier, why, sizeof why);
        if (fresh == NULL) {
            py.GILRelease(gil);
            logError(inst, "fmi2Reset: %s", why);
            return fmi2Error;
        }
        py.DecRef(inst->slave);
        inst->slave = fresh;
        py.GILRelease(gil);
        return fmi2OK;
    }
}

/* ------------------------------------------------------------ get and set */
typedef enum { PR_REAL, PR_INTEGER, PR_BOOLEAN, PR_STRING } prType;

static fmi2Status get_values(prInstance *inst, const char *f, const char *method, const fmi2ValueReference vr[],
                             size_t nvr, void *out, prType type) {
    int gil;
    PyObj *vals = NULL;
    fmi2Status s;
    size_t i;
    if (nvr == 0) return fmi2OK;
    if (vr == NULL || out == NULL) {
        logError(inst, "%s: arguments vr and value must not be NULL.", f);
        return fmi2Error;
    }
    gil = py.GILEnsure();
    s = invoke(inst, method, args2(vr_list(vr, nvr), NULL), &vals);
    if (vals != NULL && s <= fmi2Warning) {
        if (py.ListSize(vals) != (pr_ssize)nvr) {
            logError(inst, "%s: the unit returned %ld values for %lu value references.", f, (long)py.ListSize(vals),
                     (unsigned long)nvr);
            s = fmi2Error;
        } else {
            for (i = 0; i < nvr; i++) {
                PyObj *v = py.ListGetItem(vals, (pr_ssize)i);
                switch (type) {
                case PR_REAL: ((fmi2Real *)out)[i] = py.FloatAsDouble(v); break;
                case PR_INTEGER: ((fmi2Integer *)out)[i] = (fmi2Integer)py.LongAsLong(v); break;
                case PR_BOOLEAN: ((fmi2Boolean *)out)[i] = py.LongAsLong(v) ? fmi2True : fmi2False; break;
                case PR_STRING: ((fmi2String *)out)[i] = py.UnicodeAsUTF8AndSize(v, NULL); break;
                }
            }
            if (py.ErrOccurred() != NULL) {
                char text[PR_MSG];
                exception_text(text, sizeof text);
                logError(inst, "%s: a value of the unit has the wrong type: %s", f, text);
                s = fmi2Error;
            }
        }
    }
    if (type == PR_STRING && vals != NULL) {   /* the UTF-8 buffers live as long as the list */
        if (inst->strings) py.DecRef(inst->strings);
        inst->strings = vals;
    } else if (vals != NULL) {
        py.DecRef(vals);
    }
    py.GILRelease(gil);
    return s;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    CHECK_INSTANCE(GetReal);
    return get_values(inst, "fmi2GetReal", "get_real", vr, nvr, value, PR_REAL);
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    CHECK_INSTANCE(GetInteger);
    return get_values(inst, "fmi2GetInteger", "get_integer", vr, nvr, value, PR_INTEGER);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    CHECK_INSTANCE(GetBoolean);
    return get_values(inst, "fmi2GetBoolean", "get_boolean", vr, nvr, value, PR_BOOLEAN);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    CHECK_INSTANCE(GetString);
    return get_values(inst, "fmi2GetString", "get_string", vr, nvr, (void *)value, PR_STRING);
}

static fmi2Status set_values(prInstance *inst, const char *f, const char *method, const fmi2ValueReference vr[],
                             size_t nvr, const void *in, prType type) {
    int gil;
    PyObj *vals;
    fmi2Status s;
    size_t i;
    if (nvr == 0) return fmi2OK;
    if (vr == NULL || in == NULL) {
        logError(inst, "%s: arguments vr and value must not be NULL.", f);
        return fmi2Error;
    }
    gil = py.GILEnsure();
    vals = py.ListNew((pr_ssize)nvr);
    for (i = 0; i < nvr; i++) {
        PyObj *v = NULL;
        switch (type) {
        case PR_REAL: v = py.FloatFromDouble(((const fmi2Real *)in)[i]); break;
        case PR_INTEGER: v = py.LongFromLong((long)((const fmi2Integer *)in)[i]); break;
        case PR_BOOLEAN: v = py.BoolFromLong((long)((const fmi2Boolean *)in)[i]); break;
        case PR_STRING: {
            const char *str = ((const fmi2String *)in)[i];
            v = py.UnicodeFromString(str ? str : "");
            break;
        }
        }
        py.ListSetItem(vals, (pr_ssize)i, v);
    }
    s = invoke(inst, method, args2(vr_list(vr, nvr), vals), NULL);
    py.GILRelease(gil);
    return s;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    CHECK_INSTANCE(SetReal);
    return set_values(inst, "fmi2SetReal", "set_real", vr, nvr, value, PR_REAL);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    CHECK_INSTANCE(SetInteger);
    return set_values(inst, "fmi2SetInteger", "set_integer", vr, nvr, value, PR_INTEGER);
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    CHECK_INSTANCE(SetBoolean);
    return set_values(inst, "fmi2SetBoolean", "set_boolean", vr, nvr, value, PR_BOOLEAN);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    CHECK_INSTANCE(SetString);
    return set_values(inst, "fmi2SetString", "set_string", vr, nvr, value, PR_STRING);
}

/* --------------------------------------------------------------- FMU state */
/* an FMU state is a reference to the unit's Python state object */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    CHECK_INSTANCE(GetFMUstate);
    CHECK_NOT_NULL(GetFMUstate, FMUstate);
    {
        const int gil = py.GILEnsure();
        PyObj *state = NULL;
        const fmi2Status s = invoke(inst, "_get_fmu_state", NULL, &state);
        if (s <= fmi2Warning && state != NULL) {
            if (*FMUstate != NULL) py.DecRef((PyObj *)*FMUstate);   /* a given state is overwritten */
            *FMUstate = (fmi2FMUstate)state;
        } else if (state != NULL) {
            py.DecRef(state);
        }
        py.GILRelease(gil);
        return s;
    }
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    CHECK_INSTANCE(SetFMUstate);
    CHECK_NOT_NULL(SetFMUstate, FMUstate);
    {
        const int gil = py.GILEnsure();
        fmi2Status s;
        py.IncRef((PyObj *)FMUstate);
        s = invoke(inst, "_set_fmu_state", args2((PyObj *)FMUstate, NULL), NULL);
        py.GILRelease(gil);
        return s;
    }
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    CHECK_INSTANCE(FreeFMUstate);
    if (FMUstate == NULL || *FMUstate == NULL) return fmi2OK;
    {
        const int gil = py.GILEnsure();
        py.DecRef((PyObj *)*FMUstate);
        py.GILRelease(gil);
    }
    *FMUstate = NULL;
    return fmi2OK;
}

/* the serialised state: bytes from the unit's _fmu_state_to_bytes (new reference), or NULL */
static PyObj *state_bytes(prInstance *inst, const char *f, fmi2FMUstate FMUstate) {
    PyObj *b = NULL;
    py.IncRef((PyObj *)FMUstate);
    if (invoke(inst, "_fmu_state_to_bytes", args2((PyObj *)FMUstate, NULL), &b) > fmi2Warning || b == NULL) {
        if (b) py.DecRef(b);
        logError(inst, "%s: the state could not be serialised.", f);
        return NULL;
    }
    return b;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    CHECK_INSTANCE(SerializedFMUstateSize);
    CHECK_NOT_NULL(SerializedFMUstateSize, FMUstate);
    CHECK_NOT_NULL(SerializedFMUstateSize, size);
    {
        const int gil = py.GILEnsure();
        PyObj *b = state_bytes(inst, "fmi2SerializedFMUstateSize", FMUstate);
        char *data;
        pr_ssize n = 0;
        if (b != NULL) {
            py.BytesAsStringAndSize(b, &data, &n);
            py.DecRef(b);
        }
        py.GILRelease(gil);
        *size = (size_t)n;
        return b != NULL ? fmi2OK : fmi2Error;
    }
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    CHECK_INSTANCE(SerializeFMUstate);
    CHECK_NOT_NULL(SerializeFMUstate, FMUstate);
    CHECK_NOT_NULL(SerializeFMUstate, serializedState);
    {
        const int gil = py.GILEnsure();
        PyObj *b = state_bytes(inst, "fmi2SerializeFMUstate", FMUstate);
        char *data = NULL;
        pr_ssize n = 0;
        fmi2Status s = fmi2Error;
        if (b != NULL && py.BytesAsStringAndSize(b, &data, &n) == 0) {
            if ((size_t)n != size) {
                logError(inst, "fmi2SerializeFMUstate: size must be %lu (fmi2SerializedFMUstateSize); got %lu.",
                         (unsigned long)n, (unsigned long)size);
            } else {
                memcpy(serializedState, data, size);
                s = fmi2OK;
            }
        }
        if (b) py.DecRef(b);
        py.GILRelease(gil);
        return s;
    }
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    CHECK_INSTANCE(DeSerializeFMUstate);
    CHECK_NOT_NULL(DeSerializeFMUstate, serializedState);
    CHECK_NOT_NULL(DeSerializeFMUstate, FMUstate);
    {
        const int gil = py.GILEnsure();
        PyObj *state = NULL;
        const fmi2Status s = invoke(inst, "_fmu_state_from_bytes",
                                    args2(py.BytesFromStringAndSize(serializedState, (pr_ssize)size), NULL), &state);
        if (s <= fmi2Warning && state != NULL) {
            if (*FMUstate != NULL) py.DecRef((PyObj *)*FMUstate);
            *FMUstate = (fmi2FMUstate)state;
        } else if (state != NULL) {
            py.DecRef(state);
        }
        py.GILRelease(gil);
        return s;
    }
}

/* ----------------------------------------------------------- co-simulation */
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    CHECK_INSTANCE(DoStep);
    (void)noSetFMUStatePriorToCurrentPoint;
    {
        const int gil = py.GILEnsure();
        const fmi2Status s = invoke(inst, "do_step", args2(py.FloatFromDouble(currentCommunicationPoint),
                                                           py.FloatFromDouble(communicationStepSize)), NULL);
        py.GILRelease(gil);
        return s;
    }
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    CHECK_INSTANCE(SetRealInputDerivatives);
    (void)vr; (void)nvr; (void)order; (void)value;
    logError(inst, "fmi2SetRealInputDerivatives: the unit holds its inputs over a step (canInterpolateInputs = "
             "false).");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    CHECK_INSTANCE(GetRealOutputDerivatives);
    (void)vr; (void)nvr; (void)order; (void)value;
    logError(inst, "fmi2GetRealOutputDerivatives: not provided (maxOutputDerivativeOrder = 0).");
    return fmi2Error;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    CHECK_INSTANCE(CancelStep);
    logError(inst, "fmi2CancelStep: steps complete synchronously; there is nothing to cancel.");
    return fmi2Error;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    CHECK_INSTANCE(GetDirectionalDerivative);
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    logError(inst, "fmi2GetDirectionalDerivative: not provided (providesDirectionalDerivative = false).");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    CHECK_INSTANCE(GetStatus);
    CHECK_NOT_NULL(GetStatus, value);
    if (s != fmi2DoStepStatus) {
        logError(inst, "fmi2GetStatus: only fmi2DoStepStatus is a fmi2Status kind.");
        return fmi2Error;
    }
    *value = fmi2OK;   /* steps complete synchronously */
    return fmi2OK;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    CHECK_INSTANCE(GetRealStatus);
    CHECK_NOT_NULL(GetRealStatus, value);
    if (s != fmi2LastSuccessfulTime) {
        logError(inst, "fmi2GetRealStatus: only fmi2LastSuccessfulTime is a Real status kind.");
        return fmi2Error;
    }
    {
        const int gil = py.GILEnsure();
        PyObj *t = NULL;
        const fmi2Status st = invoke(inst, "last_successful_time", NULL, &t);
        if (t != NULL) {
            *value = py.FloatAsDouble(t);
            py.DecRef(t);
        }
        py.ErrClear();
        py.GILRelease(gil);
        return st;
    }
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    CHECK_INSTANCE(GetIntegerStatus);
    (void)s; (void)value;
    logError(inst, "fmi2GetIntegerStatus: no Integer status kind is defined by FMI 2.0.");
    return fmi2Error;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    CHECK_INSTANCE(GetBooleanStatus);
    CHECK_NOT_NULL(GetBooleanStatus, value);
    if (s != fmi2Terminated) {
        logError(inst, "fmi2GetBooleanStatus: only fmi2Terminated is a Boolean status kind.");
        return fmi2Error;
    }
    *value = fmi2False;   /* the unit never asks to end the simulation */
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    CHECK_INSTANCE(GetStringStatus);
    (void)s; (void)value;
    logError(inst, "fmi2GetStringStatus: no asynchronous step, so no pending status text.");
    return fmi2Error;
}

/* -------------------------------------------- model exchange: not provided */
#define NO_MODEL_EXCHANGE(F)                                                               \
    logError((prInstance *)c, "fmi2" #F ": this FMU supports co-simulation only.");      \
    return fmi2Error

fmi2Status fmi2EnterEventMode(fmi2Component c) { NO_MODEL_EXCHANGE(EnterEventMode); }
fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo) {
    (void)eventInfo;
    NO_MODEL_EXCHANGE(NewDiscreteStates);
}
fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { NO_MODEL_EXCHANGE(EnterContinuousTimeMode); }
fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    NO_MODEL_EXCHANGE(CompletedIntegratorStep);
}
fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    (void)time;
    NO_MODEL_EXCHANGE(SetTime);
}
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    (void)x; (void)nx;
    NO_MODEL_EXCHANGE(SetContinuousStates);
}
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    (void)derivatives; (void)nx;
    NO_MODEL_EXCHANGE(GetDerivatives);
}
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators; (void)ni;
    NO_MODEL_EXCHANGE(GetEventIndicators);
}
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    (void)x; (void)nx;
    NO_MODEL_EXCHANGE(GetContinuousStates);
}
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    (void)x_nominal; (void)nx;
    NO_MODEL_EXCHANGE(GetNominalsOfContinuousStates);
}
