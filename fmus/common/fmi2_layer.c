/* morphsurf's FMI 2.0 co-simulation binary: every fmi2* entry point of the three FMUs.
 *
 * It embeds (or joins) the Python interpreter, creates one BlockRuntime per instance
 * (fmus/common/runtime.py) and keeps a pointer to that runtime's float64 value buffer
 * (index = value reference), so fmi2Get/SetReal and fmi2Get/SetInteger are plain C array
 * copies with no Python object per scalar and no Python call at all. Python runs only for
 * instantiation, initialisation, doStep, reset and the FMU state.
 *
 * No Python exception ever leaves a Python call made here: each result is checked, the
 * exception is fetched, formatted into the log and cleared, and every reference taken is
 * released exactly once. The interpreter is never finalised: it is initialised once per
 * process (only if the host has none) and lives until the process exits, so nothing runs in
 * a library destructor and no Python object is touched after exit starts.
 *
 * Built by fmus/build.py with the machine's C compiler against the running Python's
 * libpython (see docs/fmi.md).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <dlfcn.h>
#include <math.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* ---- FMI 2.0 types (the ABI of fmi2TypesPlatform.h / fmi2FunctionTypes.h) ------------ */
typedef void *fmi2Component;
typedef void *fmi2ComponentEnvironment;
typedef void *fmi2FMUstate;
typedef unsigned int fmi2ValueReference;
typedef double fmi2Real;
typedef int fmi2Integer;
typedef int fmi2Boolean;
typedef char fmi2Char;
typedef const fmi2Char *fmi2String;
typedef char fmi2Byte;

typedef enum { fmi2OK, fmi2Warning, fmi2Discard, fmi2Error, fmi2Fatal, fmi2Pending } fmi2Status;
typedef enum { fmi2ModelExchange, fmi2CoSimulation } fmi2Type;
typedef enum { fmi2DoStepStatus, fmi2PendingStatus, fmi2LastSuccessfulTime, fmi2Terminated } fmi2StatusKind;

typedef void (*fmi2CallbackLogger)(fmi2ComponentEnvironment, fmi2String, fmi2Status, fmi2String,
                                   fmi2String, ...);
typedef void *(*fmi2CallbackAllocateMemory)(size_t, size_t);
typedef void (*fmi2CallbackFreeMemory)(void *);
typedef void (*fmi2StepFinished)(fmi2ComponentEnvironment, fmi2Status);

typedef struct {
    fmi2CallbackLogger logger;
    fmi2CallbackAllocateMemory allocateMemory;
    fmi2CallbackFreeMemory freeMemory;
    fmi2StepFinished stepFinished;
    fmi2ComponentEnvironment componentEnvironment;
} fmi2CallbackFunctions;

#define EXPORT __attribute__((visibility("default")))

/* ---- instance ------------------------------------------------------------------------ */
enum { ST_INSTANTIATED = 1, ST_INIT, ST_STEP, ST_TERMINATED, ST_ERROR };
static const char *STATE_NAME[] = {"?", "instantiated", "initialization mode", "step mode",
                                   "terminated", "error"};
/* variable kinds, as written by BlockRuntime.meta: causality + 4 * integer */
enum { C_PARAMETER = 0, C_INPUT = 1, C_OUTPUT = 2 };

typedef struct {
    char *name;
    fmi2CallbackFunctions cb;
    int logging_on;
    int state;
    double t;          /* time at which the next step must start */
    double t0;         /* start time (fmi2SetupExperiment) */
    int dirty;         /* initialization mode: a value was set since the outputs were computed */
    PyObject *rt;      /* the BlockRuntime */
    PyObject *array;   /* rt.buf, a C-contiguous float64 ndarray that is never reallocated */
    Py_buffer view;    /* export of array (pins its memory) */
    double *buf;
    size_t n;
    unsigned char *meta;   /* n bytes: causality | 4 * is_integer */
    double *limit;         /* n values: largest accepted |value| */
    char *err_state_reason;
} Inst;

typedef struct {
    uint32_t magic;
    uint32_t n;
    int32_t state;
    int32_t dirty;
    double t, t0;
    size_t blob_size;
    char *blob;
} State;

#define STATE_MAGIC 0x4d534653u /* "MSFS" */

static void *alloc_mem(const fmi2CallbackFunctions *cb, size_t n, size_t size)
{
    if (cb && cb->allocateMemory) return cb->allocateMemory(n, size);
    return calloc(n, size);
}

static void free_mem(const fmi2CallbackFunctions *cb, void *p)
{
    if (!p) return;
    if (cb && cb->freeMemory) cb->freeMemory(p);
    else free(p);
}

/* Shortest text that reads back as the same double (like Python's repr), for messages. */
static const char *num(double x)
{
    static __thread char bufs[8][40];
    static __thread int ix;
    char *b = bufs[ix++ & 7];
    for (int prec = 1; prec <= 17; prec++) {
        snprintf(b, 40, "%.*g", prec, x);
        if (!isfinite(x) || strtod(b, NULL) == x) break;
    }
    return b;
}

/* Log through the host's logger; '%' is doubled because the message is a format string. */
static void vlog_msg(const fmi2CallbackFunctions *cb, const char *name, int logging_on,
                     fmi2Status status, const char *fmt, va_list ap)
{
    if (!cb || !cb->logger) return;
    if (status < fmi2Warning && !logging_on) return;
    char raw[4096];
    vsnprintf(raw, sizeof raw, fmt, ap);
    char esc[8200];
    size_t j = 0;
    for (size_t i = 0; raw[i] && j < sizeof esc - 2; i++) {
        if (raw[i] == '%') esc[j++] = '%';
        esc[j++] = raw[i];
    }
    esc[j] = 0;
    const char *cat = status >= fmi2Error ? "logStatusError"
                      : status == fmi2Warning ? "logStatusWarning" : "logAll";
    cb->logger(cb->componentEnvironment, name ? name : "", status, cat, esc);
}

static void log_msg(Inst *c, fmi2Status status, const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    vlog_msg(&c->cb, c->name, c->logging_on, status, fmt, ap);
    va_end(ap);
}

/* A refused call: fmi2Error, a message, nothing changed. */
static fmi2Status refuse(Inst *c, const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    vlog_msg(&c->cb, c->name, c->logging_on, fmi2Error, fmt, ap);
    va_end(ap);
    return fmi2Error;
}

/* ---- Python ---------------------------------------------------------------------------- */
static pthread_mutex_t py_lock = PTHREAD_MUTEX_INITIALIZER;

/* The pending Python exception as a string (traceback included), cleared; malloc'ed. */
static char *fetch_exception(void)
{
    PyObject *type = NULL, *value = NULL, *tb = NULL;
    PyErr_Fetch(&type, &value, &tb);
    if (!type) return strdup("unknown Python error");
    PyErr_NormalizeException(&type, &value, &tb);
    char *out = NULL;
    PyObject *mod = PyImport_ImportModule("traceback");
    if (mod) {
        PyObject *lines = PyObject_CallMethod(mod, "format_exception", "OOO", type,
                                              value ? value : Py_None, tb ? tb : Py_None);
        if (lines) {
            PyObject *sep = PyUnicode_FromString("");
            if (sep) {
                PyObject *joined = PyUnicode_Join(sep, lines);
                if (joined) {
                    const char *s = PyUnicode_AsUTF8(joined);
                    if (s) out = strdup(s);
                    Py_DECREF(joined);
                }
                Py_DECREF(sep);
            }
            Py_DECREF(lines);
        }
        Py_DECREF(mod);
    }
    PyErr_Clear(); /* anything raised while formatting */
    if (!out) out = strdup("Python error (could not be formatted)");
    Py_XDECREF(type);
    Py_XDECREF(value);
    Py_XDECREF(tb);
    return out;
}

/* Read "key=value" from resources/morphsurf_python.txt into out (empty if absent). */
static void read_setting(const char *resources, const char *key, char *out, size_t size)
{
    out[0] = 0;
    char path[4096];
    snprintf(path, sizeof path, "%s/morphsurf_python.txt", resources);
    FILE *f = fopen(path, "r");
    if (!f) return;
    char line[4096];
    size_t klen = strlen(key);
    while (fgets(line, sizeof line, f)) {
        if (strncmp(line, key, klen) == 0 && line[klen] == '=') {
            char *v = line + klen + 1;
            v[strcspn(v, "\r\n")] = 0;
            snprintf(out, size, "%s", v);
            break;
        }
    }
    fclose(f);
}

/* Make sure an interpreter runs. In a Python host it already does; in any other host this
 * initialises one (once per process) with the Python installation the FMU was built with. */
static int ensure_python(const char *resources, char *err, size_t errsize)
{
    int rc = 0;
    pthread_mutex_lock(&py_lock);
    if (!Py_IsInitialized()) {
        char exe[4096], lib[4096];
        const char *env = getenv("MORPHSURF_FMU_PYTHON");
        if (env && *env) snprintf(exe, sizeof exe, "%s", env);
        else read_setting(resources, "executable", exe, sizeof exe);
        read_setting(resources, "libpython", lib, sizeof lib);
        /* Extension modules (numpy) resolve Py* symbols in the global scope: a host that
         * loaded this library with RTLD_LOCAL has not put libpython there. RTLD_NODELETE
         * keeps the interpreter mapped for the life of the process. */
        if (lib[0] && !dlopen(lib, RTLD_NOW | RTLD_GLOBAL | RTLD_NODELETE)) {
            snprintf(err, errsize, "cannot load %s: %s", lib, dlerror());
            rc = -1;
            goto out;
        }
        PyConfig config;
        PyConfig_InitPythonConfig(&config);
        config.install_signal_handlers = 0;
        config.parse_argv = 0;
        config.user_site_directory = 0;
        PyStatus st = PyStatus_Ok();
        if (exe[0]) st = PyConfig_SetBytesString(&config, &config.program_name, exe);
        if (!PyStatus_Exception(st)) st = Py_InitializeFromConfig(&config);
        PyConfig_Clear(&config);
        if (PyStatus_Exception(st)) {
            snprintf(err, errsize, "cannot initialise Python (%s): %s", exe,
                     st.err_msg ? st.err_msg : "unknown error");
            rc = -1;
            goto out;
        }
        PyEval_SaveThread(); /* every FMI call takes the GIL with PyGILState_Ensure */
    }
out:
    pthread_mutex_unlock(&py_lock);
    return rc;
}

/* Call rt.<method>(args...): returns the result (new reference) or NULL with *msg set
 * (the formatted exception). The GIL must be held. */
static PyObject *call_rt(Inst *c, const char *method, const char *fmt, char **msg, ...)
{
    PyObject *fn = PyObject_GetAttrString(c->rt, method);
    if (!fn) {
        *msg = fetch_exception();
        return NULL;
    }
    PyObject *args;
    va_list ap;
    va_start(ap, msg);
    args = fmt ? Py_VaBuildValue(fmt, ap) : PyTuple_New(0);
    va_end(ap);
    if (args && !PyTuple_Check(args)) {
        PyObject *t = PyTuple_Pack(1, args);
        Py_DECREF(args);
        args = t;
    }
    PyObject *res = NULL;
    if (args) {
        res = PyObject_Call(fn, args, NULL);
        Py_DECREF(args);
    }
    Py_DECREF(fn);
    if (!res) *msg = fetch_exception();
    return res;
}

/* A runtime method that returns None (success) or a str (refused, nothing changed).
 * Returns 0 ok, 1 refused (*msg set), -1 exception (*msg set). GIL held. */
static int call_checked(Inst *c, const char *method, char **msg, const char *fmt, ...)
{
    PyObject *fn = PyObject_GetAttrString(c->rt, method);
    if (!fn) {
        *msg = fetch_exception();
        return -1;
    }
    va_list ap;
    va_start(ap, fmt);
    PyObject *args = fmt ? Py_VaBuildValue(fmt, ap) : PyTuple_New(0);
    va_end(ap);
    if (args && !PyTuple_Check(args)) {
        PyObject *t = PyTuple_Pack(1, args);
        Py_DECREF(args);
        args = t;
    }
    PyObject *res = NULL;
    if (args) {
        res = PyObject_Call(fn, args, NULL);
        Py_DECREF(args);
    }
    Py_DECREF(fn);
    if (!res) {
        *msg = fetch_exception();
        return -1;
    }
    int rc = 0;
    if (PyUnicode_Check(res)) {
        const char *s = PyUnicode_AsUTF8(res);
        *msg = strdup(s ? s : "refused");
        PyErr_Clear();
        rc = 1;
    }
    Py_DECREF(res);
    return rc;
}

/* Enter the error state after a failure inside the model (its state may be half updated). */
static fmi2Status fail(Inst *c, const char *what, const char *msg)
{
    c->state = ST_ERROR;
    log_msg(c, fmi2Error, "%s failed: %s (the instance is now in error state: fmi2SetFMUstate, "
            "fmi2Reset or fmi2FreeInstance)", what, msg);
    return fmi2Error;
}

/* ---- helpers ----------------------------------------------------------------------------- */
static Inst *as_inst(fmi2Component c) { return (Inst *)c; }

static int var_kind(Inst *c, size_t k) { return c->meta[k] & 3; }
static int var_is_int(Inst *c, size_t k) { return (c->meta[k] >> 2) & 1; }

/* The variable's name for messages (from the runtime; "vr N" if unavailable). GIL not held. */
static void var_name(Inst *c, size_t k, char *out, size_t size)
{
    snprintf(out, size, "value reference %zu", k);
    PyGILState_STATE g = PyGILState_Ensure();
    PyObject *r = PyObject_CallMethod(c->rt, "name", "n", (Py_ssize_t)k);
    if (r) {
        const char *s = PyUnicode_Check(r) ? PyUnicode_AsUTF8(r) : NULL;
        if (s) snprintf(out, size, "%s", s);
        Py_DECREF(r);
    }
    PyErr_Clear();
    PyGILState_Release(g);
}

static const char *kind_word(int kind)
{
    return kind == C_PARAMETER ? "parameter" : kind == C_INPUT ? "input" : "output";
}

/* Common checks of a get/set: arrays present, references known and of the right type. */
static fmi2Status check_refs(Inst *c, const char *fn, const fmi2ValueReference vr[], size_t nvr,
                             const void *values, int want_int)
{
    if (nvr == 0) return fmi2OK;
    if (!vr || !values) return refuse(c, "%s: NULL value reference or value array for %zu values", fn, nvr);
    for (size_t i = 0; i < nvr; i++) {
        if ((size_t)vr[i] >= c->n)
            return refuse(c, "%s: unknown value reference %u (this FMU has %zu)", fn, vr[i], c->n);
        if (var_is_int(c, vr[i]) != want_int) {
            char nm[512];
            var_name(c, vr[i], nm, sizeof nm);
            return refuse(c, "%s: %s (value reference %u) is %s, not %s", fn, nm, vr[i],
                          want_int ? "a Real" : "an Integer", want_int ? "an Integer" : "a Real");
        }
    }
    return fmi2OK;
}

/* Whether variable k may be set in the current state; a message otherwise. */
static fmi2Status check_settable(Inst *c, const char *fn, size_t k, double v)
{
    char nm[512];
    int kind = var_kind(c, k);
    const char *why = NULL;
    if (kind == C_OUTPUT) why = "it is an output";
    else if (c->state == ST_TERMINATED || c->state == ST_ERROR) why = "the instance is terminated or in error state";
    else if (kind == C_PARAMETER && c->state == ST_STEP)
        why = "it is a fixed parameter and can only be set before fmi2ExitInitializationMode";
    if (why) {
        var_name(c, k, nm, sizeof nm);
        return refuse(c, "%s: cannot set %s %s = %s: %s (value kept: %s)", fn, kind_word(kind), nm,
                      num(v), why, num(c->buf[k]));
    }
    if (!isfinite(v) || fabs(v) > c->limit[k]) {
        var_name(c, k, nm, sizeof nm);
        if (!isfinite(v))
            return refuse(c, "%s: %s %s = %s is not finite: refused (value kept: %s)", fn,
                          kind_word(kind), nm, num(v), num(c->buf[k]));
        return refuse(c, "%s: %s %s = %s is outside the accepted range [-%g, %g]: refused "
                      "(value kept: %s)", fn, kind_word(kind), nm, num(v), c->limit[k], c->limit[k], num(c->buf[k]));
    }
    return fmi2OK;
}

/* In initialization mode outputs are computed from the current parameters and inputs. */
static fmi2Status refresh_initial_outputs(Inst *c, const char *fn)
{
    if (c->state != ST_INIT || !c->dirty) return fmi2OK;
    char *msg = NULL;
    PyGILState_STATE g = PyGILState_Ensure();
    int rc = call_checked(c, "preview", &msg, "(d)", c->t0);
    PyGILState_Release(g);
    if (rc == 0) {
        c->dirty = 0;
        return fmi2OK;
    }
    fmi2Status s = refuse(c, "%s: the initial outputs cannot be computed: %s", fn, msg ? msg : "");
    free(msg);
    return s;
}

/* ---- FMI 2.0: common functions ----------------------------------------------------------- */
EXPORT const char *fmi2GetTypesPlatform(void) { return "default"; }
EXPORT const char *fmi2GetVersion(void) { return "2.0"; }

EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component comp, fmi2Boolean loggingOn, size_t nCategories,
                                      const fmi2String categories[])
{
    (void)nCategories; (void)categories;
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    c->logging_on = loggingOn != 0;
    return fmi2OK;
}

static void destroy(Inst *c)
{
    if (!c) return;
    if (c->rt || c->array) {
        PyGILState_STATE g = PyGILState_Ensure();
        if (c->buf) PyBuffer_Release(&c->view);
        Py_XDECREF(c->array);
        Py_XDECREF(c->rt);
        PyGILState_Release(g);
    }
    free(c->meta);
    free(c->limit);
    free(c->err_state_reason);
    free(c->name);
    fmi2CallbackFunctions cb = c->cb;
    free_mem(&cb, c);
}

EXPORT fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                                     fmi2String fmuResourceLocation,
                                     const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                                     fmi2Boolean loggingOn)
{
    (void)visible;
    const char *name = instanceName ? instanceName : "";
    if (!functions) return NULL;
    if (fmuType != fmi2CoSimulation) {
        fmi2CallbackFunctions cb = *functions;
        if (cb.logger)
            cb.logger(cb.componentEnvironment, name, fmi2Error, "logStatusError",
                      "fmi2Instantiate: this FMU supports co-simulation only");
        return NULL;
    }
    Inst *c = (Inst *)alloc_mem(functions, 1, sizeof(Inst));
    if (!c) return NULL;
    memset(c, 0, sizeof *c);
    c->cb = *functions;
    c->logging_on = loggingOn != 0;
    c->name = strdup(name);
    c->state = ST_INSTANTIATED;

    /* resources location: a file URI (file:///path or file:/path) or a plain path */
    char res[4096];
    const char *loc = fmuResourceLocation ? fmuResourceLocation : "";
    if (strncmp(loc, "file://", 7) == 0) loc += 7;
    else if (strncmp(loc, "file:", 5) == 0) loc += 5;
    if (strncmp(loc, "localhost/", 10) == 0) loc += 9;
    /* percent-decoding of the URI */
    size_t j = 0;
    for (size_t i = 0; loc[i] && j < sizeof res - 1; i++) {
        if (loc[i] == '%' && loc[i + 1] && loc[i + 2]) {
            char hex[3] = {loc[i + 1], loc[i + 2], 0};
            res[j++] = (char)strtol(hex, NULL, 16);
            i += 2;
        } else {
            res[j++] = loc[i];
        }
    }
    res[j] = 0;
    while (j > 1 && res[j - 1] == '/') res[--j] = 0;
    if (!res[0]) {
        refuse(c, "fmi2Instantiate: no resource location given");
        destroy(c);
        return NULL;
    }

    char err[4600];
    if (ensure_python(res, err, sizeof err) != 0) {
        refuse(c, "fmi2Instantiate: %s", err);
        destroy(c);
        return NULL;
    }

    char module[512], guid[256];
    read_setting(res, "module", module, sizeof module);
    read_setting(res, "guid", guid, sizeof guid);
    if (!module[0]) {
        refuse(c, "fmi2Instantiate: %s/morphsurf_python.txt names no module", res);
        destroy(c);
        return NULL;
    }
    if (guid[0] && fmuGUID && strcmp(guid, fmuGUID) != 0) {
        refuse(c, "fmi2Instantiate: GUID %s does not match this FMU's %s", fmuGUID, guid);
        destroy(c);
        return NULL;
    }

    char *msg = NULL;
    int ok = 0;
    PyGILState_STATE g = PyGILState_Ensure();
    do {
        /* the resources directory on sys.path (once), then module.instantiate(guid) */
        PyObject *sys_path = PySys_GetObject("path"); /* borrowed */
        PyObject *dir = PyUnicode_FromString(res);
        if (!sys_path || !dir) { Py_XDECREF(dir); msg = fetch_exception(); break; }
        int has = PySequence_Contains(sys_path, dir);
        if (has == 0 && PyList_Insert(sys_path, 0, dir) != 0) has = -1;
        Py_DECREF(dir);
        if (has < 0) { msg = fetch_exception(); break; }
        PyObject *mod = PyImport_ImportModule(module);
        if (!mod) { msg = fetch_exception(); break; }
        c->rt = PyObject_CallMethod(mod, "instantiate", "ss", fmuGUID ? fmuGUID : "", name);
        Py_DECREF(mod);
        if (!c->rt) { msg = fetch_exception(); break; }
        if (PyUnicode_Check(c->rt)) { /* refused (wrong GUID) */
            const char *s = PyUnicode_AsUTF8(c->rt);
            msg = strdup(s ? s : "refused");
            PyErr_Clear();
            break;
        }
        c->array = PyObject_GetAttrString(c->rt, "buf");
        if (!c->array) { msg = fetch_exception(); break; }
        if (PyObject_GetBuffer(c->array, &c->view, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) != 0) {
            msg = fetch_exception();
            break;
        }
        if (c->view.itemsize != sizeof(double) || !c->view.format || strcmp(c->view.format, "d") != 0) {
            PyBuffer_Release(&c->view);
            msg = strdup("runtime buffer is not float64");
            break;
        }
        c->buf = (double *)c->view.buf;
        c->n = (size_t)(c->view.len / (Py_ssize_t)sizeof(double));
        PyObject *meta = PyObject_GetAttrString(c->rt, "meta");
        PyObject *limit = meta ? PyObject_GetAttrString(c->rt, "limit") : NULL;
        if (!meta || !limit || !PyBytes_Check(meta) || !PyBytes_Check(limit)
            || (size_t)PyBytes_Size(meta) != c->n || (size_t)PyBytes_Size(limit) != c->n * sizeof(double)) {
            Py_XDECREF(meta);
            Py_XDECREF(limit);
            msg = PyErr_Occurred() ? fetch_exception() : strdup("runtime meta/limit do not match the buffer");
            break;
        }
        c->meta = (unsigned char *)malloc(c->n ? c->n : 1);
        c->limit = (double *)malloc((c->n ? c->n : 1) * sizeof(double));
        if (c->meta && c->limit) {
            memcpy(c->meta, PyBytes_AsString(meta), c->n);
            memcpy(c->limit, PyBytes_AsString(limit), c->n * sizeof(double));
            ok = 1;
        } else {
            msg = strdup("out of memory");
        }
        Py_DECREF(meta);
        Py_DECREF(limit);
    } while (0);
    PyGILState_Release(g);
    if (!ok) {
        refuse(c, "fmi2Instantiate: %s", msg ? msg : "failed");
        free(msg);
        destroy(c);
        return NULL;
    }
    return c;
}

EXPORT void fmi2FreeInstance(fmi2Component comp)
{
    destroy(as_inst(comp));
}

EXPORT fmi2Status fmi2SetupExperiment(fmi2Component comp, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                                      fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    (void)toleranceDefined; (void)tolerance;
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    if (c->state != ST_INSTANTIATED)
        return refuse(c, "fmi2SetupExperiment: not allowed in %s (only after fmi2Instantiate or fmi2Reset)",
                      STATE_NAME[c->state]);
    if (!isfinite(startTime))
        return refuse(c, "fmi2SetupExperiment: startTime = %s is not finite", num(startTime));
    if (stopTimeDefined && !(stopTime >= startTime) )
        return refuse(c, "fmi2SetupExperiment: stopTime = %s is before startTime = %s", num(stopTime), num(startTime));
    c->t0 = startTime;
    c->t = startTime;
    return fmi2OK;
}

EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component comp)
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    if (c->state != ST_INSTANTIATED)
        return refuse(c, "fmi2EnterInitializationMode: not allowed in %s", STATE_NAME[c->state]);
    c->state = ST_INIT;
    c->dirty = 1;
    return fmi2OK;
}

EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component comp)
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    if (c->state != ST_INIT)
        return refuse(c, "fmi2ExitInitializationMode: not allowed in %s (call fmi2EnterInitializationMode first)",
                      STATE_NAME[c->state]);
    char *msg = NULL;
    PyGILState_STATE g = PyGILState_Ensure();
    int rc = call_checked(c, "initialize", &msg, "(d)", c->t0);
    PyGILState_Release(g);
    if (rc != 0) {
        /* initialize works on a copy and commits only on success: nothing changed */
        fmi2Status s = refuse(c, "fmi2ExitInitializationMode: %s (still in initialization mode)", msg ? msg : "");
        free(msg);
        return s;
    }
    c->state = ST_STEP;
    c->dirty = 0;
    c->t = c->t0;
    return fmi2OK;
}

EXPORT fmi2Status fmi2Terminate(fmi2Component comp)
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    if (c->state != ST_STEP)
        return refuse(c, "fmi2Terminate: not allowed in %s", STATE_NAME[c->state]);
    c->state = ST_TERMINATED;
    return fmi2OK;
}

EXPORT fmi2Status fmi2Reset(fmi2Component comp)
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    char *msg = NULL;
    PyGILState_STATE g = PyGILState_Ensure();
    int rc = call_checked(c, "reset", &msg, NULL);
    PyGILState_Release(g);
    if (rc != 0) {
        fmi2Status s = fail(c, "fmi2Reset", msg ? msg : "");
        free(msg);
        return s;
    }
    c->state = ST_INSTANTIATED;
    c->t0 = c->t = 0.0;
    c->dirty = 1;
    return fmi2OK;
}

/* ---- values -------------------------------------------------------------------------------- */
static fmi2Status check_get(Inst *c, const char *fn)
{
    if (c->state == ST_INSTANTIATED)
        return refuse(c, "%s: not allowed before fmi2EnterInitializationMode", fn);
    return refresh_initial_outputs(c, fn);
}

EXPORT fmi2Status fmi2GetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    if (!vr || !value) return check_refs(c, "fmi2GetReal", vr, nvr, value, 0);
    fmi2Status s = check_get(c, "fmi2GetReal");
    if (s != fmi2OK) return s;
    /* one pass: copy while checking; any bad reference takes the slow path for its message */
    const double *b = c->buf;
    const unsigned char *meta = c->meta;
    const size_t n = c->n;
    for (size_t i = 0; i < nvr; i++) {
        size_t k = vr[i];
        if (k >= n || (meta[k] & 4)) return check_refs(c, "fmi2GetReal", vr, nvr, value, 0);
        value[i] = b[k];
    }
    return fmi2OK;
}

EXPORT fmi2Status fmi2GetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[])
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    fmi2Status s = check_refs(c, "fmi2GetInteger", vr, nvr, value, 1);
    if (s != fmi2OK || nvr == 0) return s;
    if ((s = check_get(c, "fmi2GetInteger")) != fmi2OK) return s;
    for (size_t i = 0; i < nvr; i++) value[i] = (fmi2Integer)c->buf[vr[i]];
    return fmi2OK;
}

EXPORT fmi2Status fmi2SetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[])
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    if (!vr || !value) return check_refs(c, "fmi2SetReal", vr, nvr, value, 0);
    /* all values are checked before any is stored: a refused call changes nothing. The
     * fast pass only decides; a refusal is explained by the slow checks below. */
    const unsigned allow = c->state == ST_STEP ? 1u << C_INPUT
                           : (c->state == ST_INSTANTIATED || c->state == ST_INIT)
                                 ? (1u << C_INPUT) | (1u << C_PARAMETER) : 0u;
    const unsigned char *meta = c->meta;
    const double *limit = c->limit;
    const size_t n = c->n;
    int ok = 1;
    for (size_t i = 0; i < nvr && ok; i++) {
        size_t k = vr[i];
        ok = k < n && !(meta[k] & 4) && ((allow >> (meta[k] & 3)) & 1) && fabs(value[i]) <= limit[k];
    }
    if (!ok) {
        fmi2Status s = check_refs(c, "fmi2SetReal", vr, nvr, value, 0);
        for (size_t i = 0; i < nvr && s == fmi2OK; i++) s = check_settable(c, "fmi2SetReal", vr[i], value[i]);
        return s == fmi2OK ? refuse(c, "fmi2SetReal: refused") : s;
    }
    double *b = c->buf;
    for (size_t i = 0; i < nvr; i++) b[vr[i]] = value[i];
    if (c->state == ST_INIT) c->dirty = 1;
    return fmi2OK;
}

EXPORT fmi2Status fmi2SetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[])
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    fmi2Status s = check_refs(c, "fmi2SetInteger", vr, nvr, value, 1);
    if (s != fmi2OK || nvr == 0) return s;
    for (size_t i = 0; i < nvr; i++)
        if ((s = check_settable(c, "fmi2SetInteger", vr[i], (double)value[i])) != fmi2OK) return s;
    for (size_t i = 0; i < nvr; i++) c->buf[vr[i]] = (double)value[i];
    if (c->state == ST_INIT) c->dirty = 1;
    return fmi2OK;
}

static fmi2Status no_such_type(Inst *c, const char *fn, const fmi2ValueReference vr[], size_t nvr)
{
    if (!c) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    return refuse(c, "%s: this FMU has no variable of that type (value reference %u)", fn, vr ? vr[0] : 0u);
}

EXPORT fmi2Status fmi2GetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[])
{
    (void)value;
    return no_such_type(as_inst(comp), "fmi2GetBoolean", vr, nvr);
}

EXPORT fmi2Status fmi2GetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2String value[])
{
    (void)value;
    return no_such_type(as_inst(comp), "fmi2GetString", vr, nvr);
}

EXPORT fmi2Status fmi2SetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[])
{
    (void)value;
    return no_such_type(as_inst(comp), "fmi2SetBoolean", vr, nvr);
}

EXPORT fmi2Status fmi2SetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[])
{
    (void)value;
    return no_such_type(as_inst(comp), "fmi2SetString", vr, nvr);
}

/* ---- FMU state: the C state machine, the clock and the runtime's state bytes ------------- */
EXPORT fmi2Status fmi2GetFMUstate(fmi2Component comp, fmi2FMUstate *FMUstate)
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    if (!FMUstate) return refuse(c, "fmi2GetFMUstate: NULL state pointer");
    if (c->state == ST_ERROR)
        return refuse(c, "fmi2GetFMUstate: not allowed in error state");
    char *msg = NULL;
    PyGILState_STATE g = PyGILState_Ensure();
    PyObject *bytes = call_rt(c, "get_state", NULL, &msg);
    int ok = 0;
    size_t size = 0;
    char *blob = NULL;
    if (bytes && PyBytes_Check(bytes)) {
        size = (size_t)PyBytes_Size(bytes);
        blob = (char *)malloc(size ? size : 1);
        if (blob) {
            memcpy(blob, PyBytes_AsString(bytes), size);
            ok = 1;
        }
    } else if (bytes && !msg) {
        msg = strdup("get_state did not return bytes");
    }
    Py_XDECREF(bytes);
    PyGILState_Release(g);
    if (!ok) {
        fmi2Status s = refuse(c, "fmi2GetFMUstate: %s", msg ? msg : "out of memory");
        free(msg);
        return s;
    }
    State *st = (State *)*FMUstate;
    if (st && st->magic == STATE_MAGIC) { /* overwrite a state given back by the host */
        free(st->blob);
    } else {
        st = (State *)alloc_mem(&c->cb, 1, sizeof(State));
        if (!st) {
            free(blob);
            return refuse(c, "fmi2GetFMUstate: out of memory");
        }
    }
    st->magic = STATE_MAGIC;
    st->n = (uint32_t)c->n;
    st->state = c->state;
    st->dirty = c->dirty;
    st->t = c->t;
    st->t0 = c->t0;
    st->blob = blob;
    st->blob_size = size;
    *FMUstate = st;
    return fmi2OK;
}

EXPORT fmi2Status fmi2SetFMUstate(fmi2Component comp, fmi2FMUstate FMUstate)
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    State *st = (State *)FMUstate;
    if (!st || st->magic != STATE_MAGIC || st->n != c->n)
        return refuse(c, "fmi2SetFMUstate: not a state of this FMU");
    char *msg = NULL;
    PyGILState_STATE g = PyGILState_Ensure();
    int rc = call_checked(c, "set_state", &msg, "(y#)", st->blob, (Py_ssize_t)st->blob_size);
    PyGILState_Release(g);
    if (rc != 0) {
        /* set_state validates before it changes anything */
        fmi2Status s = refuse(c, "fmi2SetFMUstate: %s", msg ? msg : "");
        free(msg);
        return s;
    }
    c->state = st->state;
    c->dirty = st->dirty;
    c->t = st->t;
    c->t0 = st->t0;
    return fmi2OK;
}

EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component comp, fmi2FMUstate *FMUstate)
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    if (!FMUstate || !*FMUstate) return fmi2OK;
    State *st = (State *)*FMUstate;
    if (st->magic != STATE_MAGIC) return refuse(c, "fmi2FreeFMUstate: not a state of this FMU");
    st->magic = 0;
    free(st->blob);
    free_mem(&c->cb, st);
    *FMUstate = NULL;
    return fmi2OK;
}

/* serialised form: magic, n, state, dirty, t, t0, blob size, blob (host byte order) */
#define SER_HEADER (4 + 4 + 4 + 4 + 8 + 8 + 8)

EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component comp, fmi2FMUstate FMUstate, size_t *size)
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    State *st = (State *)FMUstate;
    if (!st || st->magic != STATE_MAGIC || !size) return refuse(c, "fmi2SerializedFMUstateSize: not a state of this FMU");
    *size = SER_HEADER + st->blob_size;
    return fmi2OK;
}

EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component comp, fmi2FMUstate FMUstate, fmi2Byte serializedState[],
                                        size_t size)
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    State *st = (State *)FMUstate;
    if (!st || st->magic != STATE_MAGIC) return refuse(c, "fmi2SerializeFMUstate: not a state of this FMU");
    if (!serializedState || size < SER_HEADER + st->blob_size)
        return refuse(c, "fmi2SerializeFMUstate: buffer of %zu bytes, %zu needed", size, SER_HEADER + st->blob_size);
    char *p = serializedState;
    uint64_t bs = st->blob_size;
    memcpy(p, &st->magic, 4); p += 4;
    memcpy(p, &st->n, 4); p += 4;
    memcpy(p, &st->state, 4); p += 4;
    memcpy(p, &st->dirty, 4); p += 4;
    memcpy(p, &st->t, 8); p += 8;
    memcpy(p, &st->t0, 8); p += 8;
    memcpy(p, &bs, 8); p += 8;
    memcpy(p, st->blob, st->blob_size);
    return fmi2OK;
}

EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component comp, const fmi2Byte serializedState[], size_t size,
                                          fmi2FMUstate *FMUstate)
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    if (!serializedState || !FMUstate || size < SER_HEADER)
        return refuse(c, "fmi2DeSerializeFMUstate: %zu bytes is not a serialised state of this FMU", size);
    State tmp;
    const char *p = serializedState;
    uint64_t bs;
    memcpy(&tmp.magic, p, 4); p += 4;
    memcpy(&tmp.n, p, 4); p += 4;
    memcpy(&tmp.state, p, 4); p += 4;
    memcpy(&tmp.dirty, p, 4); p += 4;
    memcpy(&tmp.t, p, 8); p += 8;
    memcpy(&tmp.t0, p, 8); p += 8;
    memcpy(&bs, p, 8); p += 8;
    if (tmp.magic != STATE_MAGIC || tmp.n != c->n || bs != size - SER_HEADER
        || tmp.state < ST_INSTANTIATED || tmp.state > ST_TERMINATED)
        return refuse(c, "fmi2DeSerializeFMUstate: %zu bytes is not a serialised state of this FMU", size);
    State *st = (State *)alloc_mem(&c->cb, 1, sizeof(State));
    char *blob = (char *)malloc(bs ? bs : 1);
    if (!st || !blob) {
        free(blob);
        free_mem(&c->cb, st);
        return refuse(c, "fmi2DeSerializeFMUstate: out of memory");
    }
    memcpy(blob, p, bs);
    *st = tmp;
    st->blob = blob;
    st->blob_size = bs;
    *FMUstate = st;
    return fmi2OK;
}

EXPORT fmi2Status fmi2GetDirectionalDerivative(fmi2Component comp, const fmi2ValueReference vUnknown_ref[],
                                               size_t nUnknown, const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                               const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    return refuse(c, "fmi2GetDirectionalDerivative: not provided (providesDirectionalDerivative=false)");
}

/* ---- co-simulation ------------------------------------------------------------------------- */
EXPORT fmi2Status fmi2SetRealInputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                              const fmi2Integer order[], const fmi2Real value[])
{
    (void)vr; (void)nvr; (void)order; (void)value;
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    return refuse(c, "fmi2SetRealInputDerivatives: inputs are not interpolated (canInterpolateInputs=false)");
}

EXPORT fmi2Status fmi2GetRealOutputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                               const fmi2Integer order[], fmi2Real value[])
{
    (void)vr; (void)nvr; (void)order; (void)value;
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    return refuse(c, "fmi2GetRealOutputDerivatives: no output derivatives (maxOutputDerivativeOrder=0)");
}

EXPORT fmi2Status fmi2DoStep(fmi2Component comp, fmi2Real currentCommunicationPoint,
                             fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    (void)noSetFMUStatePriorToCurrentPoint;
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    double t = currentCommunicationPoint, h = communicationStepSize;
    if (c->state != ST_STEP)
        return refuse(c, "fmi2DoStep(t = %s, h = %s): not allowed in %s", num(t), num(h), STATE_NAME[c->state]);
    if (!isfinite(h) || !(h > 0.0))
        return refuse(c, "fmi2DoStep: step size h = %s must be finite and > 0 (t = %s; clock kept at %s)",
                      num(h), num(t), num(c->t));
    if (!isfinite(t) || fabs(t - c->t) > 1e-9 * fmax(1.0, fabs(c->t)))
        return refuse(c, "fmi2DoStep at t = %s with h = %s: expected a step starting at t = %s",
                      num(t), num(h), num(c->t));
    if (!isfinite(t + h))
        return refuse(c, "fmi2DoStep: t + h = %s is not finite", num(t + h));
    char *msg = NULL;
    PyGILState_STATE g = PyGILState_Ensure();
    int rc = call_checked(c, "step", &msg, "(dd)", t, h);
    PyGILState_Release(g);
    if (rc == 1) {
        fmi2Status s = refuse(c, "fmi2DoStep at t = %s: %s (step refused, clock kept)", num(t), msg);
        free(msg);
        return s;
    }
    if (rc < 0) {
        char what[128];
        snprintf(what, sizeof what, "fmi2DoStep at t = %s with h = %s", num(t), num(h));
        fmi2Status s = fail(c, what, msg ? msg : "");
        free(msg);
        return s;
    }
    c->t = t + h;
    return fmi2OK;
}

EXPORT fmi2Status fmi2CancelStep(fmi2Component comp)
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    return refuse(c, "fmi2CancelStep: steps are synchronous (canRunAsynchronuously=false)");
}

EXPORT fmi2Status fmi2GetStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Status *value)
{
    (void)s; (void)value;
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    return fmi2Discard; /* no asynchronous step: no pending status */
}

EXPORT fmi2Status fmi2GetRealStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Real *value)
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    if (s == fmi2LastSuccessfulTime && value) {
        *value = c->t;
        return fmi2OK;
    }
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetIntegerStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Integer *value)
{
    (void)s; (void)value;
    return as_inst(comp) ? fmi2Discard : fmi2Error;
}

EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Boolean *value)
{
    Inst *c = as_inst(comp);
    if (!c) return fmi2Error;
    if (s == fmi2Terminated && value) {
        *value = 0; /* the slave never asks to end the simulation */
        return fmi2OK;
    }
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetStringStatus(fmi2Component comp, const fmi2StatusKind s, fmi2String *value)
{
    (void)s; (void)value;
    return as_inst(comp) ? fmi2Discard : fmi2Error;
}
