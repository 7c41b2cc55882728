"""HIL through the simulated rig (the firmware in simavr, the plant core on the measured actuator
positions, a rendered camera), in stepped simulated time: the end-to-end U-turn of prototype_t,
determinism, the comparison with the pure co-simulation, and the faults (each asserting what the
surface did and what was kept on disk). The real-time pacer is tested on a fake clock."""
from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from orchestrator.cosim.component import ArrayComponent
from orchestrator.cosim.pacing import RealTimePacer
from orchestrator.hil.system import HilOptions, run_hil
from orchestrator.scenarios import system
from orchestrator.scenarios.schema import load

SAFE_MM = 50.0


def _rows(path):
    with open(path, newline="") as f:
        r = list(csv.DictReader(f))
    return {k: np.array([float(x[k]) for x in r]) for k in r[0]}


def _sc(stop):
    return load("prototype_t").with_overrides({"run.stop_time": stop, "run.hold_time": 0.5})


NODES = load("prototype_t").grid().nodes
Z_BOARD = [f"actuators.z[{i},{j}]" for i, j in NODES]
Z_RIG = [f"rig.z[{i},{j}]" for i, j in NODES]


def _cell(x, y):
    return (int(np.floor(x / 250.0)) + 1, int(np.floor(y / 250.0)) + 1)


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    return system.build_fmus(load("prototype_t"), tmp_path_factory.mktemp("fmus"))


# -- end to end --------------------------------------------------------------------------------
def test_prototype_t_u_turn_through_the_rig_is_deterministic_and_matches_the_cosimulation(tmp_path, fmus):
    sc = _sc(5.0)
    opts = HilOptions(controller="fmu", fmu_paths=fmus)
    a = run_hil(sc, opts, out_dir=tmp_path / "a")
    run_hil(sc, opts, out_dir=tmp_path / "b")
    assert a.status == "completed" and a.extra["error"] is None
    # two runs on simulated time give the same file, byte for byte
    assert (tmp_path / "a" / "results.csv").read_bytes() == (tmp_path / "b" / "results.csv").read_bytes()
    d = _rows(tmp_path / "a" / "results.csv")
    on = d["rig.obj[1].delivered"] < 0.5
    cells = [_cell(x, y) for x, y in zip(d["rig.obj[1].x"][on], d["rig.obj[1].y"][on])]
    visited = [c for i, c in enumerate(cells) if i == 0 or c != cells[i - 1]]
    # the U-turn: west bar cell, east into the middle, south into the stem, out through its W exit
    assert visited == [(1, 2), (2, 2), (2, 1)]
    assert d["rig.obj[1].delivered"][-1] == 1.0 and d["vision.obj[1].delivered"][-1] == 1.0
    last = np.flatnonzero(on)[-1]
    assert abs(d["rig.obj[1].x"][last] - 250.0) < 30.0 and 0.0 <= d["rig.obj[1].y"][last] <= 250.0
    # the tracker in the loop (webcam view of the moving, tilting rig): a frame taken at tick k
    # shows in the row of tick k + 1, the plant's state at t_k in the row of tick k
    k = np.arange(0, len(d["time"]) - 1, 11)
    seen = (d["rig.obj[1].delivered"][k] < 0.5) & (d["vision.seen[1]"][k + 1] == 1)
    err = np.hypot(d["vision.obj[1].x"][k + 1] - d["rig.obj[1].x"][k],
                   d["vision.obj[1].y"][k + 1] - d["rig.obj[1].y"][k])[seen]
    assert len(err) >= 15 and err.mean() <= 1.0 and err.max() <= 4.0
    # the firmware keeps every cell flat on the way (its tolerance is 1 mm, measured 0.2 mm)
    assert a.metrics.max_nonplanarity <= 0.2
    # the metrics are the co-simulation's builder's (system.measure) on the tracker's columns:
    # the goal rule by hand at the control instants (every 7th tick, 11 Hz on 77 Hz): inside
    # the reference cell C(2,1) of 250 mm squares, or delivered, from the arrival to the end
    c = np.arange(len(d["time"])) % 7 == 0
    assert np.array_equal(d["time"][c], a.time)
    x, y = d["vision.obj[1].x"][c], d["vision.obj[1].y"][c]
    goal = (d["vision.obj[1].delivered"][c] > 0.5) | ((x >= 250) & (x <= 500) & (y >= 0) & (y <= 250))
    assert goal[-1] and not goal.all()
    assert a.metrics.arrival_times_s == [float(d["time"][c][np.flatnonzero(~goal)[-1] + 1])]
    # the tracker's delivery comes at most two camera frames after the plant's
    t_rig = d["time"][np.argmax(d["rig.obj[1].delivered"] > 0.5)]
    t_vis = d["time"][np.argmax(d["vision.obj[1].delivered"] > 0.5)]
    assert 0.0 <= t_vis - t_rig <= 2 / 7 + 1e-9
    # the pure co-simulation of the same scenario delivers too, at nearly the same time: its
    # actuators are the firmware's motion law modelled (the scenario's default), the rig's the
    # firmware in simavr with the L12-I following its pulses two 20 ms ticks later. The plant's
    # delivery on the rig (every base tick, 1/77 s) is within two control periods of the
    # co-simulation's (sampled at the control instants, 1/11 s; measured 0.039 s later; docs/hil.md)
    co = system.run(sc, mode="inprocess")
    assert sc["actuators.model"] == "firmware"
    assert co.metrics.delivered == 1 and a.metrics.delivered == 1
    t_co = co.time[np.argmax(co.delivered[:, 0])]
    assert abs(t_rig - t_co) <= 2 / 11 + 1e-9, (t_rig, t_co)
    # the end of the run levelled and stopped the surface
    ev = [e["event"] for e in a.extra["events"]]
    assert ev[-2:] == ["level_at_end", "stopped"]
    assert np.allclose(a.extra["rig"]["final_positions_mm"], SAFE_MM, atol=0.3)
    s = a.summary()
    assert s["status"] == "completed" and s["delivered"] == 1
    # the camera video decodes, one frame per camera sample
    cap = cv2.VideoCapture(str(tmp_path / "a" / "camera.avi"))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        n += 1
        assert frame.shape[:2] == (480, 640)           # the rig's webcam
    assert n == a.extra["rig"]["frames"] and n >= 30


# -- faults ------------------------------------------------------------------------------------
def test_frames_dropped_for_one_second_hold_the_surface_then_control_resumes(tmp_path):
    def faults(rig):
        rig.camera.drop.append((1.0, 2.0))
    r = run_hil(_sc(3.0), HilOptions(faults=faults), out_dir=tmp_path)
    d = _rows(tmp_path / "results.csv")
    assert r.status == "completed"
    t, mode = d["time"], d["actuators.mode"]
    held = (t > 1.0 + 0.4 + 0.2) & (t < 2.0)
    assert (mode[held] == 1).all()                      # held, never levelled
    assert not (mode == 2).any()
    Z = np.column_stack([d[n] for n in Z_BOARD])
    assert np.ptp(Z[held], axis=0).max() <= 0.1       # STOP froze every actuator
    assert (mode[t > 2.3] == 0).all()                   # control resumed with the frames
    assert d["vision.age"].max() >= 1.0
    ev = [e["event"] for e in r.extra["events"]]
    assert ev.index("hold") < ev.index("control")
    assert r.extra["rig"]["dropped"] == 7                # 7 Hz for 1 s


def test_occluded_object_holds_then_levels_the_surface(tmp_path):
    def faults(rig):
        rig.camera.occlude.append((0.5, 9.0, 0))
    run_hil(_sc(424 / 77), HilOptions(faults=faults), out_dir=tmp_path)  # 5.5 s rounded up to the 1/77 s grid, as it always ran
    d = _rows(tmp_path / "results.csv")
    t, mode = d["time"], d["actuators.mode"]
    # the tracker coasts for lost_after = 5 frames, then reports the object lost, on disk
    # from the row after that frame to the end
    t_fix = np.floor(0.5 * 7) / 7            # the last frame (7 Hz grid) that saw the object
    assert (d["vision.lost[1]"][t > t_fix + 5 / 7 + 2 / 77] == 1).all()
    assert (d["vision.lost[1]"][t < t_fix + 4 / 7] == 0).all()
    t_hold, t_level = t[np.argmax(mode == 1)], t[np.argmax(mode == 2)]
    # the vision's age is what it will be at its next frame; the actuators act on the next
    # control tick (11 Hz): hold 0.4 s and level 1.5 s after the last fix, within those samples
    assert 0.4 - 1 / 7 < t_hold - t_fix <= 0.4 + 1 / 11 + 2 / 77
    assert 1.5 - 1 / 7 < t_level - t_fix <= 1.5 + 1 / 11 + 2 / 77
    Z = np.column_stack([d[n] for n in Z_BOARD])
    # levelled within the slew time (at most 50 mm at 20 mm/s) plus the pulse latency
    assert np.allclose(Z[t >= t_level + 2.6], SAFE_MM, atol=0.1)
    assert np.allclose(np.column_stack([d[n] for n in Z_RIG])[t >= t_level + 2.8], SAFE_MM, atol=0.3)


def test_link_cut_mid_run_stops_cleanly_and_keeps_every_row(tmp_path):
    def faults(rig):
        rig.schedule(1.5, "cut")
    r = run_hil(_sc(4.0), HilOptions(faults=faults, open_timeout=0.3, link_timeout=0.1),
                out_dir=tmp_path)
    assert r.status == "error" and "link lost" in r.extra["error"]
    d = _rows(tmp_path / "results.csv")
    # every tick up to the control tick that found the link gone is on disk, none after it
    assert 1.5 <= d["time"][-1] <= 1.5 + 1 / 11 + 1 / 77 and len(d["time"]) == int(round(d["time"][-1] * 77)) + 1
    assert [e["event"] for e in r.extra["events"]][-2:] == ["link_lost", "end_without_link"]
    # the board, unreachable, levelled itself: its watchdog tripped and moved to the safe level
    assert np.allclose(r.extra["rig"]["final_positions_mm"], SAFE_MM, atol=0.3)


def test_stuck_actuator_is_visible_on_disk_and_the_rest_of_the_surface_levels(tmp_path):
    k = NODES.index((1, 3))

    def faults(rig):
        rig.stuck[k] = 0.4
    r = run_hil(_sc(3.0), HilOptions(faults=faults), out_dir=tmp_path)
    d = _rows(tmp_path / "results.csv")
    t = d["time"]
    z_true, z_board = d[Z_RIG[k]], d[Z_BOARD[k]]
    after = t >= 0.4 + 1 / 77
    assert np.ptp(z_true[after]) == 0.0                  # the actuator did not move
    assert np.abs(z_board - z_true)[after].max() > 5.0    # the board believes it did
    assert r.metrics.max_nonplanarity <= 0.2              # reported heights are flat...
    final = np.array(r.extra["rig"]["final_positions_mm"])
    others = np.delete(np.arange(len(NODES)), k)
    assert np.allclose(final[others], SAFE_MM, atol=0.3)  # ...and the others levelled at the end


def test_board_reset_mid_run_is_detected_and_stops_the_run(tmp_path):
    def faults(rig):
        rig.schedule(1.5, "reset")
    r = run_hil(_sc(4.0), HilOptions(faults=faults), out_dir=tmp_path)
    assert r.status == "error" and "reset" in r.extra["error"]
    d = _rows(tmp_path / "results.csv")
    assert abs(d["time"][-1] - 1.5) <= 8 / 77
    assert "board_reset" in [e["event"] for e in r.extra["rig"]["log"]]
    ev = r.extra["events"]
    names = [e["event"] for e in ev]
    assert names.index("board_reset") < names.index("level_at_end") and names[-1] == "stopped"
    assert r.extra["link"]["board_resets"] == 1       # the link saw the new boot identifier
    # the rebooted firmware pulses the safe level at once, without its slew limit, and says so;
    # the end waits out the actuators' own travel (23 mm/s) from the last pose before the reset
    assert np.allclose(ev[-1]["heights_mm"], SAFE_MM, atol=0.1)
    assert np.allclose(r.extra["rig"]["final_positions_mm"], SAFE_MM, atol=0.3)


class _Bump(ArrayComponent):
    """Passes z_cmd through, except +15 mm on one node (non-flat) and NaN on another in windows."""

    def __init__(self, grid):
        self.inputs = [f"z_cmd[{i},{j}]" for i, j in grid.nodes]
        self.outputs = list(self.inputs)
        super().__init__("filter")
        self.k_bump, self.k_nan = grid.nodes.index((4, 3)), grid.nodes.index((1, 2))

    def step(self, t, h):
        self.y[:] = self.u
        if 1.0 <= t < 1.3:
            self.y[self.k_bump] += 15.0
        if 2.0 <= t < 2.1:
            self.y[self.k_nan] = np.nan


def test_non_flat_and_nan_commands_are_rejected_and_nothing_moves_out_of_flat(tmp_path):
    r = run_hil(_sc(3.0), HilOptions(interpose=_Bump), out_dir=tmp_path)
    assert r.status == "completed"
    rej = [e for e in r.extra["events"] if e["event"] == "rejected"]
    flat = [e for e in rej if e["reason"] == "NOT_FLAT"]
    nan = [e for e in rej if e["reason"] == "NAN"]
    assert len(flat) == 4 and all(1.0 <= e["t"] < 1.3 for e in flat)   # 11 Hz over 0.3 s
    assert len(nan) == 2 and nan[0]["nodes"] == [(1, 2)]           # 11 Hz over 0.1 s... twice
    assert r.extra["link"]["board_rejects"] == 4
    d = _rows(tmp_path / "results.csv")
    assert d["actuators.rejected"][-1] == 6
    Z = np.column_stack([d[n] for n in Z_RIG])
    from fmus.common.geometry import non_planarity
    g = load("prototype_t").grid()
    ia, ja = g.node_index
    ci, cj = g.cell_index
    worst = 0.0
    for row in Z:
        H = np.zeros((g.n + 1, g.m + 1))
        H[ia, ja] = row
        worst = max(worst, non_planarity(H)[ci, cj].max())
    assert worst <= 0.3     # the true surface never left flat (simavr's actuators, not the board's word)


def test_ctrl_c_levels_and_stops_the_surface_and_keeps_the_files(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        run_hil(_sc(4.0), HilOptions(interrupt_at=1.2), out_dir=tmp_path)
    d = _rows(tmp_path / "results.csv")
    assert abs(d["time"][-1] - 1.2) <= 1 / 77
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["status"] == "interrupted"
    ev = json.loads((tmp_path / "hil_events.json").read_text())
    assert [e["event"] for e in ev][-2:] == ["level_at_end", "stopped"]
    assert np.allclose(ev[-1]["heights_mm"], SAFE_MM, atol=0.1)
    assert np.allclose(s["rig"]["final_positions_mm"], SAFE_MM, atol=0.3)


# -- real-time pacer ---------------------------------------------------------------------------
class _Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t

    def sleep(self, s):
        self.t += s


def test_pacer_sleeps_to_integer_deadlines_counts_overruns_and_skips_without_burst():
    c = _Clock()
    p = RealTimePacer(0.01, max_lag=1.0, clock=c, sleep=c.sleep)
    work = {3: 0.015, 10: 0.035}          # tick 3 overruns by half a period; tick 10 by 2.5
    starts = []
    for k in range(20):
        p.wait(k)
        starts.append(c.t)
        c.t += work.get(k, 0.002)
        p.done(k)
    r = p.report
    assert r.ticks == 20
    assert r.overruns == 2                # tick 4 starts late but finishes in time
    # lateness bins (periods): tick 3 0.5 -> (0.25,0.5]; tick 10 2.5 -> (2,5]
    h = r.as_dict()["lateness_histogram_periods"]
    assert h["(0.25,0.5]"] == 1 and h["(2,5]"] == 1 and h["<=0"] == 18
    assert r.skips == 1 and r.slip_s == pytest.approx(0.025, abs=1e-9)
    # before the skip, starts sit on the integer grid; tick 4 started at once (0.5 late),
    # tick 11 after the re-anchor; afterwards ticks are one period apart, never a burst
    assert starts[2] == pytest.approx(1000.02, abs=1e-12)
    assert starts[4] == pytest.approx(1000.045, abs=1e-12)
    assert np.diff(starts[11:]) == pytest.approx(0.01, abs=1e-12)
    # deadlines are computed, not accumulated: tick 10**7 is at anchor + 10**7 periods exactly
    q = RealTimePacer(1 / 77, clock=c, sleep=c.sleep)
    q.begin(0)
    assert q._deadline(10 ** 7) - q._anchor_t == 10 ** 7 * (1 / 77)


def test_rig_camera_and_tracker_recover_rendered_positions_to_a_fraction_of_a_pixel():
    """The simulated rig's vision stack (hardware.vision's webcam view and tracker behind the
    HIL seams, vision_adapter.perspective_rig_vision) on single frames of the rig's scene: the
    tracked floor position against the rendered one (reference: the scene's own position), 40
    places in the middle cell, the track seeded 42 mm off. Tolerance: mean 0.25 mm, max 0.5 mm
    (measured 0.145 and 0.398 mm; a pixel there is about 1.5 mm)."""
    from dataclasses import replace
    from types import SimpleNamespace

    from orchestrator.hil.camera import SceneState
    from orchestrator.hil.vision_adapter import perspective_rig_vision
    from orchestrator.hil.wiring import CameraArgs
    from orchestrator.scenarios.system import resolve
    view = CameraArgs.of(resolve(load("prototype_t")))
    rng = np.random.default_rng(1)
    err = []
    for x, y in rng.uniform(30.0, 220.0, (40, 2)) + 250.0:
        s = SceneState(0.0, np.array([x]), np.array([y]), np.array([True]), np.full(10, 50.0))
        cam, tracker = perspective_rig_vision(SimpleNamespace(scene=lambda: s, now=lambda: 0.0),
                                              replace(view, x0=[x + 30.0], y0=[y - 30.0]))
        ok, frame = cam.read()
        m = tracker.update(frame, 0.1, s.z)
        err.append(np.hypot(m.x[0] - x, m.y[0] - y))
        assert ok and not m.lost[0]
    assert np.mean(err) <= 0.25 and max(err) <= 0.5, err


def test_realtime_rig_run_paces_every_tick_and_levels_at_the_end(tmp_path):
    # no timing claim here (the machine may be loaded): the real-time path runs, the pacer
    # counts every tick, the loop fed the board (no watchdog trip) and the end levelled it
    r = run_hil(_sc(2.0), HilOptions(realtime=True, video=False), out_dir=tmp_path)
    p = r.extra["pacing"]
    assert r.status == "completed" and p["ticks"] == 154
    assert sum(p["lateness_histogram_periods"].values()) == 154
    assert r.wall_time >= 2.0 - 1e-3                   # paced: never faster than the wall clock
    assert [e["event"] for e in r.extra["events"]][-2:] == ["level_at_end", "stopped"]
    assert "watchdog_trip" not in [e["event"] for e in r.extra["events"]]
    assert np.allclose(r.extra["events"][-1]["heights_mm"], SAFE_MM, atol=0.1)


def test_cli_hil_simulated_writes_the_run_files_and_names_bad_options(tmp_path, capsys):
    from orchestrator.cli.main import main
    out = tmp_path / "o"
    assert main(["hil", "prototype_t", "--simulated", "--inprocess", "--set", "run.stop_time=1.0", "--set", "run.hold_time=0.5",
                 "--out", str(out)]) == 0
    for f in ("results.csv", "summary.json", "hil_events.json", "positions.png", "camera.avi"):
        assert (out / f).is_file(), f
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "hil-stepped" and s["status"] == "completed"
    assert main(["hil", "prototype_t", "--out", str(out)]) == 2
    assert main(["hil", "prototype_t", "--simulated", "--port", "/dev/ttyACM0", "--out", str(out)]) == 2
    assert main(["hil", "prototype_t", "--simulated", "--calibration", str(tmp_path / "none.yml"),
                 "--out", str(out)]) == 2
    from hardware.vision import CameraIntrinsics
    cal = CameraIntrinsics.from_fov(640, 480, 60.0).save(tmp_path / "cam.json")
    assert main(["hil", "prototype_t", "--inprocess", "--port", str(tmp_path / "ttyNONE"), "--camera", "9",
                 "--calibration", str(cal), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--camera 9: cannot open the capture device" in err
    assert "give --simulated, or both --port and --camera" in err
    assert "--simulated takes no --port or --camera" in err
    assert "--calibration" in err and "no such file" in err


def test_a_resolved_scenario_is_run_with_its_own_seed_and_another_is_one_line(tmp_path):
    """run_hil takes the scenario the command resolved once (system.resolve): its seed is the
    run's; another seed beside it is refused in one line before any device is opened (no rig
    started, nothing written). Reference: the seeds as given, by hand."""
    from orchestrator.cosim.errors import ConfigError
    rs = system.resolve(_sc(3.0), 1)
    assert rs.seed == 1 and rs.objects == 1 and rs.params["controller"]["Ir"] == rs.scenario["controller.reference"][0]
    with pytest.raises(ConfigError) as e:
        run_hil(rs, HilOptions(), seed=2, out_dir=tmp_path / "o")
    assert str(e.value) == "seed 2 given for a scenario resolved with seed 1"
    assert not (tmp_path / "o").exists()
