"""The board's control law (hardware/firmware/law.c): the same C source on the host (SIL) and in
the firmware in simavr (PIL), against the controller FMU's block (the model) on the same inputs;
its layout header, its frames and their refusals, and its timing and RAM figures."""
from __future__ import annotations

import re
import subprocess
import time
from dataclasses import replace

import numpy as np
import pytest
from lawcases import A_LAYOUT, a_config, random_inputs, t_config

from fmus.controller import core
from fmus.controller.block import ControllerBlock
from hardware import protocol as P
from hardware.boardlaw import ModelLaw, PilLaw, SilLaw, cycles_budget, position_blocks
from hardware.build import DoesNotFit, build
from hardware.lawspec import LAWS, PARAMS, LawError, default_config, generate_law_header, positions_detail, start_law_detail
from hardware.link import BoardRejected, SerialLink
from hardware.simboard import SimBoard

LAW_SPEC = P.SPEC["law"]
DETAIL = LAW_SPEC["detail"]


def run_pair(cfg, runners, ticks, seed):
    """Each runner's heights on the same random inputs, (runners, ticks, nodes)."""
    for r in runners:
        r.start(0.0)
    out = np.zeros((len(runners), ticks, cfg.layout.n_nodes))
    for k, inp in enumerate(random_inputs(cfg, np.random.default_rng(seed), ticks)):
        for i, r in enumerate(runners):
            out[i, k] = r.step(*inp)
    return out


def test_the_board_runs_the_controller_fmus_laws_and_parameters():
    assert {k: core.LAWS[k] for k in LAWS} == LAWS == {"funnel": 0, "distributed": 1, "wave": 2, "track": 5}
    params = {v.name for v in ControllerBlock({"n": 2, "m": 2, "objects": 1}).vars if v.causality == "parameter"}
    assert set(PARAMS) <= params and len(PARAMS) == len(set(PARAMS)) == 28
    text = generate_law_header(default_config())
    # the track law's constants come from the controller's core, not a copy
    assert f"#define MS_LAW_CREEP {core.CREEP!r}" in text and f"#define MS_LAW_EXIT_LEAN {core.EXIT_LEAN!r}" in text


def test_the_law_header_describes_the_layout():
    text = generate_law_header(a_config("wave"))
    val = {m[0]: m[1] for m in re.findall(r"#define (MS_LAW_\w+) (\S+)", text)}
    assert (val["MS_LAW_N"], val["MS_LAW_M"], val["MS_LAW_NODES"], val["MS_LAW_GRID_NODES"]) == ("5", "6", "42", "42")
    assert (val["MS_LAW_OBJECTS"], val["MS_LAW_BLOCK"], val["MS_LAW_DRIVES_CHANNELS"]) == ("20", "8", "0")
    assert val["MS_LAW_HASH"] == f"0x{A_LAYOUT.hash:08X}UL" and val["MS_LAW_MM_PER_UNIT"] == "1000.0"
    # the prototype's: ten nodes (two absent corners of the 4 x 3 grid), each driving its channel
    t = generate_law_header(default_config())
    assert "MS_LAW_NODE_INDEX[MS_LAW_NODES] = {3, 6, 1, 4, 7, 10, 2, 5, 8, 11};" in t   # [Ia-1]*(m+1) + Ja-1
    assert "MS_LAW_NODE_MASK[MS_LAW_GRID_NODES] = {0, 1, 1, 1, 1, 1, 1, 1, 1, 0, 1, 1};" in t
    assert "MS_LAW_CHANNEL_NODE[MS_N_ACT] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 9};" in t
    # another law, other gains: the same layout, other compiled defaults
    other = generate_law_header(a_config("track", Kx=0.7))
    assert other != text and f"0x{A_LAYOUT.hash:08X}UL" in other and "MS_LAW_DEFAULT_LAW 5" in other


CASES_T = [t_config(law, shape, lag, side) for law in LAWS for shape, lag in ((0, False), (1, True))
           for side in (None, 0, 2, 3, 4)]
CASES_A = [a_config(law, shape, side) for law in LAWS for shape in (0, 1) for side in (0, 1, 4)]


@pytest.mark.parametrize("cfg", CASES_T + CASES_A,
                         ids=[f"{c.layout.n}x{c.layout.m}-{c.law}-shape{c.shape}-side{c.exit_side}-tau{c.params['tau']}"
                              for c in CASES_T + CASES_A])
def test_sil_computes_the_controller_fmus_commands(cfg):
    """The C law in double equals the model to round-off (the port is exact); in float, the
    board's arithmetic, within 1e-5 of the stroke (its rounding; far below the 0.1 mm step)."""
    z = run_pair(cfg, [ModelLaw(cfg), SilLaw(cfg, "double"), SilLaw(cfg, "float")], 150, seed=cfg.layout.hash % 1000)
    stroke = cfg.params["stroke"]
    assert np.max(np.abs(z[1] - z[0])) <= 1e-12 * stroke
    assert np.max(np.abs(z[2] - z[0])) <= 1e-5 * stroke
    assert np.ptp(z[0]) > 0.1 * stroke                     # the commands did move


def test_float32_rounding_of_a_position_on_a_cell_line_is_the_only_larger_gap():
    """An object 1e-11 m short of a cell line is in the column below it for the model; rounded
    to float32 (the wire, the board) it is on the line, which belongs to the column above: the
    occupancy laws then differ by a whole share (a·l = 0.5 m here). The gap is the model's own
    command on the rounded input, so it is bounded by what one line's occupancy can change."""
    cfg = a_config("wave", shape=0, exit_side=0)
    x = np.full(20, 5.0)
    y = np.full(20, 1.0)
    x[0] = 8.0 - 1e-11                                      # float32(x) == 8.0: column 5 instead of 4
    assert np.float32(x[0]) == 8.0
    zero = np.zeros(20)
    z = run_pair_fixed(cfg, [ModelLaw(cfg), SilLaw(cfg, "float")], (0.0, x, y, zero, zero, zero))
    gap = np.max(np.abs(z[1] - z[0]))
    assert gap == pytest.approx(0.5 * cfg.params["stroke"], abs=1e-6)
    model_rounded = run_pair_fixed(cfg, [ModelLaw(cfg)], (0.0, x.astype(np.float32).astype(float), y, zero, zero, zero))
    np.testing.assert_allclose(z[1], model_rounded[0], atol=1e-6)


def run_pair_fixed(cfg, runners, inputs):
    out = []
    for r in runners:
        r.start(0.0)
        out.append(r.step(*inputs))
    return np.array(out)


@pytest.mark.parametrize("law", LAWS)
def test_the_law_on_the_board_is_the_sil_law_bit_for_bit(law):
    """The firmware in simavr (the Uno, its own 11 Hz clock) and the host library in float give
    the same heights to the last bit on the same inputs, shaping and lag estimate included."""
    cfg = t_config(law, shape=1, lag=True)
    with PilLaw(cfg, mcu="atmega328p", clock="free") as pil:
        z = run_pair(cfg, [SilLaw(cfg, "float"), pil], 40, seed=7)
        st = pil.status()
    np.testing.assert_array_equal(z[1], z[0])
    assert st.law_ticks == 40 and st.law_late == 0 and st.law_mode_name == "CONTROL"


def test_scenario_a_runs_on_the_mega_stepped_and_equals_sil():
    """Scenario A's law does not fit the Uno's 2 KB; on the Mega 2560, stepped (the traffic of
    one tick is longer than the 11 Hz period at 115200 baud), it equals SIL bit for bit."""
    cfg = a_config("track", shape=1, exit_side=4)
    with pytest.raises(DoesNotFit) as e:
        build(law=cfg, mcu="atmega328p")
    assert e.value.static_ram > 2048
    with PilLaw(cfg) as pil:
        assert (pil.mcu, pil.clock) == ("atmega2560", "stepped")
        z = run_pair(cfg, [SilLaw(cfg, "float"), pil], 12, seed=3)
        block = pil.board_block()
    np.testing.assert_array_equal(z[1], z[0])
    assert block["evaluations"] == 12 and block["max_cycles_per_tick"] < cycles_budget(cfg.params["period"])


@pytest.fixture
def law_board(tmp_path):
    cfg = t_config("track", shape=1, lag=True)
    with SimBoard(link=tmp_path / "uno.pty", law=cfg) as b, SerialLink(b.port, timeout=2.0, seed=1) as link:
        yield cfg, b, link


def test_start_law_refusals_name_the_field_and_change_nothing(law_board):
    cfg, board, link = law_board
    good = cfg.start_law()
    link.start_law(good)
    board.run(0.25)
    before = link.status().law_ticks
    cases = {
        "STRUCTURE": replace(good, structure=good.structure ^ 1),
        "FLAGS": replace(good, flags=0x80),
        "LAW": replace(good, law=core.LAWS["blend"]),
        "REFERENCE": replace(good, Ir=1, Jr=1),                      # C(1,1) is not a cell of the T
        "EXIT_SIDE": replace(good, exit_side=5),
        "SHAPE": replace(good, shape=2),
        "parameter period": replace(good, param=tuple(1e-3 if n == "period" else v for n, v in zip(PARAMS, good.param))),
        "parameter Kx": replace(good, param=tuple(float("nan") if n == "Kx" else v for n, v in zip(PARAMS, good.param))),
        "parameter z_start": replace(good, param=tuple(150.0 if n == "z_start" else v for n, v in zip(PARAMS, good.param))),
    }
    for what, msg in cases.items():
        with pytest.raises(BoardRejected, match=f"LAW: {what}"):
            link.start_law(msg)
        assert start_law_detail(msg, cfg.layout) is not None             # the Python mirror refuses it too
    assert start_law_detail(good, cfg.layout) is None
    board.run(0.3)                                             # (below the 0.5 s watchdog)
    st = link.status()
    # the running law went on (levelled: no positions were sent)
    assert st.law_mode_name == "LEVEL" and st.law_ticks >= before + 3
    assert st.rejected_by_reason["LAW"] == len(cases)


def test_config_refuses_what_the_board_would():
    cfg = t_config("track")
    with pytest.raises(LawError, match="blend"):
        cfg.replace(law="blend")
    with pytest.raises(LawError, match="period"):
        cfg.replace(period=20.0)
    with pytest.raises(LawError, match="z_start"):
        cfg.replace(z_start=-1.0)


def test_compiled_defaults_run_the_same_law_as_the_frames_parameters(tmp_path):
    cfg = t_config("wave", shape=1, lag=True)
    outs = []
    for defaults in (False, True):
        with SimBoard(law=cfg, link=tmp_path / f"d{defaults}.pty") as b, SerialLink(b.port, timeout=2.0) as link:
            msg = cfg.start_law(stepped=True, defaults=defaults)
            if defaults:
                msg = replace(msg, law=0, param=(0.0,) * len(PARAMS))     # ignored: the compiled ones run
            link.start_law(msg)
            z = []
            for t, x, y, vx, vy, d in random_inputs(cfg, np.random.default_rng(2), 8):
                for blk in position_blocks(cfg.layout, t, x, y, vx, vy, d):
                    link.positions(blk)
                z.append(link.step_law().z)
            outs.append(np.array(z))
    np.testing.assert_array_equal(outs[0], outs[1])


def test_positions_blocks_assemble_a_set_and_bad_ones_are_refused(tmp_path):
    cfg = a_config("wave", shape=0)
    with PilLaw(cfg, clock="stepped", link_path=tmp_path / "mega.pty") as pil:
        link = pil.link
        rng = np.random.default_rng(5)
        x, y = rng.uniform(0, 10, 20), rng.uniform(0, 12, 20)
        blocks = pil.blocks(1.0, x, y, 0 * x, 0 * y, np.zeros(20))
        assert [(b.first, b.count) for b in blocks] == [(0, 8), (8, 8), (16, 4)]
        assert len(blocks[2].x) == 8                           # the last block padded to the layout's size
        with pytest.raises(BoardRejected, match="LAW: BLOCK"):
            link.positions(blocks[1])                          # no set under way
        assert link.positions(blocks[0]).blocks == 8
        with pytest.raises(BoardRejected, match="LAW: BLOCK"):
            link.positions(blocks[2])                          # objects 8..15 missing
        bad = replace(blocks[1], y=(float("inf"),) + blocks[1].y[1:])
        with pytest.raises(BoardRejected, match="LAW: object 0 of the block"):
            link.positions(bad)
        assert positions_detail(bad, cfg.layout, 8, blocks[0].t_ms) == DETAIL["object_base"]
        assert link.positions(blocks[1]).blocks == 16          # the refusals changed nothing
        out = link.step_law()
        assert out.t_ms == 0 and out.mode == LAW_SPEC["modes"]["LEVEL"]   # incomplete set: never used
        ack = link.positions(blocks[2])
        assert ack.blocks == 0                                 # complete: the law reads it now
        out = link.step_law()
        assert out.t_ms == 1000 and out.mode == LAW_SPEC["modes"]["CONTROL"]
        sil = SilLaw(cfg)
        sil.start()
        sil.fixed(0, 0.5)                                      # the board levelled the first tick
        np.testing.assert_array_equal(out.z, sil.step(1.0, x, y, 0 * x, 0 * y, np.zeros(20)))
        with pytest.raises(LawError, match="object 4: vx"):
            pil.blocks(1.0, x, y, np.where(np.arange(20) == 3, np.nan, 0.0), y, np.zeros(20))


def test_step_law_only_runs_a_stepped_law_and_a_retry_runs_it_once(law_board):
    cfg, board, link = law_board
    with pytest.raises(BoardRejected, match="LAW: NOT_STEPPED"):
        link.step_law()                                        # no law yet
    link.start_law(cfg.start_law())
    with pytest.raises(BoardRejected, match="LAW: NOT_STEPPED"):
        link.step_law()                                        # it runs on its own clock
    link.start_law(cfg.start_law(stepped=True))
    first = link.step_law()
    raw = P.encode(P.StepLaw(), link._seq)                     # the same frame again (a retry)
    link._ser.write(raw)
    # the reply crosses the pty when the host gets to read it: wait for it (a timeout, not a
    # bound), then give the board as long again, so that a second answer would show
    parser = P.FrameParser("to_host", counts=cfg.layout.counts)
    again, deadline = [], time.monotonic() + 30.0
    while not again and time.monotonic() < deadline:
        board.run(0.05)
        again += parser.feed(link._ser.read(link._ser.in_waiting))
    board.run(0.05)
    again += parser.feed(link._ser.read(link._ser.in_waiting))
    assert [P.decode_message(e.msg_id, e.payload).tick for e in again] == [first.tick]
    assert link.step_law().tick == first.tick + 1 and link.status().duplicates == 1


def test_a_set_height_command_ends_the_law(law_board):
    cfg, board, link = law_board
    link.start_law(cfg.start_law())
    board.run(0.3)
    assert link.status().law_mode_name != "OFF"
    st = link.set_heights(np.full(10, 40.0))
    assert st.law_mode_name == "OFF" and st.target == (400,) * 10
    board.run(0.3)
    assert link.status().law_ticks == st.law_ticks             # no evaluation since


def test_the_law_drives_the_prototypes_actuators(tmp_path):
    """On the T the law's command (quantised to 0.1 mm) is the actuators' target, mapped to
    channels; the actuators follow it, every cell flat on the way."""
    cfg = t_config("track", shape=1, lag=True)
    with PilLaw(cfg, clock="free", link_path=tmp_path / "uno.pty") as pil:
        x, y = 60.0, 440.0
        for k in range(30):
            z = pil.step(k * cfg.params["period"], x, y, 50.0, 0.0, 0.0)
            st = pil.status()
            ch = np.array([z[n] for n in cfg.layout.channels])
            np.testing.assert_array_equal(st.target, cfg.layout.quantise(ch))
            assert max(abs(st.output[a] - st.output[b] + st.output[c] - st.output[d])
                       for a, b, c, d in P.SPEC.cell_corners) <= P.SPEC["safety"]["flat_tolerance"]
        assert max(st.target) - min(st.target) > 100           # a tilted surface (> 10 mm)
        pil.link.stop()                                        # the law ends; the board holds
        pil.board.run(4.0)
        st = pil.link.status()
        np.testing.assert_allclose(pil.board.positions(), st.output_mm, atol=0.15)


def test_timing_and_ram_figures_agree_with_the_harness(law_board, artifacts):
    """The firmware's own count of each evaluation's cycles (Timer1, 8-cycle steps) against the
    harness's on the marker pin; its count of never-written SRAM against the harness's scan of
    the simulated memory, which starts where the linker put the end of .bss."""
    cfg, board, link = law_board
    link.start_law(cfg.start_law())
    for blk in position_blocks(cfg.layout, 0.0, 300.0, 400.0, 80.0, -40.0, 0.0):
        link.positions(blk)
    board.hold(link, 1.0, period=0.2)                          # pinged: no watchdog trip
    st = link.status()
    tm = board.law_timing()
    assert tm.n == st.law_ticks >= 10
    assert abs(tm.max - st.law_max_cycles) <= 8 + 40            # Timer1 resolution + the marker's writes
    ram = board.ram_scan()
    nm = subprocess.run(["avr-nm", str(board.artifacts.elf)], capture_output=True, text=True, check=True).stdout
    end = int(next(l.split()[0] for l in nm.splitlines() if l.endswith(" _end")), 16) - 0x800000
    assert ram.start == end and ram.length == st.ram_free
