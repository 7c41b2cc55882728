"""The real-time HIL loop under load (issue 28, item 7): where the system allows it the loop runs
under SCHED_FIFO, and so do what it starts (the link's worker, the camera's grabber, the rig's
simavr harness); the rig's camera renders in a process of its own, one priority below, to the
bit the frames the in-process camera draws; the camera's pose is found during set-up, not in
the first paced tick. Where real-time scheduling is refused (no CAP_SYS_NICE) the run goes on
at normal priority and says why. The figures (overruns, skips, lateness beside 10 busy
processes and under a mixed load) are benchmarks/hil_realtime.py's, not these tests'.

References: the kernel's own account of each thread's and process's policy
(``os.sched_getscheduler``, read while the run is going), the in-process VirtualCamera's
frames, a process started without CAP_SYS_NICE (setpriv).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from orchestrator.hil.realtime import PRIORITY
from orchestrator.hil.system import HilOptions, run_hil
from orchestrator.scenarios.schema import load

ROOT = Path(__file__).resolve().parents[2]


def _policy(pid: int = 0):
    return os.sched_getscheduler(pid), os.sched_getparam(pid).sched_priority


class _Watch:
    """An observer reading, at one tick of the loop, the policies of the loop's thread, the
    rig's harness and camera processes and every thread of this process."""

    def __init__(self, at: int = 30):
        self.at, self.rig, self.seen = at, None, None

    def on_tick(self, k, t):
        if k != self.at or self.rig is None:
            return
        tids = {th.name: th.native_id for th in threading.enumerate()}
        self.seen = {"loop": _policy(0), "harness": _policy(self.rig.board._proc.pid),
                     "camera": _policy(self.rig.camera.renderer.pid),
                     "threads": {n: _policy(tid) for n, tid in tids.items() if n.startswith(("hil-", "rig-"))}}


def test_a_realtime_run_runs_its_loop_and_the_rig_under_sched_fifo_and_keeps_every_tick(tmp_path):
    """prototype_t for 2 s in real time: while it runs, the loop's thread, the link's worker,
    the camera's grabber, the rig's world thread and its simavr harness are SCHED_FIFO at the
    loop's priority, the camera's render process one below; the summary says so; 154 ticks
    (2 s of 12.99 ms) and no skip (nothing of normal priority can hold a tick back); the
    calling thread's own policy is restored after the run."""
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        pytest.skip("the test process itself already runs under a real-time policy")
    watch = _Watch()
    r = run_hil(load("prototype_t").with_overrides({"run.stop_time": 2.0}),
                HilOptions(realtime=True, video=False, observers=[watch],
                           faults=lambda rig: setattr(watch, "rig", rig)), out_dir=tmp_path)
    assert r.status == "completed" and r.extra["pacing"]["ticks"] == 154
    fifo = (os.SCHED_FIFO, PRIORITY)
    if not r.extra["realtime"].startswith("SCHED_FIFO"):   # a system that refuses it says why
        assert "refused" in r.extra["realtime"]
        pytest.skip(f"real-time scheduling refused here: {r.extra['realtime']}")
    assert r.extra["realtime"] == f"SCHED_FIFO priority {PRIORITY} (the loop, the link, the camera and the simulated rig)"
    s = watch.seen
    assert s is not None, "the watch never ran"
    assert s["loop"] == fifo and s["harness"] == fifo
    assert s["camera"] == (os.SCHED_FIFO, PRIORITY - 1)
    assert {"hil-link", "hil-camera", "rig-world"} <= set(s["threads"]), s["threads"]
    assert all(p == fifo for p in s["threads"].values()), s["threads"]
    assert r.extra["pacing"]["skips"] == 0
    assert _policy(0) == (os.SCHED_OTHER, 0)


def test_without_asking_for_it_the_run_stays_at_normal_priority(tmp_path):
    watch = _Watch()
    r = run_hil(load("prototype_t").with_overrides({"run.stop_time": 1.0}),
                HilOptions(realtime=True, video=False, realtime_priority=False, observers=[watch],
                           faults=lambda rig: setattr(watch, "rig", rig)), out_dir=tmp_path)
    assert r.status == "completed"
    assert r.extra["realtime"] == "normal priority (real-time scheduling not asked for)"
    assert watch.seen["loop"] == watch.seen["harness"] == (os.SCHED_OTHER, 0)


@pytest.mark.skipif(shutil.which("setpriv") is None, reason="needs util-linux's setpriv")
def test_where_real_time_scheduling_is_refused_the_block_runs_at_normal_priority_and_says_why():
    """A process without CAP_SYS_NICE (setpriv drops it from the bounding set): the note says
    SCHED_FIFO was refused and why; the block runs, at SCHED_OTHER."""
    code = ("import os\nfrom orchestrator.hil.realtime import realtime_scheduling\n"
            "with realtime_scheduling() as note:\n    print(note)\n    print(os.sched_getscheduler(0))\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run(["setpriv", "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice",
                        sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    if p.returncode != 0 and "setpriv" in p.stderr:
        pytest.skip(f"setpriv cannot drop capabilities here: {p.stderr.strip()}")
    assert p.returncode == 0, p.stderr
    note, policy = p.stdout.strip().splitlines()
    assert note == (f"normal priority: SCHED_FIFO {PRIORITY} refused (Operation not permitted; it needs "
                    f"root or CAP_SYS_NICE, or an RLIMIT_RTPRIO of {PRIORITY} or more)")
    assert int(policy) == os.SCHED_OTHER


def test_the_render_process_draws_the_in_process_cameras_frames_to_the_bit():
    """Three scenes (objects moving, the surface raised, one object hidden) rendered by the
    camera's process and by a VirtualCamera here with the same arguments: equal to the bit."""
    from hardware.vision import SurfaceGeometry, VirtualCamera, default_view
    from orchestrator.hil.render_process import RenderProcess
    from orchestrator.hil.vision_adapter import _grid_mm

    sc = load("prototype_t")
    geom = SurfaceGeometry.from_grid(_grid_mm(sc), sc["surface.stroke"] * 1000.0, sc["surface.exits"])
    intr, pose = default_view(geom)
    kw = {"n_objects": 3, "colors": ["orange"] * 3, "seed": 4}
    scenes = [(0.1 * k, np.full(10, 50.0 + 5 * k), np.array([[120.0, 300.0], [375.0, 300.0], [620.0, 320.0]]) + 30 * k,
               np.array([True, k != 2, True])) for k in range(3)]
    rp = RenderProcess((geom, intr, pose), kw)
    try:
        theirs = [rp.render(*s) for s in scenes]
    finally:
        rp.close()
    assert rp.proc is None
    vc = VirtualCamera(geom, intr, pose, **kw)
    for s, frame in zip(scenes, theirs):
        vc.set_state(*s)
        ours = vc.render()
        assert frame.shape == ours.shape == (intr.size[1], intr.size[0], 3)
        assert np.array_equal(frame, ours)
    assert not np.array_equal(theirs[0], theirs[1])   # the scenes differ
