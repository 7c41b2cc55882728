"""The tracker on the prototype T's U-turn: the in-process co-simulation of prototype_t (plant
core, lagging actuators, wave law) replayed through the virtual camera at the vision rate."""
from __future__ import annotations

import numpy as np

from hardware.vision import SurfaceGeometry, Tracker, VirtualCamera, default_view
from orchestrator.scenarios import system
from orchestrator.scenarios.schema import load


def test_tracker_follows_the_u_turn_and_sees_the_delivery():
    """At about 7 Hz (the control instant at or after each 1/7 s), with the actuators' real node
    heights: position within 1 mm of the plant's at every frame; velocity within 40 mm/s (speeds
    up to 350 mm/s) except in the 4 frames after a wall impact if the run has one (the plant's
    velocity jumping by more than 150 mm/s between two control instants: the run with 20 mm/s
    actuators hits the arm's south wall), where a constant-velocity filter at 7 Hz lags, within
    250 mm/s there; the same cells in the same order, from the west arm C(1,2) on;
    delivery through the stem's exit reported in the first frame after the
    plant's."""
    # the tracker is checked on the U-turn of the paper's point-mass model (the 3-D model
    # with a 20 mm disk delivers when the disk's edge, not its centre, reaches the exit)
    # and on lagging actuators, the run these bounds were set for (the scenario's default is the
    # firmware's motion law, under which this point reaches 640 mm/s and its velocity turns by
    # up to 132 mm/s between control instants without a wall, which a constant-velocity filter
    # at 7 Hz does not follow within 40 mm/s)
    sc = load("prototype_t").with_overrides({"run.stop_time": 3.0, "run.hold_time": 1.0,
                                             "plant.model": "paper", "objects.radius": 0.0,
                                             "plant.restitution": 1.0, "actuators.model": "lag"})
    r = system.run(sc, mode="inprocess")
    assert r.delivered[-1, 0]
    geom = SurfaceGeometry.from_scenario(sc)
    intr, pose = default_view(geom)
    cam = VirtualCamera(geom, intr, pose, seed=4)
    tr = Tracker(geom, intr, initial=np.column_stack([r.x0, r.y0]))
    np.testing.assert_array_equal(r.time, r.z_time)
    dv = np.hypot(np.diff(r.vx[:, 0]), np.diff(r.vy[:, 0]))
    impacts = r.time[1:][dv > 150.0]
    cells_true, cells_seen, t_plant, t_seen = [], [], None, None
    for k in range(int(3.0 * 7)):
        i = int(np.searchsorted(r.time, k / 7 - 1e-9))
        t, x, y, gone = r.time[i], r.x[i, 0], r.y[i, 0], bool(r.delivered[i, 0])
        cam.set_state(t, r.z[i], [[x, y]], visible=[not gone])
        ok, frame = cam.read()
        o = tr.update(frame, t, r.z[i]).by_id(0)
        if gone:
            t_plant = t if t_plant is None else t_plant
            if o.delivered and t_seen is None:
                t_seen = t
            continue
        assert o.status == "tracked"
        assert np.hypot(o.x - x, o.y - y) < 1.0, (t, o, x, y)
        after = np.any((impacts <= t + 1e-9) & (t < impacts + 4 / 7 - 1e-9))
        bound = 250.0 if after else 40.0
        assert np.hypot(o.vx - r.vx[i, 0], o.vy - r.vy[i, 0]) < bound, (t, o, r.vx[i, 0], r.vy[i, 0])
        c_true = tuple(int(v) + 1 for v in geom.grid.locate(x, y))
        for seq, c in ((cells_true, c_true), (cells_seen, o.cell)):
            if not seq or seq[-1] != c:
                seq.append(c)
    assert cells_true[0] == (1, 2) and len(cells_true) >= 2 and cells_seen == cells_true
    assert t_plant is not None and t_seen == t_plant
