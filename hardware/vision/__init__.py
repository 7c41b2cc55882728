"""Vision for HIL runs: camera calibration, camera pose from ArUco markers, a tracker of coloured
disks on the tilting surface, and a virtual camera that renders the simulated prototype.

Public interface (stable; names are loaded on first use, so ``import hardware.vision`` does not
import OpenCV):

Geometry (world frame: x east, y north, z up, mm; the plant's floor coordinates)
    ``SurfaceGeometry.from_scenario(sc)`` / ``.from_prototype(p)`` / ``.from_grid(grid, stroke,
    exits)``: cells, exits and the ArUco markers on the fixed frame (``default_markers``).
    Heights are accepted as the (n+1, m+1) node array or as a vector in ``grid.nodes`` order
    (row-major Ja then Ia: the FMUs' ``z[Ia,Ja]`` order), mm.
Camera model
    ``CameraIntrinsics(K, dist, size)``, ``.load(path)`` / ``.save(path)`` (JSON or OpenCV YAML),
    ``.from_fov(w, h, hfov_deg)``; ``CameraPose(rvec, tvec)`` (world -> camera, as solvePnP),
    ``CameraPose.look_at(eye, target)``.
Tracker
    ``Tracker(geometry, intrinsics, config=TrackerConfig(), pose=None, initial=None, colors=None)``;
    ``m = tracker.update(frame_or_None, t, heights) -> Measurement`` per frame (``None`` = a
    dropped frame); ``m.objects`` is a tuple of ``ObjectEstimate(id, color, status, x, y, z,
    vx, vy, t_seen, missed, cell, exit_index)`` with ``status`` in "tracked", "coasting",
    "lost", "searching", "delivered"; ``m.t``, ``m.dropped``, ``m.pose_ok``, ``m.latency_s``,
    ``m.processing_s``; per-object arrays in id order ``m.x, m.y, m.vx, m.vy, m.t_seen``,
    ``m.lost`` (not detected in this frame) and ``m.delivered``, ``m.latency``; the tracker's own
    ``tracker.x, tracker.y`` (current estimates). ``tracker.draw(frame, m)`` for videos;
    ``tracker.locate_camera(frame)``.
Virtual camera (a ``cv2.VideoCapture`` look-alike)
    ``VirtualCamera(geometry, intrinsics, pose, n_objects=1, colors=None, radius=20, blur_sigma,
    noise_sigma, drop_rate, latency_s, seed, scene=None, shape="disk"|"hemisphere")``;
    ``set_state(t, heights, positions, visible=None)`` or a ``scene() -> (t, heights, positions, visible)`` callable pulled per read;
    ``read() -> (ok, frame)``, ``grab()``, ``retrieve()``, ``isOpened()``, ``release()``,
    ``get(cv2.CAP_PROP_POS_MSEC)`` (state time of the last frame), ``drop_next(n)``,
    ``set_occluders(polygons)``, counters ``frames_read`` and ``frames_dropped``.
    ``default_view(geometry) -> (intrinsics, pose)``: the rig's webcam placement.
Real camera
    ``open_capture(device, intrinsics.size)`` -> an open ``cv2.VideoCapture`` at that size, or a
    one-line VisionError naming the device.
Calibration
    ``BoardSpec``, ``calibrate(images, spec) -> (CameraIntrinsics, report)``, ``render_board_view``;
    the command ``morphsurf calibrate`` (``hardware/vision/cli.py``).

See docs/hil.md, section "Tracker", for the method and its measured accuracy.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "VisionError": "geometry", "Marker": "geometry", "ExitSegment": "geometry",
    "SurfaceGeometry": "geometry", "intersect_surface": "geometry",
    "CameraIntrinsics": "camera_model", "CameraPose": "camera_model",
    "Tracker": "tracker", "TrackerConfig": "tracker", "Measurement": "tracker",
    "ObjectEstimate": "tracker", "Detection": "tracker", "FlatHomography": "tracker",
    "DEFAULT_COLORS": "tracker", "estimate_pose": "tracker", "detect_markers": "tracker",
    "VirtualCamera": "virtual_camera", "COLORS": "virtual_camera", "default_view": "virtual_camera",
    "open_capture": "capture",
    "BoardSpec": "calibration", "calibrate": "calibration", "render_board_view": "calibration",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
