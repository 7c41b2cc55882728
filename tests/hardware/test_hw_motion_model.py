"""The simulation's firmware actuator model (fmus/actuator_dynamics/core.py::firmware_step)
against the real firmware in simavr: the firmware's own STATUS positions at its tick counts,
and the pulses measured by the harness frame by frame, through retargets mid-move and clamping."""
from __future__ import annotations

import numpy as np

from fmus.actuator_dynamics import core
from hardware import protocol as P
from hardware.prototype import load_prototype

PROTO = load_prototype()
FW = core.FirmwareMotion(slew=PROTO.slew_mm_s, period=PROTO.update_period_s,
                         resolution=PROTO.resolution_mm, stroke=PROTO.stroke_mm)
TICK = PROTO.update_period_s


def _pulse_mm(widths_us):
    return (np.asarray(widths_us) - PROTO.pulse_min_us) / (PROTO.pulse_max_us - PROTO.pulse_min_us) * PROTO.stroke_mm


def _model(commands, z0, first_frame, last_frame):
    """Positions after every tick first_frame+1 .. last_frame; a command accepted at frame F is
    in force from tick F + 1 (the firmware handles frames between its ticks)."""
    z, out, cmd = np.array(z0, float), {}, None
    pending = sorted(commands)
    for f in range(first_frame + 1, last_frame + 1):
        while pending and pending[0][0] < f:
            cmd = pending.pop(0)[1]
        if cmd is not None:
            z = core.firmware_step(z, cmd, (f - 1) * TICK, TICK, FW)
        out[f] = z
    return out


def test_firmware_model_reproduces_the_firmware(board, link):
    level = np.full(10, PROTO.safe_height_mm)
    poses = [
        P.separable_heights([0, 2, 4, 6], [0, 6, 12]) + 50.0,        # 18 mm tilt: 45 ticks
        P.separable_heights([3, 1, -1, -3], [0, -4, -8]) + 50.0,     # retarget mid-move
        P.separable_heights([0, 0, 0, 0], [-60.0, 0.0, 60.0]) + 50.0,  # clamped to 0 / 100 mm
        P.separable_heights([0, 1, 2, 3], [2, 1, 0]) + 48.0,
    ]
    st0 = link.status()
    assert st0.output == st0.target == (500,) * 10 and not st0.moving   # at rest at the level
    commands, statuses, samples, lag = [], [], [], []
    for pose in poses:
        st = link.set_heights(pose)
        commands.append((st.time_ms // 20, pose))
        # one sample per 20 ms tick for 0.36 s (the next command feeds the watchdog); a
        # sample's frame is counted by the harness (complete pulses of the last channel,
        # which is when the firmware counts a frame too)
        for _ in range(18):
            board.run(TICK)
            s = board.state()
            samples.append((int(s.pulses[-1]), _pulse_mm(s.frame_pulse_us)))
        statuses.append(link.status())
        lag.append(int(board.state().pulses[-1]) - statuses[-1].time_ms // 20)
    statuses.append(link.status())
    # the harness's frame count, read after the STATUS reply (about 12 ms later), is the
    # firmware's or one more
    c = min(lag)
    assert all(v - c in (0, 1) for v in lag), lag
    samples = [(f - c, p) for f, p in samples]
    model = _model(commands, level, st0.time_ms // 20, statuses[-1].time_ms // 20)

    # 1. the firmware's own positions (0.1 mm, rounded half up) equal the model's at its tick count
    for st in statuses:
        z = model[st.time_ms // 20]
        assert st.output == tuple(int(v) for v in np.floor(z * 10 + 0.5)), st.time_ms
    # 2. the pulses equal the model one fixed latency behind (the frame being pulsed was
    #    computed at an earlier tick), to the pulse resolution: 0.5 us ticks = 0.05 mm, +- jitter
    err = {}
    for lat in range(0, 4):
        err[lat] = max(np.abs(p - model[f - lat]).max() for f, p in samples if f - lat in model)
    best = min(err, key=err.get)
    assert err[best] <= 0.1, err
    assert sorted(err.values())[1] > 0.3                  # one tick off is visibly wrong
    moved = max(np.abs(model[f] - level).max() for f, _ in samples)
    assert moved > 5.0                                     # the comparison covered real motion
    print(f"pulses vs model: max error {err[best]:.3f} mm at a latency of {best} tick(s); "
          f"{len(samples)} frames, {len(statuses)} statuses exact")
