"""A restored FMU state is checked as a whole before it is used (issue 28, item 3): its C header
and its model part agree, each object is in the cell its indices name, heights are within the
stroke (the plant's within its inputs' limit), counters and sample clocks within what the run
could have reached. A state that fails is refused with fmi2Error and the instance is unchanged:
after the refusal it steps exactly as an untouched twin does, to the bit. Every state a real
closed-loop run passes through is accepted (so the checks refuse no honest state).

References: hand-crafted states (tests/state_bytes.py takes the serialised bytes apart; each
case changes one thing the issue names), twin instances stepped alongside, and the states of
closed-loop runs of the model code driven here without any FMU host.
"""
from __future__ import annotations

import ctypes

import numpy as np
import pytest

from tests.state_bytes import StateBytes, serialized_state
from tests.support.conformance import ERROR, OK, Fmu

H = 0.05
ST_INSTANTIATED, ST_STEP = 1, 3   # fmi2_layer.c's FMI states


_get = serialized_state


def _restore(i, blob: bytes) -> int:
    """The worse status of deserialising ``blob`` and setting it."""
    from fmpy.fmi2 import fmi2FMUstate

    st = fmi2FMUstate()
    raw = (ctypes.c_char * len(blob)).from_buffer_copy(blob)
    s = i.dll.fmi2DeSerializeFMUstate(i.c, raw, ctypes.c_size_t(len(blob)), ctypes.byref(st))
    if s != OK:
        return s
    s = i.dll.fmi2SetFMUstate(i.c, st)
    i.dll.fmi2FreeFMUstate(i.c, ctypes.byref(st))
    return s


def _tilt(f: Fmu, i) -> None:
    """The plant's heights tilt it along x (objects slide, cross cells, hit walls)."""
    for name in f.vr:
        if name.startswith("z[") and f.vars[name].causality == "input":
            i.set(name, 0.02 * int(name[2:name.index(",")]))


def _pair(fmu_paths, kind, tmp_path, steps=6):
    """An FMU, an instance and its twin, both initialised and stepped ``steps`` times alike."""
    f = Fmu(fmu_paths(kind, "T"), tmp_path / kind)
    i, twin = f.instance(), f.instance()
    for inst in (i, twin):
        assert inst.init() == OK
        if kind == "plant":
            _tilt(f, inst)
        for k in range(steps):
            assert inst.step(k * H, H) == OK
    return f, i, twin


def _same_after_steps(i, twin, t, n=4) -> None:
    for inst in (i, twin):
        for k in range(n):
            assert inst.step(t + k * H, H) == OK
    a, b = i.snapshot(), twin.snapshot()
    assert a is not None and b is not None
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])  # bit for bit


def _crafted(kind: str, f: Fmu, good: StateBytes, case: str) -> StateBytes:
    """``good`` with the one change ``case`` names (each an issue-28 case or a sibling)."""
    s = StateBytes(good.header, good.fmt, good.init, good.steps, good.buf.copy(),
                   {k: v.copy() for k, v in good.arrays.items()})
    vr = f.vr
    if case == "cell_index":       # object 1 said to be in a neighbouring present cell
        from tests.conftest import T_MASK
        i0, j0 = int(s.arrays["ci"][0]), int(s.arrays["cj"][0])
        s.arrays["ci"][0], s.arrays["cj"][0] = next(
            (a, b) for a, b in ((i0 + 1, j0), (i0 - 1, j0), (i0, j0 + 1), (i0, j0 - 1))
            if 0 <= a < len(T_MASK) and 0 <= b < len(T_MASK[0]) and T_MASK[a][b])
    elif case == "height_1e300":
        s.arrays["Z"][1] = 1e300
    elif case == "counts_2_40":    # both parts agree: the bound refuses it
        s.arrays["counts"][:] = 2**40
        s.buf[vr["impacts"]] = 2.0**40
    elif case == "counts_disagree":
        s.arrays["counts"][1] = 7
    elif case == "moved_output":   # the output x and the state's x differ
        s.buf[vr["obj[1].x"]] += 0.01
    elif case == "sample_2_62":
        s.arrays["sample"][0] = 2**62
    elif case == "sample_ahead":   # one sample further than the clock allows
        s.arrays["sample"][0] += 1
    elif case == "command_beyond_stroke":
        s.arrays["z_hat"][1] = 5.0
    elif case == "height_beyond_stroke":
        s.buf[vr["z[1,2]"]] = 1.0   # the stroke is 0.1 m
    elif case == "travel_2_40":
        s.buf[vr["travel"]] = 2.0**40
    elif case == "steps_zero":     # the clock moved without a step
        s.steps = 0
    else:
        raise AssertionError(case)
    return s


CASES = {
    "plant": ("cell_index", "height_1e300", "counts_2_40", "counts_disagree", "moved_output", "steps_zero"),
    "controller": ("sample_2_62", "sample_ahead", "command_beyond_stroke", "steps_zero"),
    "actuators": ("height_beyond_stroke", "travel_2_40", "steps_zero"),
}
WORDS = {"cell_index": "is not in its cell", "height_1e300": "beyond the inputs' limit",
         "counts_2_40": "the event loop could count", "counts_disagree": "disagree",
         "moved_output": "disagree", "sample_2_62": "beyond sample", "sample_ahead": "next sample",
         "command_beyond_stroke": "beyond the stroke", "height_beyond_stroke": "beyond the stroke",
         "travel_2_40": "one stroke per node", "steps_zero": "no step taken"}


@pytest.mark.parametrize("kind,case", [(k, c) for k, cs in CASES.items() for c in cs])
def test_an_inconsistent_state_is_refused_and_the_instance_steps_as_its_twin(fmu_paths, tmp_path, kind, case):
    """The state of this instance after 6 steps, with one inconsistency: fmi2Error naming it,
    then 4 more steps equal the twin's bit for bit; the unchanged state restores (OK)."""
    f, i, twin = _pair(fmu_paths, kind, tmp_path)
    try:
        blob = _get(i)
        good = StateBytes.parse(blob, len(f.md.modelVariables))
        assert good.fmt == 2 and good.init == 1 and good.steps == 6 and good.fmi_state == ST_STEP
        assert good.pack() == blob  # the crafting is faithful
        bad = _crafted(kind, f, good, case).pack()
        mark = i.mark()
        assert _restore(i, bad) == ERROR
        said = i.since(mark)
        assert "fmi2SetFMUstate" in said and WORDS[case] in said, said
        _same_after_steps(i, twin, 6 * H)
        ahead = twin.snapshot()
        assert _restore(i, blob) == OK  # the honest state of 4 steps ago: accepted, and from
        for k in range(4):              # it the same 4 steps again
            assert i.step((6 + k) * H, H) == OK
        again = i.snapshot()
        assert np.array_equal(again[0], ahead[0]) and np.array_equal(again[1], ahead[1])
    finally:
        i.free()
        twin.free()


@pytest.mark.parametrize("kind", ("plant", "actuators", "controller"))
def test_a_header_in_step_mode_over_an_uninitialised_model_part_is_refused(fmu_paths, tmp_path, kind):
    """The issue's first case: the state of an instance before initialisation, its C header
    changed to step mode (on main the plant accepted it and its next doStep died with
    AttributeError ``_bound``): fmi2Error naming the disagreement; the instance steps on as
    its twin. The reverse (an initialised model part under a header before initialisation)
    is refused too."""
    f, i, twin = _pair(fmu_paths, kind, tmp_path, steps=3)
    fresh = f.instance()
    try:
        assert fresh.setup() == OK
        early = StateBytes.parse(_get(fresh), len(f.md.modelVariables))
        assert early.init == 0 and early.fmi_state == ST_INSTANTIATED
        early.fmi_state = ST_STEP
        mark = i.mark()
        assert _restore(i, early.pack()) == ERROR
        assert "its model part is not initialised" in i.since(mark)
        late = StateBytes.parse(_get(i), len(f.md.modelVariables))
        late.fmi_state = ST_INSTANTIATED
        mark = i.mark()
        assert _restore(i, late.pack()) == ERROR
        assert "before initialisation" in i.since(mark)
        _same_after_steps(i, twin, 3 * H)
    finally:
        for inst in (i, twin, fresh):
            inst.free()


def test_every_state_of_closed_loop_runs_is_accepted():
    """Every state a closed loop (controller -> actuators -> plant) passes through, for each
    reference structure and for disks with collisions, the paper's model, a moving surface and
    Coulomb friction, restores into a fresh instance given the clock it was taken at (the C
    layer passes it): no honest state is refused. The runs cross cells, hit walls, fly and
    deliver (counted), so the checks meet every kind of event."""
    from fmus.actuator_dynamics.block import ActuatorBlock
    from fmus.common.runtime import BlockRuntime
    from fmus.controller.block import ControllerBlock
    from fmus.surface_plant.block import PlantBlock
    from tests.conftest import STRUCTURES

    blocks = {"plant": PlantBlock, "act": ActuatorBlock, "ctl": ControllerBlock}
    runs = [("S56", {}), ("S1_10", {}), ("S11", {"mu_s": 0.2, "mu_k": 0.1}), ("T", {}),
            ("S56", {"moving_surface": 1}), ("T", {"radius": 0.04, "restitution": 0.5, "moving_surface": 1}),
            ("T", {"physics": 1})]
    seen = np.zeros(4, np.int64)
    delivered = 0
    states = 0
    for name, plant_params in runs:
        structure = STRUCTURES[name]
        rts = {k: BlockRuntime(b, structure) for k, b in blocks.items()}
        for k, v in plant_params.items():
            rts["plant"].buf[rts["plant"].block.index(k)] = v
        for rt in rts.values():
            assert rt.fmi("initialize", 0.0) == ""
        idx = {k: {v.name: n for n, v in enumerate(rt.block.vars)} for k, rt in rts.items()}
        links = [(src, dst, idx[src][v.name], n) for src, dst in (("plant", "ctl"), ("ctl", "act"), ("act", "plant"))
                 for n, v in enumerate(rts[dst].block.vars) if v.causality == "input" and v.name in idx[src]
                 and rts[src].block.vars[idx[src][v.name]].causality == "output"]
        assert links
        t = 0.0
        for _ in range(60):
            for src, dst, a, b in links:
                if src == "plant":
                    rts[dst].buf[b] = rts[src].buf[a]
            for k in ("ctl", "act", "plant"):
                for src, dst, a, b in links:
                    if dst == k and src != "plant":
                        rts[dst].buf[b] = rts[src].buf[a]
                assert rts[k].fmi("step", t, H) == ""
            t += H
            for k, rt in rts.items():
                again = BlockRuntime(blocks[k], structure)
                assert again.fmi("set_state", rt.fmi("get_state"), 0.0, t, ST_STEP) == "", (name, k, t)
                states += 1
        s = rts["plant"].block.state
        seen += (s.events, s.impacts, s.flights, s.collisions)
        delivered += int((~s.active).sum())
    assert states == 3 * 60 * len(runs)
    assert (seen > 0).all() and delivered > 0, (seen, delivered)  # every kind of event was met
