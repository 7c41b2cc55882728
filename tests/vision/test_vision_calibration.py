"""Calibration recovers a known virtual camera from rendered board views; the calibration file
round-trips; ``morphsurf calibrate`` on a folder; the camera pose recovered from the markers."""
from __future__ import annotations

import re

import cv2
import numpy as np
import pytest
from vision_scene import tilted

from hardware.vision import (
    BoardSpec,
    CameraIntrinsics,
    CameraPose,
    Tracker,
    VirtualCamera,
    VisionError,
    calibrate,
    estimate_pose,
    render_board_view,
)
from orchestrator.cli.main import main

TRUE = CameraIntrinsics(np.array([[610.0, 0, 322.0], [0, 605.0, 236.0], [0, 0, 1]]),
                        np.array([-0.12, 0.05, 0.001, -0.0005, 0.0]), (640, 480))


def _views(spec, n, seed=1):
    """n views of the board at 380-520 mm, tilted up to about 30 degrees and spread over the
    image, through TRUE."""
    rng = np.random.default_rng(seed)
    centre = np.array([spec.cols * spec.square / 2, spec.rows * spec.square / 2, 0.0])
    if spec.kind == "chessboard":
        centre[:2] -= spec.square  # chessboard object points start at the first inner corner
    out = []
    for k in range(n):
        rvec = np.r_[rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.3, 0.3)]
        R = cv2.Rodrigues(rvec)[0]
        tvec = rng.uniform([-110, -70, 380], [110, 70, 520]) - R @ centre
        out.append(render_board_view(spec, TRUE, CameraPose(rvec, tvec), seed=k))
    return out


def _distortion_gap(a: CameraIntrinsics, b: CameraIntrinsics, inner: float = 0.8) -> float:
    """Largest pixel distance between where the two models image the same rays, over the
    central ``inner`` part of the image (the views cover it; the far corners are extrapolated):
    what K and the coefficients do together, not the coefficients' values, which trade off."""
    w, h = a.size
    mx, my = (1 - inner) / 2 * w, (1 - inner) / 2 * h
    g = np.stack(np.meshgrid(np.linspace(mx, w - 1 - mx, 17), np.linspace(my, h - 1 - my, 13)), -1).reshape(-1, 1, 2)
    rays = cv2.undistortPoints(g, a.K, a.dist)                       # through a's lens
    pa = cv2.projectPoints(np.concatenate([rays, np.ones((len(rays), 1, 1))], 2), np.zeros(3), np.zeros(3), a.K, a.dist)[0]
    pb = cv2.projectPoints(np.concatenate([rays, np.ones((len(rays), 1, 1))], 2), np.zeros(3), np.zeros(3), b.K, b.dist)[0]
    return float(np.max(np.linalg.norm((pa - pb).reshape(-1, 2), axis=1)))


@pytest.mark.parametrize("kind", ["chessboard", "charuco"])
def test_calibration_recovers_intrinsics(kind):
    """10 rendered views: fx, fy within 0.3 %, cx, cy within 2 px, RMS reprojection below 0.2 px,
    and the whole model (K and distortion) images every ray of the central 80 % of the frame
    within 2 px of the true lens (measured 0.4-1.6 px over two seeds, mostly the principal
    point's uncertainty of about 1 px; a pose absorbs most of that)."""
    spec = BoardSpec(kind, 10, 7, 25.0, 18.0)
    got, rep = calibrate(_views(spec, 10), spec)
    assert rep["used"] == 10 and rep["rms_px"] < 0.2
    assert got.K[0, 0] == pytest.approx(610.0, rel=3e-3) and got.K[1, 1] == pytest.approx(605.0, rel=3e-3)
    assert abs(got.K[0, 2] - 322.0) < 2.0 and abs(got.K[1, 2] - 236.0) < 2.0
    assert _distortion_gap(TRUE, got) < 2.0


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_calibration_file_round_trip(tmp_path, suffix):
    p = TRUE.save(tmp_path / f"cam{suffix}")
    back = CameraIntrinsics.load(p)
    np.testing.assert_allclose(back.K, TRUE.K, rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.dist, TRUE.dist, rtol=0, atol=1e-12)
    assert back.size == TRUE.size


def test_calibration_file_errors(tmp_path):
    (tmp_path / "c.json").write_text('{"camera_matrix": [[1,0,0],[0,1,0],[0,0,1]], "image_width": 640}')
    with pytest.raises(VisionError, match="missing field dist_coeffs"):
        CameraIntrinsics.load(tmp_path / "c.json")
    with pytest.raises(VisionError, match="does not exist"):
        CameraIntrinsics.load(tmp_path / "none.json")


def test_calibrate_command(tmp_path, capsys):
    """``morphsurf calibrate --images DIR`` writes a file whose fx is within 0.5 % of the truth;
    a folder without images is a one-line error naming the option."""
    spec = BoardSpec("charuco", 10, 7, 25.0, 18.0)   # ChArUco: faster to find than the chessboard
    d = tmp_path / "views"
    d.mkdir()
    for k, im in enumerate(_views(spec, 7, seed=5)):
        cv2.imwrite(str(d / f"v{k}.png"), im)
    out = tmp_path / "cam.yaml"
    assert main(["calibrate", "--images", str(d), "--board", "charuco", "--out", str(out)]) == 0
    assert CameraIntrinsics.load(out).K[0, 0] == pytest.approx(610.0, rel=5e-3)
    assert re.search(r"board found in [5-7] of 7 views", capsys.readouterr().out)
    # the board to print is one OpenCV finds, with the inner corners the spec says
    assert main(["calibrate", "--print-board", str(tmp_path / "b.png")]) == 0
    spec = BoardSpec("chessboard", 10, 7, 25.0)
    from hardware.vision.calibration import find_board
    found = find_board(cv2.imread(str(tmp_path / "b.png")), spec)
    assert found is not None and len(found[0]) == 9 * 6
    (tmp_path / "empty").mkdir()
    assert main(["calibrate", "--images", str(tmp_path / "empty"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--images" in err[0]


def test_pose_from_markers(geom, view):
    """Camera pose from the 8 markers on the frame, through a distorting lens (barrel, about
    14 px in the corners), with the cells raised and tilted: centre within 1 mm (of 1.06 m),
    orientation within 0.03 degree of the truth (measured 0.25 mm, 0.011 degree)."""
    pose = view[1]
    intr = CameraIntrinsics(np.array([[560.0, 0, 318.0], [0, 560.0, 244.0], [0, 0, 1]]),
                            np.array([-0.08, 0.02, 0.0, 0.0, 0.0]), (640, 480))
    cam = VirtualCamera(geom, intr, pose)
    Z = tilted([30.0, 0.0, -30.0], [25.0, 0.0], base=40.0)
    cam.set_state(0.0, Z, [[375.0, 375.0]])
    got = estimate_pose(cam.read()[1], geom, intr)
    assert got.n_markers == len(geom.markers)
    assert np.linalg.norm(got.center - pose.center) < 1.0
    dR = got.R @ pose.R.T
    angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    assert angle < 0.03
    # and the tracker places an object through that lens within 0.75 mm (measured 0.18)
    tr = Tracker(geom, intr, initial=[[375.0, 375.0]])
    o = tr.update(cam.read()[1], 0.0, Z).by_id(0)
    assert np.hypot(o.x - 375.0, o.y - 375.0) < 0.75


def test_pose_needs_markers(geom, view):
    intr, pose = view
    cam = VirtualCamera(geom, intr, pose)
    cam.set_occluders([np.array([[0, 0], [640, 0], [640, 480], [0, 480]])])
    with pytest.raises(VisionError, match="at least 3 markers, found 0"):
        estimate_pose(cam.read()[1], geom, intr)


class _BoardCapture:
    """A capture device showing the board views in turn, every other read failing."""

    def __init__(self, views):
        self.views, self.k = views, 0

    def read(self):
        self.k += 1
        if self.k % 2:
            return False, None
        return True, self.views[(self.k // 2 - 1) % len(self.views)]


def test_calibration_from_capture_device(tmp_path):
    """Views collected from a capture device (failed reads skipped, saved to a folder), then
    calibrated: fx within 0.5 % of the truth, and the saved views are the ones kept."""
    from hardware.vision.calibration import images_from_device
    spec = BoardSpec("charuco", 10, 7, 25.0, 18.0)
    views = _views(spec, 8, seed=7)
    clock = iter(np.arange(0.0, 1e3, 0.5))
    kept = images_from_device(_BoardCapture(views), spec, views=6, interval_s=0.4,
                              save_dir=tmp_path / "v", clock=lambda: next(clock))
    assert len(kept) == 6 and len(list((tmp_path / "v").glob("*.png"))) == 6
    got, rep = calibrate(kept, spec)
    assert got.K[0, 0] == pytest.approx(610.0, rel=5e-3)
