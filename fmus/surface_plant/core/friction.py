"""Sliding and friction: the acceleration on a patch (gravity with curvature and surface
motion in the normal force), Coulomb friction (3-D and the paper's), Runge-Kutta steps of it,
and resting contacts on cell lines.
"""
from __future__ import annotations

import math

import numpy as np

from . import dispatch
from .model import PlantParams
from .surface import _grad, _grad1
from .walls import _open


def _normal_force(g, W, L, z, r, u, v, vx, vy):
    """The floor slope (gx, gy) of a patch with corner heights z at (u, v), its twist w, and
    the effective gravity of the normal force, g_eff = g + vᵀHv + 2∇f_t·v (H the patch's
    curvature; r the corners' rates, None on a static patch); floats or arrays."""
    z1, z2, z3, z4 = z
    w = z1 - z2 + z3 - z4
    gx = ((z2 - z1) + w * v) / W
    gy = ((z4 - z1) + w * u) / L
    geff = g + (2.0 / (W * L)) * w * vx * vy
    if r is not None:
        r1, r2, r3, r4 = r
        wr = r1 - r2 + r3 - r4
        geff = geff + 2.0 * (((r2 - r1) + wr * v) / W * vx + ((r4 - r1) + wr * u) / L * vy)
    return gx, gy, w, geff


def _accel(model, P, x, y, vx, vy, T, hold):
    """Horizontal acceleration without the viscous term, and the effective gravity.

    Physical model: the normal force carries g_eff = g + vᵀHv + 2∇f_t·v (curvature of the
    patch, surface motion), so a = -g_eff·∇f/(1 + |∇f|²); Coulomb friction μN along the 3-D
    sliding velocity (v, ∇f·v). ``hold`` (bit 1: on an x-line, bit 2: on a y-line) puts the
    object on a line: only the line's slope acts along it (on both: at rest in a corner)."""
    p = model.params
    gx, gy, _, geff = _normal_force(p.g, P.W, P.L, P.corners(T), P.r, (x - P.x0) / P.W,
                                    (y - P.y0) / P.L, vx, vy)
    if hold is not None:
        gx = np.where(hold & 1, 0.0, gx)
        gy = np.where(hold & 2, 0.0, gy)
    den = 1.0 + gx * gx + gy * gy
    q = geff / den
    ax = -q * gx
    ay = -q * gy
    if p.coulomb:
        ax, ay = _coulomb_3d(p, gx, gy, den, geff, vx, vy, ax, ay)
    return ax, ay, geff


def _coulomb_3d(p, sx, sy, den, geff, vx, vy, ax, ay):
    """Kinetic friction μ_k·N along the 3-D sliding velocity (N = g_eff·cosα per unit mass,
    horizontal part μ_k·N·v/|v_3D|); from rest stiction holds while the slope <= μ_s, else
    friction opposes the fall line, horizontal part μ_k·g_eff/(1 + s²). Arrays, or one object
    on Python floats (the same operations; numpy's where becomes a conditional)."""
    vz = sx * vx + sy * vy
    if not isinstance(vz, np.ndarray):
        sp = math.sqrt(vx * vx + vy * vy + vz * vz)
        if sp > 0:
            f = p.mu_k * (geff / math.sqrt(den)) / sp
            return ax - f * vx + 0.0 * sx, ay - f * vy + 0.0 * sy
        slope = math.sqrt(sx * sx + sy * sy)
        if slope <= p.mu_s:
            return 0.0, 0.0
        fs = p.mu_k * geff / den / (slope if slope > 0 else 1.0)
        return ax - 0.0 * vx + fs * sx, ay - 0.0 * vy + fs * sy
    sp = np.sqrt(vx * vx + vy * vy + vz * vz)
    moving = sp > 0
    N = geff / np.sqrt(den)
    f = np.where(moving, p.mu_k * N / np.where(moving, sp, 1.0), 0.0)
    slope = np.sqrt(sx * sx + sy * sy)
    stuck = ~moving & (slope <= p.mu_s)
    start = ~moving & ~stuck
    fs = np.where(start, p.mu_k * geff / den / np.where(slope > 0, slope, 1.0), 0.0)
    ax = np.where(stuck, 0.0, ax - f * vx + fs * sx)
    ay = np.where(stuck, 0.0, ay - f * vy + fs * sy)
    return ax, ay


def _coulomb_paper(p: PlantParams, gx, gy, ax, ay, vx, vy):
    """The paper model's Coulomb friction: μ_k·g·cosα along the horizontal velocity."""
    slope = np.sqrt(gx * gx + gy * gy)
    cos_a = 1.0 / np.sqrt(1.0 + slope * slope)
    speed = np.hypot(vx, vy)
    moving = speed > 0
    fk = p.mu_k * p.g * cos_a
    ux = np.where(moving, vx / np.where(moving, speed, 1.0), 0.0)
    uy = np.where(moving, vy / np.where(moving, speed, 1.0), 0.0)
    amag = np.hypot(ax, ay)
    sx = np.where(amag > 0, ax / np.where(amag > 0, amag, 1.0), 0.0)
    sy = np.where(amag > 0, ay / np.where(amag > 0, amag, 1.0), 0.0)
    stuck = ~moving & (slope <= p.mu_s)
    start = ~moving & ~stuck
    ax = np.where(moving, ax - fk * ux, np.where(start, ax - fk * sx, 0.0))
    ay = np.where(moving, ay - fk * uy, np.where(start, ay - fk * sy, 0.0))
    return ax, ay


def _stop(vx0, vy0, vx1, vy1):
    """Coulomb: an object whose velocity turned against its direction of motion has stopped."""
    rev = (vx0 * vx1 + vy0 * vy1) < 0
    return np.where(rev, 0.0, vx1), np.where(rev, 0.0, vy1)


def _rk4_increments(f, x, y, vx, vy, t, dt):
    """The classical Runge-Kutta step of dp/dt = v, dv/dt = f(p, v, t): the increments (dx, dy,
    dvx, dvy) over dt; floats or arrays (f takes and gives the same)."""
    a1x, a1y = f(x, y, vx, vy, t)
    h2 = 0.5 * dt
    v2x, v2y = vx + h2 * a1x, vy + h2 * a1y
    a2x, a2y = f(x + h2 * vx, y + h2 * vy, v2x, v2y, t + h2)
    v3x, v3y = vx + h2 * a2x, vy + h2 * a2y
    a3x, a3y = f(x + h2 * v2x, y + h2 * v2y, v3x, v3y, t + h2)
    v4x, v4y = vx + dt * a3x, vy + dt * a3y
    a4x, a4y = f(x + dt * v3x, y + dt * v3y, v4x, v4y, t + dt)
    s = dt / 6.0
    return (s * (vx + 2 * v2x + 2 * v3x + v4x), s * (vy + 2 * v2y + 2 * v3y + v4y),
            s * (a1x + 2 * a2x + 2 * a3x + a4x), s * (a1y + 2 * a2y + 2 * a3y + a4y))


def _rk4(model, P, x, y, vx, vy, t, dt, hold):
    """One Runge-Kutta step of the sliding motion on fixed cells (arrays)."""
    c = model.params.c

    def f(X, Y, VX, VY, T):
        ax, ay, _ = _accel(model, P, X, Y, VX, VY, T, hold)
        return ax - c * VX, ay - c * VY

    dx, dy, dvx, dvy = _rk4_increments(f, x, y, vx, vy, t, dt)
    return x + dx, y + dy, vx + dvx, vy + dvy


def _accel1(p, W, L, z, r, x, y, vx, vy, d, hold):
    """:func:`_accel` plus the viscous term for one object, on Python floats, in cell-local
    coordinates (x, y) at time d from the step's start (a size-1 numpy expression costs ~1 µs
    an operation; this whole function costs about as much)."""
    if r is not None:
        z = (z[0] + r[0] * d, z[1] + r[1] * d, z[2] + r[2] * d, z[3] + r[3] * d)
    gx, gy, _, geff = _normal_force(p.g, W, L, z, r, x / W, y / L, vx, vy)
    if hold & 1:
        gx = 0.0
    if hold & 2:
        gy = 0.0
    den = 1.0 + gx * gx + gy * gy
    q = geff / den
    ax, ay = -q * gx, -q * gy
    if p.coulomb:
        # Coulomb friction as the Runge-Kutta float form has always rounded it (μ_k·g_eff/√den
        # over |v_3D|, |∇f| by hypot): other last bits than _coulomb_3d's, which the physics
        # digests hold (tests/test_physics_reference.py, scene prototype_t)
        vz = gx * vx + gy * vy
        sp = math.sqrt(vx * vx + vy * vy + vz * vz)
        if sp > 0:
            f = p.mu_k * geff / math.sqrt(den) / sp
            ax -= f * vx
            ay -= f * vy
        else:
            slope = math.hypot(gx, gy)
            if slope <= p.mu_s:
                return 0.0, 0.0
            fs = p.mu_k * geff / den / slope
            ax += fs * gx
            ay += fs * gy
    c = p.c
    return ax - c * vx, ay - c * vy


def _rk4_1(model, P, q, x, y, vx, vy, t, dt, hold):
    """:func:`_rk4` for object q of the patch set P, on Python floats (the stages in cell-local
    coordinates and time from the step's start, as :func:`_accel1` takes them)."""
    p = model.params
    z = tuple(float(c[q]) for c in P.z)
    r = None if P.r is None else tuple(float(c[q]) for c in P.r)
    x0, y0 = float(P.x0[q]), float(P.y0[q])
    x, y = x - x0, y - y0
    W, L = P.W, P.L

    def f(X, Y, VX, VY, D):
        return _accel1(p, W, L, z, r, X, Y, VX, VY, D, hold)

    dx, dy, dvx, dvy = _rk4_increments(f, x, y, vx, vy, t - P.t0, dt)
    return x0 + x + dx, y0 + y + dy, vx + dvx, vy + dvy


def _rk4_any(model, P, x, y, vx, vy, t, dt, hold):
    """RK4 over a set of objects: vectorised, or object by object on floats for a few."""
    n = x.size
    if not dispatch.per_object("rk4", n):
        return _rk4(model, P, x, y, vx, vy, t, dt, hold)
    out = np.empty((4, n))
    for q in range(n):
        out[:, q] = _rk4_1(model, P, q, float(x[q]), float(y[q]), float(vx[q]), float(vy[q]),
                           float(t[q]), float(dt[q]), 0 if hold is None else int(hold[q]))
    return out[0], out[1], out[2], out[3]


def _rest1(model, surf, x, y, vx, vy, ax, ay, i, j, lo_x, hi_x, lo_y, hi_y, t):
    """:func:`_rest` of one object on Python floats (the same tests in the same order, each
    side's snap seen by the next): (hold bits, x, y, vx, vy)."""
    rl = model.rest_length
    hold = 0
    for axis in (0, 1):
        for side in (-1, 1):
            if axis == 0:
                pos, vel, acc, bnd = x, vx, ax, (hi_x if side > 0 else lo_x)
            else:
                pos, vel, acc, bnd = y, vy, ay, (hi_y if side > 0 else lo_y)
            if not (abs(pos - bnd) <= rl and acc * side > 0 and vel * vel <= 2.0 * abs(acc) * rl):
                continue
            ni, nj = (i + side, j) if axis == 0 else (i, j + side)
            if not model.pad[ni + 1, nj + 1]:   # a wall (not an exit): rest against it
                held = not _open(model, i, j, axis, side, x, y)
            else:                                # a neighbour pushing back: rest in the crease
                held = _grad1(model, surf, x, y, ni, nj, t)[axis] * side > 0
            if held:
                if axis == 0:
                    x, vx = bnd, 0.0
                else:
                    y, vy = bnd, 0.0
                hold |= 1 << axis
    return hold, x, y, vx, vy


def _rest(model, surf, x, y, i, j, vx, vy, ax, ay, t):
    """Resting contact, in place: an object on a cell line whose normal acceleration pushes it
    out, with too little normal speed to leave by more than ``rest_length``, stays on the line
    when the other side is a wall or pushes back (a crease). Prevents zero-time event loops.
    Returns the lines each object is held on (bit 1: an x-line, bit 2: a y-line)."""
    hold = np.zeros(x.shape, dtype=np.int8)
    lo_x, hi_x, lo_y, hi_y = model.bounds
    bx = (lo_x[i, j], hi_x[i, j])
    by = (lo_y[i, j], hi_y[i, j])
    rl = model.rest_length
    # within rest_length of a line counts as on it (integrated positions land a round-off
    # or an RK4 error away from the line they slide along)
    on_line = ((np.abs(x - bx[0]) <= rl) | (np.abs(x - bx[1]) <= rl) | (np.abs(y - by[0]) <= rl)
               | (np.abs(y - by[1]) <= rl))
    if not on_line.any():
        return hold
    pad = model.pad
    for axis, pos, vel, acc, b in ((0, x, vx, ax, bx), (1, y, vy, ay, by)):
        for side in (-1, +1):
            bnd = b[side > 0]
            at = (np.abs(pos - bnd) <= rl) & (acc * side > 0) & (vel * vel <= 2.0 * np.abs(acc) * rl)
            if not at.any():
                continue
            k = np.flatnonzero(at)
            ni = i[k] + (side if axis == 0 else 0)
            nj = j[k] + (side if axis == 1 else 0)
            present = pad[ni + 1, nj + 1]
            held = np.zeros(k.size, dtype=bool)
            # wall (not an exit): rest against it
            for q in np.flatnonzero(~present):
                held[q] = not _open(model, int(i[k[q]]), int(j[k[q]]), axis, side,
                                    x[k[q]], y[k[q]])
            # neighbour cell pushing back: rest in the crease
            if present.any():
                kp = k[present]
                gxn, gyn, _ = _grad(model, surf, x[kp], y[kp], ni[present], nj[present], t[kp])
                held[np.flatnonzero(present)] = (gxn if axis == 0 else gyn) * side > 0
            vel[k[held]] = 0.0
            pos[k[held]] = bnd[k[held]]
            hold[k[held]] |= 1 << axis
    return hold
