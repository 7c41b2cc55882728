"""Hardware-in-the-loop components: the prototype's actuators over ``SerialLink`` and a camera
with a tracker, behind the master's component protocol.

``HilActuators`` takes the controller's ``z_cmd`` (scenario node order and length unit), sends it
in the protocol spec's actuator order in mm, reports clamps and rejections as outputs and in its
event log, and owns the safety rules: stale measurements hold the surface, then level it; NaN
commands are refused; any end of the run levels the surface and stops it. ``HilVision`` reads
a capture device and outputs ``obj[k].x, y, vx, vy, delivered``, ``lost[k]``, age and latency.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Callable

import numpy as np

from fmus.common.geometry import Grid, non_planarity
from hardware import protocol as P
from hardware.link import BoardFault, BoardRejected, BoardReset, LinkError, SerialLink
from hardware.prototype import MM_PER_UNIT, PrototypeError, load_prototype
from orchestrator.cosim.component import ArrayComponent
from orchestrator.cosim.errors import ConfigError, StepError

__all__ = ["UNIT_MM", "node_map", "HilActuators", "HilBoardLaw", "HilVision", "MODES"]

log = logging.getLogger("morphsurf.hil")

UNIT_MM = MM_PER_UNIT
"""Millimetres per scenario length unit (the prototype definition's table)."""

MODES = {"control": 0, "hold": 1, "level": 2, "stopped": 3}


def node_map(grid: Grid) -> np.ndarray:
    """``perm`` such that ``z_channels = z_scenario[perm]``: channel k of the prototype
    (``hardware/prototype.toml``) is scenario node ``perm[k]``. ConfigError naming the nodes
    when the scenario's surface is not the prototype's."""
    proto = load_prototype()
    try:
        probe = proto.to_channels(np.arange(len(grid.nodes), dtype=float), "mm", nodes=grid.nodes)
    except PrototypeError as e:
        raise ConfigError(f"the scenario's surface is not the prototype's: {e}") from None
    return probe.astype(np.intp)


class _LinkWorker:
    """Runs link requests off the loop in real-time mode, so a tick never waits on the wire.

    The loop posts at most one request per control tick (a newer one replaces one not yet
    taken: counted as superseded); the worker never sends anything on its own, so a hung loop
    stops the frames and the board's watchdog trips as it should."""

    def __init__(self, link: SerialLink):
        self.link = link
        self._box: queue.Queue = queue.Queue(maxsize=1)
        self.superseded = 0
        self.results: queue.Queue = queue.Queue()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="hil-link", daemon=True)
        self._thread.start()

    def post(self, kind: str, arg=None) -> None:
        try:
            self._box.put_nowait((kind, arg))
        except queue.Full:
            try:
                self._box.get_nowait()
                self.superseded += 1
            except queue.Empty:
                pass
            self._box.put_nowait((kind, arg))

    def _run(self) -> None:
        while not self._stop:
            try:
                kind, arg = self._box.get(timeout=0.05)
            except queue.Empty:
                continue
            if kind == "quit":
                return
            try:
                self.results.put((kind, arg, _do(self.link, kind, arg), None))
            except BaseException as e:  # handed to the loop, which decides
                self.results.put((kind, arg, None, e))

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=5.0)


def _do(link: SerialLink, kind: str, arg):
    if kind == "law":         # law mode: a set of object states (POSITIONS, block by block),
        blocks, read = arg    # then the board's state and its law's last heights
        for block in blocks or ():
            link.positions(block)
        return (link.status(), link.law_output()) if read else None
    if kind == "set":
        return link.set_heights(arg)
    if kind == "stop":
        return link.stop()
    if kind == "level":
        return link.level()
    return link.status()


class HilActuators(ArrayComponent):
    """The prototype's actuators over a serial link.

    Inputs ``z_cmd[Ia,Ja]`` (scenario order and unit) and ``meas_age`` (s since the oldest
    current measurement of an object on the surface; connect the vision's ``age``). Outputs
    ``z[Ia,Ja]`` (the board's output heights, scenario unit), ``mode`` (0 control, 1 hold, 2
    level, 3 stopped), ``clamped`` (actuators clamped in the last accepted command),
    ``rejected`` (commands refused so far: by the board, or NaN here), ``max_nonplanarity``
    and ``travel`` (from the reported heights), ``watchdog_trips``, ``timeouts``.

    Parameters
    ----------
    link : SerialLink
        Not yet open; opened in ``setup``.
    grid : Grid
        The scenario's surface (node order of the inputs).
    unit : str
        Scenario length unit (``"mm"``, ``"cm"``, ``"m"``).
    hold_after, level_after : float
        Measurement age (s) beyond which the surface is held (STOP), then levelled (LEVEL).
    asynchronous : bool
        Real-time mode: link requests run on a worker thread (see ``_LinkWorker``).
    wait : callable
        ``wait(seconds)`` lets time pass while the surface levels at the end (``time.sleep``
        on a real rig; the simulated rig advances its simulated time).
    settle_timeout : float
        Longest wait for the surface to reach the level pose at the end, s.
    unreachable_wait : float
        At the end of a run whose link is gone: time given to the board's watchdog to level
        the surface before the run reports, s.
    """

    parameters = {"hold_after": 0.4, "level_after": 1.5}

    def __init__(self, link: SerialLink, grid: Grid, unit: str = "mm", name: str = "actuators",
                 asynchronous: bool = False, wait: Callable[[float], None] = time.sleep,
                 settle_timeout: float = 8.0, unreachable_wait: float = 3.5):
        nodes = grid.nodes
        self.inputs = self._input_names(grid)
        self.outputs = ([f"z[{i},{j}]" for i, j in nodes] +
                        ["mode", "clamped", "rejected", "max_nonplanarity", "travel",
                         "watchdog_trips", "timeouts"])
        super().__init__(name)
        if unit not in UNIT_MM:
            raise ConfigError(f"length_unit {unit!r} is not one of {sorted(UNIT_MM)}")
        self.link, self.grid, self.scale = link, grid, UNIT_MM[unit]
        self.perm = node_map(grid)
        self.proto = load_prototype()
        self._reset_from_mm = None
        self.N = len(nodes)
        self.asynchronous = asynchronous
        self.wait = wait
        self.settle_timeout = settle_timeout
        self.unreachable_wait = unreachable_wait
        self.events: list[dict] = []
        self._worker: _LinkWorker | None = None
        self._closed = False
        self._fault: BoardFault | None = None

    def _input_names(self, grid: Grid) -> list[str]:
        return [f"z_cmd[{i},{j}]" for i, j in grid.nodes] + ["meas_age"]

    # -- helpers -------------------------------------------------------------------------
    def event(self, t: float, kind: str, **detail) -> None:
        self.events.append({"t": round(float(t), 6), "event": kind, **detail})
        log.info("t=%.3f %s %s", t, kind, detail)

    def _apply_status(self, st: P.Status) -> None:
        z = np.empty(self.N)
        z[self.perm] = st.output_mm / self.scale
        prev = self.y[: self.N].copy()
        self.y[: self.N] = z
        self._travel += float(np.abs(z - prev).sum()) if self._have_z else 0.0
        self._have_z = True
        Z = np.zeros((self.grid.n + 1, self.grid.m + 1))
        ia, ja = self.grid.node_index
        Z[ia, ja] = z
        ci, cj = self.grid.cell_index
        self.y[self.N + 3] = max(self.y[self.N + 3], float(non_planarity(Z)[ci, cj].max()))
        self.y[self.N + 4] = self._travel
        if self._trips is None:   # a new board: its counters start from its own boot
            self._trips = st.watchdog_trips
        if st.watchdog_trips > self._trips:
            self.event(self._t, "watchdog_trip", trips=st.watchdog_trips)
        self._trips = st.watchdog_trips
        self.y[self.N + 5] = st.watchdog_trips
        self.y[self.N + 6] = self.link.counters.timeouts
        self.status = st

    def _request(self, kind: str, arg=None):
        """Synchronous request (also used at the end, when the worker is gone)."""
        return _do(self.link, kind, arg)

    def _handle(self, kind: str, arg, st, err) -> None:
        if err is None:
            self._apply_status(st)
            if kind == "set":
                low, high = st.limits_hit()
                self.y[self.N + 1] = len(low) + len(high)
                if low or high:
                    self.event(self._t, "clamped", low=low, high=high)
            return
        if isinstance(err, BoardRejected):
            self.y[self.N + 2] += 1
            self.event(self._t, "rejected", reason=err.reject.reason_name, cell=err.reject.detail,
                       heights_mm=[round(float(v), 1) for v in arg] if arg is not None else None)
            return
        raise err

    def _send(self, kind: str, arg=None) -> None:
        if self._worker is not None:
            self._worker.post(kind, arg)
            self._drain()
        else:
            try:
                st = self._request(kind, arg)
            except (BoardRejected,) as e:
                self._handle(kind, arg, None, e)
                return
            self._handle(kind, arg, st, None)

    def _drain(self) -> None:
        while True:
            try:
                kind, arg, st, err = self._worker.results.get_nowait()
            except queue.Empty:
                return
            self._handle(kind, arg, st, err)

    def _set_mode(self, mode: str, t: float, **why) -> None:
        if self._mode != mode:
            self.event(t, mode, **why)
            self._mode = mode
            self.y[self.N] = MODES[mode]

    # -- component -----------------------------------------------------------------------
    def initialize(self, start_time, stop_time):
        self._t = start_time
        self._have_z = False
        self._travel = 0.0
        self._trips = 0
        self._mode = "control"
        self.status = None
        self.y[:] = 0.0
        self.link.open()
        self.event(start_time, "link_open", url=self.link.url,
                   firmware=f"{self.link.pong.fw_major}.{self.link.pong.fw_minor}")
        try:
            st = self._request("status")
        except BoardFault as e:
            self._fault = e
            self.event(start_time, "board_fault", message=str(e), reply=_as_dict(e.reply))
            raise StepError(self.name, start_time, f"{e} from {self.link.url}") from None
        self._trips = st.watchdog_trips  # trips before this run are not this run's events
        self._apply_status(st)
        if self.asynchronous:
            self._worker = _LinkWorker(self.link)

    def step(self, t: float, h: float) -> None:
        self._t = t
        age = float(self.u[self.N])
        cmd = self.u[: self.N] * self.scale
        if self._worker is not None:
            self._drain()
        if age > self.params["level_after"]:
            if self._mode != "level":
                self._set_mode("level", t, meas_age=round(age, 3))
                self._send("level")
            else:
                self._send("status")   # keeps the watchdog fed from the loop
            return
        if age > self.params["hold_after"]:
            if self._mode not in ("hold", "level"):
                self._set_mode("hold", t, meas_age=round(age, 3))
                self._send("stop")
            else:
                self._send("status")
            return
        if not np.isfinite(cmd).all():
            self.y[self.N + 2] += 1
            bad = [self.grid.nodes[i] for i in np.flatnonzero(~np.isfinite(cmd))]
            self.event(t, "rejected", reason="NAN", nodes=bad)
            self._send("status")
            return
        self._set_mode("control", t)
        self._send("set", cmd[self.perm])

    def do_step(self, t: float, h: float) -> None:
        try:
            self.step(t, h)
        except BoardReset as e:  # the link saw a new boot identifier: the board lost our pose
            self.event(t, "board_reset", message=str(e))
            # a rebooted firmware pulses its safe level at once, without its slew limit: the
            # actuators travel from the last pose at their own speed, which the end must wait out
            self._reset_from_mm = self.y[: self.N] * self.scale
            self._trips = None
            raise StepError(self.name, t, f"board reset: {e}") from None
        except BoardFault as e:  # its state cannot be trusted: the end levels and stops it blind
            self._fault = e
            self.event(t, "board_fault", message=str(e), reply=_as_dict(e.reply))
            raise StepError(self.name, t, f"{e} from {self.link.url}") from None
        except LinkError as e:
            self.event(t, "link_lost", message=str(e))
            raise StepError(self.name, t, f"link lost: {e}") from None

    def _blind_stop(self) -> None:
        """After a board fault: LEVEL, wait the longest level move can take (the whole stroke at
        the firmware's slew, then a few pulse frames), STOP; the replies are not read."""
        self.link.check_replies = False
        self.link.level()
        self.event(self._t, "level_at_end", replies="not trusted (board fault)")
        lag = self.proto.stroke_mm / self.proto.slew_mm_s + 3 * self.proto.update_period_s
        if self._reset_from_mm is not None:
            lag = max(lag, self.proto.stroke_mm / self.proto.speed_mm_s)
        self.wait(lag)
        self.link.stop()
        self._mode = "stopped"
        self.y[self.N] = MODES["stopped"]
        self.event(self._t + lag, "stopped", replies="not trusted (board fault)")

    def terminate(self) -> None:
        """Level the surface, wait until it stops moving, then STOP; close the link. Idempotent;
        best effort (a lost link cannot be levelled from here: the board's watchdog does it)."""
        if self._closed:
            return
        self._closed = True
        if self._worker is not None:
            self._worker.close()
            self._worker = None
        try:
            if not self.link.is_open and self._mode == "stopped":
                return
            if self._fault is not None:
                self._blind_stop()
                return
            st = self._request("level")
            self._apply_status(st)
            self.event(self._t, "level_at_end")
            waited = 0.0
            # the MOVING flag is raised by the next firmware tick, not by LEVEL itself: wait
            # for the pulsed heights to reach the level target instead
            while (np.abs(st.output_mm - st.target_mm).max() > 0.05 or st.moving) \
                    and waited < self.settle_timeout:
                self.wait(0.2)
                waited += 0.2
                st = self._request("status")
                self._apply_status(st)
            # the actuators follow the pulses within a few pulse frames (the slew is below their
            # speed); after a reboot they cross the whole distance at their own speed
            lag = 3 * self.proto.update_period_s
            if self._reset_from_mm is not None:
                lag += float(np.abs(self._reset_from_mm - st.target_mm[np.argsort(self.perm)]).max()) \
                    / self.proto.speed_mm_s
            self.wait(lag)
            waited += lag
            st = self._request("stop")
            self._apply_status(st)
            self._mode = "stopped"
            self.y[self.N] = MODES["stopped"]
            self.event(self._t + waited, "stopped", heights_mm=[round(float(v), 1) for v in st.output_mm])
        except BoardFault as e:  # a fault seen only now, while levelling
            self._fault = e
            self.event(self._t, "board_fault", message=str(e), reply=_as_dict(e.reply))
            try:
                self._blind_stop()
            except (LinkError, OSError) as e2:
                self.event(self._t, "end_without_link", message=str(e2))
                self.wait(self.unreachable_wait)
        except (LinkError, BoardReset, OSError) as e:
            self.event(self._t, "end_without_link", message=str(e))
            # the board's watchdog levels the surface (0.5 s without frames, then at most
            # 2.5 s of travel): give it that time before the run reports its end
            self.wait(self.unreachable_wait)
        finally:
            self.link.close()


#: the board's law modes ([law.modes] of the protocol spec) as the actuators' ``mode`` output
_LAW_TO_MODE = {"CONTROL": "control", "HOLD": "hold", "LEVEL": "level", "OFF": "stopped"}


class HilBoardLaw(HilActuators):
    """The paper's architecture: the board runs the control law; the PC tracks and sends.

    At the start it sends START_LAW (the scenario's law and parameters, ``config``), after
    checking that the firmware was built for this law layout (PONG's law hash). At every camera
    frame received (input ``frames`` grows) it sends the objects' states as a POSITIONS set
    (inputs ``obj[k].x, y, vx, vy, delivered``, scenario unit), stamped with the frame's time
    and ``meas_age`` (connect the vision's ``fix_age``: how old the oldest fix is); a dropped
    frame sends nothing. The board holds the surface when its positions are 0.4 s old and
    levels it at 1.5 s, by itself: this side has no hold/level rule of its own. At every
    control instant (``period``) it reads STATUS (the outputs, as HilActuators') and the law's
    last heights (GET_LAW). ``mode`` is the board's law mode (control, hold, level; stopped when
    the law is off). The model law (the controller FMU's block) runs on the set each of the
    board's evaluations used, while the board's ticks are seen one after another in CONTROL;
    ``board_block()`` is summary.json's ``board`` block. Ends as HilActuators (LEVEL stops the
    law, then STOP).
    """

    def __init__(self, link: SerialLink, grid: Grid, config, unit: str = "mm", name: str = "actuators",
                 asynchronous: bool = False, wait: Callable[[float], None] = time.sleep,
                 law_timing: Callable | None = None, **kw):
        from hardware.boardlaw import Comparison, ModelLaw
        self.config = config
        self.K = config.layout.objects
        super().__init__(link, grid, unit, name, asynchronous, wait, **kw)
        self.period = float(config.params["period"])
        self.law_timing = law_timing
        self.model = ModelLaw(config)
        self.comparison = Comparison(config.layout)
        self._Comparison = Comparison

    def _input_names(self, grid: Grid) -> list[str]:
        return ([f"obj[{k}].{f}" for f in ("x", "y", "vx", "vy", "delivered") for k in range(1, self.K + 1)]
                + ["meas_age", "frames"])

    def initialize(self, start_time, stop_time):
        from hardware.link import BoardRejected as _Rejected
        super().initialize(start_time, stop_time)
        lay = self.config.layout
        if self.link.pong.law_hash != lay.hash:
            raise StepError(self.name, start_time, f"the firmware on {self.link.url} is built for law layout "
                            f"0x{self.link.pong.law_hash:08X}, this scenario needs 0x{lay.hash:08X} "
                            "(flash the firmware built for it: hardware/README.md)")
        self._t0 = start_time
        self._frames = -1
        self._next_k = 0                   # the next control instant, in periods from the start
        self._sets: dict[int, tuple] = {}  # t_ms -> the states sent (this side's float64)
        self._seen_tick = -1               # the board's last evaluation compared
        self._comparing = True
        self.comparison = self._Comparison(lay)
        self.model.start(0.0)
        self.law_events = {"sets_sent": 0, "positions_bytes": 0, "law_reads": 0, "ticks_skipped": 0,
                           "stopped_comparing": None}
        try:
            ack = self.link.start_law(self.config.start_law())
        except _Rejected as e:
            raise StepError(self.name, start_time, f"START_LAW refused: {e}") from None
        self.event(start_time, "law_started", law=self.config.law, next_us=ack.next_us)
        self._set_mode("control", start_time)

    def step(self, t: float, h: float) -> None:
        self._t = t
        if self._worker is not None:
            self._drain()
        K = self.K
        u = self.u
        blocks = None
        frames = int(u[5 * K + 1])
        if frames != self._frames:        # a frame was tracked: its states go to the board
            self._frames = frames
            blocks = self._positions(t, u)
        k = int(round((t - self._t0) / self.period))
        read = k >= self._next_k and abs(t - self._t0 - k * self.period) <= 0.5 * h + 1e-12
        if read:
            self._next_k = k + 1
        if blocks or read:                # one request a tick (the worker takes one at a time)
            self._send("law", (blocks, read))

    def _positions(self, t: float, u):
        """This frame's POSITIONS blocks (None when a state is not finite: nothing is sent, and
        the board ages the last set)."""
        from hardware.boardlaw import position_blocks
        from hardware.lawspec import LawError
        K = self.K
        states = tuple(u[i * K:(i + 1) * K].copy() for i in range(5))
        age_ms = int(min(max(u[5 * K] * 1e3, 0.0), 65535.0))
        try:
            blocks = position_blocks(self.config.layout, t - self._t0, *states, age_ms=age_ms)
        except LawError as e:
            self.y[self.N + 2] += 1
            self.event(t, "rejected", reason="NAN", message=str(e))
            return None
        self._sets[blocks[0].t_ms] = states
        self.law_events["sets_sent"] += 1
        self.law_events["positions_bytes"] += sum(len(P.encode(b, 0)) for b in blocks)
        return blocks

    def _handle(self, kind: str, arg, st, err) -> None:
        if kind != "law":
            return super()._handle(kind, arg, st, err)
        if err is not None:
            if isinstance(err, BoardRejected):  # a set the board refused (LAW: which object)
                self.y[self.N + 2] += 1
                self.event(self._t, "rejected", reason=err.reject.reason_name, message=str(err))
                return
            raise err
        if st is None:                    # positions only
            return
        status, out = st
        self._apply_status(status)
        self.law_events["law_reads"] += 1
        self._set_mode(_LAW_TO_MODE.get(P.LAW_MODES.get(status.law_mode, "OFF"), "stopped"), self._t,
                       law_mode=status.law_mode_name, stale_ms=status.stale_ms)
        self._compare(out)

    def _compare(self, out) -> None:
        """The model on the set the board's evaluation used, while its ticks come one by one."""
        if not self._comparing or out.tick == 0xFFFFFFFF or out.tick <= self._seen_tick:
            return
        why = None
        if out.tick != self._seen_tick + 1:
            why = f"board tick {self._seen_tick + 1} not seen (read tick {out.tick})"
        elif out.mode_name != "CONTROL":
            why = f"board tick {out.tick} in {out.mode_name}"
        elif out.t_ms not in self._sets:
            why = f"board tick {out.tick} used a set this side did not send (t_ms {out.t_ms})"
        if why is not None:   # the model cannot follow the board's own state from here
            self._comparing = False
            self.law_events["stopped_comparing"] = why
            return
        self._seen_tick = out.tick
        z_model = self.model.step(out.tick * self.period, *self._sets[out.t_ms])
        self.comparison.add(z_model, np.asarray(out.z, float))

    def board_block(self) -> dict:
        """summary.json's ``board`` block: the law, its cycles (the harness's marker-pin count on
        the simulated rig, else the firmware's own Timer1 count), RAM high water (the Uno's
        2 KB, stack painting), the serial traffic, and the comparison with the model."""
        from hardware.boardlaw import cycles_budget
        st = self.status
        budget = cycles_budget(self.period)
        tm = self.law_timing() if self.law_timing is not None else None
        cycles = tm.max if tm is not None else (st.law_max_cycles if st is not None else None)
        sram = 2048
        sets = max(self.law_events["sets_sent"], 1)
        block = {"law": self.config.law, "mode": "hil", "board": "Arduino Uno", "clock": "free",
                 "evaluations": st.law_ticks if st is not None else None,
                 "max_cycles_per_tick": cycles,
                 "cycles_source": "harness marker pin" if tm is not None else "firmware Timer1",
                 "cycles_budget": budget, "max_share_of_budget": cycles / budget if cycles is not None else None,
                 "firmware_max_cycles": st.law_max_cycles if st is not None else None,
                 "late_ticks": st.law_late if st is not None else None,
                 "ram_high_water_bytes": sram - st.ram_free if st is not None else None, "sram_bytes": sram,
                 "positions_bytes_per_set": self.law_events["positions_bytes"] / sets,
                 "sets_sent": self.law_events["sets_sent"], "law_reads": self.law_events["law_reads"],
                 "stopped_comparing": self.law_events["stopped_comparing"]}
        block.update(self.comparison.summary())
        return block

    def terminate(self) -> None:
        if self._worker is not None:   # the link is this thread's from here (no request in flight)
            self._worker.close()
            self._worker = None
        if not self._closed and self.link.is_open and self._fault is None:
            try:   # the last state of the run's law (its counters), before LEVEL stops it
                self.status = self._request("status")
            except (LinkError, BoardReset, OSError):
                pass
        super().terminate()


def _as_dict(reply) -> dict:
    """A protocol message as JSON-ready fields (the STATUS kept in hil_events.json)."""
    import dataclasses

    return {"message": type(reply).__name__, **{k: list(v) if isinstance(v, tuple) else v
                                                for k, v in dataclasses.asdict(reply).items()}}


class HilVision(ArrayComponent):
    """A capture device and a tracker as a component.

    Inputs ``z[Ia,Ja]`` (current node heights, for trackers that map onto the raised surface).
    Outputs ``obj[k].x, y, vx, vy, delivered``, ``lost[k]``, ``seen[k]`` (detected in the
    last frame), ``age`` (s since the oldest fix of an
    object still on the surface, as it will be at the next frame; 0 when all are delivered),
    ``latency`` (s, of the last frame), ``frames``/``dropped`` counts and ``fix_age`` (the same
    oldest fix's age at this frame: what a POSITIONS set sent now carries). Lost objects keep their last position, zero velocity.

    Parameters
    ----------
    capture : cv2.VideoCapture-like
        ``read() -> (ok, frame)``; ``get(cv2.CAP_PROP_POS_MSEC)`` is used as the capture time
        when ``frame_time`` is not given.
    tracker : object
        ``update(frame or None, t, heights) -> Measurement`` (see hil_camera.Measurement).
    frame_time : callable, optional
        Capture time of the frame just read (s on the run's clock).
    on_frame : callable, optional
        ``on_frame(frame, measurement)`` after each tracked frame (the video writer).
    """

    def __init__(self, capture, tracker, objects: int, grid: Grid, name: str = "vision",
                 frame_time: Callable[[], float] | None = None, on_frame=None, grabber: bool = False):
        K = objects
        fields = ("x", "y", "vx", "vy", "delivered")
        self.inputs = [f"z[{i},{j}]" for i, j in grid.nodes]
        self.outputs = ([f"obj[{k}].{f}" for f in fields for k in range(1, K + 1)] +
                        [f"lost[{k}]" for k in range(1, K + 1)] + [f"seen[{k}]" for k in range(1, K + 1)] +
                        ["age", "latency", "frames", "dropped", "fix_age"])
        super().__init__(name)
        self.cap, self.tracker, self.K = capture, tracker, K
        self.frame_time = frame_time
        self.on_frame = on_frame
        self.grabber = grabber
        self._latest = None
        self._lock = threading.Lock()
        self._run = False

    def _now(self) -> float:
        """Capture time on the run's clock: the rig's, or this component's own (wall time since
        set-up, counted from the start time like the paced master's ticks)."""
        if self.frame_time is not None:
            return self.frame_time()
        return self._t0 + (time.perf_counter() - self._wall0)

    def _grab(self) -> None:
        while self._run:
            ok, frame = self.cap.read()
            t = self._now()
            with self._lock:
                self._latest = (ok, frame, t)
            if not ok:
                time.sleep(0.01)

    def initialize(self, start_time, stop_time):
        K = self.K
        tr = self.tracker
        self._t0, self._wall0 = start_time, time.perf_counter()
        self.y[0:K], self.y[K:2 * K] = tr.x, tr.y
        self._t_fix = np.full(K, start_time)
        self._frames = self._dropped = 0
        if self.grabber:
            self._run = True
            self._thread = threading.Thread(target=self._grab, name="hil-camera", daemon=True)
            self._thread.start()
            self._locate_camera()

    #: how long set-up waits for the camera's first frame (real time)
    first_frame_timeout = 10.0

    def _locate_camera(self) -> None:
        """Real time: the camera's pose from the first frame grabbed, during set-up, so that the
        first paced tick does not pay for it (tens of ms against a 13 ms tick); the frame stays
        the latest for that tick. A tracker without ``locate``, or no frame in time: the first
        tick's update finds the pose as before."""
        locate = getattr(self.tracker, "locate", None)
        if locate is None:
            return
        deadline = time.monotonic() + self.first_frame_timeout
        while time.monotonic() < deadline:
            with self._lock:
                got = self._latest
            if got is not None and got[0]:
                locate(got[1])
                return
            time.sleep(0.005)

    def step(self, t: float, h: float) -> None:
        K = self.K
        if self.grabber:
            with self._lock:
                got, self._latest = self._latest, None
            ok, frame, tf = got if got is not None else (False, None, t)
        else:
            ok, frame = self.cap.read()
            tf = self.frame_time() if self.frame_time else t
        if not ok:
            frame = None
            self._dropped += 1
        else:
            self._frames += 1
        m = self.tracker.update(frame, tf, self.u)
        y = self.y
        y[0:K], y[K:2 * K], y[2 * K:3 * K], y[3 * K:4 * K] = m.x, m.y, m.vx, m.vy
        y[4 * K:5 * K] = m.delivered
        y[5 * K:6 * K] = m.lost
        if m.t_seen is not None:   # the tracker says when it last saw each object
            fresh = np.isfinite(m.t_seen)
            self._t_fix[fresh] = np.maximum(self._t_fix[fresh], m.t_seen[fresh] - tf + t)
            seen = fresh & (np.abs(m.t_seen - tf) < 1e-9) & (frame is not None) & ~m.delivered
        else:
            seen = ~m.lost & ~m.delivered & (frame is not None)
            self._t_fix[seen] = t
        y[6 * K:7 * K] = seen
        on = ~m.delivered
        y[7 * K] = float(t + h - self._t_fix[on].min()) if on.any() else 0.0
        y[7 * K + 1] = m.latency
        y[7 * K + 2], y[7 * K + 3] = self._frames, self._dropped
        y[7 * K + 4] = float(t - self._t_fix[on].min()) if on.any() else 0.0
        if self.on_frame is not None and frame is not None:
            self.on_frame(frame, m)

    def terminate(self) -> None:
        self._run = False
        if self.grabber and getattr(self, "_thread", None) is not None:
            self._thread.join(timeout=2.0)
