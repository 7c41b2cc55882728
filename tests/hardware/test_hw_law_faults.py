"""Faults with the law on the board (the prototype T's firmware in simavr, its own 11 Hz clock):
positions that stop (hold after 0.4 s, level after 1.5 s, on the board itself), a cut link
(the watchdog levels and stops the law), a board reset (detected by the PC)."""
from __future__ import annotations

import numpy as np
import pytest
from lawcases import t_config

from hardware import protocol as P
from hardware.boardlaw import PilLaw, position_blocks
from hardware.link import BoardReset
from hardware.sil import SilLaw

MODES = P.SPEC["law"]["modes"]
HOLD_S = P.SPEC["law"]["hold_after_ms"] / 1e3
LEVEL_S = P.SPEC["law"]["level_after_ms"] / 1e3
SAFE = P.SPEC["safety"]["safe_height"]                  # 0.1 mm
SLEW = P.SPEC["safety"]["slew_rate"] / 10.0             # mm/s


def moving_object(k: int, period: float):
    """An object crossing the T's bar eastwards at 60 mm/s (a new measurement every tick)."""
    t = k * period
    return t, 60.0 + 60.0 * t, 440.0, 60.0, 0.0, 0.0


@pytest.fixture
def pil(tmp_path):
    cfg = t_config("track", shape=1, lag=True)
    with PilLaw(cfg, mcu="atmega328p", clock="free", link_path=tmp_path / "uno.pty") as p:
        yield p


def run_silent(pil, sil, first_k: int, ticks: int):
    """``ticks`` ticks without positions (the link alive: GET_LAW each tick); the board's mode,
    its heights and the SIL twin following the same hold/level rules, per tick."""
    period = pil.config.params["period"]
    out = []
    for k in range(first_k, first_k + ticks):
        z = pil.step(*moving_object(k, period), send=False)
        mode = pil.last_output.mode
        st = pil.status()
        if mode == MODES["HOLD"]:
            zs = sil.fixed(2 if out and out[-1][0] == MODES["HOLD"] else 1)
        elif mode == MODES["LEVEL"]:
            zs = sil.fixed(0, 0.5 * pil.config.params["stroke"])
        else:
            zs = sil.step(*moving_object(k, period))
        out.append((mode, z, zs, st, pil.board.positions()))
    return out


def check_stale_rules(silent, period):
    """Per tick the positions' age grows by one period (within 3 ms: whole milliseconds, and an
    evaluation starts up to 2 ms after its instant, at the next pulse interrupt); the board
    holds from the first tick they are older than 0.4 s and levels from the first they are
    older than 1.5 s (STATUS then reports 0xFFFF: expired)."""
    stale = np.array([st.stale_ms for *_, st, _ in silent], float)
    known = stale[stale < 0xFFFF]
    np.testing.assert_allclose(np.diff(known), period * 1e3, atol=3.0)
    assert np.all(stale[len(known):] == 0xFFFF)
    for (mode, *_), age in zip(silent, stale):
        want = "LEVEL" if age > LEVEL_S * 1e3 else "HOLD" if age > HOLD_S * 1e3 else "CONTROL"
        assert mode == MODES[want], (age, mode)
    assert stale[0] < HOLD_S * 1e3 < stale[-1]


def start_both(pil, ticks: int = 12):
    sil = SilLaw(pil.config)
    sil.start()
    period = pil.config.params["period"]
    for k in range(ticks):
        z = pil.step(*moving_object(k, period))
        np.testing.assert_array_equal(z, sil.step(*moving_object(k, period)))
    assert pil.last_output.mode == MODES["CONTROL"]
    return sil


def test_positions_stopping_for_1_s_hold_the_surface_then_control_resumes(pil):
    sil = start_both(pil)
    period = pil.config.params["period"]
    silent = run_silent(pil, sil, 12, 11)                        # 1 s without positions
    check_stale_rules(silent, period)
    assert [m for m, *_ in silent][-1] == MODES["HOLD"]            # held to the end, never levelled
    for mode, z, zs, st, pos in silent:                          # the board's rules, twinned in SIL
        np.testing.assert_array_equal(z, zs)
    # held: the targets are where the actuators were, and they stay there (within a pulse step)
    held = [(st, pos) for mode, z, zs, st, pos in silent if mode == MODES["HOLD"]]
    assert all(st.target == held[0][0].target for st, _ in held)
    np.testing.assert_allclose(np.array(held[0][0].target) / 10, held[0][0].output_mm, atol=0.1)
    for _, pos in held[2:]:                                       # after the pulse latency
        np.testing.assert_allclose(pos, held[2][1], atol=0.1)
    # positions again: control resumes at once, from the held estimate, as the model of it does
    for k in range(23, 30):
        z = pil.step(*moving_object(k, period))
        assert pil.last_output.mode == MODES["CONTROL"]
        np.testing.assert_array_equal(z, sil.step(*moving_object(k, period)))
    assert pil.status().target != held[0][0].target


def test_positions_reported_old_by_the_pc_hold_at_once(pil):
    """The tracker lost the object: the PC keeps sending its last fix with the fix's age."""
    start_both(pil)
    period = pil.config.params["period"]
    t, x, y, vx, vy, d = moving_object(12, period)
    for blk in position_blocks(pil.config.layout, t, x, y, vx, vy, d, age_ms=int(HOLD_S * 1e3) + 50):
        pil.link.positions(blk)
    pil.board.run(pil._next_us * 1e-6 + 2.5e-3)
    assert pil.read().mode == MODES["HOLD"]


def test_positions_stopping_for_2_s_level_the_surface(pil):
    sil = start_both(pil)
    period = pil.config.params["period"]
    silent = run_silent(pil, sil, 12, 22)                         # 2 s without positions
    check_stale_rules(silent, period)
    modes = [m for m, *_ in silent]
    first_level = modes.index(MODES["LEVEL"]) + 1
    assert modes[-1] == MODES["LEVEL"] and MODES["HOLD"] in modes
    for mode, z, zs, st, pos in silent:
        np.testing.assert_array_equal(z, zs)
        if mode == MODES["LEVEL"]:
            assert st.target == (SAFE,) * 10 and np.all(np.asarray(z) == 0.5 * pil.config.params["stroke"])
    # level within the slew time of the largest move, plus the pulse latency
    pos0 = silent[first_level - 1][4]
    need = np.max(np.abs(pos0 - SAFE / 10)) / SLEW + 0.1
    pil.board.hold(pil.link, need)
    np.testing.assert_allclose(pil.board.positions(), SAFE / 10, atol=0.1)


def test_a_cut_link_trips_the_watchdog_which_levels_and_stops_the_law(pil):
    start_both(pil)
    ticks_before = pil.status().law_ticks
    last_rx = pil.board.last_rx_time()
    pil.board.run(1.0)                                            # nothing arrives for 1 s
    trip_wait = P.SPEC["safety"]["watchdog_ms"] / 1e3
    st = pil.status()
    assert st.watchdog_trips == 1 and st.law_mode_name == "OFF" and st.target == (SAFE,) * 10
    # the law ran until the trip (0.5 s after the last frame), not after
    period = pil.config.params["period"]
    assert st.law_ticks - ticks_before in (int(trip_wait / period), int(trip_wait / period) + 1)
    assert st.time_ms / 1e3 > last_rx + trip_wait
    pil.board.hold(pil.link, 50 / SLEW / 10 + 2.0)                # levelled (slew-limited)
    np.testing.assert_allclose(pil.board.positions(), SAFE / 10, atol=0.1)
    with pytest.raises(Exception, match="NOT_STEPPED"):
        pil.link.step_law()                                       # the law is off until START_LAW


def test_a_board_reset_mid_run_is_detected(pil):
    start_both(pil)
    boot = pil.link.boot_id
    pil.board.reset()
    period = pil.config.params["period"]
    with pytest.raises(BoardReset) as e:
        pil.step(*moving_object(12, period))
    assert e.value.new == boot + 1 and pil.link.counters.board_resets == 1
    st = pil.status()                                              # the link adopted the new boot
    assert st.law_mode_name == "OFF" and st.law_ticks == 0 and st.target == (SAFE,) * 10
