/* The controller FMU's laws in C (see law.h). Each function names the Python function of
 * fmus/controller/core.py (or fmus/common/geometry.py) it ports; the arithmetic follows numpy's
 * order of evaluation, so the double build agrees with the model to round-off. */
#include <math.h>
#include <string.h>
#include "law.h"

#if defined(LAW_DOUBLE)
#define L_FLOOR floor
#define L_CEIL ceil
#define L_FABS fabs
#define L_EXP exp
#else
#define L_FLOOR floorf
#define L_CEIL ceilf
#define L_FABS fabsf
#define L_EXP expf
#endif

#define N MS_LAW_N
#define M MS_LAW_M
#define NODE(i, j) ((uint16_t)(i) * (M + 1) + (j))   /* grid node [Ia-1][Ja-1] */
#define CELL(i, j) MS_LAW_CELL_MASK[(uint16_t)(i) * M + (j)]
#define P(name) (s->p[MS_P_##name])

static law_real lmin(law_real a, law_real b) { return b < a ? b : a; }
static law_real lmax(law_real a, law_real b) { return b > a ? b : a; }
/* np.clip(v, lo, hi) = min(max(v, lo), hi) */
static law_real clip(law_real v, law_real lo, law_real hi) { return lmin(lmax(v, lo), hi); }
/* np.sign */
static law_real sgn(law_real v) { return v > R(0) ? R(1) : (v < R(0) ? R(-1) : R(0)); }
static uint8_t finite(law_real v) { return v == v && v - v == R(0); }

/* Grid.locate: floor(v / size) clipped to 0..count-1 */
static uint8_t locate(law_real v, law_real size, uint8_t count) {
    law_real f = L_FLOOR(v / size);
    if (!(f > R(0))) return 0;                 /* also NaN: the board refuses NaN before this */
    if (f > (law_real)(count - 1)) return (uint8_t)(count - 1);
    return (uint8_t)f;
}

static uint8_t locate_ceil(law_real v, law_real size, uint8_t count) {   /* clip(ceil(v/size) - 1) */
    law_real f = L_CEIL(v / size) - R(1);
    if (!(f > R(0))) return 0;
    if (f > (law_real)(count - 1)) return (uint8_t)(count - 1);
    return (uint8_t)f;
}

/* Grid.locate_present: a point on the line between a present and an absent cell belongs to the
 * present one (candidates (ceil-1, floor), (floor, ceil-1), (ceil-1, ceil-1), in that order). */
static void locate_present(law_real x, law_real y, law_real W, law_real L, uint8_t *ci, uint8_t *cj) {
    uint8_t i = locate(x, W, N), j = locate(y, L, M);
    if (!CELL(i, j)) {
        uint8_t i2 = locate_ceil(x, W, N), j2 = locate_ceil(y, L, M);
        if (CELL(i2, j)) i = i2;
        else if (CELL(i, j2)) j = j2;
        else if (CELL(i2, j2)) { i = i2; j = j2; }
    }
    *ci = i;
    *cj = j;
}

/* ------------------------------------------------------------------ occupancy laws */

/* _static: every line left of r gets total/(r-1), right of it -total/(count-r) (r 1-based) */
static void law_static(law_real *d, uint8_t count, uint8_t r, law_real total) {
    for (uint8_t k = 0; k < count; k++) {
        if (k + 1 < r) d[k] = total / (law_real)(r - 1);
        else if (k + 1 > r) d[k] = -total / (law_real)(count - r);
        else d[k] = R(0);
    }
}

/* _allocate: the side's share split evenly among its occupied lines */
static void law_allocate(law_real *d, const uint8_t *occ, uint8_t count, uint8_t r, law_real total) {
    uint8_t left = 0, right = 0;
    for (uint8_t k = 0; k < count; k++) {
        if (occ[k] && k + 1 < r) left++;
        if (occ[k] && k + 1 > r) right++;
    }
    for (uint8_t k = 0; k < count; k++) {
        d[k] = R(0);
        if (occ[k] && k + 1 < r) d[k] = total / (law_real)left;
        if (occ[k] && k + 1 > r) d[k] = -total / (law_real)right;
    }
}

/* _outermost: the whole share on the outermost occupied line of each side */
static void law_outermost(law_real *d, const uint8_t *occ, uint8_t count, uint8_t r, law_real total) {
    int16_t first_left = -1, last_right = -1;
    for (uint8_t k = 0; k < count; k++) {
        d[k] = R(0);
        if (occ[k] && k + 1 < r && first_left < 0) first_left = k;
        if (occ[k] && k + 1 > r) last_right = k;
    }
    if (first_left >= 0) d[first_left] = total;
    if (last_right >= 0) d[last_right] = -total;
}

/* geometry._profile: the reference line's first node at 0; left of it the sum of the differences
 * from the node to the reference line, right of it minus the sum from the reference line */
static void profile(const law_real *d, uint8_t count, uint8_t r, law_real *z) {
    law_real acc = R(0);
    for (int16_t k = (int16_t)r - 2; k >= 0; k--) {
        acc = acc + d[k];
        z[k] = acc;
    }
    z[r - 1] = R(0);
    acc = R(0);
    for (uint8_t k = r - 1; k < count; k++) {
        acc = acc + d[k];
        z[k + 1] = -acc;
    }
}

/* ------------------------------------------------------------------ law 'track' */

/* One object's command on one axis (_axis_track, before the per-line midrange). */
static law_real axis_u(const law_state_t *s, law_real err, law_real vel, law_real K, law_real D, law_real F,
                       law_real cap, law_real size, uint8_t push, uint8_t has_boost, law_real boost) {
    law_real u = -K * err - D * vel;
    if (has_boost) u = u - D * sgn(err) * boost;
    const law_real mu_s = P(mu_s), mu_k = P(mu_k);
    if (mu_s > R(0) || mu_k > R(0)) {
        const uint8_t moving = L_FABS(vel) > R(1e-6) * size;
        /* scaled by 1 + F: the lag feedback leaves a steady difference of u / (1 + F) */
        u = u + (moving ? (R(1) + F) * mu_k * size * sgn(vel) : R(0));
        const uint8_t stuck = err != R(0) && -sgn(err) * vel < R(MS_LAW_CREEP) * size;
        const law_real floor_u = (R(1) + F) * R(1.1) * mu_s * size;
        if (stuck) u = -sgn(err) * lmax(L_FABS(u), floor_u);
    }
    if (push && err != R(0)) u = -sgn(err) * (R(1) + F) * cap;
    return u;
}

/* _fit_share: scale a line's differences so that its profile spans at most `share`; the profile
 * shifted to its minimum at 0 goes to z (count + 1 values) */
static void fit_share(law_real *d, uint8_t count, law_real share, law_real *z) {
    z[0] = R(0);
    law_real acc = R(0);
    for (uint8_t k = 0; k < count; k++) {
        acc = acc + d[k];
        z[k + 1] = -acc;
    }
    law_real lo = z[0], hi = z[0];
    for (uint8_t k = 1; k <= count; k++) {
        lo = lmin(lo, z[k]);
        hi = lmax(hi, z[k]);
    }
    const law_real span = hi - lo;
    if (span > share && share > R(0)) {
        const law_real f = share / span;
        for (uint8_t k = 0; k < count; k++) d[k] = d[k] * f;
        for (uint8_t k = 0; k <= count; k++) z[k] = z[k] * f;
        lo = z[0];
        for (uint8_t k = 1; k <= count; k++) lo = lmin(lo, z[k]);
    }
    for (uint8_t k = 0; k <= count; k++) z[k] = z[k] - lo;
}

/* track: the midrange of the per-object state feedbacks per column and row (docs/control.md). */
static void law_track(const law_state_t *s, const law_real *x, const law_real *y, const law_real *vx,
                      const law_real *vy, const uint8_t *active, law_real *Z) {
    const law_real W = P(W), L = P(L), xr = P(xr), yr = P(yr), band = P(band);
    const law_real ax = P(a) * P(stroke), ay = (R(1) - P(a)) * P(stroke);
    const uint8_t side = s->exit_side, Ir = s->Ir, Jr = s->Jr;
    law_real hi1[N], lo1[N], hi2[M], lo2[M], d1[N], d2[M], zc[N + 1], zr[M + 1];
    uint8_t on1[N], on2[M];
    memset(on1, 0, sizeof on1);
    memset(on2, 0, sizeof on2);
    memset(hi1, 0, sizeof hi1);   /* read only where on1/on2 is set; cleared for the compiler */
    memset(lo1, 0, sizeof lo1);
    memset(hi2, 0, sizeof hi2);
    memset(lo2, 0, sizeof lo2);
    uint8_t exit_any = 0, exit_all = 1;     /* objects on the exit's line; all on its row? */
    for (uint8_t k = 0; k < MS_LAW_OBJECTS; k++) {
        if (!active[k]) continue;
        const uint8_t ci = locate(x[k], W, N), cj = locate(y[k], L, M);
        /* _exit_targets: the target interval on each axis, and which axes push */
        law_real x_lo = xr - band, x_hi = xr + band, y_lo = yr - band, y_hi = yr + band;
        uint8_t px = 0, py = 0;
        if (side == 1 || side == 2) {
            const law_real sg = side == 1 ? R(-1) : R(1);
            if (cj == Jr - 1) {
                x_lo = x_hi = xr + sg * R(2) * W;
                px = 1;
            } else {
                if (sg < R(0)) x_hi = xr;
                else x_lo = xr;
                py = 1;
            }
        } else if (side == 3 || side == 4) {
            const law_real sg = side == 3 ? R(-1) : R(1);
            if (ci == Ir - 1) {
                y_lo = y_hi = yr + sg * R(2) * L;
                py = 1;
            } else {
                if (sg < R(0)) y_hi = yr;
                else y_lo = yr;
                px = 1;
            }
        }
        law_real dx = x[k] - clip(x[k], x_lo, x_hi);
        law_real dy = y[k] - clip(y[k], y_lo, y_hi);
        if (P(edge_gain) != R(1) && !side) {
            if (L_FABS(x[k] - xr) <= R(0.5) * W && cj == Jr - 1) dx = P(edge_gain) * dx;
            if (L_FABS(y[k] - yr) <= R(0.5) * L && ci == Ir - 1) dy = P(edge_gain) * dy;
        }
        const law_real ex = clip(dx, -P(Mx), P(Mx)), ey = clip(dy, -P(My), P(My));
        const uint8_t boost = P(boost) > R(0);
        law_real bx = R(0), by = R(0);
        if (boost) {
            bx = lmin(P(boost), P(boost_rate) * lmax(L_FABS(dx) - P(boost_from), R(0)));
            by = lmin(P(boost), P(boost_rate) * lmax(L_FABS(dy) - P(boost_from), R(0)));
        }
        const law_real u1 = axis_u(s, ex, vx[k], P(Kx), P(Dx), P(Fx), ax, W, px, boost, bx);
        const law_real u2 = axis_u(s, ey, vy[k], P(Ky), P(Dy), P(Fy), ay, L, py, boost, by);
        if (!on1[ci] || u1 > hi1[ci]) hi1[ci] = u1;
        if (!on1[ci] || u1 < lo1[ci]) lo1[ci] = u1;
        if (!on2[cj] || u2 > hi2[cj]) hi2[cj] = u2;
        if (!on2[cj] || u2 < lo2[cj]) lo2[cj] = u2;
        on1[ci] = on2[cj] = 1;
        if (side == 1 || side == 2) {
            if (ci == Ir - 1) { exit_any = 1; if (cj != Jr - 1) exit_all = 0; }
        } else if (side == 3 || side == 4) {
            if (cj == Jr - 1) { exit_any = 1; if (ci != Ir - 1) exit_all = 0; }
        }
    }
    /* the estimated actual differences of the lines: h1[I] = z(I, 1) - z(I+1, 1), h2 likewise */
    for (uint8_t i = 0; i < N; i++) {
        const law_real h = s->z_hat[NODE(i, 0)] - s->z_hat[NODE(i + 1, 0)];
        d1[i] = on1[i] ? R(0.5) * (hi1[i] + lo1[i]) - P(Fx) * h : R(0);
        d1[i] = clip(d1[i], -ax, ax);
    }
    for (uint8_t j = 0; j < M; j++) {
        const law_real h = s->z_hat[NODE(0, j)] - s->z_hat[NODE(0, j + 1)];
        d2[j] = on2[j] ? R(0.5) * (hi2[j] + lo2[j]) - P(Fy) * h : R(0);
        d2[j] = clip(d2[j], -ay, ay);
    }
    if (side) {
        /* the exit's line: the whole share towards the exit once every object on it is on the
         * exit's row (column), else the lean towards it */
        const uint8_t ready = exit_any && exit_all;
        if (side == 1 || side == 2) {
            const law_real sg = side == 1 ? R(-1) : R(1);
            d1[Ir - 1] = sg * (ready ? ax : lmin(R(MS_LAW_EXIT_LEAN) * P(stroke), ax));
        } else {
            const law_real sg = side == 3 ? R(-1) : R(1);
            d2[Jr - 1] = sg * (ready ? ay : lmin(R(MS_LAW_EXIT_LEAN) * P(stroke), ay));
        }
    }
    fit_share(d1, N, ax, zc);
    fit_share(d2, M, ay, zr);
    for (uint8_t i = 0; i <= N; i++)
        for (uint8_t j = 0; j <= M; j++) Z[NODE(i, j)] = zc[i] + zr[j];
}

/* ------------------------------------------------------------------ command (core.command) */

static void law_command(const law_state_t *s, const law_real *x, const law_real *y, const law_real *vx,
                        const law_real *vy, const uint8_t *active, law_real *Z) {
    if (s->law == MS_LAWCODE_TRACK) {
        law_track(s, x, y, vx, vy, active, Z);
        return;
    }
    const law_real W = P(W), L = P(L);
    const uint8_t side = s->exit_side;
    const law_real scale = R(1) - (side ? P(exit_tilt) : R(0));
    const law_real stroke = scale == R(1) ? P(stroke) : P(stroke) * scale;
    const law_real tx = P(a) * stroke, ty = (R(1) - P(a)) * stroke;
    law_real d1[N], d2[M], zc[N + 1], zr[M + 1];
    if (s->law == MS_LAWCODE_FUNNEL) {
        law_static(d1, N, s->Ir, tx);
        law_static(d2, M, s->Jr, ty);
    } else {
        uint8_t cols[N], rows[M];
        memset(cols, 0, sizeof cols);
        memset(rows, 0, sizeof rows);
        const law_real pr = P(predict);
        for (uint8_t k = 0; k < MS_LAW_OBJECTS; k++) {
            if (!active[k]) continue;
            law_real xs = x[k], ys = y[k];
            if (pr > R(0)) {   /* occupancy where the objects will be one actuator lag ahead */
                xs = clip(x[k] + pr * vx[k], R(0), (law_real)N * W);
                ys = clip(y[k] + pr * vy[k], R(0), (law_real)M * L);
            }
            uint8_t ci, cj;
            locate_present(xs, ys, W, L, &ci, &cj);
            cols[ci] = rows[cj] = 1;
        }
        if (s->law == MS_LAWCODE_DISTRIBUTED) {
            law_allocate(d1, cols, N, s->Ir, tx);
            law_allocate(d2, rows, M, s->Jr, ty);
        } else {
            law_outermost(d1, cols, N, s->Ir, tx);
            law_outermost(d2, rows, M, s->Jr, ty);
        }
    }
    if (side) {
        const law_real tilt = P(exit_tilt) * P(stroke);
        if (side == 1) d1[s->Ir - 1] = -tilt;
        else if (side == 2) d1[s->Ir - 1] = tilt;
        else if (side == 3) d2[s->Jr - 1] = -tilt;
        else d2[s->Jr - 1] = tilt;
    }
    profile(d1, N, s->Ir, zc);
    profile(d2, M, s->Jr, zr);
    for (uint8_t i = 0; i <= N; i++)
        for (uint8_t j = 0; j <= M; j++) Z[NODE(i, j)] = zc[i] + zr[j];
    if (side) {   /* shifted so that the lowest present node is at 0 */
        uint8_t first = 1;
        law_real lo = R(0);
        for (uint16_t k = 0; k < MS_LAW_GRID_NODES; k++)
            if (MS_LAW_NODE_MASK[k] && (first || Z[k] < lo)) { lo = Z[k]; first = 0; }
        for (uint16_t k = 0; k < MS_LAW_GRID_NODES; k++) Z[k] = Z[k] - lo;
    }
}

/* ------------------------------------------------------------------ estimate and shaping */

/* actuator_model_step over one period h with the previous command held */
static void model_step(law_state_t *s) {
    const law_real h = P(period), tau = P(tau), v = P(v_max), stroke = P(stroke);
    for (uint16_t k = 0; k < MS_LAW_GRID_NODES; k++) {
        const law_real z = s->z_hat[k];
        const law_real target = clip(s->last[k], R(0), stroke);
        const law_real e = target - z;
        law_real znew;
        if (v > R(0)) {
            const law_real ae = L_FABS(e);
            const law_real t_sat = lmax(ae - tau * v, R(0)) / v;
            law_real rest = ae - lmin(t_sat, h) * v;
            const law_real t_lin = h - lmin(t_sat, h);
            if (tau > R(0)) rest = rest * L_EXP(-t_lin / tau);
            else rest = t_sat < h ? R(0) : rest;
            znew = target - sgn(e) * rest;
        } else if (tau > R(0)) {
            znew = target - e * L_EXP(-h / tau);
        } else {
            znew = target;
        }
        s->z_hat[k] = clip(znew, R(0), stroke);
    }
}

/* shape_command: shift by the common level that makes the largest move smallest (tips kept in
 * [0, stroke]), then move from the estimate towards the command by at most gap at any node */
static void shape(const law_state_t *s, law_real *Z) {
    law_real dlo = R(0), dhi = R(0), zlo = R(0), zhi = R(0);
    uint8_t first = 1;
    for (uint16_t k = 0; k < MS_LAW_GRID_NODES; k++) {
        if (!MS_LAW_NODE_MASK[k]) continue;
        const law_real d = Z[k] - s->z_hat[k];
        if (first || d < dlo) dlo = d;
        if (first || d > dhi) dhi = d;
        if (first || Z[k] < zlo) zlo = Z[k];
        if (first || Z[k] > zhi) zhi = Z[k];
        first = 0;
    }
    const law_real c = R(-0.5) * (dhi + dlo);
    const law_real lo = -zlo, hi = P(stroke) - zhi;
    const law_real shift = lo <= hi ? lmin(lmax(c, lo), hi) : R(0);
    law_real m = R(0);
    for (uint16_t k = 0; k < MS_LAW_GRID_NODES; k++) {
        Z[k] = Z[k] + shift;
        m = lmax(m, L_FABS(Z[k] - s->z_hat[k]));
    }
    if (m <= s->gap || m == R(0)) return;
    const law_real f = s->gap / m;
    for (uint16_t k = 0; k < MS_LAW_GRID_NODES; k++) Z[k] = s->z_hat[k] + (Z[k] - s->z_hat[k]) * f;
}

/* ------------------------------------------------------------------ entry points */

int law_init(law_state_t *s, uint8_t law, uint8_t Ir, uint8_t Jr, uint8_t exit_side, uint8_t shape_on,
             const law_real *param) {
    if (law != MS_LAWCODE_FUNNEL && law != MS_LAWCODE_DISTRIBUTED && law != MS_LAWCODE_WAVE &&
        law != MS_LAWCODE_TRACK)
        return MS_LAWREJ_LAW;
    if (Ir < 1 || Ir > N || Jr < 1 || Jr > M || !CELL(Ir - 1, Jr - 1)) return MS_LAWREJ_REFERENCE;
    if (exit_side > 4) return MS_LAWREJ_EXIT_SIDE;
    if (shape_on > 1) return MS_LAWREJ_SHAPE;
    for (uint8_t k = 0; k < MS_N_LAW_PARAMS; k++) {
        const law_real v = param[k];
        if (!finite(v)) return MS_LAWREJ_PARAM_BASE + k;
        uint8_t bad = 0;
        switch (k) {
            case MS_P_Fx: case MS_P_Fy: case MS_P_xr: case MS_P_yr: break;   /* any finite value */
            case MS_P_W: case MS_P_L: case MS_P_stroke: bad = !(v > R(0)); break;
            case MS_P_a: case MS_P_blend: bad = v < R(0) || v > R(1); break;
            case MS_P_exit_tilt: bad = v < R(0) || !(v < R(1)); break;
            case MS_P_period:
                bad = v < R(MS_LAW_MIN_PERIOD_MS) * R(1e-3) || v > R(MS_LAW_MAX_PERIOD_MS) * R(1e-3);
                break;
            case MS_P_z_start: bad = v < R(0) || v > param[MS_P_stroke]; break;
            default: bad = v < R(0);   /* gains, saturations, friction, boost, lag, slew */
        }
        if (bad) return MS_LAWREJ_PARAM_BASE + k;
    }
    s->law = law;
    s->Ir = Ir;
    s->Jr = Jr;
    s->exit_side = exit_side;
    s->shape = shape_on;
    for (uint8_t k = 0; k < MS_N_LAW_PARAMS; k++) s->p[k] = param[k];
    /* the controller FMU's shaping gap: v_max * max(tau, period / 2) */
    s->gap = P(v_max) * lmax(P(tau), R(0.5) * P(period));
    for (uint16_t k = 0; k < MS_LAW_GRID_NODES; k++) s->z_hat[k] = s->last[k] = P(z_start);
    s->have_last = 0;
    return -1;
}

static void output(const law_state_t *s, law_real *z_out) {
    if (!z_out) return;
    for (uint8_t k = 0; k < MS_LAW_NODES; k++) z_out[k] = s->last[MS_LAW_NODE_INDEX[k]];
}

void law_step(law_state_t *s, const law_real *x, const law_real *y, const law_real *vx, const law_real *vy,
              const uint8_t *active, law_real *z_out) {
    if (s->have_last) model_step(s);
    law_command(s, x, y, vx, vy, active, s->last);
    if (s->shape && P(v_max) > R(0)) shape(s, s->last);
    s->have_last = 1;
    output(s, z_out);
}

void law_fixed(law_state_t *s, uint8_t how, law_real value, law_real *z_out) {
    if (s->have_last) model_step(s);
    if (how == LAW_FIX_LEVEL)
        for (uint16_t k = 0; k < MS_LAW_GRID_NODES; k++) s->last[k] = value;
    else if (how == LAW_FIX_HERE)
        memcpy(s->last, s->z_hat, sizeof s->last);
    s->have_last = 1;
    output(s, z_out);
}
