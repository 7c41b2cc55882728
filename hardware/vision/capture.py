"""Opening a real capture device for the tracker: ``cv2.VideoCapture`` on an index, a device
path, a video file or a URL, at the calibration's resolution, with one-line errors.
"""
from __future__ import annotations

import cv2

from .geometry import VisionError

__all__ = ["open_capture"]


def open_capture(device, size=None, option: str = "--camera"):
    """Open ``device`` (an int index, or a string: a digit string is an index too) and check
    that it delivers frames of ``size`` = (width, height), asking for that size first.

    Returns the open ``cv2.VideoCapture``; raises VisionError naming ``option`` otherwise.
    The first frame is read to check the size and then dropped.
    """
    dev = int(device) if isinstance(device, str) and device.isdigit() else device
    cap = cv2.VideoCapture(dev)
    if not cap.isOpened():
        raise VisionError(f"{option} {device}: cannot open the capture device")
    if size is not None:
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(size[0]))
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(size[1]))
    ok, frame = cap.read()
    if not ok or frame is None:
        cap.release()
        raise VisionError(f"{option} {device}: opened but delivers no frames")
    got = (frame.shape[1], frame.shape[0])
    if size is not None and got != tuple(int(v) for v in size):
        cap.release()
        raise VisionError(f"{option} {device}: delivers {got[0]}x{got[1]} frames, the calibration is for "
                          f"{size[0]}x{size[1]} (calibrate at this size, or use CameraIntrinsics.scaled_to)")
    return cap
