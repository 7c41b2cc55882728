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

from fmus.common.inputs import read_input

from .camera_model import CameraIntrinsics, CameraPose
from .geometry import VisionError

__all__ = ["CHECKS", "BoardSpec", "board_texture", "find_board", "calibrate", "images_from_folder",
           "read_image",
           "images_from_device", "render_board_view", "distortion_map"]

_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}

#: What a calibration accepts (docs/hil.md, "Calibration"). An image is refused before it is
#: decoded when its file or its pixel count is over the limit (a 4K webcam frame is 8.3 MP).
#: A view set is refused when it is degenerate: views whose corners lie within
#: ``same_view_px`` (mean) of an earlier view's are the same view and count once; fewer than
#: ``min_orientations`` board orientations that differ pairwise by ``orientation_deg`` leave
#: the focal length undetermined (Zhang's method needs three); the corners of all views
#: together must span ``coverage`` of the image's width and of its height. The result is
#: refused when its intrinsics are not a physical camera: a horizontal field of view outside
#: ``fov_deg``, pixels whose aspect fy/fx is outside ``aspect``, a principal point farther
#: than ``centre`` of the image size from the centre, or an RMS error over ``rms_px``.
CHECKS = {"image_bytes": 64 * 2**20, "image_pixels": 40_000_000, "same_view_px": 1.0,
          "min_orientations": 3, "orientation_deg": 5.0, "coverage": 0.5,
          "fov_deg": (10.0, 160.0), "aspect": (0.8, 1.25), "centre": 0.25, "rms_px": 2.0}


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
        if not (3 <= self.cols <= 64 and 3 <= self.rows <= 64):
            raise VisionError(f"a board needs 3 to 64 squares each way, got --cols {self.cols} "
                              f"--rows {self.rows}")
        if not 0 < self.square < 1e4:
            raise VisionError(f"--square must be > 0 mm and < 10 m, got {self.square}")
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
    img_pts, obj_pts, size, n, same = [], [], None, 0, 0
    for im in images:
        n += 1
        s = (im.shape[1], im.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise VisionError(f"image {n} is {s[0]}x{s[1]}, the first was {size[0]}x{size[1]}: one resolution per calibration")
        found = find_board(im, spec)
        if found is not None:
            if any(_same_view(found, (i, o)) for i, o in zip(img_pts, obj_pts)):
                same += 1
                continue
            img_pts.append(found[0])
            obj_pts.append(found[1])
    if len(img_pts) < min_views:
        dup = f" ({same} more were the same view again)" if same else ""
        raise VisionError(f"board ({spec.kind} {spec.cols}x{spec.rows} squares) found in "
                          f"{len(img_pts) + same} of {n} images, {len(img_pts)} distinct{dup}; "
                          f"need at least {min_views} distinct views (move or tilt the board "
                          "between them)")
    _check_coverage(img_pts, size)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj_pts, img_pts, size, None, None, flags=flags)
    _check_orientations(rvecs)
    per_view = []
    for o, i, r, t in zip(obj_pts, img_pts, rvecs, tvecs):
        p, _ = cv2.projectPoints(o, r, t, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((p.reshape(-1, 2) - i) ** 2, axis=1)))))
    intr = CameraIntrinsics(K, dist.ravel(), size, float(rms))
    _check_intrinsics(intr)
    return intr, {"views": n, "used": len(img_pts), "same_views": same, "rms_px": float(rms),
                  "per_view_rms_px": per_view}


def _same_view(a, b) -> bool:
    """The same board corners within CHECKS['same_view_px'] (mean): one view seen twice."""
    (ia, oa), (ib, ob) = a, b
    if len(ia) != len(ib) or not np.array_equal(oa, ob):
        return False
    return float(np.mean(np.linalg.norm(ia - ib, axis=1))) < CHECKS["same_view_px"]


def _check_coverage(img_pts, size) -> None:
    pts = np.concatenate(img_pts)
    span = (pts.max(axis=0) - pts.min(axis=0)) / np.asarray(size, float)
    if span.min() < CHECKS["coverage"]:
        raise VisionError(f"the board's corners span {100 * span[0]:.0f} % of the image width and "
                          f"{100 * span[1]:.0f} % of its height over all views, need "
                          f"{100 * CHECKS['coverage']:.0f} % of both: show the board in every "
                          "part of the image")


def _check_orientations(rvecs) -> None:
    Rs = [cv2.Rodrigues(np.asarray(r, float))[0] for r in rvecs]
    kept = []
    for R in Rs:  # greedy: orientations at least orientation_deg from every one kept
        if all(_angle_deg(R, Q) >= CHECKS["orientation_deg"] for Q in kept):
            kept.append(R)
    if len(kept) < CHECKS["min_orientations"]:
        raise VisionError(f"the views show the board in {len(kept)} orientation(s) at least "
                          f"{CHECKS['orientation_deg']:g} degrees apart, need "
                          f"{CHECKS['min_orientations']}: tilt the board between views (with one "
                          "orientation the focal length is not determined)")


def _angle_deg(R, Q) -> float:
    c = (np.trace(R @ Q.T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _check_intrinsics(intr: CameraIntrinsics) -> None:
    w, h = intr.size
    fx, fy, cx, cy = intr.K[0, 0], intr.K[1, 1], intr.K[0, 2], intr.K[1, 2]
    fov = 2 * np.degrees(np.arctan(w / (2 * fx))) if fx > 0 else 180.0
    lo, hi = CHECKS["fov_deg"]
    what = None
    if not lo <= fov <= hi:
        what = (f"fx = {fx:.1f} px for a {w} px wide image is a {fov:.1f} degree field of view, "
                f"outside {lo:g}-{hi:g}")
    elif not CHECKS["aspect"][0] <= fy / fx <= CHECKS["aspect"][1]:
        what = f"fy / fx = {fy / fx:.3f}, outside {CHECKS['aspect'][0]:g}-{CHECKS['aspect'][1]:g}"
    elif max(abs(cx - w / 2) / w, abs(cy - h / 2) / h) > CHECKS["centre"]:
        what = (f"the principal point ({cx:.1f}, {cy:.1f}) px is more than "
                f"{100 * CHECKS['centre']:.0f} % of the image from its centre")
    elif intr.rms is not None and intr.rms > CHECKS["rms_px"]:
        what = f"the RMS reprojection error is {intr.rms:.2f} px, over {CHECKS['rms_px']:g} px"
    if what:
        raise VisionError(f"calibration refused: {what} (not a physical camera; check the board "
                          "size options and use more varied views)")


def images_from_folder(folder):
    """The images of a folder, in name order (png, jpg, bmp, tif)."""
    p = Path(folder)
    if not p.is_dir():
        raise VisionError(f"--images {folder}: not a folder")
    files = sorted(f for f in p.iterdir() if f.suffix.lower() in _IMAGE_SUFFIXES)
    if not files:
        raise VisionError(f"--images {folder}: no image files (png, jpg, bmp, tif)")
    for f in files:
        yield read_image(f, f"--images {folder}: {f.name}")


def read_image(path, what: str) -> np.ndarray:
    """An image file decoded (BGR) after its checks: a regular file of at most
    CHECKS['image_bytes'], whose header (read without decoding) gives at most
    CHECKS['image_pixels'] pixels; VisionError naming ``what`` otherwise."""
    import io
    import warnings

    from PIL import Image, UnidentifiedImageError

    data = read_input(path, what, CHECKS["image_bytes"], VisionError)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as im:  # reads the header only
                w, h = im.size
    except Image.DecompressionBombError as e:
        raise VisionError(f"{what}: {e} (over the limit of {CHECKS['image_pixels']} pixels)") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError):
        raise VisionError(f"{what}: not an image file this reader knows (png, jpg, bmp, tif)") from None
    if w * h > CHECKS["image_pixels"]:
        raise VisionError(f"{what}: {w} x {h} pixels, over the limit of "
                          f"{CHECKS['image_pixels']} pixels")
    im = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if im is None:
        raise VisionError(f"{what}: cannot decode the image (damaged or unsupported)")
    return im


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
