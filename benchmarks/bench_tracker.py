"""Tracker accuracy and speed on rendered 640x480 frames of the prototype T while it tilts.

The virtual camera renders the T (flat cells at separable node heights swinging between 0 and
100 mm), its 8 ArUco markers and four coloured disks moving over raised cells (blur, noise).
The tracker estimates the camera pose from the markers once, then places every disk on the
surface at the current heights; the error is the floor distance to the true position. Beside
it, the flat shortcut: one homography from the markers to their plane, applied to the same
blob centroids. Tracking time (tracker.update alone) and rendering time are printed apart,
pinned to one core with OpenCV single-threaded.
Run: .venv/bin/python benchmarks/bench_tracker.py [--frames 600] [--distortion] [--shape hemisphere]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402

from fmus.common.geometry import separable_heights  # noqa: E402
from hardware.vision import CameraIntrinsics, FlatHomography, SurfaceGeometry, Tracker, TrackerConfig, VirtualCamera, default_view  # noqa: E402
from orchestrator.scenarios.schema import load  # noqa: E402

COLORS = ["orange", "green", "blue", "magenta"]


def heights_at(t: float) -> np.ndarray:
    """Node heights (4, 3) [mm]: flat cells, column and row differences swinging at different
    rates, the reference cell C(2,1)'s south-west node between 38 and 62 mm; every node stays
    inside the stroke [0, 100] (checked), so the cells are flat at every instant."""
    dz1 = np.array([20 * np.sin(0.9 * t), 0.0, -18 * np.sin(0.7 * t + 1.0)])
    dz2 = np.array([0.0, 15 * np.sin(1.1 * t + 0.5)])
    Z = separable_heights(dz1, dz2, 2, 1) + 50.0 + 12 * np.sin(0.4 * t)
    assert Z.min() >= 0 and Z.max() <= 100, (Z.min(), Z.max())
    return Z


def positions_at(t: float) -> np.ndarray:
    """Four disks (radius 20 mm) that never touch: one along the north part of the bar across
    both creases, one circling on each arm cell and one on the stem."""
    return np.array([
        [375 + 290 * np.sin(0.5 * t), 460 + 15 * np.sin(1.3 * t)],
        [125 + 55 * np.cos(0.8 * t), 345 + 55 * np.sin(0.8 * t)],
        [625 + 55 * np.cos(-0.6 * t), 345 + 55 * np.sin(-0.6 * t)],
        [375 + 80 * np.sin(0.7 * t), 125 + 70 * np.cos(0.9 * t)],
    ])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--rate", type=float, default=7.0, help="frame rate of the simulated camera [Hz]")
    ap.add_argument("--distortion", action="store_true", help="a barrel lens (k1 = -0.08), known to the tracker")
    ap.add_argument("--shape", choices=["disk", "hemisphere"], default="disk",
                    help="objects rendered and modelled as flat disks or as hemispheres (radius 20 mm)")
    ap.add_argument("--noise", type=float, default=2.0, help="sensor noise [grey levels]")
    ap.add_argument("--blur", type=float, default=0.7, help="optical blur [px]")
    a = ap.parse_args(argv)

    try:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    except (AttributeError, OSError):
        pass
    cv2.setNumThreads(1)
    geom = SurfaceGeometry.from_scenario(load("prototype_t"))
    intr, pose = default_view(geom)
    if a.distortion:
        intr = CameraIntrinsics(intr.K, [-0.08, 0.02, 0, 0, 0], intr.size)
    cam = VirtualCamera(geom, intr, pose, n_objects=4, colors=COLORS, blur_sigma=a.blur,
                        noise_sigma=a.noise, seed=1, shape=a.shape)
    tracker = Tracker(geom, intr, TrackerConfig(shape=a.shape), initial=positions_at(0.0), colors=COLORS)
    render_s, track_s, render_cpu, track_cpu, errs, flat_errs, heights_seen = [], [], [], [], [], [], []
    flat = None
    flat_heights = []
    pose_s = 0.0
    for k in range(a.frames):
        t = k / a.rate
        Z, P = heights_at(t), positions_at(t)
        cam.set_state(t, Z, P)
        t0, c0 = time.perf_counter(), time.thread_time()
        ok, frame = cam.read()
        render_s.append(time.perf_counter() - t0)
        render_cpu.append(time.thread_time() - c0)
        if k == 0:
            t0 = time.perf_counter()
            tracker.locate_camera(frame)     # the pose once, timed apart (the camera is fixed)
            pose_s = time.perf_counter() - t0
            flat = FlatHomography(frame, geom, intr)
        t0, c0 = time.perf_counter(), time.thread_time()
        m = tracker.update(frame, t, Z)
        track_s.append(time.perf_counter() - t0)
        track_cpu.append(time.thread_time() - c0)
        for o in m.objects:
            if o.status != "tracked":
                raise SystemExit(f"frame {k}: object {o.id} is {o.status}")
            errs.append(np.hypot(o.x - P[o.id, 0], o.y - P[o.id, 1]))
            heights_seen.append(geom.surface_height(P[o.id, 0], P[o.id, 1], Z))
        for d in m.detections:
            i = COLORS.index(d.color)
            q = flat.map([[d.u, d.v]])[0]
            flat_errs.append(np.hypot(q[0] - P[i, 0], q[1] - P[i, 1]))
            flat_heights.append(geom.surface_height(P[i, 0], P[i, 1], Z))
    errs, flat_errs = np.array(errs), np.array(flat_errs)
    hs = np.array(heights_seen)
    tr_ms, rd_ms = 1e3 * np.array(track_s), 1e3 * np.array(render_s)
    tr_cpu, rd_cpu = 1e3 * np.array(track_cpu), 1e3 * np.array(render_cpu)
    fps = 1e3 / tr_cpu.mean()
    print("command: .venv/bin/python benchmarks/bench_tracker.py " + " ".join(argv if argv is not None else sys.argv[1:]))
    print(f"{a.frames} frames 640x480 at {a.rate:g} Hz simulated, 4 {a.shape}s, surface under them at "
          f"{hs.min():.0f}-{hs.max():.0f} mm (mean {hs.mean():.0f}), lens {'k1 = -0.08' if a.distortion else 'ideal'}, "
          f"blur {a.blur} px, noise {a.noise} grey levels; one core, cv2 threads {cv2.getNumThreads()}")
    print(f"camera pose from {tracker.pose.n_markers} markers: reprojection RMS {tracker.pose.rms:.3f} px, "
          f"centre error {np.linalg.norm(tracker.pose.center - pose.center):.2f} mm, took {1e3 * pose_s:.1f} ms (once)")
    print(f"{'':24}{'mean':>8}{'p95':>8}{'max':>8}  [mm, floor distance to the true position]")
    print(f"{'tracker (tilted cells)':24}{errs.mean():8.2f}{np.percentile(errs, 95):8.2f}{errs.max():8.2f}"
          f"   target mean <= 1, max <= 4: {'PASS' if errs.mean() <= 1 and errs.max() <= 4 else 'FAIL'}")
    print(f"{'flat homography':24}{flat_errs.mean():8.2f}{np.percentile(flat_errs, 95):8.2f}{flat_errs.max():8.2f}"
          f"   ({flat_errs.mean() / errs.mean():.0f}x the tracker's mean)")
    fh = np.array(flat_heights)
    print("by the surface's height under the object (the markers lie at 0):")
    for lo in range(0, 100, 20):
        a_ = (hs >= lo) & (hs < lo + 20)
        b_ = (fh >= lo) & (fh < lo + 20)
        if a_.any() and b_.any():
            print(f"  {lo:3d}-{lo + 20:<3d} mm: tracker mean {errs[a_].mean():5.2f} max {errs[a_].max():5.2f};  "
                  f"flat homography mean {flat_errs[b_].mean():5.1f} max {flat_errs[b_].max():5.1f}  ({a_.sum()} fixes)")
    loadavg = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"tracking, CPU time of the thread on one core: {tr_cpu.mean():.2f} ms/frame mean, {np.median(tr_cpu):.2f} "
          f"median, {np.percentile(tr_cpu, 95):.2f} p95 = {fps:.0f} frames/s   target >= 100: {'PASS' if fps >= 100 else 'FAIL'}")
    print(f"tracking, wall time (shared machine, load average {loadavg:.1f}): {tr_ms.mean():.2f} ms/frame mean, "
          f"{np.median(tr_ms):.2f} median = {1e3 / tr_ms.mean():.0f} frames/s")
    print(f"rendering (not included above), CPU {rd_cpu.mean():.2f} ms/frame mean = {1e3 / rd_cpu.mean():.0f} frames/s, "
          f"wall {rd_ms.mean():.2f} ms; render + track {1e3 / (rd_cpu.mean() + tr_cpu.mean()):.0f} frames/s of CPU "
          f"(a 7 Hz loop needs 7)")
    return 0 if errs.mean() <= 1 and errs.max() <= 4 and fps >= 100 else 1


if __name__ == "__main__":
    sys.exit(main())
