"""Object tracker: camera pose from ArUco markers on the fixed frame, coloured disks found by an
HSV threshold, mapped onto the surface at its current height, kept as tracks with identity,
velocity, a lost state and delivery through an exit.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from .assignment import assign
from .camera_model import CameraIntrinsics, CameraPose
from .geometry import SurfaceGeometry, VisionError, intersect_surface

__all__ = ["DEFAULT_COLORS", "TrackerConfig", "Detection", "ObjectEstimate", "Measurement",
           "Tracker", "FlatHomography", "detect_markers", "estimate_pose"]

# HSV bands (OpenCV hue 0-180) of the disk colours; grey cells, black/white markers and the
# dark frame have saturation near 0 and fall outside every band
DEFAULT_COLORS = {
    "orange": ((8, 110, 90), (25, 255, 255)),
    "green": ((45, 110, 80), (75, 255, 255)),
    "blue": ((95, 110, 80), (115, 255, 255)),
    "magenta": ((140, 90, 80), (165, 255, 255)),
}

TRACKED, COASTING, LOST, SEARCHING, DELIVERED = "tracked", "coasting", "lost", "searching", "delivered"


@dataclass
class TrackerConfig:
    """Tracker settings (lengths in mm, times in s).

    Parameters
    ----------
    colors : dict
        Colour name -> (HSV low, HSV high) band, OpenCV scale (H 0-180, S and V 0-255).
    radius : float
        Disk (or hemisphere) radius, used to undo the perspective shift of a blob's centroid [mm].
    shape : str
        ``"disk"`` (flat on the surface) or ``"hemisphere"`` (dome up on its flat face): what
        the centroid correction models. A hemisphere's image centroid lies well off the image
        of its contact point (several mm at the prototype's viewing angles); the position
        reported is the centre of its flat face.
    lift : float
        Height of the tracked disk above the surface [mm].
    min_area_px, max_area_px : int
        Blob area range accepted as an object [px].
    gate_mm : float
        Largest distance between a track's prediction and a detection it may take [mm]
        (widened by three standard deviations of the prediction).
    reacquire_mm : float
        Largest distance from a lost track's last position at which a new detection takes
        that track's identity back [mm].
    lost_after : int
        A track is "lost" after this many consecutive received frames without a detection
        (dropped frames do not count: nothing was seen either way).
    accel_noise : float
        Standard deviation of the white acceleration of the constant-velocity Kalman filter
        [mm/s^2]. 1000 follows the prototype's U-turn at 7 Hz within 25 mm/s away from wall
        impacts and recovers from one in about 4 frames (3000 rings longer after an impact).
    meas_noise : float
        Standard deviation of a position measurement [mm].
    exit_reach_mm, exit_misses : float, int
        A track missed in ``exit_misses`` (2) received frames in a row whose last detection was
        within ``exit_reach_mm`` (50 mm, 2.5 disk radii) of an exit opening is delivered,
        besides a track whose path crosses an exit. (An object hidden right next to an exit
        is therefore taken as delivered.)
    pose_every : int
        Re-estimate the camera pose from the markers every that many frames (0: once, on the
        first frame, and on :meth:`Tracker.locate_camera`).
    min_markers : int
        Fewest markers a pose estimate accepts.
    capture_latency_s : float
        Latency from exposure to the frame reaching the tracker (camera and driver), added
        to the processing time in each measurement's ``latency_s``.
    """

    colors: dict = field(default_factory=lambda: dict(DEFAULT_COLORS))
    radius: float = 20.0
    shape: str = "disk"
    lift: float = 0.0
    min_area_px: int = 15
    max_area_px: int = 20000
    gate_mm: float = 60.0
    reacquire_mm: float = 250.0
    lost_after: int = 5
    accel_noise: float = 1000.0
    meas_noise: float = 0.7
    exit_reach_mm: float = 50.0
    exit_misses: int = 2
    pose_every: int = 0
    min_markers: int = 3
    capture_latency_s: float = 0.0

    def __post_init__(self):
        for name in ("radius", "gate_mm", "reacquire_mm", "accel_noise", "meas_noise"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise VisionError(f"tracker {name} must be > 0, got {v!r}")
        if self.shape not in ("disk", "hemisphere"):
            raise VisionError(f"tracker shape must be 'disk' or 'hemisphere', got {self.shape!r}")
        if int(self.exit_misses) < 1 or not self.exit_reach_mm >= 0:
            raise VisionError(f"tracker exit_misses must be >= 1 and exit_reach_mm >= 0, got "
                              f"{self.exit_misses!r}, {self.exit_reach_mm!r}")
        if int(self.lost_after) < 1:
            raise VisionError(f"tracker lost_after must be >= 1 frame, got {self.lost_after!r}")
        if int(self.min_markers) < 1:
            raise VisionError(f"tracker min_markers must be >= 1, got {self.min_markers!r}")


@dataclass(frozen=True)
class Detection:
    """One blob of one frame: colour, image centroid [px], area [px], surface point [mm];
    ``merged`` when its area exceeds 1.6 times that of one disk there (objects touching or
    crossing: no track takes it, they coast)."""

    color: str
    u: float
    v: float
    area: float
    x: float
    y: float
    z: float
    cell: tuple
    merged: bool = False


@dataclass(frozen=True)
class ObjectEstimate:
    """A track as reported in one measurement.

    ``x, y, z`` [mm] and ``vx, vy`` [mm/s] are the filtered state at the measurement's time
    ``t`` (predicted when the object was not seen in this frame); ``t_seen`` is the time of the
    last frame it was detected in; ``status`` is one of "tracked" (seen in this frame),
    "coasting" (missed fewer than ``lost_after`` frames), "lost", "searching" (an initial track
    not seen yet) and "delivered" (left through exit ``exit_index``)."""

    id: int
    color: str
    status: str
    x: float
    y: float
    z: float
    vx: float
    vy: float
    t_seen: float
    missed: int
    cell: tuple
    exit_index: int = -1

    @property
    def delivered(self) -> bool:
        return self.status == DELIVERED

    @property
    def valid(self) -> bool:
        """True while the position is a measurement or a short prediction (tracked, coasting)."""
        return self.status in (TRACKED, COASTING)


@dataclass(frozen=True)
class Measurement:
    """What the tracker reports for one frame (or one dropped frame).

    Attributes
    ----------
    t : float
        Timestamp of the frame, in the caller's clock [s].
    index : int
        Frame counter (dropped frames included).
    dropped : bool
        No frame arrived (the capture device returned ``ok == False``); ``objects`` are the
        estimates of the last frame, unchanged.
    pose_ok : bool
        The tracker has a camera pose; without one no object can be placed.
    processing_s : float
        Wall time spent in :meth:`Tracker.update` [s].
    latency_s : float
        ``capture_latency_s + processing_s``: from exposure to this result [s].
    objects : tuple of ObjectEstimate
        Every track, ordered by id.
    detections : tuple of Detection
        The blobs found in this frame.
    """

    t: float
    index: int
    dropped: bool
    pose_ok: bool
    processing_s: float
    latency_s: float
    objects: tuple
    detections: tuple = ()

    def by_id(self, k: int) -> ObjectEstimate:
        for o in self.objects:
            if o.id == k:
                return o
        raise KeyError(k)

    # arrays over the objects in id order, for components that copy them into outputs
    def _arr(self, f) -> np.ndarray:
        return np.array([f(o) for o in self.objects], dtype=float)

    @property
    def x(self) -> np.ndarray:
        return self._arr(lambda o: o.x)

    @property
    def y(self) -> np.ndarray:
        return self._arr(lambda o: o.y)

    @property
    def vx(self) -> np.ndarray:
        return self._arr(lambda o: o.vx)

    @property
    def vy(self) -> np.ndarray:
        return self._arr(lambda o: o.vy)

    @property
    def t_seen(self) -> np.ndarray:
        return self._arr(lambda o: o.t_seen)

    @property
    def delivered(self) -> np.ndarray:
        """Bool per object: left through an exit."""
        return np.array([o.status == DELIVERED for o in self.objects], bool)

    @property
    def lost(self) -> np.ndarray:
        """Bool per object: not detected in this frame (coasting, lost, searching, or the frame
        was dropped) and not delivered; its position is a prediction or the last fix."""
        return np.array([o.status != DELIVERED and (self.dropped or o.status != TRACKED)
                         for o in self.objects], bool)

    @property
    def latency(self) -> float:
        """Alias of ``latency_s``."""
        return self.latency_s


@dataclass
class _Track:
    id: int
    color: str
    s: np.ndarray          # state [x, y, vx, vy] at time t
    P: np.ndarray
    t: float
    t_seen: float
    status: str
    z: float = 0.0
    cell: tuple = (0, 0)
    missed: int = 0
    exit_index: int = -1
    fix: tuple | None = None   # floor position of the last detection


def detect_markers(frame: np.ndarray, dictionary: int = 0):
    """ArUco markers in a BGR or grey frame, corners refined to sub-pixel.

    Returns
    -------
    ids : ndarray (k,) of int
    corners : ndarray (k, 4, 2) [px], ArUco order (top-left, top-right, bottom-right, bottom-left)
    """
    det = _aruco_detector(dictionary)
    grey = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    corners, ids, _ = det.detectMarkers(grey)
    if ids is None or len(ids) == 0:
        return np.zeros(0, int), np.zeros((0, 4, 2))
    quads = np.array(corners, np.float64).reshape(-1, 4, 2)
    return ids.ravel().astype(int), np.array([_refine_by_edges(grey, q) for q in quads])


def _refine_by_edges(grey: np.ndarray, quad: np.ndarray, half: float = 2.5, step: float = 0.1,
                     n_along: int = 16) -> np.ndarray:
    """Marker corners as intersections of the four outer edges, each a line fitted to the
    sub-pixel mid-level crossings of intensity profiles across it.

    Corner refinement on the corner itself (cornerSubPix) is biased at an outer corner by a
    few tenths of a pixel; a straight edge's mid-level crossing is not (rendered markers: 0.06
    px mean corner error against 0.2 px). Keeps the given corners if an edge has too few
    clean crossings (a partly hidden marker)."""
    g = grey.astype(np.float32) if grey.dtype != np.float32 else grey
    c = quad.mean(0)
    ts = np.linspace(0.15, 0.85, n_along)
    ss = np.arange(-half, half + 1e-9, step)
    lines = []
    for i in range(4):
        a, b = quad[i], quad[(i + 1) % 4]
        d = (b - a) / np.linalg.norm(b - a)
        nrm = np.array([d[1], -d[0]])
        if np.dot(nrm, (a + b) / 2 - c) < 0:
            nrm = -nrm                                   # outward: from the black border to the white
        P = a + (b - a) * ts[:, None, None] + nrm * ss[None, :, None]
        prof = cv2.remap(g, P[..., 0].astype(np.float32), P[..., 1].astype(np.float32), cv2.INTER_LINEAR)
        pts = []
        for k in range(n_along):
            p = prof[k]
            lo, hi = p[:5].mean(), p[-5:].mean()
            if hi - lo < 40:
                continue
            mid = 0.5 * (lo + hi)
            j = np.flatnonzero((p[:-1] < mid) & (p[1:] >= mid))
            if len(j) != 1:
                continue
            j = j[0]
            s = ss[j] + step * (mid - p[j]) / (p[j + 1] - p[j])
            pts.append(a + (b - a) * ts[k] + nrm * s)
        if len(pts) < n_along // 2:
            return quad
        vx, vy, x0, y0 = cv2.fitLine(np.array(pts, np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()
        lines.append((np.array([x0, y0], float), np.array([vx, vy], float)))
    out = np.empty((4, 2))
    for i in range(4):
        (p1, d1), (p2, d2) = lines[i - 1], lines[i]      # edges ending and starting at corner i
        try:
            t = np.linalg.solve(np.column_stack([d1, -d2]), p2 - p1)
        except np.linalg.LinAlgError:
            return quad
        out[i] = p1 + t[0] * d1
    if np.max(np.linalg.norm(out - quad, axis=1)) > 2.0:
        return quad                                      # the fit went astray: keep ArUco's
    return out


_DETECTORS: dict = {}


def _aruco_detector(dictionary: int):
    if dictionary not in _DETECTORS:
        p = cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        p.cornerRefinementWinSize = 3
        p.cornerRefinementMinAccuracy = 0.01
        p.cornerRefinementMaxIterations = 50
        _DETECTORS[dictionary] = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(dictionary), p)
    return _DETECTORS[dictionary]


def estimate_pose(frame: np.ndarray, geometry: SurfaceGeometry, intrinsics: CameraIntrinsics,
                  min_markers: int = 3) -> CameraPose:
    """Camera pose from the geometry's markers seen in ``frame`` (solvePnP on all their
    corners: IPPE for the planar start, then Levenberg-Marquardt refinement).

    Raises
    ------
    VisionError
        Fewer than ``min_markers`` known markers are visible.
    """
    ids, corners = detect_markers(frame, geometry.dictionary)
    known = {m.id for m in geometry.markers}
    keep = np.array([i in known for i in ids], bool)
    ids, corners = ids[keep], corners[keep]
    if len(ids) < min_markers:
        raise VisionError(f"camera pose needs at least {min_markers} markers, found {len(ids)} "
                          f"(ids {sorted(ids.tolist())})")
    obj = geometry.marker_object_points(ids)
    img = corners.reshape(-1, 2)
    planar = np.ptp(obj[:, 2]) < 1e-9
    flag = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP
    ok, rvec, tvec = cv2.solvePnP(obj, img, intrinsics.K, intrinsics.dist, flags=flag)
    if not ok:
        raise VisionError("solvePnP failed on the marker corners")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, intrinsics.K, intrinsics.dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, intrinsics.K, intrinsics.dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    return CameraPose(rvec, tvec, rms, len(ids))


class Tracker:
    """Tracks coloured disks on the morphing surface, frame by frame.

    Parameters
    ----------
    geometry : SurfaceGeometry
        Cells, exits and the markers' world points.
    intrinsics : CameraIntrinsics
        From the calibration file of the camera (``CameraIntrinsics.load``).
    config : TrackerConfig, optional
    pose : CameraPose, optional
        A known camera pose; default: estimated from the markers on the first frame.
    initial : array (k, 2), optional
        Expected start positions [mm] of k objects: tracks 0..k-1 are created there ("searching")
        so identities follow that order (the scenario's object numbering); then no other
        tracks are created. Without it every unmatched detection starts a new track.
    colors : sequence of str, optional
        Colour of each initial object (default: any colour of ``config.colors``).

    Notes
    -----
    :meth:`update` is the whole per-frame step: it works the same on frames of a
    ``cv2.VideoCapture`` and of a :class:`VirtualCamera`.
    """

    def __init__(self, geometry: SurfaceGeometry, intrinsics: CameraIntrinsics,
                 config: TrackerConfig | None = None, pose: CameraPose | None = None,
                 initial=None, colors=None):
        self.geometry = geometry
        self.intrinsics = intrinsics
        self.config = config or TrackerConfig()
        self.pose = pose
        self._index = 0
        self._tracks: list[_Track] = []
        self._fixed = initial is not None
        self._circle = np.stack([np.cos(np.linspace(0, 2 * np.pi, 24, endpoint=False)),
                                 np.sin(np.linspace(0, 2 * np.pi, 24, endpoint=False))], axis=1)
        if initial is not None:
            init = np.asarray(initial, float).reshape(-1, 2)
            cols = list(colors) if colors is not None else [None] * len(init)
            if len(cols) != len(init):
                raise VisionError(f"colors must name {len(init)} objects, got {len(cols)}")
            for k, (p, c) in enumerate(zip(init, cols)):
                if c is not None and c not in self.config.colors:
                    raise VisionError(f"unknown object colour {c!r}; known: {', '.join(self.config.colors)}")
                self._tracks.append(self._new_track(k, c, p, 0.0, SEARCHING))
        self._last: Measurement | None = None
        # the coarse saturation mask takes anything at least as saturated and bright as a band
        self._s_min = int(min(lo[1] for lo, _ in self.config.colors.values()))
        self._v_min = int(min(lo[2] for lo, _ in self.config.colors.values()))

    # --- camera -------------------------------------------------------------------------------
    def locate_camera(self, frame: np.ndarray) -> CameraPose:
        """Estimate and keep the camera pose from the markers in ``frame``."""
        self.pose = estimate_pose(frame, self.geometry, self.intrinsics, self.config.min_markers)
        return self.pose

    def pixels_to_surface(self, pixels, heights):
        """Surface points (k, 3) [mm] and cells (k, 2) under image points (k, 2) [px] of the
        distorted frame, at the given node heights (exact ray-surface intersection)."""
        if self.pose is None:
            raise VisionError("no camera pose yet: call locate_camera or update first")
        pix = np.asarray(pixels, np.float64).reshape(-1, 1, 2)
        if len(pix) == 0:
            return np.zeros((0, 3)), np.zeros((0, 2), int)
        if self.intrinsics.has_distortion:
            nrm = cv2.undistortPointsIter(pix, self.intrinsics.K, self.intrinsics.dist, None, None,
                                          (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9))
        else:
            K = self.intrinsics.K
            nrm = (pix - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
        dirs = self.pose.rays(nrm.reshape(-1, 2))
        return intersect_surface(self.geometry, self.pose.center, dirs, heights, self.config.lift)

    def surface_to_pixels(self, points) -> np.ndarray:
        """Image points (k, 2) [px, distorted frame] of world points (k, 3) [mm]."""
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        uv, _ = cv2.projectPoints(pts, self.pose.rvec, self.pose.tvec, self.intrinsics.K, self.intrinsics.dist)
        return uv.reshape(-1, 2)

    # --- detection ------------------------------------------------------------------------------
    def detect(self, frame: np.ndarray, heights) -> list[Detection]:
        """Coloured blobs of ``frame`` placed on the surface at ``heights``.

        Each blob's centroid is taken in the image, then corrected for the perspective shift
        of a disk's image centroid from the image of its centre (computed from the disk
        projected at the first estimate), and the corrected point is intersected with the
        surface.
        """
        cfg = self.config
        blobs = self._blobs(frame)
        if not blobs:
            return []
        uv = np.array([[b[1], b[2]] for b in blobs])
        Z = self.geometry.node_heights(heights)
        pts, _ = self.pixels_to_surface(uv, Z)
        # the image centroid of a tilted disk (or a dome) is not the image of its centre: predict
        # the shift from the object drawn at the current estimate, remove it, intersect again
        # (a disk needs one pass; a hemisphere's shift is larger, three passes converge)
        single = np.zeros(len(uv))
        for _ in range(1 if cfg.shape == "disk" else 3):
            shift = np.zeros_like(uv)
            for k, p in enumerate(pts):
                poly = self._outline_uv(p, Z)
                c_uv = self.surface_to_pixels(p[None, :])[0]
                m = cv2.moments(poly.astype(np.float32))
                if m["m00"] > 0:
                    shift[k] = (m["m10"] / m["m00"] - c_uv[0], m["m01"] / m["m00"] - c_uv[1])
                    single[k] = m["m00"]
            pts, cells = self.pixels_to_surface(uv - shift, Z)
        return [Detection(b[0], float(b[1]), float(b[2]), b[3], float(p[0]), float(p[1]), float(p[2]),
                          (int(c[0]), int(c[1])), bool(b[3] > 1.6 * a1))
                for b, p, c, a1 in zip(blobs, pts, cells, single)]

    def _outline_uv(self, p, Z) -> np.ndarray:
        """Image outline (k, 2) of the object whose centre is the surface point p."""
        cfg = self.config
        r = cfg.radius
        if cfg.shape == "disk":
            ring = p[:2] + r * self._circle
            zr = self.geometry.surface_height(ring[:, 0], ring[:, 1], Z) + cfg.lift
            return self.surface_to_pixels(np.column_stack([ring, zr]))
        # hemisphere: the convex hull of its base ring and three rings up to the pole, in the
        # cell's tangent plane at p
        d = 1.0
        sh = self.geometry.surface_height
        gx = float(sh(p[0] + d, p[1], Z) - sh(p[0] - d, p[1], Z)) / (2 * d)
        gy = float(sh(p[0], p[1] + d, Z) - sh(p[0], p[1] - d, Z)) / (2 * d)
        n = np.array([-gx, -gy, 1.0])
        n /= np.linalg.norm(n)
        u = np.cross([0.0, 1.0, 0.0], n)
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        rings = [p + r * n]
        for el in np.radians([0.0, 30.0, 60.0]):
            rings.append(p + r * (np.cos(el) * (self._circle[:, :1] * u + self._circle[:, 1:] * v) + np.sin(el) * n))
        uv = self.surface_to_pixels(np.vstack(rings))
        return cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2)

    def _blobs(self, frame: np.ndarray) -> list:
        """(colour, u, v, area) of each blob: candidates from a half-resolution saturation mask,
        then colour band, centroid and area measured at full resolution in a window around each."""
        cfg = self.config
        h, w = frame.shape[:2]
        small = cv2.resize(frame, (w // 2, h // 2), interpolation=cv2.INTER_NEAREST)
        lo = np.array([0, self._s_min, self._v_min], np.uint8)
        mask = cv2.inRange(cv2.cvtColor(small, cv2.COLOR_BGR2HSV), lo, np.array([180, 255, 255], np.uint8))
        n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
        out = []
        for k in range(1, n):
            x, y, bw, bh, area = stats[k]
            if area * 4 < cfg.min_area_px / 2 or area * 4 > cfg.max_area_px * 2:
                continue
            x0, y0 = max(2 * x - 4, 0), max(2 * y - 4, 0)
            x1, y1 = min(2 * (x + bw) + 4, w), min(2 * (y + bh) + 4, h)
            hsv = cv2.cvtColor(np.ascontiguousarray(frame[y0:y1, x0:x1]), cv2.COLOR_BGR2HSV)
            # every colour separately: disks of two colours touching make one saturated blob
            for name, (clo, chi) in cfg.colors.items():
                cm = cv2.inRange(hsv, np.array(clo, np.uint8), np.array(chi, np.uint8))
                if cv2.countNonZero(cm) < cfg.min_area_px:
                    continue
                nc, _, cst, ccent = cv2.connectedComponentsWithStats(cm, connectivity=8, ltype=cv2.CV_32S)
                for q in range(1, nc):
                    u, v = x0 + ccent[q, 0], y0 + ccent[q, 1]
                    # the window overlaps its neighbours: a blob belongs to the candidate it is centred in
                    inside = 2 * x - 1 <= u <= 2 * (x + bw) and 2 * y - 1 <= v <= 2 * (y + bh)
                    if inside and cfg.min_area_px <= cst[q, cv2.CC_STAT_AREA] <= cfg.max_area_px:
                        out.append((name, float(u), float(v), float(cst[q, cv2.CC_STAT_AREA])))
        return out

    # --- tracking ------------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """Current x estimate of every track, id order [mm] (start positions before any frame)."""
        return np.array([tr.s[0] for tr in self._tracks])

    @property
    def y(self) -> np.ndarray:
        """Current y estimate of every track, id order [mm]."""
        return np.array([tr.s[1] for tr in self._tracks])

    @property
    def tracks(self) -> tuple:
        """Current estimates of every track (as in the last measurement)."""
        return self._last.objects if self._last is not None else tuple(self._estimate(tr) for tr in self._tracks)

    def update(self, frame, t: float, heights) -> Measurement:
        """Process one frame taken at time ``t`` [s] with the surface at node ``heights``
        (grid array or node order, mm). ``frame = None`` reports a dropped frame."""
        t0 = time.perf_counter()
        cfg = self.config
        index = self._index
        self._index += 1
        if frame is None:
            objs = self._last.objects if self._last is not None else tuple(self._estimate(tr) for tr in self._tracks)
            m = Measurement(float(t), index, True, self.pose is not None, time.perf_counter() - t0,
                            cfg.capture_latency_s + time.perf_counter() - t0, objs)
            self._last = m
            return m
        if frame.shape[1::-1] != tuple(self.intrinsics.size):
            raise VisionError(f"frame is {frame.shape[1]}x{frame.shape[0]} but the calibration is for "
                              f"{self.intrinsics.size[0]}x{self.intrinsics.size[1]} "
                              "(set the capture size, or use CameraIntrinsics.scaled_to)")
        if self.pose is None or (cfg.pose_every and index % cfg.pose_every == 0):
            try:
                self.locate_camera(frame)
            except VisionError:
                if self.pose is None:
                    dt = time.perf_counter() - t0
                    m = Measurement(float(t), index, False, False, dt, cfg.capture_latency_s + dt,
                                    tuple(self._estimate(tr) for tr in self._tracks))
                    self._last = m
                    return m
        dets = self.detect(frame, heights)
        self._associate(dets, float(t))
        objs = tuple(self._estimate(tr) for tr in self._tracks)
        dt = time.perf_counter() - t0
        m = Measurement(float(t), index, False, True, dt, cfg.capture_latency_s + dt, objs, tuple(dets))
        self._last = m
        return m

    def _new_track(self, k, color, p, t, status) -> _Track:
        P = np.diag([self.config.meas_noise ** 2] * 2 + [300.0 ** 2] * 2)
        return _Track(k, color, np.array([p[0], p[1], 0.0, 0.0]), P, t, t, status)

    def _predict(self, tr: _Track, t: float) -> None:
        dt = t - tr.t
        if dt <= 0:
            return
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        q = self.config.accel_noise ** 2
        Q1 = q * np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
        Q = np.zeros((4, 4))
        Q[np.ix_([0, 2], [0, 2])] = Q1
        Q[np.ix_([1, 3], [1, 3])] = Q1
        tr.s = F @ tr.s
        tr.P = F @ tr.P @ F.T + Q
        tr.t = t

    def _correct(self, tr: _Track, d: Detection) -> None:
        Rm = np.eye(2) * self.config.meas_noise ** 2
        nu = np.array([d.x, d.y]) - tr.s[:2]
        S = tr.P[:2, :2] + Rm
        Kg = tr.P[:, :2] @ np.linalg.inv(S)
        tr.s = tr.s + Kg @ nu
        tr.P = (np.eye(4) - Kg @ np.eye(2, 4)) @ tr.P
        tr.z, tr.cell = d.z, d.cell
        tr.fix = (d.x, d.y)

    def _associate(self, dets: list[Detection], t: float) -> None:
        cfg = self.config
        active = [tr for tr in self._tracks if tr.status in (TRACKED, COASTING)]
        prev = {tr.id: tr.s[:2].copy() for tr in active}
        for tr in active:
            self._predict(tr, t)
        free = {j for j, d in enumerate(dets) if not d.merged}
        seen = set()
        # 1. active tracks take detections of their colour near their prediction
        if active and dets:
            C = np.full((len(active), len(dets)), 1e9)
            for a, tr in enumerate(active):
                gate = cfg.gate_mm + 3.0 * np.sqrt(max(tr.P[0, 0], tr.P[1, 1]))
                for b, d in enumerate(dets):
                    if b in free and (tr.color is None or d.color == tr.color):
                        dist = np.hypot(d.x - tr.s[0], d.y - tr.s[1])
                        if dist <= gate:
                            C[a, b] = dist
            for a, b in zip(*assign(C)):
                if C[a, b] < 1e9:
                    tr = active[a]
                    self._correct(tr, dets[b])
                    tr.status, tr.missed, tr.t_seen = TRACKED, 0, t
                    seen.add(tr.id)
                    free.discard(b)
        # 2. tracks not seen: coast, deliver if their path leaves through an exit, or get lost
        for tr in active:
            if tr.id in seen:
                k = self.geometry.exit_crossed(prev[tr.id], tr.s[:2])
            else:
                tr.missed += 1
                tr.status = COASTING if tr.missed < cfg.lost_after else LOST
                k = self.geometry.exit_crossed(prev[tr.id], tr.s[:2])
                if k < 0 and tr.missed >= cfg.exit_misses and tr.fix is not None:
                    # vanished next to an exit opening: it left, whatever the filtered velocity
                    # says (at 7 Hz an object bouncing in a corner before leaving has a velocity
                    # pointing elsewhere, and its predicted path misses the exit it took)
                    k = self.geometry.exit_near(tr.fix, cfg.exit_reach_mm)
            if k >= 0:
                tr.status, tr.exit_index = DELIVERED, k
        # 3. lost or not yet seen tracks take back remaining detections near their last position
        idle = [tr for tr in self._tracks if tr.status in (LOST, SEARCHING)]
        rest = sorted(free)
        if idle and rest:
            C = np.full((len(idle), len(rest)), 1e9)
            for a, tr in enumerate(idle):
                for b, j in enumerate(rest):
                    d = dets[j]
                    if tr.color is None or d.color == tr.color:
                        dist = np.hypot(d.x - tr.s[0], d.y - tr.s[1])
                        if dist <= cfg.reacquire_mm:
                            C[a, b] = dist
            for a, b in zip(*assign(C)):
                if C[a, b] < 1e9:
                    tr, d = idle[a], dets[rest[b]]
                    fresh = self._new_track(tr.id, tr.color if tr.color is not None else d.color, (d.x, d.y), t, TRACKED)
                    tr.s, tr.P, tr.t, tr.t_seen, tr.status, tr.missed = fresh.s, fresh.P, t, t, TRACKED, 0
                    tr.color, tr.z, tr.cell, tr.fix = fresh.color, d.z, d.cell, (d.x, d.y)
                    free.discard(rest[b])
        # 4. without a fixed set of objects, what is left starts new tracks
        if not self._fixed:
            for j in sorted(free):
                d = dets[j]
                tr = self._new_track(len(self._tracks), d.color, (d.x, d.y), t, TRACKED)
                tr.z, tr.cell, tr.fix = d.z, d.cell, (d.x, d.y)
                self._tracks.append(tr)

    def _estimate(self, tr: _Track) -> ObjectEstimate:
        return ObjectEstimate(tr.id, tr.color or "", tr.status, float(tr.s[0]), float(tr.s[1]), float(tr.z),
                              float(tr.s[2]), float(tr.s[3]), float(tr.t_seen), int(tr.missed), tr.cell,
                              tr.exit_index)

    # --- drawing ---------------------------------------------------------------------------------
    def draw(self, frame: np.ndarray, m: Measurement) -> np.ndarray:
        """A copy of ``frame`` with each track drawn (circle, id, velocity arrow over 0.5 s)."""
        out = frame.copy()
        if self.pose is None:
            return out
        colour = {TRACKED: (0, 255, 0), COASTING: (0, 255, 255), LOST: (0, 0, 255),
                  SEARCHING: (128, 128, 128), DELIVERED: (255, 255, 0)}
        for o in m.objects:
            a, b = self.surface_to_pixels(np.array([[o.x, o.y, o.z], [o.x + 0.5 * o.vx, o.y + 0.5 * o.vy, o.z]]))
            if not np.all(np.isfinite([a, b])):
                continue
            p, q = tuple(int(round(c)) for c in a), tuple(int(round(c)) for c in b)
            cv2.circle(out, p, 12, colour[o.status], 2, cv2.LINE_AA)
            cv2.arrowedLine(out, p, q, colour[o.status], 1, cv2.LINE_AA)
            cv2.putText(out, f"#{o.id + 1} {o.status}", (p[0] + 14, p[1] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        colour[o.status], 1, cv2.LINE_AA)
        return out


class FlatHomography:
    """The flat-plane shortcut, for contrast: one homography from the markers' image corners to
    their floor points, applied to every blob as if the whole surface lay in the marker plane."""

    def __init__(self, frame: np.ndarray, geometry: SurfaceGeometry, intrinsics: CameraIntrinsics):
        ids, corners = detect_markers(frame, geometry.dictionary)
        known = {m.id for m in geometry.markers}
        keep = np.array([i in known for i in ids], bool)
        if keep.sum() < 2:
            raise VisionError(f"homography needs at least 2 markers, found {int(keep.sum())}")
        self.intrinsics = intrinsics
        obj = geometry.marker_object_points(ids[keep])[:, :2]
        img = self._undistort(corners[keep].reshape(-1, 2))
        self.H, _ = cv2.findHomography(img, obj, 0)

    def _undistort(self, pix):
        i = self.intrinsics
        if not i.has_distortion:
            return np.asarray(pix, np.float64)
        return cv2.undistortPoints(np.asarray(pix, np.float64).reshape(-1, 1, 2), i.K, i.dist, None, i.K).reshape(-1, 2)

    def map(self, pixels) -> np.ndarray:
        """Floor points (k, 2) [mm] of image points (k, 2) [px]."""
        p = self._undistort(np.asarray(pixels, np.float64).reshape(-1, 2))
        return cv2.perspectiveTransform(p.reshape(-1, 1, 2), self.H).reshape(-1, 2)
