"""Camera calibration from views of a chessboard or ChArUco board (``morphsurf calibrate``):
find the board in each image, ``cv2.calibrateCamera``, write the calibration file; and board
views rendered through a known virtual camera, for the tests.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .camera_model import CameraIntrinsics, CameraPose
from .geometry import VisionError

__all__ = ["BoardSpec", "board_texture", "find_board", "calibrate", "images_from_folder",
           "images_from_device", "render_board_view", "distortion_map"]

_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board.

    Parameters
    ----------
    kind : str
        ``"chessboard"`` or ``"charuco"``.
    cols, rows : int
        Number of squares across and down (a chessboard of 10 x 7 squares has 9 x 6 inner
        corners; a ChArUco board of 7 x 5 squares has 6 x 4).
    square : float
        Side of one square [mm].
    marker : float
        ChArUco only: side of the ArUco marker inside a white square [mm].
    dictionary : int
        ChArUco only: ``cv2.aruco`` predefined dictionary id (default DICT_4X4_50).
    """

    kind: str = "chessboard"
    cols: int = 10
    rows: int = 7
    square: float = 25.0
    marker: float = 18.0
    dictionary: int = cv2.aruco.DICT_4X4_50

    def __post_init__(self):
        if self.kind not in ("chessboard", "charuco"):
            raise VisionError(f"--board must be 'chessboard' or 'charuco', got {self.kind!r}")
        if self.cols < 3 or self.rows < 3:
            raise VisionError(f"a board needs at least 3 x 3 squares, got --cols {self.cols} --rows {self.rows}")
        if not self.square > 0:
            raise VisionError(f"--square must be > 0 mm, got {self.square}")
        if self.kind == "charuco" and not 0 < self.marker < self.square:
            raise VisionError(f"--marker must be in (0, --square) for ChArUco, got {self.marker}")

    @property
    def inner(self) -> tuple[int, int]:
        return self.cols - 1, self.rows - 1

    def charuco_board(self):
        dic = cv2.aruco.getPredefinedDictionary(self.dictionary)
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker, dic)

    def object_points(self) -> np.ndarray:
        """Chessboard inner corners on the board plane (z = 0), row by row [mm]."""
        nx, ny = self.inner
        g = np.mgrid[0:nx, 0:ny].T.reshape(-1, 2) * self.square
        return np.column_stack([g, np.zeros(len(g))]).astype(np.float32)


def board_texture(spec: BoardSpec, px_per_square: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Image of the board (for printing and rendering) and the 3x3 map from its pixels to the
    board plane [mm], whose origin is the frame :meth:`BoardSpec.object_points` uses (the first
    inner corner for a chessboard, the board's corner for ChArUco)."""
    margin = px_per_square
    if spec.kind == "charuco":
        size = (spec.cols * px_per_square + 2 * margin, spec.rows * px_per_square + 2 * margin)
        img = spec.charuco_board().generateImage(size, marginSize=margin, borderBits=1)
        s = spec.square / px_per_square
        # pixel (u, v) -> board (x, y): ChArUco object points start at the board corner
        A = np.array([[s, 0, -(margin - 0.5) * s], [0, s, -(margin - 0.5) * s], [0, 0, 1]])
        return img, A
    w, h = spec.cols * px_per_square + 2 * margin, spec.rows * px_per_square + 2 * margin
    img = np.full((h, w), 255, np.uint8)
    for j in range(spec.rows):
        for i in range(spec.cols):
            if (i + j) % 2 == 0:
                img[margin + j * px_per_square: margin + (j + 1) * px_per_square,
                    margin + i * px_per_square: margin + (i + 1) * px_per_square] = 0
    s = spec.square / px_per_square
    off = margin + px_per_square - 0.5   # pixel coordinate of the first inner corner
    A = np.array([[s, 0, -off * s], [0, s, -off * s], [0, 0, 1]])
    return img, A


def find_board(image: np.ndarray, spec: BoardSpec):
    """The board's image points (k, 2) and matching object points (k, 3), or None if not found
    (or, for ChArUco, fewer than 6 corners seen)."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if spec.kind == "chessboard":
        ok, corners = cv2.findChessboardCornersSB(grey, spec.inner, cv2.CALIB_CB_ACCURACY)
        if not ok:
            return None
        return corners.reshape(-1, 2).astype(np.float32), spec.object_points()
    det = cv2.aruco.CharucoDetector(spec.charuco_board())
    corners, ids, _, _ = det.detectBoard(grey)
    if ids is None or len(ids) < 6:
        return None
    obj, img = spec.charuco_board().matchImagePoints(corners, ids)
    return img.reshape(-1, 2).astype(np.float32), obj.reshape(-1, 3).astype(np.float32)


def calibrate(images, spec: BoardSpec, min_views: int = 5,
              flags: int = cv2.CALIB_FIX_K3) -> tuple[CameraIntrinsics, dict]:
    """Intrinsics from board views.

    Parameters
    ----------
    images : iterable of ndarray
        Views (BGR or grey) of one camera at one resolution.
    spec : BoardSpec
    min_views : int
        Fewest views with the board found that a calibration accepts.
    flags : int
        ``cv2.calibrateCamera`` flags. Default: k1, k2, p1, p2 and a free aspect ratio, k3 held
        at 0 (a webcam lens; a free k3 fits the board's area and swings in the image corners).

    Returns
    -------
    intrinsics : CameraIntrinsics
        With ``rms`` set to the RMS reprojection error [px].
    report : dict
        ``views`` (images given), ``used`` (board found), ``rms_px``, ``per_view_rms_px``.
    """
    img_pts, obj_pts, size, n = [], [], None, 0
    for im in images:
        n += 1
        s = (im.shape[1], im.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise VisionError(f"image {n} is {s[0]}x{s[1]}, the first was {size[0]}x{size[1]}: one resolution per calibration")
        found = find_board(im, spec)
        if found is not None:
            img_pts.append(found[0])
            obj_pts.append(found[1])
    if len(img_pts) < min_views:
        raise VisionError(f"board ({spec.kind} {spec.cols}x{spec.rows} squares) found in {len(img_pts)} of {n} "
                          f"images, need at least {min_views}")
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj_pts, img_pts, size, None, None, flags=flags)
    per_view = []
    for o, i, r, t in zip(obj_pts, img_pts, rvecs, tvecs):
        p, _ = cv2.projectPoints(o, r, t, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((p.reshape(-1, 2) - i) ** 2, axis=1)))))
    intr = CameraIntrinsics(K, dist.ravel(), size, float(rms))
    return intr, {"views": n, "used": len(img_pts), "rms_px": float(rms), "per_view_rms_px": per_view}


def images_from_folder(folder):
    """The images of a folder, in name order (png, jpg, bmp, tif)."""
    p = Path(folder)
    if not p.is_dir():
        raise VisionError(f"--images {folder}: not a folder")
    files = sorted(f for f in p.iterdir() if f.suffix.lower() in _IMAGE_SUFFIXES)
    if not files:
        raise VisionError(f"--images {folder}: no image files (png, jpg, bmp, tif)")
    for f in files:
        im = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if im is None:
            raise VisionError(f"--images {folder}: cannot read {f.name}")
        yield im


def images_from_device(capture, spec: BoardSpec, views: int = 20, interval_s: float = 1.0,
                       timeout_s: float = 120.0, save_dir=None, clock=time.monotonic):
    """Frames of an open capture device in which the board is seen, at most one every
    ``interval_s`` (move the board between them), until ``views`` frames or ``timeout_s``.

    ``capture`` is anything with ``read() -> (ok, frame)`` (``cv2.VideoCapture``,
    :class:`VirtualCamera`). With ``save_dir`` the kept frames are also written there."""
    kept = []
    t_end = clock() + timeout_s
    last = -np.inf
    misses = 0
    while len(kept) < views and clock() < t_end:
        ok, frame = capture.read()
        if not ok:
            misses += 1
            if misses > 100:
                raise VisionError("capture device returns no frames (100 failed reads in a row)")
            continue
        misses = 0
        if clock() - last < interval_s or find_board(frame, spec) is None:
            continue
        last = clock()
        kept.append(frame)
        if save_dir is not None:
            Path(save_dir).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(Path(save_dir) / f"view_{len(kept):03d}.png"), frame)
    return kept


def distortion_map(intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """For every pixel of a distorted frame, where it lies in the ideal pinhole image of the
    same K (float32 maps for ``cv2.remap``): how a virtual lens distorts a rendered view."""
    key = (intrinsics.K.tobytes(), intrinsics.dist.tobytes(), intrinsics.size)
    if key not in _MAPS:
        w, h = intrinsics.size
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
        und = cv2.undistortPointsIter(pts, intrinsics.K, intrinsics.dist, None, intrinsics.K,
                                      (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-6))
        und = und.reshape(h, w, 2).astype(np.float32)
        _MAPS.clear()  # keep one lens: the maps are 2.4 MB at 640x480
        _MAPS[key] = (np.ascontiguousarray(und[..., 0]), np.ascontiguousarray(und[..., 1]))
    return _MAPS[key]


_MAPS: dict = {}


def render_board_view(spec: BoardSpec, intrinsics: CameraIntrinsics, board_pose: CameraPose,
                      blur_sigma: float = 0.6, noise_sigma: float = 2.0, seed: int = 0) -> np.ndarray:
    """The board seen by a virtual camera: the texture warped by the plane's homography
    K·[r1 r2 t], then the lens distortion applied by remap, blur and noise (grey, uint8).

    ``board_pose`` maps board coordinates (mm, z = 0 on the board) to camera coordinates."""
    tex, A = board_texture(spec)
    w, h = intrinsics.size
    R = board_pose.R
    H = intrinsics.K @ np.column_stack([R[:, 0], R[:, 1], board_pose.tvec]) @ A
    # a plain warp aliases where the board is minified: warp at 3x and average down
    ss = 3
    S = np.diag([ss, ss, 1.0]) @ np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]]) @ H
    S = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1]]) @ S
    big = cv2.warpPerspective(tex, S, (w * ss, h * ss), flags=cv2.INTER_LINEAR, borderValue=128)
    ideal = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    if intrinsics.has_distortion:
        mx, my = distortion_map(intrinsics)
        ideal = cv2.remap(ideal, mx, my, cv2.INTER_LINEAR, borderValue=128)
    if blur_sigma > 0:
        ideal = cv2.GaussianBlur(ideal, (0, 0), blur_sigma)
    if noise_sigma > 0:
        rng = np.random.default_rng(seed)
        ideal = np.clip(ideal + rng.normal(0, noise_sigma, ideal.shape), 0, 255).astype(np.uint8)
    return ideal
