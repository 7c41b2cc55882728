"""Three ways to run one control law, tick by tick, on the same inputs (back-to-back testing):

- ``ModelLaw``: the model, the controller FMU's own block (``fmus.controller``), in float64;
- ``SilLaw``: software in the loop, the firmware's C law built for the host (``hardware.sil``);
- ``PilLaw``: processor in the loop, the firmware in simavr (``hardware.simboard``), fed
  through the serial bytes (START_LAW once, POSITIONS when the inputs change, GET_LAW to read
  the board's heights), time stepped on simulated time in lockstep with the caller's ticks.

Each takes ``start(t0)`` and then one ``step(t, x, y, vx, vy, delivered)`` per control tick (the
objects' measured states in the scenario's length unit, as the controller FMU's inputs), and
returns the node heights in the law's node order (``Grid.nodes``, the FMU's ``z_cmd``). The
board's command is those heights quantised to its 0.1 mm (``LawLayout.command``).
``Comparison`` accumulates the differences against the model; ``PilLaw.board_block`` is the
``board`` block of a run's summary.json.
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fmus.common.errors import MorphsurfError

from . import protocol as P
from .build import MCUS, DoesNotFit, avr_size, build
from .lawspec import LawConfig, LawError, LawLayout
from .link import SerialLink
from .sil import SilLaw
from .simboard import SimBoard
from .spec import encoded_size, load_spec

__all__ = ["MODES", "CYCLES_PER_S", "ModelLaw", "SilLaw", "PilLaw", "PilError", "Comparison", "make_law",
           "position_blocks",
           "choose_mcu", "cycles_budget", "link_budget", "tick_link_seconds"]

MODES = ("model", "sil", "pil")
CYCLES_PER_S = 16_000_000
_SPEC = load_spec()
_LAW = _SPEC["law"]


def cycles_budget(period: float) -> int:
    """CPU cycles of one law period at 16 MHz (1 454 545 at 11 Hz)."""
    return int(CYCLES_PER_S * period)


class ModelLaw:
    """The model: the controller FMU's block (the same code as the FMU), one sample a tick."""

    mode = "model"

    def __init__(self, config: LawConfig):
        from fmus.controller.block import ControllerBlock
        self.config = config
        self.block = ControllerBlock(config.structure())
        self.buf = self.block.start_values()
        for k, v in config.fmu_parameters().items():
            self.buf[self.block.index(k)] = v
        self._in = None

    def start(self, t0: float = 0.0) -> None:
        b = self.block
        b.initialize(self.buf, t0)
        self._in = {k: b.group("in_" + k) for k in ("x", "y", "vx", "vy", "delivered")}
        self._cmd, self._samples = b.group("cmd"), b.index("samples")

    def step(self, t: float, x, y, vx, vy, delivered) -> np.ndarray:
        K = self.config.layout.objects
        for name, v in zip(("x", "y", "vx", "vy", "delivered"), (x, y, vx, vy, np.asarray(delivered, float))):
            self.buf[self._in[name]] = np.broadcast_to(np.asarray(v, float), (K,))
        before = self.buf[self._samples]
        self.block.check_inputs(self.buf)
        self.block.step(self.buf, t, self.config.params["period"])
        if self.buf[self._samples] != before + 1:
            raise LawError(f"t = {t!r} s is no sample instant of the controller (period "
                           f"{self.config.params['period']!r} s)")
        return self.buf[self._cmd].copy()

    def close(self) -> None:
        pass


class PilError(MorphsurfError):
    """The board did not run the tick the caller asked for (the message says what it did)."""


def choose_mcu(config: LawConfig, stack_reserve: int = 512) -> str:
    """The smallest board of ``hardware.build.MCUS`` whose SRAM holds the firmware's static data
    for ``config`` with ``stack_reserve`` bytes left for the stack (the Uno for the prototype T)."""
    for mcu in sorted(MCUS, key=lambda m: MCUS[m]["sram"]):
        try:
            size = avr_size(build(law=config, mcu=mcu))
        except DoesNotFit:
            continue
        if size["static_ram"] + stack_reserve <= size["sram"] and size["flash"] <= size["flash_size"]:
            return mcu
    raise LawError(f"the law for S({config.layout.n},{config.layout.m}) with {config.layout.objects} objects "
                   f"fits none of {sorted(MCUS)}")


def tick_link_seconds(layout: LawLayout) -> float:
    """Wire time of one lockstep tick: a POSITIONS set with its acknowledgements, and the
    heights read back (GET_LAW and LAW_OUTPUT), at the spec's baud rate."""
    ms = layout.messages()
    n = (layout.n_blocks * (encoded_size(ms["POSITIONS"].size) + encoded_size(ms["LAW_ACK"].size))
         + encoded_size(0) + encoded_size(ms["LAW_OUTPUT"].size))
    return n * 10.0 / _SPEC["protocol"]["baudrate"]


def link_budget(layout: LawLayout, rate_hz: float = 7.0) -> dict:
    """Serial bytes of one POSITIONS set (its blocks and their LAW_ACK replies) and what they
    take of the link at ``rate_hz`` sets a second (10 bits a byte at the spec's baud rate)."""
    ms = layout.messages()
    to_board = layout.n_blocks * encoded_size(ms["POSITIONS"].size)
    to_host = layout.n_blocks * encoded_size(ms["LAW_ACK"].size)
    bytes_per_s = _SPEC["protocol"]["baudrate"] / 10.0
    return {"blocks": layout.n_blocks, "to_board_bytes": to_board, "to_host_bytes": to_host,
            "period_capacity_bytes": bytes_per_s / rate_hz,
            "to_board_share": to_board * rate_hz / bytes_per_s, "to_host_share": to_host * rate_hz / bytes_per_s}


def position_blocks(layout: LawLayout, t: float, x, y, vx, vy, delivered, age_ms: int = 0) -> list[P.Positions]:
    """The POSITIONS blocks of one set of object states at time ``t`` (s; its t_ms), values
    rounded to float32 as the wire carries them, the last block padded to the layout's size;
    refuses non-finite values here, naming the object and the value."""
    K, B = layout.objects, layout.block
    arrs = [np.broadcast_to(np.asarray(v, float), (K,)) for v in (x, y, vx, vy)]
    dl = np.broadcast_to(np.asarray(delivered, float) >= 0.5, (K,))
    for name, a in zip(("x", "y", "vx", "vy"), arrs):
        bad = np.flatnonzero(~np.isfinite(a) | (np.abs(a) > 3.0e38))
        if bad.size:
            raise LawError(f"object {int(bad[0]) + 1}: {name} = {float(a[bad[0]])!r} cannot be sent "
                           f"(not a finite 32-bit float)")
    t_ms = int(round(t * 1e3)) & 0xFFFFFFFF
    out = []
    for first in range(0, K, B):
        n = min(B, K - first)
        sl = slice(first, first + n)
        bits = sum(1 << i for i, d in enumerate(dl[sl]) if d)
        pad = (0.0,) * (B - n)                   # every block has the layout's size; count says how many
        out.append(P.Positions(t_ms, int(age_ms), first, n, bits,
                               *(tuple(float(np.float32(v)) for v in a[sl]) + pad for a in arrs)))
    return out


class PilLaw:
    """Processor in the loop: the firmware in simavr runs the law; this side feeds it.

    Parameters
    ----------
    config : the law and its layout (the firmware is built for it).
    mcu : ``"auto"`` (:func:`choose_mcu`), or a name of ``hardware.build.MCUS``.
    send : ``"changed"`` sends POSITIONS when a tick's inputs differ from the last set sent (a
        7 Hz camera under an 11 Hz law then sends 7 sets a second, as the paper's PC did) or when
        that set is ``refresh`` s old (a camera keeps sending a still scene; the board holds the
        surface once its positions are 0.4 s old); ``"every"`` sends every tick.
    clock : ``"free"``: the board runs the law on its own clock at the law's period, as on the
        rig, and ``step`` keeps in lockstep with it; ``"stepped"``: START_LAW with the STEPPED
        flag, one STEP_LAW per tick (law time advances one period per evaluation), for layouts
        whose traffic does not fit one period of the link (scenario A: three POSITIONS blocks and
        42 heights read back, 75 ms of the 91 ms at 115200 baud, besides a 20-34 ms
        evaluation); ``"auto"``: free when the traffic of one tick takes at most half a period.
    link_path : optional path for the pty's symlink (default: a temporary folder).

    ``step`` runs one law period: the set for tick k goes out before the board's tick k (the
    board must not have evaluated it yet), then (free clock) simulated time runs past the
    board's tick and GET_LAW reads it, or (stepped) STEP_LAW evaluates it; the heights must come
    from exactly tick k and exactly that set, anything else raises :class:`PilError`.
    ``bytes`` counts the serial traffic: ``positions`` (POSITIONS and their acknowledgements:
    what the paper's architecture sends) and ``readback`` (GET_LAW or STEP_LAW and LAW_OUTPUT,
    which only the co-simulation needs).
    """

    mode = "pil"

    def __init__(self, config: LawConfig, mcu: str = "auto", send: str = "changed", clock: str = "auto",
                 link_path: str | Path | None = None, grace_ms: float = 5.0, refresh: float = 0.2):
        if send not in ("changed", "every"):
            raise ValueError(f"send must be 'changed' or 'every', got {send!r}")
        if clock not in ("free", "stepped", "auto"):
            raise ValueError(f"clock must be 'free', 'stepped' or 'auto', got {clock!r}")
        if clock == "auto":
            clock = "free" if tick_link_seconds(config.layout) <= 0.5 * config.params["period"] else "stepped"
        self.clock = clock
        self.config = config
        self.mcu = choose_mcu(config) if mcu == "auto" else mcu
        if self.mcu not in MCUS:
            raise LawError(f"mcu must be 'auto' or one of {sorted(MCUS)}, got {mcu!r}")
        self.send = send
        self.refresh = refresh
        self.grace_ms = grace_ms
        self._last_sent_t = -np.inf
        self._tmp = None
        if link_path is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="morphsurf-pil-")
            link_path = Path(self._tmp.name) / "board.pty"
        self.link_path = Path(link_path)
        self.board: SimBoard | None = None
        self.link: SerialLink | None = None
        self.bytes = {"positions": 0, "readback": 0, "sets": 0}
        self.k = 0
        self._last_sent = None
        self._next_us = 0
        self._t0 = 0.0
        self._set_t_ms = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self, t0: float = 0.0) -> "PilLaw":
        """Boot the simulated board, handshake and START_LAW; tick 0 follows one period later."""
        if self.board is None:
            self.board = SimBoard(law=self.config, mcu=self.mcu, link=self.link_path, grace_ms=self.grace_ms).start()
            self.link = SerialLink(self.board.port, timeout=2.0, seed=0).open()
            lay = self.config.layout
            pong = self.link.pong
            if pong.law_hash != lay.hash:
                raise PilError(f"board built for law layout 0x{pong.law_hash:08X}, expected 0x{lay.hash:08X}")
        ack = self.link.start_law(self.config.start_law(stepped=self.clock == "stepped"))
        self._next_us = ack.next_us
        self.k = 0
        self._t0 = t0
        self._last_sent, self._last_sent_t = None, -np.inf
        return self

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
            self.link = None
        if self.board is not None:
            self.board.close()
            self.board = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> "PilLaw":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ ticks
    def blocks(self, t: float, x, y, vx, vy, delivered, age_ms: int = 0) -> list[P.Positions]:
        """The POSITIONS blocks of this tick's set (see :func:`position_blocks`)."""
        return position_blocks(self.config.layout, t - self._t0, x, y, vx, vy, delivered, age_ms)

    def send_positions(self, blocks: list[P.Positions]) -> P.LawAck:
        """Send one set, block by block; returns the last acknowledgement."""
        ack = None
        for b in blocks:
            ack = self.link.positions(b)
            self.bytes["positions"] += len(P.encode(b, 0)) + encoded_size(P.LawAck.spec().size)
        self.bytes["sets"] += 1
        self._set_t_ms = blocks[0].t_ms
        self._next_us = ack.next_us
        return ack

    def read(self, step: bool = False) -> P.LawOutput:
        """GET_LAW: the heights of the board's last evaluation (``step``: STEP_LAW, evaluate
        a stepped law once first)."""
        out = self.link.step_law() if step else self.link.law_output()
        self.bytes["readback"] += encoded_size(0) + encoded_size(P.LawOutput.spec(self.config.layout.counts).size)
        self._next_us = out.next_us
        return out

    def step(self, t: float, x, y, vx, vy, delivered, send: bool = True) -> np.ndarray:
        """One law period: the board's heights of tick k from this tick's inputs (``send=False``
        withholds them: the board works from the last set it has, to test its stale rules)."""
        k = self.k
        key = tuple(np.broadcast_to(np.asarray(v, float), (self.config.layout.objects,)).tobytes()
                    for v in (x, y, vx, vy, np.asarray(delivered, float) >= 0.5))
        if send and (self.send == "every" or key != self._last_sent or t - self._last_sent_t >= self.refresh - 1e-9):
            ack = self.send_positions(self.blocks(t, x, y, vx, vy, delivered))
            if ack.ticks != k:
                raise PilError(f"tick {k}: the board had already evaluated {ack.ticks} ticks when the "
                               f"positions arrived (mode {ack.mode_name}): the set did not fit in one period")
            self._last_sent, self._last_sent_t = key, t
        if self.clock == "free":
            # past the board's tick k, which starts within 2 ms of its instant (the next pulse
            # interrupt wakes the loop; the harness does not pause inside an evaluation)
            self.board.run(self._next_us * 1e-6 + 2.5e-3)
            out = self.read()
        else:
            out = self.read(step=True)
        if out.tick != k:
            raise PilError(f"tick {k}: the board's last evaluation is {out.tick} (mode {out.mode_name}, "
                           f"law {P.LAW_MODES.get(self.status().law_mode)})")
        if send and out.mode == _LAW["modes"]["CONTROL"] and out.t_ms != self._set_t_ms:
            raise PilError(f"tick {k}: the board used the set of t_ms {out.t_ms}, sent {self._set_t_ms}")
        self.k += 1
        self.last_output = out
        return np.asarray(out.z, float)

    def status(self) -> P.Status:
        return self.link.status()

    # ------------------------------------------------------------------ report
    def board_block(self, comparison: "Comparison | None" = None) -> dict:
        """The ``board`` block of summary.json: the law, its timing on the target (cycles per
        evaluation timed by the harness on the marker pin, against the period's budget at
        16 MHz), RAM high water (stack painting, read back in STATUS), flash and static RAM
        (avr-size), the serial traffic, and the largest command difference from the model."""
        st = self.status()
        tm = self.board.law_timing()
        size = avr_size(self.board.artifacts)
        period = self.config.params["period"]
        budget = cycles_budget(period)
        sets = max(self.bytes["sets"], 1)
        block = {
            "law": self.config.law, "mcu": self.mcu, "board": MCUS[self.mcu]["name"], "clock": self.clock,
            "evaluations": tm.n, "max_cycles_per_tick": tm.max,
            "mean_cycles_per_tick": tm.total / tm.n if tm.n else None,
            "cycles_budget": budget, "max_share_of_budget": tm.max / budget,
            "firmware_max_cycles": st.law_max_cycles, "late_ticks": st.law_late,
            "ram_high_water_bytes": size["sram"] - st.ram_free, "sram_bytes": size["sram"],
            "static_ram_bytes": size["static_ram"], "flash_bytes": size["flash"], "flash_size_bytes": size["flash_size"],
            "positions_bytes_per_set": self.bytes["positions"] / sets, "sets_sent": self.bytes["sets"],
            "readback_bytes": self.bytes["readback"],
        }
        if comparison is not None:
            block.update(comparison.summary())
        return block


def make_law(mode: str, config: LawConfig, **kwargs):
    """The law runner of ``mode`` (one of :data:`MODES`)."""
    if mode == "model":
        return ModelLaw(config)
    if mode == "sil":
        return SilLaw(config, **kwargs)
    if mode == "pil":
        return PilLaw(config, **kwargs)
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


@dataclass
class Comparison:
    """Back-to-back differences of a board (SIL or PIL) against the model on the same ticks.

    ``add(z_model, z_board)`` per tick. The command difference is between the board's command
    (its heights quantised to 0.1 mm, what its actuators or the master get) and the model's
    heights; the raw difference between the heights before quantisation. Both in mm.
    """

    layout: LawLayout
    ticks: int = 0
    max_command_diff_mm: float = 0.0
    max_raw_diff_mm: float = 0.0
    worst_tick: int = -1
    over_step: list = field(default_factory=list)   # ticks whose command differs by more than 0.1 mm

    STEP_MM = 0.1

    def add(self, z_model, z_board) -> float:
        lay = self.layout
        zm = np.asarray(z_model, float) * lay.mm_per_unit
        cmd = lay.quantise(z_board) * 0.1
        d = float(np.max(np.abs(cmd - zm))) if zm.size else 0.0
        raw = float(np.max(np.abs(np.asarray(z_board, float) * lay.mm_per_unit - zm))) if zm.size else 0.0
        if d > self.max_command_diff_mm:
            self.max_command_diff_mm, self.worst_tick = d, self.ticks
        self.max_raw_diff_mm = max(self.max_raw_diff_mm, raw)
        if d > self.STEP_MM + 1e-9:
            self.over_step.append(self.ticks)
        self.ticks += 1
        return d

    def summary(self) -> dict:
        return {"ticks_compared": self.ticks, "max_command_diff_mm": self.max_command_diff_mm,
                "max_raw_diff_mm": self.max_raw_diff_mm, "resolution_mm": self.STEP_MM,
                "ticks_over_one_step": len(self.over_step)}
