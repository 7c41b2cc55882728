/* A minimal non-Python FMI 2.0 co-simulation host for the tests: loads an FMU binary with
 * dlopen(RTLD_LOCAL) as C hosts do (no libpython preloaded), or LoadLibrary on Windows (built
 * for it with zig cc -target x86_64-windows-gnu, run under Wine), runs it and prints outputs.
 *
 *   fmi_c_host BINARY RESOURCE_URI GUID H STEPS VALUE NIN VR [VR ...]
 *
 * The first NIN VRs are inputs, set to VALUE before every step (VALUE "A:B" sets input i, from
 * 0, to A + B * i: a tilted surface when the inputs are a grid's heights in order); the others
 * are outputs.
 * Prints "STATUS name value" for the checked misuses (a zero step, setting the first
 * output), then "OUT vr value" per output VR after STEPS steps of size H (17 significant
 * digits), and exits 0 when every call that should succeed did.
 */
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#ifdef _WIN32
#include <windows.h>
static void *dlopen_(const char *path) { return (void *)LoadLibraryA(path); }
static void *dlsym(void *lib, const char *name) { return (void *)GetProcAddress((HMODULE)lib, name); }
static const char *dlerror(void) { static char b[64]; snprintf(b, sizeof b, "error %lu", GetLastError()); return b; }
static void dlclose(void *lib) { FreeLibrary((HMODULE)lib); }
#else
#include <dlfcn.h>
static void *dlopen_(const char *path) { return dlopen(path, RTLD_NOW | RTLD_LOCAL); }
#endif

typedef void *comp_t;
typedef struct {
    void (*logger)(void *, const char *, int, const char *, const char *, ...);
    void *(*allocateMemory)(size_t, size_t);
    void (*freeMemory)(void *);
    void (*stepFinished)(void *, int);
    void *componentEnvironment;
} callbacks_t;

static void logger(void *env, const char *name, int status, const char *cat, const char *msg, ...)
{
    (void)env; (void)cat;
    char text[4096];
    va_list ap;
    va_start(ap, msg);
    vsnprintf(text, sizeof text, msg, ap);
    va_end(ap);
    printf("LOG %d %s: %s\n", status, name, text);
}

typedef comp_t (*inst_f)(const char *, int, const char *, const char *, const callbacks_t *, int, int);
typedef int (*setup_f)(comp_t, int, double, double, int, double);
typedef int (*mode_f)(comp_t);
typedef int (*step_f)(comp_t, double, double, int);
typedef int (*get_f)(comp_t, const unsigned *, size_t, double *);
typedef int (*set_f)(comp_t, const unsigned *, size_t, const double *);
typedef void (*free_f)(comp_t);

#define SYM(T, name) T name = (T)dlsym(lib, #name); if (!name) { printf("missing %s\n", #name); return 2; }

int main(int argc, char **argv)
{
    if (argc < 10) {
        fprintf(stderr, "usage: %s BINARY RESOURCE_URI GUID H STEPS VALUE NIN VR...\n", argv[0]);
        return 2;
    }
    void *lib = dlopen_(argv[1]);
    if (!lib) {
        printf("dlopen: %s\n", dlerror());
        return 2;
    }
    SYM(inst_f, fmi2Instantiate)
    SYM(setup_f, fmi2SetupExperiment)
    SYM(mode_f, fmi2EnterInitializationMode)
    SYM(mode_f, fmi2ExitInitializationMode)
    SYM(step_f, fmi2DoStep)
    SYM(get_f, fmi2GetReal)
    SYM(set_f, fmi2SetReal)
    SYM(mode_f, fmi2Terminate)
    SYM(free_f, fmi2FreeInstance)

    callbacks_t cb = {logger, calloc, free, NULL, NULL};
    comp_t c = fmi2Instantiate("chost", 1, argv[3], argv[2], &cb, 0, 0);
    if (!c) {
        printf("instantiate failed\n");
        fflush(stdout);
        return 1;
    }
    double h = atof(argv[4]);
    int steps = atoi(argv[5]);
    double value = atof(argv[6]);
    int nin = atoi(argv[7]);
    int n = argc - 8;
    unsigned *vr = malloc(n * sizeof *vr);
    double *val = malloc(n * sizeof *val);
    for (int i = 0; i < n; i++) vr[i] = (unsigned)atoi(argv[8 + i]);
    const char *ramp = strchr(argv[6], ':');
    for (int i = 0; i < nin; i++) val[i] = ramp ? value + atof(ramp + 1) * i : value;
    int bad = 0;
    bad |= fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) != 0;
    bad |= fmi2EnterInitializationMode(c) != 0;
    bad |= fmi2ExitInitializationMode(c) != 0;
    /* misuses: a step of size 0 and setting an output (the first VR given is one) */
    printf("STATUS step0 %d\n", fmi2DoStep(c, 0.0, 0.0, 1));
    double x = 1.0;
    printf("STATUS set_output %d\n", fmi2SetReal(c, vr + nin, 1, &x));
    for (int k = 0; k < steps; k++) {
        bad |= fmi2SetReal(c, vr, nin, val) != 0;
        bad |= fmi2DoStep(c, k * h, h, 1) != 0;
    }
    bad |= fmi2GetReal(c, vr + nin, n - nin, val + nin) != 0;
    for (int i = nin; i < n; i++) printf("OUT %u %.17g\n", vr[i], val[i]);
    bad |= fmi2Terminate(c) != 0;
    fmi2FreeInstance(c);
    dlclose(lib);
    free(vr);
    free(val);
    printf(bad ? "FAILED\n" : "DONE\n");
    return bad;
}
