"""Cross-validation of the point-mass plant against the MuJoCo plant on small scenes.

Each :class:`Scene` drives both plant blocks with the same height schedule and initial
state; :func:`compare` returns the largest distance between the two trajectories relative to
the distance travelled. Used by tests/test_crossval.py and benchmarks/crossval_plants.py.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from fmus.common.geometry import Grid, separable_heights
from fmus.surface_plant.block import PlantBlock

__all__ = ["Scene", "SCENES", "run_scene", "compare"]


@dataclass
class Scene:
    """A plant-level scene: structure, parameters, heights Z(t) and how to judge it.

    ``same`` is True where both models claim the same physics (the 1 % criterion applies);
    otherwise ``why`` says what differs."""

    name: str
    n: int
    m: int
    W: float
    heights: Callable[[float], np.ndarray]
    x0: list
    y0: list
    vx0: list
    vy0: list
    params: dict = field(default_factory=dict)
    shape: str = "sphere"
    T: float = 5.0
    h: float = 0.01
    same: bool = True
    why: str = ""
    mask: list | None = None
    exits: list = field(default_factory=list)


def _plane(n, m, W, dz1, dz2, base=5.0):
    Z = separable_heights(dz1, dz2, 1, 1)
    return Z - Z.min() + base


def _static(Z):
    return lambda t: Z


def _valley():
    Z = np.zeros((3, 2))
    for ja, y in enumerate((0.0, 20.0)):
        Z[0, ja] = 5.0 + 0.05 * y
        Z[1, ja] = Z[0, ja] - 0.2 * 10.0
        Z[2, ja] = Z[1, ja] + 0.3 * 10.0
    return Z


def _ridge():
    Z = np.zeros((3, 2))
    for ja, y in enumerate((0.0, 20.0)):
        Z[0, ja] = 5.0
        Z[1, ja] = 5.0 + 0.05 * 10.0
        Z[2, ja] = Z[1, ja] - 0.5 * 10.0
    return Z


def _rising(t):
    """A plane of slopes (-0.2, 0.1) rising with 0.5 g upwards."""
    Z = _plane(1, 1, 40.0, [8.0], [-4.0])
    return Z + 0.5 * 0.5 * 9.81 * t * t


def _rising_open(t):
    """The same rise on a 200 m cell: no wall within reach over 5 s."""
    Z = _plane(1, 1, 200.0, [40.0], [-20.0])
    return Z + 0.5 * 0.5 * 9.81 * t * t


def _tilting(t):
    """A cell tilting from level to a slope of 0.25 over 2 s, then held."""
    s = min(t / 2.0, 1.0)
    return _plane(1, 1, 40.0, [10.0 * s], [0.0], base=10.0)


_RISE_WALL = ("MuJoCo's drag (joint damping) acts on the absolute velocity, the point plant's on "
              "the sliding velocity: b·f_t adds to the normal force (5.8 % without walls); the "
              "wall impacts under g_eff = 1.5 g add the rest (5.0 % at b = 0; not explained)")
_TILT = ("the tilt's sudden stop throws the point up (f_t drops by more than g·h within a "
         "step); the sphere, in a soft contact, is thrown less")

SCENES = [
    Scene("slide, viscous (b = 0.1), two-axis tilt", 1, 1, 40.0, _static(_plane(1, 1, 40.0, [4.0], [2.0])),
          [10.0], [10.0], [0.5], [-0.3], {"b": 0.1}),
    Scene("slide, Coulomb mu = 0.2 (flat-bottomed box)", 1, 1, 40.0, _static(_plane(1, 1, 40.0, [14.0], [0.0])),
          [5.0], [20.0], [0.0], [0.0], {"b": 0.0, "mu_s": 0.2, "mu_k": 0.2}, shape="box"),
    Scene("crease both ways (valley A -> B -> A), inelastic", 2, 1, 10.0, _static(_valley()),
          [3.0], [10.0], [3.0], [0.2], {"b": 0.0, "crease": "inelastic", "radius": 0.02}),
    Scene("crease both ways (valley A -> B -> A), smooth", 2, 1, 10.0, _static(_valley()),
          [3.0], [10.0], [3.0], [0.2], {"b": 0.0}, same=False,
          why="a sphere in a sharp valley meets plane B with its normal speed and loses it "
              "(MuJoCo's plate contact is inelastic): the point plant's 'inelastic' crease"),
    Scene("wall bounce on a two-axis tilt (e = 1, r = 0.2)", 1, 1, 10.0,
          _static(_plane(1, 1, 10.0, [-1.5], [1.0])), [5.0], [5.0], [1.5], [0.8],
          {"b": 0.0, "radius": 0.2}),
    Scene("two disks colliding (r = 0.5, level)", 1, 1, 20.0, _static(np.full((2, 2), 5.0)),
          [4.0, 12.0], [10.0, 10.4], [2.0, -1.0], [0.0, 0.0], {"b": 0.0, "radius": 0.5}),
    Scene("ridge fast enough to fly over", 2, 1, 10.0, _static(_ridge()),
          [2.0], [10.0], [6.0], [0.0], {"b": 0.0}, same=False,
          why="a sphere pivots about the ridge edge before it leaves (a point leaves at once)"),
    Scene("surface rising at 0.5 g, no wall in reach, b = 0", 1, 1, 200.0, _rising_open,
          [100.0], [100.0], [0.0], [0.0], {"b": 0.0}, h=0.002),
    Scene("surface rising at 0.5 g under a sliding object", 1, 1, 40.0, _rising,
          [20.0], [20.0], [0.0], [0.0], {"b": 0.1}, h=0.002, same=False, why=_RISE_WALL),
    Scene("surface tilting under an object at rest", 1, 1, 40.0, _tilting,
          [20.0], [20.0], [0.0], [0.0], {"b": 0.1}, h=0.002, same=False, why=_TILT),
    Scene("rolling sphere (mu = 0.1) on a tilt of 0.2", 1, 1, 40.0,
          _static(_plane(1, 1, 40.0, [8.0], [0.0])), [5.0], [20.0], [0.0], [0.0],
          {"b": 0.0, "mu_s": 0.1, "mu_k": 0.1}, same=False,
          why="the sphere rolls without slipping: a = (5/7) g sin(a) cos(a) against the sliding "
              "point's g (sin a - mu cos a) cos(a)"),
]


def _blocks(scene: Scene):
    from fmus.surface_plant.mujoco_block import MujocoPlantBlock

    st = {"n": scene.n, "m": scene.m, "objects": len(scene.x0), "x0": scene.x0, "y0": scene.y0,
          "params": {"W": scene.W, "L": scene.W, "h_max": 1e-3, **scene.params},
          "mask": scene.mask, "exits": scene.exits, "shape": scene.shape}
    return PlantBlock(st), MujocoPlantBlock(st)


def run_scene(block, scene: Scene):
    """Run one block through a scene; returns times, positions (K, T, 2) and the wall time."""
    buf = block.start_values()
    g = Grid(scene.n, scene.m, scene.W, scene.W, scene.mask)
    ia, ja = g.node_index
    for k, (vx, vy) in enumerate(zip(scene.vx0, scene.vy0)):
        buf[block.index(f"obj[{k + 1}].vx0")] = vx
        buf[block.index(f"obj[{k + 1}].vy0")] = vy
    buf[block.group("z")] = scene.heights(0.0)[ia, ja]
    block.initialize(buf, 0.0)
    n = int(round(scene.T / scene.h))
    K = len(scene.x0)
    X = np.zeros((K, n + 1, 2))
    X[:, 0, 0], X[:, 0, 1] = buf[block.group("out_x")], buf[block.group("out_y")]
    t0 = time.perf_counter()
    for s in range(n):
        buf[block.group("z")] = scene.heights((s + 1) * scene.h)[ia, ja]
        block.step(buf, s * scene.h, scene.h)
        X[:, s + 1, 0], X[:, s + 1, 1] = buf[block.group("out_x")], buf[block.group("out_y")]
    return np.arange(n + 1) * scene.h, X, time.perf_counter() - t0


def compare(scene: Scene) -> dict:
    """Both plants through a scene: largest trajectory distance, distance travelled, ratio."""
    point, mj = _blocks(scene)
    t, A, ta = run_scene(point, scene)
    _, B, tb = run_scene(mj, scene)
    dev = float(np.max(np.linalg.norm(A - B, axis=2)))
    travelled = float(np.max(np.sum(np.linalg.norm(np.diff(A, axis=1), axis=2), axis=1)))
    return {"scene": scene.name, "same": scene.same, "max_dev": dev, "travelled": travelled,
            "ratio": dev / travelled if travelled > 0 else float("nan"),
            "end_point": A[:, -1].tolist(), "end_mujoco": B[:, -1].tolist(),
            "wall_point_s": ta, "wall_mujoco_s": tb, "why": scene.why,
            "flights": int(point.state.flights), "collisions": int(point.state.collisions)}
