"""hardware.vision (the perspective virtual camera and the ArUco/height-aware tracker) behind the
HIL vision component's seams: a pull camera for the simulated rig and a tracker adapter that
turns ``hardware.vision.Measurement`` into the component's per-object arrays.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from orchestrator.hil.camera import Measurement, SceneState, near_exit

__all__ = ["RigVirtualCamera", "VisionTracker", "perspective_rig_vision", "real_vision"]

_LOST = ("lost", "searching")


class RigVirtualCamera:
    """``hardware.vision.VirtualCamera`` reading the rig's state at each ``read`` (it renders what
    the rig holds at that instant), with the rig's fault windows: ``drop`` [(t0, t1)] returns no
    frame, ``occlude`` [(t0, t1, k)] hides object k. ``fps`` > 0 blocks like a device."""

    def __init__(self, scene: Callable[[], SceneState], vc, scale: float = 1.0, fps: float = 0.0,
                 renderer=None):
        self.scene, self.vc, self.scale = scene, vc, float(scale)
        #: a render_process.RenderProcess drawing the frames in a process of its own (real
        #: time), or None: ``vc`` draws them here
        self.renderer = renderer
        self.drop: list = []
        self.occlude: list = []
        self.frames = 0
        self.dropped = 0
        self.fps = float(fps)
        self._next = None

    def isOpened(self) -> bool:  # noqa: N802
        return self.vc.isOpened()

    def release(self) -> None:
        self.vc.release()
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def get(self, prop: int) -> float:
        return self.vc.get(prop)

    def read(self):
        if self.fps > 0:
            import time
            now = time.perf_counter()
            if self._next is None or self._next < now - 1.0 / self.fps:
                self._next = now
            if self._next > now:
                time.sleep(self._next - now)
            self._next += 1.0 / self.fps
        s = self.scene()
        if any(a <= s.t < b for a, b in self.drop):
            self.dropped += 1
            return False, None
        visible = s.active.copy()
        for a, b, k in self.occlude:
            if a <= s.t < b:
                visible[k] = False
        state = (s.t, s.z * self.scale, np.column_stack([s.x, s.y]) * self.scale, visible)
        if self.renderer is not None and self.vc.isOpened():
            self.vc.set_state(*state)      # this side's timestamp and counts, as a read keeps them
            self.vc.timestamp = s.t
            frame = self.renderer.render(*state)
            self.vc.frames_read += 1
            ok = True
        else:
            self.vc.set_state(*state)
            ok, frame = self.vc.read()
        if ok:
            self.frames += 1
        else:
            self.dropped += 1
        return ok, frame


class VisionTracker:
    """``hardware.vision.Tracker`` as the HIL vision component's tracker: ``update(frame, t,
    heights)`` with heights in the scenario's unit, returning per-object arrays in that unit
    (latency on ``clock`` when given, else the tracker's own). "lost" and "searching" tracks
    are lost; "coasting" ones keep their prediction but no fresh fix (``t_seen``), so the
    safety age still grows.

    Delivery: the tracker's own (the predicted path crossed an exit), and also a track missed
    in ``misses`` received frames in a row whose last fix was within ``reach`` of an exit
    opening. At 7 Hz an object at 400 mm/s moves 57 mm between frames, and one bouncing in the
    stem's corner before leaving has a filtered velocity that points elsewhere: the prediction
    then misses the exit it took (seen on the simulated rig, prototype_t)."""

    def __init__(self, tracker, objects: int, scale: float, x0, y0, grid=None, exits=(),
                 reach: float = 50.0, misses: int = 2, clock=None):
        self.tracker, self.K, self.scale = tracker, objects, float(scale)
        self.x = np.array(x0, float)
        self.y = np.array(y0, float)
        self.grid, self.exits, self.reach, self.misses = grid, list(exits), float(reach), int(misses)
        self.gone = np.zeros(objects, bool)
        self.clock = clock
        self.processing_s: list[float] = []
        self._fix: dict[int, tuple[float, float]] = {}

    def locate(self, frame) -> None:
        """The camera's pose from ``frame``'s markers, if not known yet (the first update would
        find it otherwise); markers not found: left to that update."""
        from hardware.vision import VisionError
        intr = getattr(self.tracker, "intrinsics", None)
        if getattr(self.tracker, "pose", True) is None and intr is not None \
                and frame.shape[1::-1] == tuple(intr.size):   # a wrong size: the update says so
            try:
                self.tracker.locate_camera(frame)
            except VisionError:
                pass

    def update(self, frame, t: float, heights) -> Measurement:
        m = self.tracker.update(frame, t, np.asarray(heights, float) * self.scale)
        K, s = self.K, self.scale
        x, y, vx, vy = (np.zeros(K) for _ in range(4))
        lost, delivered = np.ones(K, bool), np.zeros(K, bool)
        t_seen = np.full(K, -np.inf)
        for o in m.objects:
            k = o.id
            if not 0 <= k < K:
                continue
            x[k], y[k], vx[k], vy[k] = o.x / s, o.y / s, o.vx / s, o.vy / s
            if o.status == "tracked":
                self._fix[k] = (o.x / s, o.y / s)
            elif (not m.dropped and o.missed >= self.misses and self.grid is not None
                  and k in self._fix and near_exit(self.grid, self.exits, *self._fix[k], self.reach)):
                self.gone[k] = True
            delivered[k] = o.delivered or self.gone[k]
            lost[k] = o.status in _LOST
            t_seen[k] = o.t_seen
        self.x, self.y = x, y
        lost &= ~delivered
        self.processing_s.append(m.processing_s)
        # latency on the run's clock: the rig's simulated time does not move while tracking
        latency = self.clock() - t if self.clock is not None else m.latency_s
        return Measurement(m.t, x, y, np.where(lost, 0.0, vx), np.where(lost, 0.0, vy), lost, delivered,
                           latency, t_seen=t_seen, raw=m)

    def draw(self, frame, m: Measurement):
        """The frame with the tracks drawn by hardware.vision (for the video)."""
        return self.tracker.draw(frame, m.raw) if m.raw is not None else frame.copy()


def perspective_rig_vision(rig, a):
    """The rig's webcam (``default_view``: 640x480 above the south side) rendering the rig's state,
    and a tracker that finds its own pose from the markers on the first frame; ``a`` is the
    scenario's view (wiring.CameraArgs)."""
    from hardware.vision import Tracker, VirtualCamera, default_view
    from orchestrator.hil.components import UNIT_MM
    scale = UNIT_MM[a.unit]
    geom = _geometry(a)
    intr, pose = default_view(geom)
    K = len(a.x0)
    colors = ["orange"] * K
    vc = VirtualCamera(geom, intr, pose, n_objects=K, colors=colors, seed=a.seed)
    # in real time the camera renders 14 frames a second (twice the 7 Hz vision rate) instead
    # of a webcam's 30: half the renderer's share of the two cores, the newest frame at most
    # 71 ms old
    # in real time the frames are drawn in a process of their own: off the loop's interpreter
    renderer = None
    if a.realtime:
        from orchestrator.hil.render_process import RenderProcess
        renderer = RenderProcess((geom, intr, pose), {"n_objects": K, "colors": colors, "seed": a.seed})
    cam = RigVirtualCamera(rig.scene, vc, scale, fps=14.0 if a.realtime else 0.0, renderer=renderer)
    tr = Tracker(geom, intr, initial=np.column_stack([a.x0, a.y0]) * scale, colors=colors,
                 config=rig_tracker_config())
    return cam, VisionTracker(tr, K, scale, a.x0, a.y0, a.grid, a.exits, 2.5 * 20.0 / scale, clock=rig.now)


def real_vision(a, device, calibration: str):
    """A capture device at the calibration's frame size and the calibrated tracker for a real
    prototype (markers at the default places of ``SurfaceGeometry``; the pose comes from them on
    the first frame); ``a`` is the scenario's view (wiring.CameraArgs). ConfigError naming the
    option for a bad file or device."""
    from hardware.vision import CameraIntrinsics, Tracker, VisionError
    from hardware.vision.capture import open_capture
    from orchestrator.cosim.errors import ConfigError
    from orchestrator.hil.components import UNIT_MM
    scale = UNIT_MM[a.unit]
    try:
        intr = CameraIntrinsics.load(calibration)
        cap = open_capture(device, intr.size, "--camera")
    except VisionError as e:
        raise ConfigError(f"--calibration {calibration} / --camera {device}: {e}") from None
    K = len(a.x0)
    tr = Tracker(_geometry(a), intr, initial=np.column_stack([a.x0, a.y0]) * scale, colors=["orange"] * K,
                 config=rig_tracker_config())
    return cap, VisionTracker(tr, K, scale, a.x0, a.y0, a.grid, a.exits, 2.5 * 20.0 / scale)


def rig_tracker_config():
    """The tracker's settings for the prototype's dynamics: objects reach 400 mm/s and bounce
    off the outline, 57 mm between frames at 7 Hz; with the default 60 mm gate the re-detection
    after a bounce in the stem's corner is refused, the track coasts on into the stem and is
    declared delivered 0.5 s early (prototype_t on the simulated rig). A 150 mm gate keeps it."""
    from hardware.vision import TrackerConfig
    return TrackerConfig(gate_mm=150.0)


def _geometry(a):
    """The surface's geometry in mm (markers, stroke, exits) for the camera and the tracker."""
    from hardware.vision import SurfaceGeometry
    from orchestrator.hil.components import UNIT_MM
    return SurfaceGeometry.from_grid(grid_mm(a.grid, a.unit), a.stroke * UNIT_MM[a.unit], a.exits)


def grid_mm(g, unit: str):
    """A surface ``g`` in scenario ``unit`` as the same surface in mm."""
    from fmus.common.geometry import Grid
    from orchestrator.hil.components import UNIT_MM
    f = UNIT_MM[unit]
    return Grid(g.n, g.m, g.W * f, g.L * f, g.mask)


def _grid_mm(sc):
    """The surface of scenario ``sc`` in mm."""
    return grid_mm(sc.grid(), sc["length_unit"])
