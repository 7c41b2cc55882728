"""The surface plant on MuJoCo: the same variables as :class:`.block.PlantBlock`, with the
cells as kinematically driven plates (heavy free bodies whose pose and velocity are set
from the heights at every MuJoCo step), the objects as spheres or flat-bottomed
boxes with contact friction, walls as boxes along the outline (docs/physics.md)."""
from __future__ import annotations

import math

import numpy as np

from ..common.block import Block, BlockError, object_count
from ..common.geometry import non_planarity
from . import core
from .block import check_start_speeds, declare_objects_and_surface, plant_structure_model

__all__ = ["MujocoPlantBlock", "plate_pose", "SHAPES"]

SHAPES = ("sphere", "box")


def plate_pose(z1, z2, z3, z4, W, L):
    """Centre height, floor gradient and orientation (w, x, y, z quaternion) of the plate
    through four corner heights: the least-squares plane (exact for a flat cell; a warped
    cell gets its mean gradient and corners off the plate by ±|Z1 - Z2 + Z3 - Z4|/4).

    The plate's local x axis lies along (1, 0, gx) and its normal along (-gx, -gy, 1).
    Plain floats: called for every plate at every MuJoCo step."""
    gx = ((z2 - z1) + (z3 - z4)) / (2.0 * W)
    gy = ((z4 - z1) + (z3 - z2)) / (2.0 * L)
    zc = 0.25 * (z1 + z2 + z3 + z4)
    a = 1.0 / math.sqrt(1.0 + gx * gx + gy * gy)
    nx, ny, nz = -gx * a, -gy * a, a
    c = 1.0 / math.sqrt(1.0 + gx * gx)
    ex, ey_, ez = c, 0.0, gx * c
    # ey = n x ex
    yx, yy, yz = ny * ez - nz * ey_, nz * ex - nx * ez, nx * ey_ - ny * ex
    # rotation matrix R with columns ex, ey, n -> quaternion
    w = 0.5 * math.sqrt(max(0.0, 1.0 + ex + yy + nz))
    q = (w, (yz - ny) / (4 * w), (nx - ez) / (4 * w), (0.0 - yx) / (4 * w))
    qn = math.sqrt(sum(v * v for v in q))
    return zc, gx, gy, tuple(v / qn for v in q)


class MujocoPlantBlock(Block):
    """Objects on the surface simulated by MuJoCo: inputs z[Ia,Ja], outputs object states."""

    model_name = "MorphsurfPlant"
    #: a quarter of the natural period of the wall and object-pair contacts [s]
    TC = 0.005
    description = ("Objects on a morphing surface simulated by MuJoCo: cells as kinematically "
                   "driven plates, spheres or flat-bottomed boxes with contact friction and "
                   "viscous drag, walls on the outline, exits.")

    def __init__(self, structure: dict):
        super().__init__(structure)
        self.model0 = plant_structure_model(structure)
        g = self.model0.grid
        K = object_count(structure)
        self.K = K
        self.shape = structure.get("shape", "sphere")
        if self.shape not in SHAPES:
            raise BlockError(f"shape must be one of {SHAPES}, got {self.shape!r}")
        self.declare("mujoco", docs={
            "b": "viscous drag b (F = -b v, 3-D)",
            "mu_s": "static friction coefficient (MuJoCo has one coefficient: mu_k is used)",
            "mu_k": "contact friction coefficient", "h_max": "MuJoCo time step (largest)",
            "restitution": "wall restitution (1: elastic; set through the contact damping)",
            "radius": "object radius (0: 2 % of the smaller cell side, MuJoCo needs a size)"})
        declare_objects_and_surface(
            self, structure, g, K, centre=" of the centre", height="height of the object's lowest point",
            impacts="number of wall contacts begun so far")
        self._ia, self._ja = g.node_index
        self._ci, self._cj = g.cell_index

    # --- model ------------------------------------------------------------------------------
    def _xml(self, W, L, gr, b, mass, mu, r, h, e, stroke, collide):
        g = self.model.grid
        t = 0.1 * min(W, L)  # plate thickness
        wall_h = 4.0 * stroke + 10 * r
        # walls and object pairs: soft contacts whose damping ratio zeta sets the restitution,
        # e = exp(-zeta·pi/sqrt(1 - zeta²)) for a linear spring-damper (zeta >= 0.02: stable)
        # (MuJoCo's direct form solref = (-stiffness, -damping): a_ref = -b·v - k·r)
        le = np.log(max(e, 1e-6))
        zeta = -le / np.sqrt(np.pi ** 2 + le * le)
        w0 = 2.0 * np.pi / (4.0 * self.TC)
        ref = f"{-float(w0 * w0)!r} {-float(2.0 * zeta * w0)!r}"
        parts = [f'<mujoco model="morphsurf"><option timestep="{h!r}" gravity="0 0 {-gr!r}" '
                 f'integrator="implicitfast" cone="elliptic" impratio="10"/>',
                 '<default><geom solref="0.004 1" solimp="0.95 0.99 0.001"/></default><worldbody>']
        for k, (x0, y0, x1, y1) in enumerate(self._wall_segments(W, L)):
            cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
            hx = max(abs(x1 - x0) / 2, 0.0) + (t / 2 if x0 == x1 else 0.0)
            hy = max(abs(y1 - y0) / 2, 0.0) + (t / 2 if y0 == y1 else 0.0)
            # the wall's face lies on the outline: shift it outwards by half its thickness
            ox, oy = self._wall_out[k]
            parts.append(f'<geom name="wall{k}" type="box" pos="{cx + ox * t / 2!r} {cy + oy * t / 2!r} '
                         f'{wall_h / 2 - stroke!r}" size="{hx!r} {hy!r} {wall_h / 2 + stroke!r}" '
                         f'friction="0 0 0" contype="1" conaffinity="2" priority="1" '
                         f'solref="{ref}"/>')
        for k in range(self.K):
            if self.shape == "sphere":
                geom = f'type="sphere" size="{r!r}"'
            else:
                geom = f'type="box" size="{r!r} {r!r} {r / 2!r}"'
            cond = 3 if mu > 0 else 1
            parts.append(f'<body name="obj{k}" pos="0 0 {(2 * k + 2) * stroke!r}"><freejoint/>'
                         f'<geom name="g{k}" {geom} mass="{mass!r}" friction="{mu!r} 0 0" '
                         f'condim="{cond}" contype="2" conaffinity="1"/></body>')
        # plates: free bodies after the objects (qpos/qvel of objects first), posed with
        # their velocity at the start of every step (MuJoCo's contacts with mocap bodies miss
        # the plate's velocity); weightless (gravcomp) and heavy, so that within a step they
        # move at that velocity (an object's contact changes it by ~1e-6 relative)
        M = 1e6 * mass * max(1, self.K)
        for (I, J) in g.cells:
            parts.append(f'<body name="plate{I}_{J}" pos="{(I - 0.5) * W!r} {(J - 0.5) * L!r} 0" '
                         f'gravcomp="1"><freejoint/>'
                         f'<geom type="box" size="{W / 2!r} {L / 2!r} {t / 2!r}" pos="0 0 {-t / 2!r}" '
                         f'mass="{M!r}" friction="0 0 0" contype="1" conaffinity="2"/></body>')
        parts.append("</worldbody>")
        if collide and self.K > 1:
            # object pairs with their own contact (restitution through the damping ratio)
            parts.append("<contact>")
            for a in range(self.K):
                for c in range(a + 1, self.K):
                    parts.append(f'<pair geom1="g{a}" geom2="g{c}" condim="1" '
                                 f'solref="{ref}" solimp="0.95 0.99 0.001"/>')
            parts.append("</contact>")
        parts.append("</mujoco>")
        return "".join(parts)

    def _wall_segments(self, W, L):
        """Outline segments that are not exits: (x0, y0, x1, y1) with the outward normal."""
        g = self.model.grid
        pad = self.model.pad
        segs, out = [], []
        for (I, J) in g.cells:
            i, j = I - 1, J - 1
            for side, (di, dj) in (("W", (-1, 0)), ("E", (1, 0)), ("S", (0, -1)), ("N", (0, 1))):
                if pad[i + di + 1, j + dj + 1]:
                    continue
                opens = sorted(self.model._exit_table.get((i, j, side), ()))
                lo = 0.0
                pieces = []
                for a, b_ in opens:
                    if a > lo:
                        pieces.append((lo, a))
                    lo = max(lo, b_)
                if lo < 1.0:
                    pieces.append((lo, 1.0))
                for a, b_ in pieces:
                    if side in ("W", "E"):
                        x = (i + (side == "E")) * W
                        segs.append((x, (j + a) * L, x, (j + b_) * L))
                        out.append((di, 0))
                    else:
                        y = (j + (side == "N")) * L
                        segs.append(((i + a) * W, y, (i + b_) * W, y))
                        out.append((0, dj))
        self._wall_out = out
        return segs

    def initialize(self, buf: np.ndarray, t0: float) -> None:
        try:
            import mujoco  # noqa: PLC0415 (only this plant needs it)
        except ImportError as e:  # the same line in every host (orchestrator.cosim.errors.require)
            raise BlockError("plant.model = 'mujoco' needs the 'mujoco' extra (no module 'mujoco'): "
                             "pip install 'morphsurf[mujoco]'") from e

        self.mj = mujoco
        W, L, gr, b, mass, mu, _, h, e, r_given = (
            self.param(buf, k) for k in ("W", "L", "g", "b", "mass", "mu_k", "mu_s", "h_max",
                                         "restitution", "radius"))
        r = r_given or 0.02 * min(W, L)
        if 2 * r >= min(W, L):
            raise BlockError(f"parameter radius must be less than half the cell size, got {r!r}")
        try:
            self.model = plant_structure_model(self.structure, W, L, core.PlantParams(g=gr, radius=r))
        except ValueError as err:
            raise BlockError(str(err)) from None
        self.W, self.L, self.r, self.h, self.b = W, L, r, h, b
        g = self.model.grid
        self.Z = np.zeros((g.n + 1, g.m + 1))
        self._zs = self.group("z")
        self.Z[self._ia, self._ja] = buf[self._zs]
        stroke = max(1e-3 * min(W, L), float(np.max(np.abs(self.Z))), 0.1 * min(W, L))
        self.mjm = mujoco.MjModel.from_xml_string(self._xml(W, L, gr, b, mass, mu, r, h, e, stroke, r_given > 0))
        # viscous drag -b·v on the centre (the paper's b_f): joint damping on the free joint's
        # translational DOFs (rotation undamped)
        self.mjm.dof_damping[:] = 0.0
        for k in range(self.K):
            self.mjm.dof_damping[6 * k:6 * k + 3] = b
        self.mjd = mujoco.MjData(self.mjm)
        self._plate_geoms = [int(self.mjm.body_geomadr[mujoco.mj_name2id(
            self.mjm, mujoco.mjtObj.mjOBJ_BODY, f"plate{I}_{J}")]) for I, J in self.model.grid.cells]
        # the plates grow with their tilt: a bounding radius that covers any tilt
        self.mjm.geom_rbound[self._plate_geoms] = 2.0 * np.hypot(W, L)
        self._pq, self._pv = 7 * self.K, 6 * self.K
        self._set_plates(self._poses(self.Z))
        x0 = buf[self.group("x0")]
        y0 = buf[self.group("y0")]
        try:
            st = core.initial_state(self.model, x0, y0)  # validates and clamps like the point plant
        except ValueError as err:
            raise BlockError(str(err)) from None
        check_start_speeds(self, buf)
        vx0, vy0 = buf[self.group("vx0")], buf[self.group("vy0")]
        self.active = np.ones(self.K, dtype=bool)
        self.t_del = np.full(self.K, np.nan)
        self.lowest = r if self.shape == "sphere" else r / 2
        for k in range(self.K):
            i, j = int(st.ci[k]), int(st.cj[k])
            zc, gx, gy, q = plate_pose(*self._corners(self.Z, i, j), W, L)
            zs = zc + gx * (st.x[k] - (i + 0.5) * W) + gy * (st.y[k] - (j + 0.5) * L)
            n = np.array([-gx, -gy, 1.0]) / np.sqrt(1 + gx * gx + gy * gy)
            c = np.array([st.x[k], st.y[k], zs]) + self.lowest * n
            self.mjd.qpos[7 * k:7 * k + 3] = c
            self.mjd.qpos[7 * k + 3:7 * k + 7] = q if self.shape == "box" else (1, 0, 0, 0)
            self.mjd.qvel[6 * k:6 * k + 3] = (vx0[k], vy0[k], gx * vx0[k] + gy * vy0[k])
        mujoco.mj_forward(self.mjm, self.mjd)
        self._wall_ids = {mujoco.mj_name2id(self.mjm, mujoco.mjtObj.mjOBJ_GEOM, f"wall{k}")
                          for k in range(len(self._wall_out))}
        self._obj_geom = {int(self.mjm.body_geomadr[mujoco.mj_name2id(self.mjm, mujoco.mjtObj.mjOBJ_BODY,
                                                                       f"obj{k}")]): k
                          for k in range(self.K)}
        self._touch = set()
        self._exit_pos = {}
        self.impacts = 0
        self._out = {k: self.group("out_" + k) for k in
                     ("x", "y", "vx", "vy", "z", "delivered", "t_delivered")}
        self._np = self.group("np")
        self._imax = self.index("max_nonplanarity")
        self._iimp = self.index("impacts")
        self.t = t0
        self._write(buf)

    def state_arrays(self) -> dict[str, np.ndarray]:
        d = self.mjd
        ex = np.array([self._exit_pos.get(k, (np.nan, np.nan)) for k in range(self.K)], float)
        touch = np.array(sorted(self._touch), np.int64).reshape(-1)
        return {"qpos": d.qpos, "qvel": d.qvel, "qacc_warmstart": d.qacc_warmstart,
                "time": np.array([d.time, self.t]), "Z": self.Z, "active": self.active,
                "t_del": self.t_del, "exit_pos": ex, "impacts": np.array([self.impacts], np.int64),
                "n_touch": np.array([touch.size // 2], np.int64),
                "touch": np.concatenate([touch, np.zeros(2 * len(self._wall_ids) * self.K - touch.size,
                                                         np.int64)])}

    def _load_state(self, a: dict[str, np.ndarray], reached=None) -> None:
        nt = int(a["n_touch"][0])
        if not (0 <= nt <= a["touch"].size // 2) or a["impacts"][0] < 0 \
                or any(np.isnan(a[k]).any() for k in ("qpos", "qvel", "qacc_warmstart", "time", "Z")):
            raise ValueError("MuJoCo plant state out of range (NaN or bad counts)")
        if (np.abs(a["Z"]) > self.input_limit).any():
            raise ValueError(f"plant heights beyond the inputs' limit of {self.input_limit:g}")
        if reached is not None:
            # the outputs are the state's; a wall contact starts an impact at most once per
            # wall, object and MuJoCo substep (at most (t - t0)/timestep + 1 of them a step)
            imp = int(a["impacts"][0])
            if float(reached.buf[self._iimp]) != imp:
                raise ValueError(f"plant output impacts = {float(reached.buf[self._iimp]):g} and state {imp} disagree")
            subs = reached.steps + (reached.t - reached.t0) / float(self.mjm.opt.timestep)
            top = subs * max(1, len(self._wall_ids)) * self.K
            if imp > top:
                raise ValueError(f"plant impacts = {imp} is beyond the {top:.3g} contacts the "
                                 f"{reached.steps} steps could start")
            if not reached.t0 <= float(a["time"][1]) <= reached.t:
                raise ValueError(f"plant time {float(a['time'][1])!r} is outside the run's [{reached.t0!r}, {reached.t!r}]")
        d = self.mjd
        d.qpos[:], d.qvel[:], d.qacc_warmstart[:] = a["qpos"], a["qvel"], a["qacc_warmstart"]
        d.time, self.t = float(a["time"][0]), float(a["time"][1])
        self.Z = a["Z"].copy()
        self.active, self.t_del = a["active"].copy(), a["t_del"].copy()
        self._exit_pos = {k: (float(a["exit_pos"][k, 0]), float(a["exit_pos"][k, 1]))
                          for k in np.flatnonzero(~self.active)}
        self.impacts = int(a["impacts"][0])
        pairs = a["touch"][:2 * nt].reshape(-1, 2)
        self._touch = {(int(p), int(q)) for p, q in pairs}

    @staticmethod
    def _corners(Z, i, j):
        return Z[i, j], Z[i + 1, j], Z[i + 1, j + 1], Z[i, j + 1]

    def _poses(self, Z):
        """Plate poses (qpos rows: centre, quaternion) from the heights, and resize each
        plate's top face so that its floor projection covers its cell (exact along x; along
        y to within L·|gx·gy|/2)."""
        gs = self.mjm.geom_size
        P = np.empty((len(self._plate_geoms), 7))
        for k, (I, J) in enumerate(self.model.grid.cells):
            zc, gx, gy, q = plate_pose(*self._corners(Z, I - 1, J - 1), self.W, self.L)
            P[k, :3] = ((I - 0.5) * self.W, (J - 0.5) * self.L, zc)
            P[k, 3:] = q
            gid = self._plate_geoms[k]
            sx = math.sqrt(1.0 + gx * gx)
            gs[gid, 0] = 0.5 * self.W * sx
            # the plate's y axis n x ex has floor-y component sqrt(1+gx²)/sqrt(1+gx²+gy²)
            gs[gid, 1] = 0.5 * self.L * math.sqrt(1.0 + gx * gx + gy * gy) / sx
        return P

    def _set_plates(self, P0, P1=None, dt=None):
        """Plates at poses P0, moving to P1 over dt (their velocity, which the contacts see:
        linear in world axes, angular in the plate's frame, MuJoCo's free-joint convention:
        the rotation vector of conj(q0)·q1 over dt)."""
        nq, nv = self._pq, self._pv
        self.mjd.qpos[nq:] = P0.ravel()
        if P1 is None:
            self.mjd.qvel[nv:] = 0.0
            return
        V = np.zeros((P0.shape[0], 6))
        V[:, 2] = (P1[:, 2] - P0[:, 2]) / dt
        w0, v0 = P0[:, 3], -P0[:, 4:7]  # conj(q0)
        w1, v1 = P1[:, 3], P1[:, 4:7]
        w = w0 * w1 - np.sum(v0 * v1, axis=1)
        cr = np.empty_like(v0)  # v0 x v1 (np.cross costs ~100 µs on these small arrays)
        cr[:, 0] = v0[:, 1] * v1[:, 2] - v0[:, 2] * v1[:, 1]
        cr[:, 1] = v0[:, 2] * v1[:, 0] - v0[:, 0] * v1[:, 2]
        cr[:, 2] = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
        v = w0[:, None] * v1 + w1[:, None] * v0 + cr
        sgn = np.where(w < 0, -1.0, 1.0)  # the shorter way round
        w, v = w * sgn, v * sgn[:, None]
        nrm = np.sqrt(np.einsum("ij,ij->i", v, v))
        ang = 2.0 * np.arctan2(nrm, w)
        f = np.where(nrm > 0, ang / np.where(nrm > 0, nrm, 1.0), 2.0)
        V[:, 3:] = v * f[:, None] / dt
        self.mjd.qvel[nv:] = V.ravel()

    def step(self, buf: np.ndarray, t: float, h: float) -> None:
        mj = self.mj
        Z1 = self.Z.copy()
        Z1[self._ia, self._ja] = buf[self._zs]
        n = max(1, int(np.ceil(h / self.h - 1e-9)))
        self.mjm.opt.timestep = h / n
        moving = not np.array_equal(Z1, self.Z)
        if moving:
            # the plates start the step at the pose of its start with the velocity that
            # reaches the pose of its end (centre heights linear, as the node heights; the
            # rotation at a constant rate); top faces sized for the end pose
            Pa = self._poses(self.Z)
            self._set_plates(Pa, self._poses(Z1), h)
            for s in range(n):
                mj.mj_step(self.mjm, self.mjd)
                self._contacts()
        else:
            self._set_plates(self._poses(Z1))
            mj.mj_step(self.mjm, self.mjd, n)
            self._contacts()
        self.Z = Z1
        self.t = t + h
        self._deliver(t + h)
        self._write(buf)

    def _contacts(self):
        d = self.mjd
        if d.ncon == 0:
            self._touch = set()
            return
        g1 = d.contact.geom1[:d.ncon]
        g2 = d.contact.geom2[:d.ncon]
        now = set()
        for a, b in zip(g1.tolist(), g2.tolist()):
            if a in self._wall_ids and b in self._obj_geom:
                now.add((a, b))
            elif b in self._wall_ids and a in self._obj_geom:
                now.add((b, a))
        self.impacts += len(now - self._touch)
        self._touch = now

    def _deliver(self, t):
        """An object whose centre passes its cell's bound on the outline where an exit is open
        to its size (the point plant's rule), or that left the surface, is delivered; it is
        then parked below the surface without contacts."""
        q = self.mjd.qpos
        g = self.model.grid
        lo_x, hi_x, lo_y, hi_y = self.model.bounds
        for k in np.flatnonzero(self.active):
            x, y = float(q[7 * k]), float(q[7 * k + 1])
            gone = not g.inside(np.array([x]), np.array([y]))[0]
            if not gone:
                ci, cj = g.locate_present(np.array([x]), np.array([y]))
                i, j = int(ci[0]), int(cj[0])
                for axis, pos, lo, hi in ((0, x, lo_x[i, j], hi_x[i, j]), (1, y, lo_y[i, j], hi_y[i, j])):
                    for side, past in ((-1, pos < lo), (1, pos > hi)):
                        if past and core._open(self.model, i, j, axis, side, x, y):
                            gone = True
            if gone:
                self.active[k] = False
                self.t_del[k] = t
                self._exit_pos[k] = (x, y)
                for gid, kk in self._obj_geom.items():
                    if kk == k:
                        self.mjm.geom_contype[gid] = 0
                        self.mjm.geom_conaffinity[gid] = 0
        for k in np.flatnonzero(~self.active):
            ex, ey = self._exit_pos[k]
            self.mjd.qpos[7 * k:7 * k + 3] = (ex, ey, -100.0 * max(self.W, self.L))
            self.mjd.qvel[6 * k:6 * k + 6] = 0.0

    def _write(self, buf: np.ndarray) -> None:
        o = self._out
        q, v = self.mjd.qpos, self.mjd.qvel
        K = self.K
        x = q[0:7 * K:7].copy()
        y = q[1:7 * K:7].copy()
        z = q[2:7 * K:7].copy()
        # report the contact point (centre minus the lowest-point offset along the normal of
        # the plate below), the point plant's position
        ci, cj = self.model.grid.locate_present(x, y)
        for k in range(K):
            _, gx, gy, _ = plate_pose(*self._corners(self.Z, int(ci[k]), int(cj[k])), self.W, self.L)
            nrm = np.sqrt(1.0 + gx * gx + gy * gy)
            x[k] += self.lowest * gx / nrm
            y[k] += self.lowest * gy / nrm
            z[k] -= self.lowest / nrm
        for k, (ex, ey) in self._exit_pos.items():
            x[k], y[k] = ex, ey
        buf[o["x"]] = x
        buf[o["y"]] = y
        buf[o["vx"]] = np.where(self.active, v[0:6 * K:6], 0.0)
        buf[o["vy"]] = np.where(self.active, v[1:6 * K:6], 0.0)
        buf[o["z"]] = z
        buf[o["delivered"]] = ~self.active
        buf[o["t_delivered"]] = np.where(self.active, -1.0, self.t_del)
        npl = non_planarity(self.Z)[self._ci, self._cj]
        buf[self._np] = npl
        buf[self._imax] = npl.max()
        buf[self._iimp] = self.impacts

