"""Tracker on rendered frames of the prototype T: positions on raised tilted cells, identity
through a crossing, lost and re-acquired, delivery through the exit, dropped frames, velocity."""
from __future__ import annotations

import numpy as np
import pytest
from vision_scene import tilted

from hardware.vision import FlatHomography, Tracker, TrackerConfig, VirtualCamera, VisionError, intersect_surface
from hardware.vision.assignment import assign


def test_ray_surface_intersection_is_exact(geom):
    """Points on flat and on non-flat (bilinear) cells, seen from a camera: the intersection of
    the ray through each point returns the point (reference: the point itself, 1e-9 mm)."""
    rng = np.random.default_rng(0)
    Z = rng.uniform(0, 100, (4, 3))                      # arbitrary, non-flat cells
    cam = np.array([375.0, -100.0, 1060.0])
    cells = [(2, 2), (1, 2), (3, 2), (2, 1)]
    for I, J in cells:
        x = (I - 1 + rng.uniform(0.05, 0.95, 50)) * 250.0
        y = (J - 1 + rng.uniform(0.05, 0.95, 50)) * 250.0
        z = geom.surface_height(x, y, Z)
        p = np.column_stack([x, y, z])
        got, cell = intersect_surface(geom, cam, p - cam, Z)
        # a ray may meet a nearer raised cell first; those points are hidden from the camera
        seen = np.all(cell == (I, J), axis=1)
        assert seen.mean() > 0.5
        np.testing.assert_allclose(got[seen], p[seen], atol=1e-9)


def _frames(geom, view, heights, pos, **kw):
    intr, pose = view
    cam = VirtualCamera(geom, intr, pose, n_objects=len(pos), **kw)
    cam.set_state(0.0, heights, pos)
    ok, frame = cam.read()
    assert ok
    return cam, frame


def test_positions_on_raised_tilted_cells(geom, view):
    """Disks on every cell of a tilted T (nodes at 35-90 mm): floor error mean <= 0.5 mm, max
    <= 1.5 mm (measured 0.18, 0.38), while the flat homography through the markers is off by
    more than 20 mm on average (parallax)."""
    intr, pose = view
    Z = tilted([-20.0, 0.0, 25.0], [-30.0, 0.0], base=60.0)
    rng = np.random.default_rng(3)
    errs, flat = [], []
    for trial in range(6):
        pos = np.array([[(I - 1 + rng.uniform(0.2, 0.8)) * 250, (J - 1 + rng.uniform(0.2, 0.8)) * 250]
                        for I, J in [(1, 2), (2, 2), (3, 2), (2, 1)]])
        cam, frame = _frames(geom, view, Z, pos, seed=trial, colors=["orange", "green", "blue", "magenta"])
        tr = Tracker(geom, intr, initial=pos, colors=["orange", "green", "blue", "magenta"])
        m = tr.update(frame, 0.0, Z)
        est = np.array([[o.x, o.y] for o in m.objects])
        assert [o.status for o in m.objects] == ["tracked"] * 4
        errs.append(np.hypot(*(est - pos).T))
        H = FlatHomography(frame, geom, intr)
        hpos = H.map([[d.u, d.v] for d in sorted(m.detections, key=lambda d: ["orange", "green", "blue", "magenta"].index(d.color))])
        flat.append(np.hypot(*(hpos - pos).T))
    errs, flat = np.concatenate(errs), np.concatenate(flat)
    assert errs.mean() <= 0.5 and errs.max() <= 1.5, errs
    assert flat.mean() > 20.0, flat


def test_hemispheres_on_raised_tilted_cells(geom, view):
    """Hemispheres (radius 20 mm, dome up, like the prototype's) on every cell of the tilted T:
    with the hemisphere model the flat face's centre within 0.5 mm mean, 1 mm max (measured
    0.17, 0.33); the disk model, which ignores the dome, is off by more (measured 1.0 mean)."""
    intr, pose = view
    Z = tilted([-20.0, 0.0, 25.0], [-30.0, 0.0], base=60.0)
    rng = np.random.default_rng(3)
    cols = ["orange", "green", "blue", "magenta"]
    errs = {"hemisphere": [], "disk": []}
    for trial in range(4):
        pos = np.array([[(I - 1 + rng.uniform(0.2, 0.8)) * 250, (J - 1 + rng.uniform(0.2, 0.8)) * 250]
                        for I, J in [(1, 2), (2, 2), (3, 2), (2, 1)]])
        cam = VirtualCamera(geom, intr, pose, n_objects=4, seed=trial, colors=cols, shape="hemisphere")
        cam.set_state(0.0, Z, pos)
        frame = cam.read()[1]
        for shape in errs:
            m = Tracker(geom, intr, TrackerConfig(shape=shape), initial=pos, colors=cols).update(frame, 0.0, Z)
            errs[shape].append(np.hypot(*(np.array([[o.x, o.y] for o in m.objects]) - pos).T))
    h, d = np.concatenate(errs["hemisphere"]), np.concatenate(errs["disk"])
    assert h.mean() <= 0.5 and h.max() <= 1.0, h
    assert d.mean() > 2 * h.mean(), (d.mean(), h.mean())


def test_velocity_timestamp_latency(geom, view):
    """An object moving at (120, -60) mm/s seen at 7 Hz, filter tuned for slow accelerations
    (300 mm/s^2): velocity within 5 mm/s after 1.6 s; each measurement carries the frame's time
    and latency = capture latency + processing."""
    intr, pose = view
    Z = tilted([10.0, 0.0, -10.0], [20.0, 0.0])
    cam = VirtualCamera(geom, intr, pose, latency_s=0.03)
    tr = Tracker(geom, intr, TrackerConfig(capture_latency_s=0.03, accel_noise=300.0), initial=[[300.0, 440.0]])
    v = np.array([120.0, -60.0])
    for k in range(12):
        t = k / 7.0
        cam.set_state(t, Z, [[300.0, 440.0] + v * t])
        ok, frame = cam.read()
        m = tr.update(frame, t, Z)
        assert m.t == t and m.latency_s == pytest.approx(0.03 + m.processing_s, abs=1e-12)
    o = m.by_id(0)
    assert o.status == "tracked" and np.hypot(o.vx - v[0], o.vy - v[1]) < 5.0, (o.vx, o.vy)


def test_identity_kept_through_crossing(geom, view):
    """Two orange disks cross on the bar (their images merge into one blob at the crossing, which
    neither track takes): after it each track still follows its own object (within 3 mm)."""
    intr, pose = view
    Z = tilted([0.0, 0.0, 0.0], [0.0, 0.0], base=40.0)
    cam = VirtualCamera(geom, intr, pose, n_objects=2)
    a0, va = np.array([150.0, 305.0]), np.array([250.0, 120.0])
    b0, vb = np.array([150.0, 445.0]), np.array([250.0, -20.0])   # paths cross at t = 1
    tr = Tracker(geom, intr, initial=[a0, b0])
    merged = 0
    for k in range(15):
        t = k * 1 / 7.0
        pa, pb = a0 + va * t, b0 + vb * t
        cam.set_state(t, Z, [pa, pb])
        ok, frame = cam.read()
        m = tr.update(frame, t, Z)
        merged += any(d.merged for d in m.detections)
    assert merged >= 1  # the test does go through a merged blob
    est = np.array([[o.x, o.y] for o in m.objects])
    assert np.hypot(*(est[0] - pa)) < 3.0 and np.hypot(*(est[1] - pb)) < 3.0, (est, pa, pb)


def test_lost_after_occlusion_and_reacquired(geom, view):
    """A hand hides the object: "coasting" for lost_after - 1 frames, then "lost"; when the hand
    goes, the same id is tracked again at the true position (within 2 mm)."""
    intr, pose = view
    Z = tilted([0.0, 15.0, 0.0], [0.0, 0.0])
    cam = VirtualCamera(geom, intr, pose)
    p = np.array([375.0, 375.0])
    cfg = TrackerConfig(lost_after=4)
    tr = Tracker(geom, intr, cfg, initial=[p])
    cam.set_state(0.0, Z, [p])
    assert tr.update(cam.read()[1], 0.0, Z).by_id(0).status == "tracked"
    uv = tr.surface_to_pixels([[p[0], p[1], geom.surface_height(p[0], p[1], Z)]])[0]
    cam.set_occluders([uv + np.array([[-40, -40], [40, -40], [40, 40], [-40, 40]])])
    statuses = []
    for k in range(1, 7):
        m = tr.update(cam.read()[1], k / 7, Z)
        statuses.append(m.by_id(0).status)
    assert statuses == ["coasting"] * 3 + ["lost"] * 3
    assert m.lost.tolist() == [True] and m.delivered.tolist() == [False]
    p2 = p + [30.0, -20.0]            # it moved while hidden
    cam.set_occluders([])
    cam.set_state(1.0, Z, [p2])
    o = tr.update(cam.read()[1], 1.0, Z).by_id(0)
    assert o.status == "tracked" and np.hypot(o.x - p2[0], o.y - p2[1]) < 2.0


def test_delivery_through_exit(geom, view):
    """The object runs west through the exit of the stem C(2,1) and vanishes: delivered through
    exit 0 (its predicted path crosses it). One that bounces in the stem's corner and leaves
    between two frames: delivered once missed in 2 frames after its last fix 26 mm from the
    opening (its prediction heads through the south wall). One that vanishes in mid-cell is
    lost, not delivered."""
    intr, pose = view
    Z = tilted([0.0, 40.0, 0.0], [0.0, 0.0], base=30.0)
    cam = VirtualCamera(geom, intr, pose)
    tr = Tracker(geom, intr, initial=[[450.0, 125.0]])
    x, vx = 450.0, -300.0
    for k in range(14):
        t = k / 7.0
        x = 450.0 + vx * t
        cam.set_state(t, Z, [[x, 125.0]], visible=[x > 250.0])  # gone once through the exit line
        m = tr.update(cam.read()[1], t, Z)
    o = m.by_id(0)
    assert o.status == "delivered" and o.exit_index == 0
    assert m.delivered.tolist() == [True] and m.lost.tolist() == [False]
    # bouncing off the stem's south wall in its west corner and leaving west between two frames:
    # the filtered velocity points south, through a wall, but the track vanished next to the exit
    tr3 = Tracker(geom, intr, initial=[[300.0, 200.0]])
    path = [(300.0, 200.0), (292.0, 150.0), (284.0, 100.0), (276.0, 50.0)]
    for k, (x, y) in enumerate(path + [(240.0, 20.0)] * 3):
        cam.set_state(k / 7, Z, [[x, y]], visible=[x > 250.0])
        m = tr3.update(cam.read()[1], k / 7, Z)
        assert m.by_id(0).status == ("tracked" if k < 4 else "coasting" if k == 4 else "delivered"), (k, m.by_id(0))
    assert m.by_id(0).exit_index == 0 and geom.exit_crossed((276.0, 50.0), (m.by_id(0).x, m.by_id(0).y)) == -1
    # vanishing in the middle of the cell
    tr2 = Tracker(geom, intr, initial=[[375.0, 375.0]])
    for k in range(10):
        t = k / 7.0
        y = 375.0 - 100.0 * t
        cam.set_state(t, Z, [[375.0, y]], visible=[k < 3])
        m = tr2.update(cam.read()[1], t, Z)
    assert m.by_id(0).status == "lost"


def test_dropped_frames_reported(geom, view):
    """Three dropped frames: the camera reads (False, None) and counts them; the tracker reports
    each as dropped with the estimates unchanged, and the track is not counted as missed."""
    intr, pose = view
    Z = tilted([0.0, 0.0, 0.0], [0.0, 0.0])
    cam = VirtualCamera(geom, intr, pose)
    tr = Tracker(geom, intr, initial=[[375.0, 300.0]])
    cam.set_state(0.0, Z, [[375.0, 300.0]])
    ok, frame = cam.read()
    first = tr.update(frame, 0.0, Z)
    cam.drop_next(3)
    for k in range(3):
        ok, frame = cam.read()
        assert not ok and frame is None
        m = tr.update(frame, (k + 1) / 7, Z)
        assert m.dropped and m.objects == first.objects and m.by_id(0).missed == 0
        assert m.lost.tolist() == [True]        # no fix in this frame, for the consumer
        assert m.t_seen.tolist() == [0.0]
    assert cam.frames_dropped == 3 and cam.frames_read == 1
    ok, frame = cam.read()
    assert ok and not tr.update(frame, 4 / 7, Z).dropped


def test_capture_interface(geom, view):
    """The VideoCapture subset: open until released, then read fails; size and time via get."""
    import cv2
    intr, pose = view
    cam = VirtualCamera(geom, intr, pose)
    cam.set_state(2.5, np.full(10, 50.0), [[375.0, 300.0]])
    assert cam.isOpened()
    ok, frame = cam.read()
    assert ok and frame.shape == (480, 640, 3) and frame.dtype == np.uint8
    assert cam.get(cv2.CAP_PROP_FRAME_WIDTH) == 640 and cam.get(cv2.CAP_PROP_POS_MSEC) == 2500.0
    cam.release()
    assert not cam.isOpened() and cam.read() == (False, None)
    # pull model: the state comes from a callable at each read
    state = {"t": 1.0}
    pulled = VirtualCamera(geom, intr, pose, noise_sigma=0.0,
                           scene=lambda: (state["t"], np.full(10, 50.0), [[375.0, 300.0]], [True]))
    a = pulled.read()[1]
    state["t"] = 3.0
    b = pulled.read()[1]
    assert pulled.get(cv2.CAP_PROP_POS_MSEC) == 3000.0 and np.array_equal(a, b)
    assert np.array_equal(VirtualCamera(geom, intr, pose, noise_sigma=0.0).render(np.full(10, 50.0), [[375.0, 300.0]]), a)


def test_assignment_matches_brute_force():
    """The Hungarian method against enumeration of all matchings (random 1..5 x 1..5 costs)."""
    import itertools
    rng = np.random.default_rng(1)
    for _ in range(300):
        n, m = (int(v) for v in rng.integers(1, 6, 2))
        C = rng.uniform(0, 100, (n, m))
        r, c = assign(C)
        k = min(n, m)
        if n <= m:
            best = min(sum(C[i, p[i]] for i in range(n)) for p in itertools.permutations(range(m), n))
        else:
            best = min(sum(C[p[j], j] for j in range(m)) for p in itertools.permutations(range(n), m))
        assert len(r) == k and C[r, c].sum() == pytest.approx(best, abs=1e-9)


def test_tracker_unchanged_on_a_video_capture(geom, view, tmp_path):
    """Virtual frames written as an MJPG video and read back through cv2.VideoCapture (the real
    capture path, JPEG artefacts included): the same tracker places the disk within 1 mm; a
    capture of the wrong size is refused with a message naming the option."""
    import cv2

    from hardware.vision import open_capture
    intr, pose = view
    Z = tilted([15.0, 0.0, -15.0], [20.0, 0.0])
    cam = VirtualCamera(geom, intr, pose)
    path = str(tmp_path / "v.avi")
    wr = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 7.0, intr.size)
    truth = [np.array([200.0 + 30 * k, 380.0 - 10 * k]) for k in range(5)]
    for p in truth:
        cam.set_state(0.0, Z, [p])
        wr.write(cam.read()[1])
    wr.release()
    cap = open_capture(path, intr.size)      # reads (and drops) the first frame
    tr = Tracker(geom, intr, initial=[truth[1]])
    for k in range(1, 5):
        ok, frame = cap.read()
        assert ok
        o = tr.update(frame, k / 7, Z).by_id(0)
        assert o.status == "tracked" and np.hypot(o.x - truth[k][0], o.y - truth[k][1]) < 1.0, (k, o)
    cap.release()
    with pytest.raises(VisionError, match=r"--camera .*delivers 640x480 frames, the calibration is for 320x240"):
        open_capture(path, (320, 240))


def test_pose_reestimated_when_the_camera_moves(geom, view):
    """With pose_every = 3 a camera knocked 40 mm sideways is found again at the next pose
    frame (centre within 1 mm), and objects are placed right again (within 1 mm)."""
    from hardware.vision import CameraPose
    intr, pose = view
    Z = tilted([0.0, 20.0, 0.0], [15.0, 0.0])
    cam = VirtualCamera(geom, intr, pose)
    p = np.array([375.0, 320.0])
    cam.set_state(0.0, Z, [p])
    tr = Tracker(geom, intr, TrackerConfig(pose_every=3), initial=[p])
    tr.update(cam.read()[1], 0.0, Z)
    moved = CameraPose.look_at(pose.center + [40.0, 0.0, 0.0], (415.0, 250.0, 0.0))
    cam.set_pose(moved)
    errs = []
    for k in range(1, 4):                     # frames 1, 2 on the old pose, frame 3 re-estimates
        o = tr.update(cam.read()[1], k / 7, Z).by_id(0)
        errs.append(np.hypot(o.x - p[0], o.y - p[1]))
    assert np.linalg.norm(tr.pose.center - moved.center) < 1.0
    assert errs[0] > 5.0 and errs[2] < 1.0, errs     # wrong on the old pose, right on the new


def test_draw_marks_each_track(geom, view):
    """The annotated frame differs from the frame only around the tracked object."""
    intr, pose = view
    Z = tilted([0.0, 0.0, 0.0], [0.0, 0.0])
    cam = VirtualCamera(geom, intr, pose, noise_sigma=0.0)
    cam.set_state(0.0, Z, [[375.0, 320.0]])
    frame = cam.read()[1]
    tr = Tracker(geom, intr, initial=[[375.0, 320.0]])
    out = tr.draw(frame, tr.update(frame, 0.0, Z))
    changed = np.argwhere(np.any(out != frame, axis=2))
    uv = tr.surface_to_pixels([[375.0, 320.0, 50.0]])[0]
    assert len(changed) > 50
    assert np.all(np.hypot(changed[:, 1] - uv[0], changed[:, 0] - uv[1]) < 120)


def test_the_largest_seed_a_scenario_allows_renders_and_tracks(geom, view):
    """run.seed may be up to 2**63 - 1 (the schema's MAX_SEED); the camera's noise generator
    takes a C int. With that seed the noisy frames render, two cameras of one seed give the same
    frame bit for bit, and the tracker finds the four disks within 1.5 mm of where they were put
    (the bound of the tilted-T test above)."""
    from orchestrator.scenarios.guards import MAX_SEED
    Z = tilted([-20.0, 0.0, 25.0], [-30.0, 0.0], base=60.0)
    pos = np.array([[(I - 0.5) * 250, (J - 0.5) * 250] for I, J in [(1, 2), (2, 2), (3, 2), (2, 1)]])
    colors = ["orange", "green", "blue", "magenta"]
    _, frame = _frames(geom, view, Z, pos, seed=MAX_SEED, colors=colors)
    _, again = _frames(geom, view, Z, pos, seed=MAX_SEED, colors=colors)
    assert np.array_equal(frame, again)
    intr, _ = view
    m = Tracker(geom, intr, initial=pos, colors=colors).update(frame, 0.0, Z)
    est = np.array([[o.x, o.y] for o in m.objects])
    assert np.hypot(*(est - pos).T).max() <= 1.5
