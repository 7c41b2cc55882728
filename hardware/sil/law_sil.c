/* Software in the loop: the board's law (hardware/firmware/law.c) as a host shared library,
 * loaded by hardware/sil.py with ctypes. Inputs and outputs are doubles; with LAW_REAL = float
 * they are rounded to float32 on the way in, as the wire (POSITIONS, START_LAW) rounds them. */
#include <stddef.h>
#include "law.h"

size_t law_sil_state_size(void) { return sizeof(law_state_t); }
size_t law_sil_real_size(void) { return sizeof(law_real); }
uint32_t law_sil_hash(void) { return MS_LAW_HASH; }
int law_sil_nodes(void) { return MS_LAW_NODES; }
int law_sil_objects(void) { return MS_LAW_OBJECTS; }

int law_sil_init(law_state_t *s, int law, int Ir, int Jr, int exit_side, int shape, const double *param) {
    law_real p[MS_N_LAW_PARAMS];
    for (int k = 0; k < MS_N_LAW_PARAMS; k++) p[k] = (law_real)param[k];
    if (law < 0 || law > 255 || Ir < 0 || Ir > 255 || Jr < 0 || Jr > 255 || exit_side < 0 || exit_side > 255 ||
        shape < 0 || shape > 255)
        return MS_LAWREJ_LAW;
    return law_init(s, (uint8_t)law, (uint8_t)Ir, (uint8_t)Jr, (uint8_t)exit_side, (uint8_t)shape, p);
}

static void out(const law_real *z, double *z_out) {
    for (int k = 0; k < MS_LAW_NODES; k++) z_out[k] = (double)z[k];
}

void law_sil_step(law_state_t *s, const double *x, const double *y, const double *vx, const double *vy,
                  const uint8_t *active, double *z_out) {
    law_real xs[MS_LAW_OBJECTS], ys[MS_LAW_OBJECTS], us[MS_LAW_OBJECTS], vs[MS_LAW_OBJECTS], z[MS_LAW_NODES];
    for (int k = 0; k < MS_LAW_OBJECTS; k++) {
        xs[k] = (law_real)x[k];
        ys[k] = (law_real)y[k];
        us[k] = (law_real)vx[k];
        vs[k] = (law_real)vy[k];
    }
    law_step(s, xs, ys, us, vs, active, z);
    out(z, z_out);
}

void law_sil_fixed(law_state_t *s, int how, double value, double *z_out) {
    law_real z[MS_LAW_NODES];
    law_fixed(s, (uint8_t)how, (law_real)value, z);
    out(z, z_out);
}
