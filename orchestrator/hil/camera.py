"""A top-down camera of the simulated rig and a colour-blob tracker for it.

``OverheadCamera`` renders orthographic frames of the rig's state behind a
``cv2.VideoCapture``-like interface (``read``, ``get``, ``isOpened``, ``release``), with dropped
frames and occlusion as injectable faults; ``BlobTracker`` maps red blobs back onto the surface,
keeps identities by nearest neighbour, estimates velocities and flags lost and delivered
objects. The HIL vision component uses hardware.vision's perspective camera and tracker when
that package is present and these otherwise (see docs/hil.md, HIL runs).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from fmus.common.geometry import Grid

__all__ = ["SceneState", "OverheadCamera", "BlobTracker", "Measurement", "near_exit"]

_RED_MINUS_GREEN = np.array([[0.0, -1.0, 1.0]])


def near_exit(g: Grid, exits, x: float, y: float, reach: float) -> bool:
    """True when floor point (x, y) is within ``reach`` of an exit opening (scenario exits
    ``{I, J, side, lo, hi}``), on either side of the border."""
    for e in exits:
        I, J, side = int(e["I"]), int(e["J"]), e["side"]
        lo, hi = float(e.get("lo", 0.0)), float(e.get("hi", 1.0))
        if side in ("W", "E"):
            xb = (I - 1) * g.W if side == "W" else I * g.W
            y0, y1 = (J - 1 + lo) * g.L, (J - 1 + hi) * g.L
            if abs(x - xb) <= reach and y0 <= y <= y1:
                return True
        else:
            yb = (J - 1) * g.L if side == "S" else J * g.L
            x0, x1 = (I - 1 + lo) * g.W, (I - 1 + hi) * g.W
            if abs(y - yb) <= reach and x0 <= x <= x1:
                return True
    return False


@dataclass
class SceneState:
    """What a camera of the rig sees: time, object positions and which are still on the surface,
    node heights (scenario order)."""
    t: float
    x: np.ndarray
    y: np.ndarray
    active: np.ndarray
    z: np.ndarray


@dataclass
class Measurement:
    """One tracked frame: per-object positions (scenario length unit), velocities, lost and
    delivered flags, the frame's capture time and the tracking latency (s)."""
    t: float
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    lost: np.ndarray
    delivered: np.ndarray
    latency: float
    t_seen: np.ndarray | None = None
    """Time of each object's last detection (None: this frame's ``t`` for the objects seen)."""
    raw: object = None
    """The tracker's own measurement, for drawing."""


class OverheadCamera:
    """Orthographic top-down view of the rig, ``px`` pixels per length unit, with a margin.

    Parameters
    ----------
    scene : callable
        Returns the current :class:`SceneState`.
    grid : Grid
        Surface layout (cell sizes in the scenario's length unit).
    px : float
        Pixels per length unit.
    radius : float
        Object radius drawn, length unit.
    margin : float
        Border around the surface, length unit.

    fps : float
        0: ``read`` returns at once (stepped rig). > 0: ``read`` blocks until the next frame
        instant on the wall clock, like a capture device running at that rate.
    """

    def __init__(self, scene: Callable[[], SceneState], grid: Grid, px: float = 0.8,
                 radius: float = 20.0, margin: float = 40.0, stroke: float = 100.0, fps: float = 0.0):
        self.scene, self.grid, self.px = scene, grid, float(px)
        self.radius, self.margin, self.stroke = float(radius), float(margin), float(stroke)
        W, L = grid.size
        self.shape = (int(round((L + 2 * margin) * px)), int(round((W + 2 * margin) * px)))
        self.drop: list[tuple[float, float]] = []        # [t0, t1): read() returns no frame
        self.occlude: list[tuple[float, float, int]] = []  # [t0, t1): object k hidden
        self.frames = 0
        self.dropped = 0
        self._t = 0.0
        self._open = True
        self.fps = float(fps)
        self._next = None

    def to_px(self, x, y):
        """Surface point -> pixel (u right = +x, v down = -y)."""
        H = self.shape[0]
        return (np.asarray(x) + self.margin) * self.px, H - (np.asarray(y) + self.margin) * self.px

    def isOpened(self) -> bool:
        return self._open

    def release(self) -> None:
        self._open = False

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self._t * 1e3
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return float(self.shape[1])
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return float(self.shape[0])
        return 0.0

    def read(self):
        """``(True, frame)`` (BGR uint8), or ``(False, None)`` for a dropped frame."""
        if self.fps > 0:
            import time
            now = time.perf_counter()
            if self._next is None or self._next < now - 1.0 / self.fps:
                self._next = now  # first frame, or fell behind: no burst of stale frames
            if self._next > now:
                time.sleep(self._next - now)
            self._next += 1.0 / self.fps
        s = self.scene()
        self._t = s.t
        if any(a <= s.t < b for a, b in self.drop):
            self.dropped += 1
            return False, None
        self.frames += 1
        return True, self.render(s)

    def render(self, s: SceneState) -> np.ndarray:
        g = self.grid
        img = np.full((*self.shape, 3), 30, np.uint8)
        Z = np.zeros((g.n + 1, g.m + 1))
        ia, ja = g.node_index
        Z[ia, ja] = s.z
        for I, J in g.cells:
            mean = Z[I - 1:I + 1, J - 1:J + 1].mean()
            shade = int(90 + 110 * np.clip(mean / self.stroke, 0, 1))
            u0, v0 = self.to_px((I - 1) * g.W, J * g.L)
            u1, v1 = self.to_px(I * g.W, (J - 1) * g.L)
            cv2.rectangle(img, (int(u0), int(v0)), (int(u1) - 1, int(v1) - 1), (shade,) * 3, -1)
            cv2.rectangle(img, (int(u0), int(v0)), (int(u1) - 1, int(v1) - 1), (60, 60, 60), 1)
        hidden = {k for a, b, k in self.occlude if a <= s.t < b}
        r = max(2, int(round(self.radius * self.px)))
        for k in np.flatnonzero(s.active):
            u, v = self.to_px(s.x[k], s.y[k])
            cv2.circle(img, (int(round(u * 16)), int(round(v * 16))), r * 16, (30, 30, 220), -1,
                       cv2.LINE_AA, 4)  # 4 fractional bits: sub-pixel centres
            if k in hidden:
                cv2.circle(img, (int(round(u)), int(round(v))), r + 4, (70, 70, 70), -1)
        return img


class BlobTracker:
    """Red blobs -> object positions on the surface of an :class:`OverheadCamera` view.

    Identity: each blob goes to the nearest not yet assigned object (the previous fix); an
    object without a blob is *lost* and keeps its last position with zero velocity; a lost
    object whose path from its last fix, extrapolated with its velocity to the frame's time,
    comes within ``exit_reach`` of an exit opening is *delivered*.

    Parameters
    ----------
    camera : OverheadCamera
        Gives the pixel mapping (a real overhead camera would give its calibration).
    objects : int
        Number of objects.
    x0, y0 : arrays
        Initial positions (identity seeds).
    exits : list of dict
        Scenario exits ``{I, J, side, lo, hi}``.
    """

    def __init__(self, camera: OverheadCamera, objects: int, x0, y0, exits=(),
                 exit_reach: float | None = None, clock: Callable[[], float] | None = None):
        import time
        self.cam = camera
        self.K = objects
        self.x = np.array(x0, float)
        self.y = np.array(y0, float)
        self.vx = np.zeros(objects)
        self.vy = np.zeros(objects)
        self.t_fix = np.full(objects, np.nan)
        self.lost = np.zeros(objects, bool)
        self.delivered = np.zeros(objects, bool)
        self.exits = list(exits)
        self.reach = 2.5 * camera.radius if exit_reach is None else exit_reach
        self.clock = clock or time.perf_counter

    def _near_exit(self, x: float, y: float) -> bool:
        return near_exit(self.cam.grid, self.exits, x, y, self.reach)

    def draw(self, frame: np.ndarray, m: Measurement) -> np.ndarray:
        """A copy of ``frame`` with each object's estimate drawn (green tracked, orange lost)."""
        img = frame.copy()
        for k in range(len(m.x)):
            if m.delivered[k]:
                continue
            u, v = self.cam.to_px(m.x[k], m.y[k])
            colour = (0, 200, 255) if m.lost[k] else (0, 255, 0)
            cv2.circle(img, (int(u), int(v)), 10, colour, 2)
            cv2.putText(img, f"#{k + 1}{' lost' if m.lost[k] else ''}", (int(u) + 12, int(v) - 8),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1)
        return img

    def update(self, frame: np.ndarray | None, t: float, heights=None) -> Measurement:
        """Track one frame captured at ``t`` (None: a dropped frame, everyone lost this time).
        ``heights`` (node heights) are not needed by a top-down view."""
        w0 = self.clock()
        blobs = np.zeros((0, 2))
        if frame is not None:
            # red where R exceeds G by 80 (grey surface: R = G; one saturating transform)
            red = cv2.transform(frame, _RED_MINUS_GREEN)
            _, mask = cv2.threshold(red, 80, 255, cv2.THRESH_BINARY)
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            min_area = 0.3 * np.pi * (self.cam.radius * self.cam.px) ** 2
            found = []
            for c in contours:
                x, y, w, h = cv2.boundingRect(c)
                mo = cv2.moments(mask[y:y + h, x:x + w], binaryImage=True)
                if mo["m00"] >= min_area:  # centroid of the pixels, not of the outline
                    found.append((x + mo["m10"] / mo["m00"], y + mo["m01"] / mo["m00"]))
            if found:
                c = np.array(found)
                H = self.cam.shape[0]
                # OpenCV draws with pixel centres at integer coordinates, as to_px maps them
                blobs = np.column_stack([c[:, 0] / self.cam.px - self.cam.margin,
                                         (H - c[:, 1]) / self.cam.px - self.cam.margin])
        active = np.flatnonzero(~self.delivered)
        taken = set()
        seen = np.zeros(self.K, bool)
        if len(blobs) and len(active):
            d = np.hypot(blobs[:, 0][:, None] - self.x[active][None], blobs[:, 1][:, None] - self.y[active][None])
            for flat in np.argsort(d, axis=None):
                bi, oi = np.unravel_index(flat, d.shape)
                k = active[oi]
                if bi in taken or seen[k]:
                    continue
                taken.add(bi)
                seen[k] = True
                nx, ny = blobs[bi]
                if np.isfinite(self.t_fix[k]) and t > self.t_fix[k]:
                    dt = t - self.t_fix[k]
                    self.vx[k], self.vy[k] = (nx - self.x[k]) / dt, (ny - self.y[k]) / dt
                self.x[k], self.y[k], self.t_fix[k] = nx, ny, t
        for k in active:
            if not seen[k]:
                # gone near an exit, or on course through one since the last fix: delivered
                if frame is not None and np.isfinite(self.t_fix[k]):
                    dt = max(0.0, t - self.t_fix[k])
                    for f in np.linspace(0.0, 1.0, 6):
                        if self._near_exit(self.x[k] + f * self.vx[k] * dt, self.y[k] + f * self.vy[k] * dt):
                            self.delivered[k] = True
                            break
                self.vx[k] = self.vy[k] = 0.0
        self.lost = ~seen & ~self.delivered
        return Measurement(t, self.x.copy(), self.y.copy(), self.vx.copy(), self.vy.copy(),
                           self.lost.copy(), self.delivered.copy(), self.clock() - w0)
