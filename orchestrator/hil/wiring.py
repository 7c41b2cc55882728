"""The HIL loop wired by type: one factory per component kind, each taking a dataclass of what
it needs, and one wiring function per loop shape (the law on the PC, the law on the board).

The kinds: the simulated rig (:func:`make_rig`), the camera and its tracker
(:func:`make_camera`, :func:`make_vision`), the actuators over the serial link
(:func:`make_actuators`), the PC's law (:func:`make_pc_law`: the controller FMU or its block
in-process) and the board's law (:func:`make_board_law`: the same link, the law started on the
board). ``hil/system.py`` chooses the shape once, at assembly: :func:`wire_pc_law` or
:func:`wire_board_law`; nothing is made that the loop does not run, and nothing is registered
by importing a module.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

from fmus.common.geometry import Grid
from fmus.controller.block import ControllerBlock
from hardware.link import SerialLink
from orchestrator.cosim.component import Component
from orchestrator.cosim.errors import ConfigError
from orchestrator.cosim.fmu_component import FmuComponent
from orchestrator.cosim.inprocess import BlockComponent
from orchestrator.cosim.master import Connection
from orchestrator.hil.components import HilActuators, HilBoardLaw, HilVision
from orchestrator.hil.rig import RigClock, SimulatedRig

__all__ = ["LinkArgs", "RigArgs", "CameraArgs", "VisionArgs", "ActuatorArgs", "BoardLawArgs", "PcLawArgs",
           "Loop", "make_link", "make_rig", "make_camera", "make_vision", "make_actuators", "make_board_law",
           "make_pc_law", "wire_pc_law", "wire_board_law", "FIELDS"]

#: the per-object states the vision sends on (to the PC's law, or to the board)
FIELDS = ("x", "y", "vx", "vy", "delivered")


# -- what each kind takes -------------------------------------------------------------------------
@dataclass(frozen=True)
class LinkArgs:
    """The serial link to the board: its port (a device, or the simulated rig's pty) and the
    link's retry rules; ``seed`` seeds its boot-identifier nonce."""
    port: str
    timeout: float = 0.5
    retries: int = 3
    open_timeout: float = 5.0
    seed: int = 0


@dataclass(frozen=True)
class RigArgs:
    """The simulated rig: the FMUs' structure and the plant's parameters (start positions
    included), the length unit, the actuators' start height, the pace, and the law its firmware
    is built for (None: the default build's)."""
    structure: dict
    plant_params: dict
    unit: str
    z_start: float
    realtime: bool
    law: object = None


@dataclass(frozen=True)
class CameraArgs:
    """What the camera and its tracker need of the scenario: the surface (scenario unit), the
    unit, the stroke and the exits (the markers' geometry), the start positions (the tracks'
    start), the renderer's seed and the pace."""
    grid: Grid
    unit: str
    stroke: float
    exits: list
    x0: object
    y0: object
    seed: int = 0
    realtime: bool = False

    @classmethod
    def of(cls, rs, realtime: bool = False) -> "CameraArgs":
        """The view of a resolved scenario (system.ResolvedScenario)."""
        sc = rs.scenario
        return cls(rs.grid, rs.unit, sc["surface.stroke"], sc["surface.exits"], rs.x0, rs.y0, rs.seed, realtime)


@dataclass(frozen=True)
class VisionArgs:
    """The vision component: a capture device and a tracker, the number of objects, the
    surface, the capture clock (``frame_time``; None: the component's own), a frame callback
    (the video) and whether frames are grabbed on a thread (real time)."""
    capture: object
    tracker: object
    objects: int
    grid: Grid
    frame_time: Callable[[], float] | None = None
    on_frame: Callable | None = None
    grabber: bool = False


@dataclass(frozen=True)
class ActuatorArgs:
    """The actuators over the link, the PC's law feeding them: the surface and unit, the
    asynchronous link (real time), how time passes at the end (``wait``), and the stale
    measurement ages at which the surface is held and levelled, s."""
    link: SerialLink
    grid: Grid
    unit: str
    asynchronous: bool = False
    wait: Callable[[float], None] = time.sleep
    hold_after: float = 0.4
    level_after: float = 1.5


@dataclass(frozen=True)
class BoardLawArgs:
    """The actuators over the link with the law on the board: the law's configuration
    (hardware.lawspec.LawConfig), the surface and unit, the asynchronous link, ``wait``, and
    the harness's timing of the law's evaluations (the simulated rig's; None on a real one)."""
    link: SerialLink
    grid: Grid
    unit: str
    law: object
    asynchronous: bool = False
    wait: Callable[[float], None] = time.sleep
    law_timing: Callable | None = None


@dataclass(frozen=True)
class PcLawArgs:
    """The law on the PC: ``kind`` "fmu" (the built controller FMU, ``fmu_paths['controller']``)
    or "inprocess" (its block), the FMUs' structure and the controller's parameters."""
    kind: str
    structure: dict
    params: dict
    fmu_paths: dict | None = None


# -- the factories --------------------------------------------------------------------------------
def make_link(a: LinkArgs) -> SerialLink:
    return SerialLink(a.port, timeout=a.timeout, retries=a.retries, open_timeout=a.open_timeout, seed=a.seed)


def make_rig(a: RigArgs) -> SimulatedRig:
    """The simulated rig, started (the firmware in simavr, the plant core)."""
    return SimulatedRig(a.structure, a.plant_params, a.unit, a.z_start, realtime=a.realtime, law=a.law).start()


def make_camera(a: CameraArgs, rig: SimulatedRig | None = None, device=None, calibration: str | None = None):
    """(capture, tracker): the simulated rig's rendered webcam, or a real ``device`` with its
    ``calibration`` file."""
    from orchestrator.hil.vision_adapter import perspective_rig_vision, real_vision
    if rig is not None:
        capture, tracker = perspective_rig_vision(rig, a)
        rig.camera = capture  # the one the faults act on
        return capture, tracker
    return real_vision(a, device, calibration)


def make_vision(a: VisionArgs) -> HilVision:
    return HilVision(a.capture, a.tracker, a.objects, a.grid, "vision", frame_time=a.frame_time,
                     on_frame=a.on_frame, grabber=a.grabber)


def make_actuators(a: ActuatorArgs) -> HilActuators:
    act = HilActuators(a.link, a.grid, a.unit, "actuators", asynchronous=a.asynchronous, wait=a.wait)
    act.set_parameters({"hold_after": a.hold_after, "level_after": a.level_after})
    return act


def make_board_law(a: BoardLawArgs) -> HilBoardLaw:
    return HilBoardLaw(a.link, a.grid, a.law, a.unit, "actuators", asynchronous=a.asynchronous, wait=a.wait,
                       law_timing=a.law_timing)


def make_pc_law(a: PcLawArgs) -> Component:
    """The controller FMU or its block, its parameters set."""
    if a.kind == "fmu":
        if not a.fmu_paths or "controller" not in a.fmu_paths:
            raise ConfigError("controller 'fmu' needs fmu_paths with the built controller FMU (see build_fmus)")
        c = FmuComponent(a.fmu_paths["controller"], name="controller")
    elif a.kind == "inprocess":
        c = BlockComponent(ControllerBlock(a.structure), "controller")
    else:
        raise ConfigError(f"controller must be 'fmu' or 'inprocess', got {a.kind!r}")
    c.set_parameters(a.params)
    return c


# -- the loop shapes ------------------------------------------------------------------------------
@dataclass
class Loop:
    """A wired loop: components by name, stepping order, connections and decimations."""
    components: dict[str, Component]
    order: list[str]
    connections: list[Connection]
    decimation: dict[str, int]

    def add(self, name: str, component: Component, decimation: int = 1) -> None:
        """A component stepped last, connected to nothing (the rig's clock)."""
        self.components[name] = component
        self.order.append(name)
        self.decimation[name] = decimation

    def add_rig_clock(self, rig: SimulatedRig) -> None:
        self.add("rig", RigClock(rig))


def wire_pc_law(vision: HilVision, controller: Component, actuators: HilActuators, grid: Grid,
                objects: int, dec_camera: int, dec_controller: int, interpose: Component | None = None) -> Loop:
    """The law on the PC: vision -> controller [-> interpose] -> actuators, the actuators'
    heights back to the vision; the measurement age to the actuators' hold/level rules."""
    K, nodes = objects, grid.nodes
    comps = {"vision": vision, "controller": controller}
    conns = [Connection(f"vision.obj[{k}].{f}", f"controller.obj[{k}].{f}") for f in FIELDS for k in range(1, K + 1)]
    dec = {"vision": dec_camera, "controller": dec_controller, "actuators": dec_controller}
    src = "controller"
    if interpose is not None:
        comps["filter"] = interpose
        dec["filter"] = dec_controller
        conns += [Connection(f"controller.z_cmd[{i},{j}]", f"filter.z_cmd[{i},{j}]") for i, j in nodes]
        src = "filter"
    comps["actuators"] = actuators
    conns += [Connection(f"{src}.z_cmd[{i},{j}]", f"actuators.z_cmd[{i},{j}]") for i, j in nodes]
    conns += [Connection("vision.age", "actuators.meas_age")]
    conns += [Connection(f"actuators.z[{i},{j}]", f"vision.z[{i},{j}]") for i, j in nodes]
    return Loop(comps, list(comps), conns, dec)


def wire_board_law(vision: HilVision, board: HilBoardLaw, grid: Grid, objects: int, dec_camera: int) -> Loop:
    """The law on the board: vision -> actuators (HilBoardLaw, stepped every base tick:
    POSITIONS at each frame, STATUS and GET_LAW at each control instant), the actuators'
    heights back to the vision; the fix age and frame count to the board's side."""
    K = objects
    conns = [Connection(f"vision.obj[{k}].{f}", f"actuators.obj[{k}].{f}") for f in FIELDS for k in range(1, K + 1)]
    conns += [Connection("vision.fix_age", "actuators.meas_age"), Connection("vision.frames", "actuators.frames")]
    conns += [Connection(f"actuators.z[{i},{j}]", f"vision.z[{i},{j}]") for i, j in grid.nodes]
    return Loop({"vision": vision, "actuators": board}, ["vision", "actuators"], conns,
                {"vision": dec_camera, "actuators": 1})
