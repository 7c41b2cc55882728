"""The simulated rig: the firmware in simavr (its L12-I model driven by the measured pulse
widths), the plant core fed those actuator positions, and a camera rendering the plant's state.

The HIL stack reaches it only through the pty path (``port``) and a capture device
(``camera``), as it would a real prototype. Stepped mode: the ``RigClock`` component advances
simavr and the plant to each master tick (simulated time, deterministic). Real-time mode: simavr
free-runs at real time and a thread steps the plant on the wall clock every 20 ms.
"""
from __future__ import annotations

import os
import shutil
import threading
import time

import numpy as np

from fmus.common.procs import owned_tempdir
from fmus.surface_plant.block import PlantBlock
from hardware.simboard import SimBoard
from orchestrator.cosim.component import ArrayComponent
from orchestrator.cosim.inprocess import BlockComponent
from orchestrator.hil.camera import SceneState
from orchestrator.hil.components import UNIT_MM, node_map

__all__ = ["SimulatedRig", "RigClock"]


class SimulatedRig:
    """The prototype simulated in one process tree (simavr harness + this process).

    Parameters
    ----------
    structure : dict
        The scenario's build structure (``system.structure_of``).
    plant_params : dict
        The plant's parameters (``system.parameters_of(...)["plant"]``), initial positions included.
    unit : str
        Scenario length unit.
    z_start : float
        Initial actuator position, scenario unit (the board powers up pulsing its safe level).
    realtime : bool
        Free-run at real time (a thread steps the plant) instead of stepped simulated time.
    law : hardware.lawspec.LawConfig, optional
        The law the firmware is built for (its layout and compiled defaults; default: the
        default build's), for runs with the law on the board.
    """

    def __init__(self, structure: dict, plant_params: dict, unit: str = "mm", z_start: float = 50.0,
                 realtime: bool = False, law=None):
        self.structure, self.plant_params = structure, dict(plant_params)
        self.scale = UNIT_MM[unit]
        self.z_start = z_start
        self.realtime = realtime
        #: the camera rendering this rig (hardware.vision's, set by the HIL run:
        #: vision_adapter.perspective_rig_vision); its ``drop`` and ``occlude`` are faults
        self.camera = None
        self.law = law
        self.board: SimBoard | None = None
        self.t = 0.0
        self.stuck: dict[int, float] = {}       # scenario node index -> time from which it sticks
        self._stuck_at: dict[int, float] = {}
        self.actions: list[tuple[float, str]] = []   # (time, "reset" | "cut")
        self.log: list[dict] = []
        self._lock = threading.RLock()
        self._thread = None
        self._run = False
        self._board_t0 = 0.0
        self._dir = None

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> "SimulatedRig":
        from fmus.common.geometry import Grid
        st = self.structure
        W, L = self.plant_params["W"], self.plant_params["L"]
        self.grid = Grid(int(st["n"]), int(st["m"]), W, L, st.get("mask"))
        self.perm = node_map(self.grid)
        self._dir = owned_tempdir("morphsurf-rig-")  # a killed command's is removed by the next
        self.port = str(self._dir / "ttyRIG")
        self.board = self._new_board()
        self.plant = BlockComponent(PlantBlock(st), "rig_plant")
        self.plant.set_parameters(self.plant_params)
        self.plant.setup(0.0, None)
        K = int(st["objects"])
        g = self.grid
        self._hz = self.plant.resolve_inputs([f"z[{i},{j}]" for i, j in g.nodes])
        self._hout = self.plant.resolve_outputs([f"obj[{k}].{f}" for f in ("x", "y", "delivered")
                                                 for k in range(1, K + 1)])
        self.K = K
        self.z = np.full(len(g.nodes), self.z_start)
        self.plant.set_inputs(self._hz, self.z)
        self._read_truth()
        if self.realtime:
            self._run = True
            self._wall0 = time.perf_counter()
            self._thread = threading.Thread(target=self._loop, name="rig-world", daemon=True)
            self._thread.start()
        return self

    def _new_board(self) -> SimBoard:
        b = SimBoard(initial_mm=self.z_start * self.scale, speed=1.0 if self.realtime else 0.0,
                     link=self.port, law=self.law)
        return b.start()

    def close(self) -> None:
        self._run = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self.camera is not None and hasattr(self.camera, "release"):
            self.camera.release()     # its renderer process too (real time)
        if self.board is not None:
            self.board.close()
            self.board = None
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def __enter__(self) -> "SimulatedRig":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- world ----------------------------------------------------------------------------
    def _read_truth(self) -> None:
        v = self.plant.get_outputs(self._hout)
        K = self.K
        self.x, self.y = v[:K].copy(), v[K:2 * K].copy()
        self.delivered = v[2 * K:] > 0.5

    def scene(self) -> SceneState:
        with self._lock:
            return SceneState(self.t, self.x.copy(), self.y.copy(), ~self.delivered, self.z.copy())

    def law_timing(self):
        """The firmware's law evaluations as the harness timed them (``SimBoard.law_timing``),
        under the rig's lock (in real time the world thread talks to the harness too)."""
        with self._lock:
            return self.board.law_timing()

    def board_time(self) -> float:
        return self._board_t0 + self.board.time()

    def _positions(self, t: float) -> np.ndarray:
        pos_spec = self.board.positions()
        z = np.empty(len(pos_spec))
        z[self.perm] = pos_spec / self.scale
        for k, t0 in self.stuck.items():
            if t >= t0:
                z[k] = self._stuck_at.setdefault(k, self.z[k])
        return z

    def _actions(self, t: float) -> None:
        while self.actions and self.actions[0][0] <= t + 1e-12:
            _, what = self.actions.pop(0)
            if what == "reset":
                self.reset_board()
            elif what == "cut":
                self.cut_link()

    def schedule(self, t: float, what: str) -> None:
        """At simulated time ``t``: ``"reset"`` the board or ``"cut"`` the link."""
        self.actions.append((float(t), what))
        self.actions.sort()

    def advance_to(self, t: float) -> None:
        """Stepped mode: run simavr until ``t`` (it may already be a little ahead: serial
        exchanges take simulated time), then step the plant from its time to ``t`` on the
        actuator positions measured there."""
        with self._lock:
            self._actions(t)
            dt = t - self.board_time()
            if dt > 1e-6:
                self.board.run(dt)
            self.z = self._positions(t)
            h = t - self.t
            if h > 1e-12:
                self.plant.set_inputs(self._hz, self.z)
                self.plant.do_step(self.t, h)
                self.t = t
            self._read_truth()

    def wait(self, seconds: float) -> None:
        """Let ``seconds`` pass on the rig's clock (used while the surface levels at the end)."""
        if self.realtime:
            time.sleep(seconds)
        else:
            self.advance_to(self.t + seconds)

    def now(self) -> float:
        """The rig's clock: simulated time (stepped) or wall time since start (real time)."""
        return self.t if not self.realtime else time.perf_counter() - self._wall0

    def _loop(self) -> None:
        while self._run:
            t = time.perf_counter() - self._wall0
            try:
                with self._lock:
                    self._actions(t)
                    self.z = self._positions(t)
                    h = t - self.t
                    if h > 1e-6:
                        self.plant.set_inputs(self._hz, self.z)
                        self.plant.do_step(self.t, h)
                        self.t = t
                    self._read_truth()
            except Exception as e:  # the world stops; the HIL side sees a dead board
                self.log.append({"t": t, "event": "rig_error", "message": str(e)})
                return
            time.sleep(0.02)  # the board updates its pulses every 20 ms pulse frame

    # -- faults ---------------------------------------------------------------------------
    def reset_board(self) -> None:
        """Reset the board's CPU behind the port (the reset button, a brown-out): the firmware
        restarts, pulsing its safe level, on the same pty; the actuators stay where they are."""
        with self._lock:
            before = self.board_time()
            self.board.reset()
            # the harness's clock jumps at a reset (simavr's avr_reset keeps its cycle counter,
            # which the harness adds again): keep the rig's clock where it was
            self._board_t0 += before - self.board_time()
            self.log.append({"t": self.t, "event": "board_reset"})

    def cut_link(self) -> None:
        """Pull the cable for good: the board keeps running (its watchdog levels the surface)
        on a pty nobody knows, and the port path disappears."""
        with self._lock:
            self.board.unplug()
            try:
                os.unlink(self.port)
            except FileNotFoundError:
                pass
            self.log.append({"t": self.t, "event": "link_cut"})


class RigClock(ArrayComponent):
    """Stepped mode: advances the rig to each tick, after the HIL components have stepped.

    Outputs the rig's truth (``obj[k].x, y, delivered`` and the actuators' ``z[Ia,Ja]``) for the
    recorder; nothing of it is connected to the HIL components."""

    def __init__(self, rig: SimulatedRig, name: str = "rig"):
        K = rig.K
        self.inputs = []
        self.outputs = ([f"obj[{k}].{f}" for f in ("x", "y", "delivered") for k in range(1, K + 1)] +
                        [f"z[{i},{j}]" for i, j in rig.grid.nodes])
        super().__init__(name)
        self.rig = rig

    def initialize(self, start_time, stop_time):
        self._write()

    def _write(self) -> None:
        r, K = self.rig, self.rig.K
        self.y[:K], self.y[K:2 * K], self.y[2 * K:3 * K] = r.x, r.y, r.delivered
        self.y[3 * K:] = r.z

    def step(self, t: float, h: float) -> None:
        self.rig.advance_to(t + h)
        self._write()
