"""The point-mass plant against the MuJoCo plant (an independent physics engine), and the
MuJoCo plant as an FMU: built by `morphsurf build`, validated by fmpy, run in the master."""
from __future__ import annotations

import mujoco  # noqa: F401  (a dependency: a missing engine fails here, it is not skipped)
import numpy as np
import pytest
from fmpy.validation import validate_fmu  # noqa: E402

from orchestrator.cli.main import main as cli  # noqa: E402
from orchestrator.scenarios import system  # noqa: E402
from orchestrator.scenarios.schema import load  # noqa: E402
from tests.support import crossval as cv  # noqa: E402

_SAME = [s for s in cv.SCENES if s.same]


@pytest.mark.parametrize("scene", _SAME, ids=[s.name for s in _SAME])
def test_plants_agree_where_they_claim_the_same_physics(scene):
    """Sliding without rolling (frictionless spheres, a flat-bottomed box with Coulomb
    friction), a valley crossed both ways, a wall bounce on a two-axis tilt, two colliding
    disks: the largest distance between the trajectories over 5 s is within 1 % of the
    distance travelled."""
    r = cv.compare(scene)
    assert r["travelled"] > 5.0
    assert r["ratio"] <= 0.01, r


def test_rolling_sphere_differs_as_rolling_predicts():
    """A sphere with friction rolls: (5/7) g s/(1+s²) along the slope against the sliding
    point's g (s - mu)/(1+s²); the distances over 5 s have that ratio within 2 %."""
    scene = next(s for s in cv.SCENES if s.name.startswith("rolling"))
    point, mj = cv._blocks(scene)
    _, A, _ = cv.run_scene(point, scene)
    _, B, _ = cv.run_scene(mj, scene)
    s, mu = 8.0 / 40.0, 0.1
    ratio = (5.0 / 7.0) * s / (s - mu)
    got = np.linalg.norm(B[0, -1] - B[0, 0]) / np.linalg.norm(A[0, -1] - A[0, 0])
    assert got == pytest.approx(ratio, rel=0.02)


@pytest.fixture(scope="module")
def mujoco_t(tmp_path_factory):
    sc = load("prototype_t").with_overrides({"plant.model": "mujoco", "run.stop_time": 30.0})
    out = tmp_path_factory.mktemp("fmu_mj")
    assert cli(["build", "prototype_t", "--set", "plant.model='mujoco'", "--out", str(out)]) == 0
    return sc, {k: out / f"{n}.fmu" for k, n in (("plant", "MorphsurfPlant"),
                                                  ("actuators", "MorphsurfActuators"),
                                                  ("controller", "MorphsurfController"))}


def test_mujoco_plant_fmu_is_valid_and_runs_in_the_master(mujoco_t):
    """`morphsurf build` makes the MuJoCo plant FMU; fmpy's validate_fmu finds no problem;
    co-simulated with the T's actuators and controller it delivers the object through the
    exit like the in-process run of the same block (positions within 1e-9)."""
    sc, paths = mujoco_t
    assert validate_fmu(str(paths["plant"])) == []
    a = system.run(sc, mode="fmu", fmu_paths=paths, record_z=False)
    b = system.run(sc, mode="inprocess", record_z=False)
    assert a.status == b.status == "completed"
    assert a.metrics.delivered == b.metrics.delivered == 1
    assert np.max(np.abs(a.x - b.x)) <= 1e-9 and np.max(np.abs(a.y - b.y)) <= 1e-9
