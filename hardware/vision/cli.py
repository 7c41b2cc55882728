"""``morphsurf calibrate``: camera intrinsics from board views in a folder or from a capture
device, written as the calibration file the tracker reads. Importing this module is cheap (no
OpenCV) so the main CLI can register the sub-command without slowing the others.
"""
from __future__ import annotations

import argparse
import json
import math

__all__ = ["add_calibrate_parser", "cmd_calibrate"]


def _int(lo: int, hi: int):
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            v = None
        if v is None or not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer >= {lo} and <= {hi}")
        return v
    parse.__name__ = "int"
    return parse


def _seconds(text):
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and 0 <= v <= 86400):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds in [0, 86400]")
    return v


_seconds.__name__ = "seconds"


def add_calibrate_parser(sub) -> None:
    """Register ``calibrate`` on an argparse sub-parser collection."""
    c = sub.add_parser("calibrate", help="camera intrinsics from chessboard or ChArUco views",
                       description="Calibrate a camera from views of a board: a folder of images "
                                   "(--images) or a capture device (--device). Writes the calibration "
                                   "file (.json or OpenCV .yaml) that the tracker reads.")
    src = c.add_mutually_exclusive_group()
    src.add_argument("--images", metavar="DIR", help="folder of board images (png, jpg, bmp, tif)")
    src.add_argument("--device", metavar="DEV", help="capture device: index (0) or path/URL")
    c.add_argument("--board", choices=["chessboard", "charuco"], default="chessboard")
    c.add_argument("--cols", type=_int(3, 64), default=10, help="squares across (default 10: 9 inner corners)")
    c.add_argument("--rows", type=_int(3, 64), default=7, help="squares down (default 7: 6 inner corners)")
    c.add_argument("--square", type=float, default=25.0, help="square side [mm] (default 25)")
    c.add_argument("--marker", type=float, default=18.0, help="ChArUco marker side [mm] (default 18)")
    c.add_argument("--views", type=_int(1, 1000), default=20, help="--device: views to collect (default 20)")
    c.add_argument("--interval", type=_seconds, default=1.0, help="--device: seconds between views (default 1)")
    c.add_argument("--timeout", type=_seconds, default=120.0, help="--device: give up after this many s")
    c.add_argument("--save-views", metavar="DIR", help="--device: also write the views used here")
    c.add_argument("--min-views", type=_int(3, 1000), default=5,
                   help="fewest distinct views with the board found (default 5, at least 3)")
    c.add_argument("--print-board", metavar="PNG", help="write the board image to print, then exit")
    c.add_argument("--out", help="calibration file to write (.json, .yaml or .yml)")


def cmd_calibrate(a) -> int:
    """Run ``morphsurf calibrate``; prints the intrinsics and the reprojection error."""
    import cv2

    from .calibration import BoardSpec, board_texture, calibrate, images_from_device, images_from_folder
    from .geometry import VisionError

    if not a.print_board and not (a.images or a.device):
        raise VisionError("calibrate needs --images DIR or --device DEV (or --print-board PNG)")
    if not a.print_board and not a.out:
        raise VisionError("calibrate needs --out FILE (.json, .yaml or .yml)")
    if a.out and not str(a.out).lower().endswith((".json", ".yaml", ".yml")):
        raise VisionError(f"--out {a.out}: suffix must be .json, .yaml or .yml")
    spec = BoardSpec(a.board, a.cols, a.rows, a.square, a.marker)
    if a.print_board:
        img, _ = board_texture(spec, 100)
        if not str(a.print_board).lower().endswith(".png"):
            raise VisionError(f"--print-board {a.print_board}: give a .png file")
        try:
            ok = cv2.imwrite(a.print_board, img)
        except cv2.error:
            ok = False
        if not ok:
            raise VisionError(f"--print-board {a.print_board}: cannot write it (does its "
                              "folder exist?)")
        print(f"wrote {a.print_board}: {spec.kind} {spec.cols}x{spec.rows} squares; print it so "
              f"a square measures {spec.square} mm")
        return 0
    if a.images:
        images = images_from_folder(a.images)
    else:
        dev = int(a.device) if a.device.isdigit() else a.device
        cap = cv2.VideoCapture(dev)
        if not cap.isOpened():
            raise VisionError(f"--device {a.device}: cannot open the capture device")
        try:
            images = images_from_device(cap, spec, a.views, a.interval, a.timeout, a.save_views)
        finally:
            cap.release()
    intr, rep = calibrate(images, spec, a.min_views)
    path = intr.save(a.out)
    K = intr.K
    print(f"board found in {rep['used']} of {rep['views']} views; RMS reprojection error {rep['rms_px']:.3f} px "
          f"(worst view {max(rep['per_view_rms_px']):.3f} px)")
    print(f"fx {K[0, 0]:.2f}  fy {K[1, 1]:.2f}  cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f} px, image "
          f"{intr.size[0]}x{intr.size[1]}; distortion {json.dumps([round(float(d), 5) for d in intr.dist])}")
    print(f"wrote {path}")
    return 0
