/* The control laws of the controller FMU (fmus/controller/core.py) in C, for the board and the
 * host: funnel, distributed, wave and track, with the exit tilt, the look-ahead occupancy, the
 * actuator-state estimate (lag + slew + clamp) and command shaping under a slew limit.
 *
 * One source, two targets: the firmware compiles it for the AVR (float is 32-bit there, and so
 * is double), hardware/sil builds it for the host as a shared library (software in the loop),
 * with LAW_REAL = float (the board's arithmetic) or double (the model's, to separate the float
 * effect). The layout (grid, mask, nodes, objects) comes from law_gen.h (hardware/lawspec.py).
 * Every literal goes through R() and every function through the LAW_* macros, so no expression
 * is silently promoted to double on the host (the host build uses -Wdouble-promotion -Werror).
 */
#pragma once
#include <stdint.h>
#include "law_gen.h"

#ifndef LAW_REAL
#define LAW_REAL float
#endif
typedef LAW_REAL law_real;

#define R(c) ((law_real)(c))

#ifdef __cplusplus
extern "C" {
#endif

/* Law state: the parameters and the estimate of the actual node heights (full grid, as the
 * controller FMU keeps it, absent nodes included). One instance per running law. */
typedef struct {
    uint8_t law, Ir, Jr, exit_side, shape, have_last;
    law_real p[MS_N_LAW_PARAMS];         /* START_LAW.param order (MS_P_*) */
    law_real gap;                        /* shaping: largest lead of a command over the estimate */
    law_real z_hat[MS_LAW_GRID_NODES];   /* estimated actual heights, [Ia-1][Ja-1] */
    law_real last[MS_LAW_GRID_NODES];    /* the previous command */
} law_state_t;

/* Check and take the parameters; the state starts at z_start. Returns -1 when accepted, else
 * the LAW rejection detail (MS_LAWREJ_*, or MS_LAWREJ_PARAM_BASE + k for param[k]); a refused
 * configuration leaves the state as it was. */
int law_init(law_state_t *s, uint8_t law, uint8_t Ir, uint8_t Jr, uint8_t exit_side, uint8_t shape,
             const law_real *param);

/* One sample, as the controller FMU's step: advance the estimate over one period with the
 * previous command, compute the law's command from the objects (active[k] != 0: not
 * delivered), shape it if configured, keep it, and write the law nodes' heights to z_out
 * (MS_LAW_NODES, law node order; NULL: only kept, in last[MS_LAW_NODE_INDEX[k]]). */
void law_step(law_state_t *s, const law_real *x, const law_real *y, const law_real *vx,
              const law_real *vy, const uint8_t *active, law_real *z_out);

/* A sample without the law (the board holds or levels): advance the estimate, then command
 * every node `value` (LAW_FIX_LEVEL), the estimated heights now (LAW_FIX_HERE: entering a
 * hold) or the previous command again (LAW_FIX_KEEP: staying in it); z_out as in law_step. */
#define LAW_FIX_LEVEL 0
#define LAW_FIX_HERE 1
#define LAW_FIX_KEEP 2
void law_fixed(law_state_t *s, uint8_t how, law_real value, law_real *z_out);

#ifdef __cplusplus
}
#endif
