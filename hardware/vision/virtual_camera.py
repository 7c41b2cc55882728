"""Virtual camera: renders the simulated prototype as a webcam would see it, behind the
interface of ``cv2.VideoCapture``, so the tracker runs unchanged on a device and on simulated
state. Filled anti-aliased polygons at 1/16 px (no ray tracing), lens distortion by one remap,
then blur, noise, occluders and dropped frames."""
from __future__ import annotations

import cv2
import numpy as np

from .camera_model import CameraIntrinsics, CameraPose
from .geometry import SurfaceGeometry, VisionError

__all__ = ["COLORS", "VirtualCamera", "project_points", "default_view"]

COLORS = {
    # BGR of the disks; the tracker's default HSV bands (tracker.DEFAULT_COLORS) match them
    "orange": (0, 140, 255),
    "green": (60, 200, 40),
    "blue": (230, 120, 20),
    "magenta": (200, 40, 200),
}

# OpenCV's RNG seed is a C int
_CV_SEED_MOD = 2**31 - 1
_SHIFT = 4                      # fixed-point bits of the drawing calls: 1/16 px vertices
_SCALE = float(1 << _SHIFT)


def project_points(pts: np.ndarray, pose: CameraPose, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection (no distortion) of world points (k, 3): pixels (k, 2), depths (k,)."""
    pc = pts @ pose.R.T + pose.tvec
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc[:, :2] / z[:, None]) @ K[:2, :2].T + K[:2, 2]
    return uv, z


def _fix(uv: np.ndarray) -> np.ndarray:
    return np.round(uv * _SCALE).astype(np.int32)


def default_view(geometry: SurfaceGeometry, width: int = 640, height: int = 480,
                 hfov_deg: float = 60.0, margin: float = 0.06) -> tuple[CameraIntrinsics, CameraPose]:
    """A webcam placement for the simulated rig: square pixels, no distortion, above the south
    side (a fifth of the depth beyond it) looking at the centre, as low as keeps every marker
    inside the image with ``margin`` (fraction of the size) to spare."""
    intr = CameraIntrinsics.from_fov(width, height, hfov_deg)
    X, Y = geometry.grid.size
    pts = np.concatenate([m.corners() for m in geometry.markers]) if geometry.markers else \
        np.array([[0, 0, 0], [X, Y, 0.0]])
    target = (X / 2, Y / 2, 0.0)
    for hgt in np.arange(200.0, 20000.0, 10.0):
        pose = CameraPose.look_at((X / 2, -0.2 * Y, hgt), target)
        uv, z = project_points(pts, pose, intr.K)
        if np.all(z > 0) and uv[:, 0].min() >= margin * width and uv[:, 0].max() <= (1 - margin) * width \
                and uv[:, 1].min() >= margin * height and uv[:, 1].max() <= (1 - margin) * height:
            return intr, pose
    raise VisionError("default_view: no camera height keeps every marker in view")


class VirtualCamera:
    """A rendered capture device looking at the simulated surface.

    Parameters
    ----------
    geometry : SurfaceGeometry
        Cells, markers and exits to draw.
    intrinsics : CameraIntrinsics
        The virtual lens (its distortion is applied to the frames).
    pose : CameraPose
        Where the camera is (world to camera).
    n_objects : int
        Number of objects in the state; colours default to all ``"orange"``.
    colors : sequence of str, optional
        Colour name (key of :data:`COLORS`) of each object.
    radius : float
        Disk (or hemisphere) radius [mm].
    shape : str
        ``"disk"`` (flat, lying on the surface) or ``"hemisphere"`` (dome up, its flat face on
        the cell, like the prototype's polycarbonate hemispheres).
    lift : float
        Height of the disk above the surface [mm] (0: a flat marker disk on the cell).
    blur_sigma : float
        Gaussian blur of the optics [px] (0: none).
    noise_sigma : float
        Sensor noise, standard deviation in grey levels (0: none).
    drop_rate : float
        Probability that a frame is dropped (``read`` returns ``(False, None)``).
    latency_s : float
        Capture latency this camera stands for (exposure to delivery) [s], kept as
        :attr:`latency_s` for ``TrackerConfig.capture_latency_s``; a frame shows the state at
        the time it was set, the delay itself is not simulated.
    seed : int
        Seed of the noise and drop generator (deterministic frames).
    scene : callable, optional
        Pull model: ``scene() -> (t, heights, positions, visible)`` is called by every
        ``grab``/``read`` for the state to show (a camera read from its own thread, like a
        capture device); without it the state is the one last given to :meth:`set_state`.
    """

    def __init__(self, geometry: SurfaceGeometry, intrinsics: CameraIntrinsics, pose: CameraPose, *,
                 n_objects: int = 1, colors=None, radius: float = 20.0, lift: float = 0.0,
                 blur_sigma: float = 0.7, noise_sigma: float = 2.0, drop_rate: float = 0.0,
                 latency_s: float = 0.0, seed: int = 0, scene=None, shape: str = "disk"):
        self.geometry = geometry
        self.intrinsics = intrinsics
        self.radius = float(radius)
        self.lift = float(lift)
        if shape not in ("disk", "hemisphere"):
            raise VisionError(f"shape must be 'disk' or 'hemisphere', got {shape!r}")
        self.shape = shape
        self.blur_sigma = float(blur_sigma)
        self.noise_sigma = float(noise_sigma)
        if not 0.0 <= drop_rate <= 1.0:
            raise VisionError(f"drop_rate must be in [0, 1], got {drop_rate}")
        self.drop_rate = float(drop_rate)
        self.latency_s = float(latency_s)
        self._rng = np.random.default_rng(seed)
        self._seed = int(seed)
        self.scene = scene
        self._open = True
        self._drop_pending = 0
        self._grabbed: np.ndarray | None = None
        self._occluders: list[np.ndarray] = []
        self.frames_read = 0
        self.frames_dropped = 0
        self.timestamp = 0.0          # state time of the last frame delivered (or dropped) [s]
        self._t = 0.0
        g = geometry.grid
        self._Z = np.full((g.n + 1, g.m + 1), geometry.stroke / 2.0)
        self._pos = np.zeros((n_objects, 2))
        self._visible = np.ones(n_objects, bool)
        self.colors = list(colors) if colors is not None else ["orange"] * n_objects
        self._check_colors(self.colors, n_objects)
        w, h = intrinsics.size
        self._map = None
        if intrinsics.has_distortion:
            from .calibration import distortion_map
            self._map = cv2.convertMaps(*distortion_map(intrinsics), cv2.CV_16SC2)
        self._circle = np.stack([np.cos(np.linspace(0, 2 * np.pi, 48, endpoint=False)),
                                 np.sin(np.linspace(0, 2 * np.pi, 48, endpoint=False))], axis=1)
        self.set_pose(pose)

    @staticmethod
    def _check_colors(colors, n):
        if len(colors) != n:
            raise VisionError(f"colors must name {n} objects, got {len(colors)}")
        for c in colors:
            if c not in COLORS:
                raise VisionError(f"unknown object colour {c!r}; known: {', '.join(COLORS)}")

    # --- the simulated world -------------------------------------------------------------------
    def set_pose(self, pose: CameraPose) -> None:
        """Move the camera (re-renders the static frame and markers once)."""
        self.pose = pose
        self._static = self._render_static()

    def set_state(self, t: float, heights, positions, visible=None, colors=None) -> None:
        """The state the next frame shows: time [s], node heights (grid array or node order),
        object floor positions (k, 2) [mm], which objects are on the surface (delivered ones
        are not), optional colour names."""
        self._t = float(t)
        self._Z = self.geometry.node_heights(heights).astype(float, copy=True)
        pos = np.asarray(positions, float).reshape(-1, 2)
        self._pos = pos.copy()
        self._visible = np.ones(len(pos), bool) if visible is None else np.asarray(visible, bool).copy()
        if colors is not None:
            self._check_colors(list(colors), len(pos))
            self.colors = list(colors)
        elif len(self.colors) != len(pos):
            self._check_colors(self.colors, len(pos))

    def set_occluders(self, polygons) -> None:
        """Image-space polygons (each (k, 2) px) drawn over the scene, e.g. a hand; [] clears."""
        self._occluders = [np.asarray(p, float).reshape(-1, 2) for p in polygons]

    def drop_next(self, n: int = 1) -> None:
        """Drop the next ``n`` frames (they are read as ``(False, None)``)."""
        self._drop_pending += int(n)

    # --- cv2.VideoCapture interface ------------------------------------------------------------
    def isOpened(self) -> bool:  # noqa: N802 (cv2.VideoCapture's name)
        return self._open

    def release(self) -> None:
        self._open = False
        self._grabbed = None

    def grab(self) -> bool:
        """Capture the current state; False if the frame is dropped or the camera released."""
        if not self._open:
            return False
        if self.scene is not None:
            self.set_state(*self.scene())
        self.timestamp = self._t
        drop = self._drop_pending > 0 or (self.drop_rate > 0 and self._rng.random() < self.drop_rate)
        if drop:
            self._drop_pending = max(0, self._drop_pending - 1)
            self.frames_dropped += 1
            self._grabbed = None
            return False
        self._grabbed = self.render()
        self.frames_read += 1
        return True

    def retrieve(self, image=None, flag: int = 0):
        if self._grabbed is None:
            return False, None
        frame, self._grabbed = self._grabbed, None
        return True, frame

    def read(self, image=None):
        """``(True, frame)`` (BGR uint8, height x width x 3), or ``(False, None)`` when dropped."""
        if not self.grab():
            return False, None
        return self.retrieve()

    def get(self, prop: int) -> float:
        w, h = self.intrinsics.size
        return {cv2.CAP_PROP_FRAME_WIDTH: float(w), cv2.CAP_PROP_FRAME_HEIGHT: float(h),
                cv2.CAP_PROP_POS_MSEC: 1000.0 * self.timestamp,
                cv2.CAP_PROP_POS_FRAMES: float(self.frames_read + self.frames_dropped)}.get(prop, 0.0)

    def set(self, prop: int, value: float) -> bool:
        return False  # like a device that refuses the property

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()

    # --- rendering -------------------------------------------------------------------------------
    def _poly(self, img, pts3d, color):
        uv, z = project_points(pts3d, self.pose, self.intrinsics.K)
        if np.any(z <= 1.0):
            return  # behind the camera: skip rather than draw a wrapped polygon
        cv2.fillConvexPoly(img, _fix(uv), color, cv2.LINE_AA, _SHIFT)

    def _render_static(self) -> np.ndarray:
        """Background, fixed frame and markers (they do not move with the actuators)."""
        w, h = self.intrinsics.size
        img = np.full((h, w, 3), 35, np.uint8)
        g = self.geometry.grid
        X, Y = g.size
        mk = self.geometry.markers
        pad = max([0.0] + [max(abs(m.x - X / 2) - X / 2, abs(m.y - Y / 2) - Y / 2) + 0.7 * m.size
                           for m in mk]) + 20.0
        frame = np.array([[-pad, -pad, 0], [X + pad, -pad, 0], [X + pad, Y + pad, 0], [-pad, Y + pad, 0]])
        self._poly(img, frame, (105, 105, 105))
        dic = cv2.aruco.getPredefinedDictionary(self.geometry.dictionary)
        for m in mk:
            # the marker and its white quiet zone as one texture, warped once per pose (the
            # static layer), so adjacent bits show no anti-aliasing seams
            nb = dic.markerSize + 2
            px = 16                                  # texture pixels per bit
            quiet = 2 * px                           # quiet zone of two bits
            tex = np.full((nb * px + 2 * quiet,) * 2, 245, np.uint8)
            bits = cv2.aruco.generateImageMarker(dic, m.id, nb)
            tex[quiet:-quiet, quiet:-quiet] = np.where(
                cv2.resize(bits, (nb * px, nb * px), interpolation=cv2.INTER_NEAREST) > 127, 245, 0)
            n = tex.shape[0]
            half = m.size / 2 * n / (nb * px)
            world = np.array([[m.x - half, m.y + half, m.z], [m.x + half, m.y + half, m.z],
                              [m.x + half, m.y - half, m.z], [m.x - half, m.y - half, m.z]])
            uv, z = project_points(world, self.pose, self.intrinsics.K)
            if np.any(z <= 1.0):
                continue
            # warp at 4x around the marker and average down: a direct warp minifies the texture
            # without a prefilter and moves its edges by up to a quarter pixel
            ss = 4
            x0, y0 = np.floor(uv.min(0)).astype(int) - 2
            x1, y1 = np.ceil(uv.max(0)).astype(int) + 3
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
            if x1 <= x0 or y1 <= y0:
                continue
            dst = (uv - [x0, y0] + 0.5) * ss - 0.5
            src = np.array([[0, 0], [n, 0], [n, n], [0, n]], np.float32) - 0.5
            H = cv2.getPerspectiveTransform(src, dst.astype(np.float32))
            size = ((x1 - x0) * ss, (y1 - y0) * ss)
            warped = cv2.warpPerspective(tex, H, size, flags=cv2.INTER_LINEAR)
            alpha = cv2.warpPerspective(np.full((n, n), 255, np.uint8), H, size, flags=cv2.INTER_LINEAR)
            warped = cv2.resize(warped, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA).astype(np.float32)
            a = cv2.resize(alpha, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA).astype(np.float32)[..., None] / 255.0
            roi = img[y0:y1, x0:x1].astype(np.float32)
            img[y0:y1, x0:x1] = (roi * (1 - a) + warped[..., None] * a + 0.5).astype(np.uint8)
        return img

    def _dome(self, xy, Z) -> np.ndarray:
        """Points of a hemisphere standing on the cell under ``xy``: its flat face in the
        cell's tangent plane there, 10-degree rings up to the pole (a convex body: its image
        is the convex hull of theirs)."""
        h = 0.5
        x, y = float(xy[0]), float(xy[1])
        sh = self.geometry.surface_height
        z0 = float(sh(x, y, Z)) + self.lift
        gx = float(sh(x + h, y, Z) - sh(x - h, y, Z)) / (2 * h)
        gy = float(sh(x, y + h, Z) - sh(x, y - h, Z)) / (2 * h)
        n = np.array([-gx, -gy, 1.0]) / np.sqrt(1 + gx * gx + gy * gy)
        e1 = np.array([1.0, 0.0, gx])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        c = np.array([x, y, z0])
        pts = [c + self.radius * n]
        for el in np.radians(np.arange(0, 90, 10)):
            ring = np.cos(el) * (self._circle[:, :1] * e1 + self._circle[:, 1:] * e2) + np.sin(el) * n
            pts.append(c + self.radius * ring)
        return np.vstack([np.atleast_2d(p) for p in pts])

    def render(self, heights=None, positions=None, visible=None) -> np.ndarray:
        """One frame of the given state (default: the state set last), distortion, blur and
        noise applied; occluders drawn; never dropped."""
        Z = self._Z if heights is None else self.geometry.node_heights(heights)
        pos = self._pos if positions is None else np.asarray(positions, float).reshape(-1, 2)
        vis = (self._visible if positions is None else np.ones(len(pos), bool)) if visible is None \
            else np.asarray(visible, bool)
        img = self._static.copy()
        g = self.geometry.grid
        K = self.intrinsics.K
        ci, cj = g.cell_index
        x0, y0 = ci * g.W, cj * g.L
        corners = np.stack([
            np.stack([x0, y0, Z[ci, cj]], 1), np.stack([x0 + g.W, y0, Z[ci + 1, cj]], 1),
            np.stack([x0 + g.W, y0 + g.L, Z[ci + 1, cj + 1]], 1), np.stack([x0, y0 + g.L, Z[ci, cj + 1]], 1)],
            axis=1)                                     # (cells, 4, 3)
        uv, z = project_points(corners.reshape(-1, 3), self.pose, K)
        uv = uv.reshape(-1, 4, 2)
        depth = z.reshape(-1, 4).mean(axis=1)
        # shade each cell by its tilt towards a light above the camera (video readability)
        nrm = np.cross(corners[:, 1] - corners[:, 0], corners[:, 3] - corners[:, 0])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        light = np.array([0.3, -0.4, 1.0]) / np.linalg.norm([0.3, -0.4, 1.0])
        shade = 0.75 + 0.25 * np.clip(nrm @ light, 0, 1)
        for k in np.argsort(-depth):               # painter's order: far cells first
            val = int(215 * shade[k])
            pts = _fix(uv[k])
            cv2.fillConvexPoly(img, pts, (val, val, val - 5), cv2.LINE_AA, _SHIFT)
            cv2.polylines(img, [pts], True, (80, 80, 80), 1, cv2.LINE_AA, _SHIFT)
        if len(pos):
            r = self.radius
            for k in np.flatnonzero(vis):
                if self.shape == "hemisphere":
                    puv, pz = project_points(self._dome(pos[k], Z), self.pose, K)
                    if np.all(pz > 1.0):
                        hull = cv2.convexHull(_fix(puv))
                        cv2.fillConvexPoly(img, hull, COLORS[self.colors[k]], cv2.LINE_AA, _SHIFT)
                    continue
                ring = pos[k] + r * self._circle
                zr = self.geometry.surface_height(ring[:, 0], ring[:, 1], Z) + self.lift
                puv, pz = project_points(np.column_stack([ring, zr]), self.pose, K)
                if np.all(pz > 1.0):
                    cv2.fillPoly(img, [_fix(puv)], COLORS[self.colors[k]], cv2.LINE_AA, _SHIFT)
        for poly in self._occluders:
            cv2.fillPoly(img, [_fix(poly)], (28, 28, 28), cv2.LINE_AA, _SHIFT)
        if self._map is not None:
            img = cv2.remap(img, self._map[0], self._map[1], cv2.INTER_LINEAR, borderValue=(35, 35, 35))
        if self.blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma)
        if self.noise_sigma > 0:
            noise = np.empty(img.shape, np.int16)
            # OpenCV's generator (fast), reseeded per frame so a run's frames are reproducible;
            # it takes a C int, and run.seed goes up to 2**63 - 1: the seed is folded into
            # [0, 2**31 - 1), which leaves every seed below 2147 as it was
            cv2.setRNGSeed((self._seed * 1_000_003 + self.frames_read) % _CV_SEED_MOD)
            cv2.randn(noise, 0, self.noise_sigma)
            img = cv2.add(img, noise, dtype=cv2.CV_8U)
        return img
