"""What the surface can do: a receding-horizon optimiser (model-predictive control) over the
separable height profile, solved with OSQP at every control period, run in-process as the
controller of a co-simulation (docs/control.md, "The optimiser").

Each sample it plans the columns' and rows' height differences over a horizon of ``STEPS``
steps on the objects' predicted motion (the paper model along each axis, linearised in the
slope at the share's secant, viscous friction exact, the actuators' first-order lag), with
the stroke span of each axis's profile (fixed shares, or ``whole``: the two spans sharing the
stroke), and minimises the squared distances of the objects to the reference cell over the
horizon plus those of their friction endpoints x + v/b at its end. Which line an object is on
at each step comes from the previous plan's prediction (one convex QP per sample). The first
step's differences are sent. Not a law for the controller FMU: it needs OSQP (extra
``design``) and a few ms a sample.
"""
from __future__ import annotations

import math

import numpy as np

from fmus.controller import core
from fmus.controller.block import ControllerBlock
from orchestrator.cosim import registry
from orchestrator.cosim.inprocess import BlockComponent

__all__ = ["STEPS", "MpcPlanner", "MpcControllerBlock", "horizon_of"]

#: steps of the plan
STEPS = 12
#: weight of the friction endpoints' distance at the horizon's end, against one step's
TERMINAL = 20.0
#: weight of the differences (per unit share, squared) against the distances (per cell)
EFFORT = 1e-3
#: the objects are steered to the reference cell less this many cells on each side
MARGIN = 0.25


def horizon_of(g: float, W: float, b: float, share: float) -> float:
    """The plan's horizon [s]: 2/b where friction dominates, else four times the time
    sqrt(W/A) a cell takes at the share's acceleration A (the shorter)."""
    A = g * (share / W) / (1 + (share / W) ** 2)
    t_dyn = 4.0 * math.sqrt(W / A)
    return min(2.0 / b, t_dyn) if b > 0 else t_dyn


class MpcPlanner:
    """The QP of one sample, for a grid and the law's parameters (see the module doc)."""

    def __init__(self, grid, p: core.ControlParams, whole: bool = False):
        self.grid, self.p, self.whole = grid, p, whole
        self.b = p.b / p.mass
        self.share = (p.a * p.stroke, (1.0 - p.a) * p.stroke)
        self.H = STEPS
        self.dt = horizon_of(p.g, min(grid.W, grid.L), self.b, min(self.share)) / STEPS
        b, dt = self.b, self.dt
        e = math.exp(-b * dt) if b > 0 else 1.0
        phi = (1 - e) / b if b > 0 else dt                  # v gain of a held acceleration
        psi = (dt - phi) / b if b > 0 else 0.5 * dt * dt    # x gain of it
        # position at the end of step t (1..H) from a unit acceleration held over step s (0..H-1)
        # and from the initial velocity
        H = self.H
        self.P = np.zeros((H, H))
        for s in range(H):
            x, v = psi, phi
            self.P[s, s] = x
            for t in range(s + 1, H):
                x, v = x + phi * v, e * v
                self.P[t, s] = x
        self.Pv = np.array([phi * (1 - e ** (t + 1)) / (1 - e) if b > 0 else dt * (t + 1) for t in range(H)])
        # velocity at the end of step t from a unit acceleration over step s, and from v0
        self.V = np.array([[phi * e ** (t - s) if s <= t else 0.0 for s in range(H)] for t in range(H)])
        self.ve = e ** (np.arange(H) + 1)
        # the actuators' lag over a step: d_act' = al·d_act + (1 - al)·u
        self.al = math.exp(-dt / p.tau) if p.tau > 0 else 0.0
        self.prev = None   # the previous plan: (n + m, H) differences
        self.last_lines = None

    def _axis(self, pos, vel, count, r, W, share, g, hat, plan_prev):
        """Predicted lines (K, H) of the objects along one axis from the previous plan."""
        H = self.H
        K = pos.shape[0]
        kap = (g * (share / W) / (1 + (share / W) ** 2)) / share   # secant: exact at the share
        lines = np.empty((K, H), int)
        x, v = pos.copy(), vel.copy()
        b = self.b
        e = math.exp(-b * self.dt) if b > 0 else 1.0
        phi = (1 - e) / b if b > 0 else self.dt
        psi = (self.dt - phi) / b if b > 0 else 0.5 * self.dt ** 2
        for t in range(H):
            li = np.clip((x // W).astype(int), 0, count - 1)
            lines[:, t] = li
            d = plan_prev[:, t] if plan_prev is not None else hat
            a = kap * d[li]
            x, v = x + phi * v + psi * a, e * v + phi * a
            # elastic walls fold the prediction back
            lo, hi = 0.0, count * W
            x, v = np.where(x < lo, 2 * lo - x, x), np.where(x < lo, -v, v)
            x, v = np.where(x > hi, 2 * hi - x, x), np.where(x > hi, -v, v)
        return lines, kap

    def solve(self, x, y, vx, vy, hat1, hat2):
        """The plan's differences (n + m, STEPS) from the objects' states
        row-major lines
        (columns, then rows)."""
        import osqp
        from scipy import sparse

        g, p, H = self.p.g, self.p, self.H
        n, m = self.grid.n, self.grid.m
        nl = n + m
        nu = nl * H                      # u[l, t] at column l*H + t
        K = x.shape[0]
        I, J = p.Ir - 1, p.Jr - 1
        prev = self.prev
        al = self.al
        # actual difference at step s = al^(s+1)·hat + sum_{j<=s} lagw[s, j]·u_j (per line)
        sj = np.arange(H)
        lagw = np.where(sj[None, :] <= sj[:, None], (1 - al) * al ** np.maximum(sj[:, None] - sj[None, :], 0), 0.0)
        decay = al ** (sj + 1)
        n_e, n_f, n_z = 2 * K * H, 2 * K * H, 2 * 2 * H
        N = nu + n_e + n_f + n_z
        A_rows, lo_b, hi_b = [], [], []

        def row_block(dense_u, slack_cols, slack_val):
            blk = np.zeros((dense_u.shape[0], N))
            blk[:, :nu] = dense_u
            if slack_cols is not None:
                blk[np.arange(dense_u.shape[0]), slack_cols] = slack_val
            return blk

        for ax, (pos, vel, count, r, W, share, hat, off) in enumerate(
                ((x, vx, n, I, self.grid.W, self.share[0], hat1, 0),
                 (y, vy, m, J, self.grid.L, self.share[1], hat2, n))):
            pp = None if prev is None else np.hstack([prev[off:off + count, 1:], prev[off:off + count, -1:]])
            lines, kap = self._axis(pos, vel, count, r, W, share, g, hat, pp)
            lo, hi = r * W, (r + 1) * W
            m_in = MARGIN * W
            for k in range(K):
                Cx = np.zeros((H, nu))                 # x at the end of step t, per u
                Cf = np.zeros((H, nu))                 # its friction endpoint x + v/b
                base_x = pos[k] + self.Pv * vel[k]
                base_f = base_x + (self.ve * vel[k] / self.b if self.b > 0 else 0.0)
                for li in np.unique(lines[k]):
                    msk = (lines[k] == li).astype(float)
                    Pl = kap * self.P * msk[None, :]
                    Vl = (kap / self.b) * self.V * msk[None, :] if self.b > 0 else 0.0 * Pl
                    cols = slice((off + li) * H, (off + li + 1) * H)
                    Cx[:, cols] += Pl @ lagw
                    Cf[:, cols] += (Pl + Vl) @ lagw
                    base_x = base_x + Pl @ (decay * hat[li])
                    base_f = base_f + (Pl + Vl) @ (decay * hat[li])
                ecol = nu + (ax * K + k) * H + sj
                fcol = nu + n_e + (ax * K + k) * H + sj
                for sgn, bound in ((1.0, hi - m_in), (-1.0, -(lo + m_in))):
                    A_rows.append(row_block(sgn * Cx, ecol, -1.0))
                    lo_b.append(np.full(H, -np.inf))
                    hi_b.append(bound - sgn * base_x)
                    if self.b > 0:
                        A_rows.append(row_block(sgn * Cf, fcol, -1.0))
                        lo_b.append(np.full(H, -np.inf))
                        hi_b.append(bound - sgn * base_f)
            # the span of each step's profile: zmin <= z_j <= zmax, z_j = -sum_{i<j} u_i
            for t in range(H):
                zi = nu + n_e + n_f + (ax * H + t) * 2
                Z = np.zeros((count + 1, nu))
                for j in range(1, count + 1):
                    Z[j, [(off + i) * H + t for i in range(j)]] = -1.0
                for sgn, zcol in ((1.0, zi), (-1.0, zi + 1)):
                    A_rows.append(row_block(sgn * Z, np.full(count + 1, zcol), -sgn))
                    lo_b.append(np.full(count + 1, -np.inf))
                    hi_b.append(np.zeros(count + 1))
                if not self.whole:
                    blk = np.zeros((1, N))
                    blk[0, zi] = 1.0
                    blk[0, zi + 1] = -1.0
                    A_rows.append(blk)
                    lo_b.append(np.array([-np.inf]))
                    hi_b.append(np.array([self.share[ax]]))
        if self.whole:
            for t in range(H):
                blk = np.zeros((1, N))
                for ax in range(2):
                    zi = nu + n_e + n_f + (ax * H + t) * 2
                    blk[0, zi] = 1.0
                    blk[0, zi + 1] = -1.0
                A_rows.append(blk)
                lo_b.append(np.array([-np.inf]))
                hi_b.append(np.array([p.stroke]))
        # bounds: every difference within the stroke (share), slacks >= 0
        lim = np.repeat(np.where(np.arange(nl) < n, self.share[0], self.share[1]), H)
        if self.whole:
            lim[:] = p.stroke
        box_lo = np.concatenate([-lim, np.zeros(n_e + n_f)])
        box_hi = np.concatenate([lim, np.full(n_e + n_f, np.inf)])
        A = sparse.vstack([sparse.csr_matrix(np.vstack(A_rows)),
                           sparse.eye(nu + n_e + n_f, N, format="csr")]).tocsc()
        lo_all = np.concatenate(lo_b + [box_lo])
        hi_all = np.concatenate(hi_b + [box_hi])
        diag = np.zeros(N)
        wpos = 1.0 / (min(self.grid.W, self.grid.L) ** 2)
        diag[:nu] = EFFORT / (min(self.share) ** 2)
        diag[nu:nu + n_e] = wpos
        diag[nu + n_e:nu + n_e + n_f] = TERMINAL * wpos / H
        diag[nu + n_e + n_f:] = 1e-9
        prob = osqp.OSQP()
        prob.setup(sparse.diags(diag).tocsc(), np.zeros(N), A, lo_all, hi_all, verbose=False,
                   eps_abs=1e-4, eps_rel=1e-4, max_iter=4000, polishing=False)
        if prev is not None:
            x0 = np.zeros(N)
            x0[:nu] = np.hstack([prev[:, 1:], prev[:, -1:]]).ravel()
            prob.warm_start(x=x0)
        res = prob.solve(raise_error=False)
        if res.x is None or not np.all(np.isfinite(res.x)):
            u = np.zeros((nl, H)) if prev is None else np.hstack([prev[:, 1:], prev[:, -1:]])
        else:
            u = res.x[:nu].reshape(nl, H)
        self.prev = u
        self.status = res.info.status
        return u


class MpcControllerBlock(ControllerBlock):
    """The controller FMU's block with the optimiser in place of its law (same variables and
    parameters, the same sampling, actuator estimate and output)."""

    whole = False

    def initialize(self, buf, t0):
        super().initialize(buf, t0)
        self.planner = MpcPlanner(self.grid, self.params, whole=self.whole)
        self._estimate = True
        self._k = 0
        self.solves = 0

    def step(self, buf, t, h):
        if not self.sampler.due(t):
            return
        i, p = self._in, self.params
        if self._last is not None:
            self.z_hat = core.actuator_model_step(self.z_hat, self._last[1], t - self._last[0],
                                                  self.tau, self.v_max, p.stroke)
        act = buf[i["delivered"]] < 0.5
        zh = self.z_hat
        h1, h2 = zh[:-1, 0] - zh[1:, 0], zh[0, :-1] - zh[0, 1:]
        pl = self.planner
        every = max(1, round(pl.dt / self.sampler.period / 2))
        if self._k % every == 0 or pl.prev is None:
            u = pl.solve(buf[i["x"]][act], buf[i["y"]][act], buf[i["vx"]][act], buf[i["vy"]][act], h1, h2)
            self._u0 = u[:, 0].copy()
            self.solves += 1
        self._k += 1
        n = self.grid.n
        d1, d2 = self._u0[:n], self._u0[n:]
        zc = np.concatenate(([0.0], -np.cumsum(d1)))
        zr = np.concatenate(([0.0], -np.cumsum(d2)))
        Z = (zc - zc.min())[:, None] + (zr - zr.min())[None, :]
        Z = np.clip(Z, 0.0, p.stroke)
        d1, d2 = Z[:-1, 0] - Z[1:, 0], Z[0, :-1] - Z[0, 1:]
        self._publish(buf, t, Z, d1, d2)


class _WholeBlock(MpcControllerBlock):
    whole = True


@registry.register("controller_mpc")
def _mpc(ctx: dict) -> BlockComponent:
    return BlockComponent(MpcControllerBlock(ctx["structure"]), "controller")


@registry.register("controller_mpc_whole")
def _mpc_whole(ctx: dict) -> BlockComponent:
    return BlockComponent(_WholeBlock(ctx["structure"]), "controller")
