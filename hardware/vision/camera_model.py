"""Pinhole camera with OpenCV distortion: intrinsics (and their calibration file) and pose.

A calibration file is JSON (``.json``) or OpenCV YAML (``.yaml``/``.yml``, as OpenCV's own
tools write it) with ``camera_matrix`` (3x3), ``dist_coeffs`` and ``image_width``/``image_height``.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .geometry import VisionError

__all__ = ["CameraIntrinsics", "CameraPose"]


@dataclass(frozen=True, eq=False)
class CameraIntrinsics:
    """Camera matrix, distortion and image size.

    Parameters
    ----------
    K : array (3, 3)
        Camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels.
    dist : array
        OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...]); zeros for none.
    size : (int, int)
        Image (width, height) in pixels that K refers to.
    rms : float or None
        RMS reprojection error of the calibration that produced it [px], if known.
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    size: tuple = (640, 480)
    rms: float | None = None

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise VisionError(f"camera_matrix must be a finite 3x3 matrix with fx, fy > 0, got {K.tolist()}")
        d = np.asarray(self.dist, dtype=np.float64).ravel()
        if d.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
            raise VisionError(f"dist_coeffs must hold 4, 5, 8, 12 or 14 finite values, got {d.tolist()}")
        w, h = (int(v) for v in self.size)
        if w <= 0 or h <= 0:
            raise VisionError(f"image size must be positive, got {self.size}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "size", (w, h))

    @classmethod
    def from_fov(cls, width: int = 640, height: int = 480, hfov_deg: float = 60.0,
                 dist=None) -> "CameraIntrinsics":
        """Square pixels, principal point at the image centre, horizontal field of view."""
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        K = np.array([[f, 0, (width - 1) / 2.0], [0, f, (height - 1) / 2.0], [0, 0, 1]])
        return cls(K, np.zeros(5) if dist is None else dist, (width, height))

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    # --- file ----------------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Write the calibration file (JSON or OpenCV YAML, chosen by the suffix)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.suffix.lower() == ".json":
            doc = {"camera_matrix": self.K.tolist(), "dist_coeffs": self.dist.tolist(),
                   "image_width": self.size[0], "image_height": self.size[1]}
            if self.rms is not None:
                doc["rms_px"] = self.rms
            p.write_text(json.dumps(doc, indent=2) + "\n")
        elif p.suffix.lower() in (".yaml", ".yml"):
            fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
            fs.write("image_width", self.size[0])
            fs.write("image_height", self.size[1])
            fs.write("camera_matrix", self.K)
            fs.write("dist_coeffs", self.dist.reshape(1, -1))
            if self.rms is not None:
                fs.write("rms_px", float(self.rms))
            fs.release()
        else:
            raise VisionError(f"calibration file {p}: suffix must be .json, .yaml or .yml")
        return p

    @classmethod
    def load(cls, path) -> "CameraIntrinsics":
        """Read a calibration file written by :meth:`save` (or OpenCV's YAML with those keys)."""
        p = Path(path)
        if not p.is_file():
            raise VisionError(f"calibration file {p} does not exist")
        if p.suffix.lower() == ".json":
            try:
                doc = json.loads(p.read_text())
            except json.JSONDecodeError as e:
                raise VisionError(f"calibration file {p}: not valid JSON: {e}") from None
            get = doc.get
        elif p.suffix.lower() in (".yaml", ".yml"):
            try:
                fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
            except cv2.error as e:
                raise VisionError(f"calibration file {p}: not readable as OpenCV YAML: {e}") from None

            def get(key):
                n = fs.getNode(key)
                if n.empty():
                    return None
                return n.mat() if n.isMap() or n.isSeq() else n.real()
        else:
            raise VisionError(f"calibration file {p}: suffix must be .json, .yaml or .yml")
        missing = [k for k in ("camera_matrix", "dist_coeffs", "image_width", "image_height")
                   if get(k) is None]
        if missing:
            raise VisionError(f"calibration file {p}: missing field {missing[0]}")
        try:
            return cls(np.asarray(get("camera_matrix"), float), np.asarray(get("dist_coeffs"), float),
                       (int(get("image_width")), int(get("image_height"))), get("rms_px"))
        except VisionError as e:
            raise VisionError(f"calibration file {p}: {e}") from None

    def scaled_to(self, size) -> "CameraIntrinsics":
        """The same camera at another resolution (a capture device that delivers another size)."""
        sx, sy = size[0] / self.size[0], size[1] / self.size[1]
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        return CameraIntrinsics(K, self.dist, tuple(size), self.rms)


@dataclass(frozen=True, eq=False)
class CameraPose:
    """World-to-camera transform X_cam = R · X_world + t (OpenCV convention: camera looks
    along +z, x right, y down in the image).

    Parameters
    ----------
    rvec, tvec : array (3,)
        Rodrigues rotation vector and translation [mm], as ``cv2.solvePnP`` returns them.
    rms : float or None
        RMS reprojection error of the marker corners when estimated [px].
    n_markers : int
        Number of markers the estimate used (0 when given, not estimated).
    """

    rvec: np.ndarray
    tvec: np.ndarray
    rms: float | None = None
    n_markers: int = 0

    def __post_init__(self):
        object.__setattr__(self, "rvec", np.asarray(self.rvec, np.float64).reshape(3))
        object.__setattr__(self, "tvec", np.asarray(self.tvec, np.float64).reshape(3))
        R = cv2.Rodrigues(self.rvec)[0]
        R.setflags(write=False)
        c = -R.T @ self.tvec
        c.setflags(write=False)
        object.__setattr__(self, "_R", R)
        object.__setattr__(self, "_c", c)

    @property
    def R(self) -> np.ndarray:
        """Rotation matrix world -> camera."""
        return self._R

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates [mm]."""
        return self._c

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 0.0, 1.0)) -> "CameraPose":
        """Camera at ``eye`` looking at ``target`` (world mm), image 'up' towards ``up``."""
        eye = np.asarray(eye, float)
        fwd = np.asarray(target, float) - eye
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, np.asarray(up, float))
        if np.linalg.norm(right) < 1e-9:
            raise VisionError("look_at: viewing direction is parallel to 'up'")
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd])
        return cls(cv2.Rodrigues(R)[0], -R @ eye)

    def rays(self, K_inv_points: np.ndarray) -> np.ndarray:
        """World directions (k, 3) of normalised image points (k, 2) (undistorted, K removed)."""
        p = np.column_stack([K_inv_points, np.ones(len(K_inv_points))])
        return p @ self.R  # R.T @ p for each row
