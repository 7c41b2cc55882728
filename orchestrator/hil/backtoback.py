"""Back-to-back runs: a scenario run in-process with the model law driving the plant, its
controller's inputs recorded tick by tick, then replayed through SIL and PIL and compared; and
the same co-simulation with the board's law (SIL or PIL) as the controller, in the loop.

``record(scenario, law, seed)`` runs the scenario's co-simulation (the orchestrator's in-process
components: plant, actuators, camera, and the controller FMU's block) and keeps, at every
control tick, what the controller read (time, the objects' measured positions, velocities and
delivery flags) and what it commanded. ``replay(runner, recording)`` feeds those inputs to any
runner of ``hardware.boardlaw`` (model, SIL, PIL) and returns its heights per tick.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fmus.controller.block import ControllerBlock
from hardware.boardlaw import Comparison, ModelLaw, PilLaw, SilLaw, choose_mcu
from hardware.build import missing_tools
from hardware.lawspec import LawConfig, LawError
from orchestrator.cosim.errors import ConfigError
from orchestrator.cosim.inprocess import BlockComponent
from orchestrator.cosim.master import CosimConfig, Cosimulation
from orchestrator.cosim.observers import MemoryRecorder
from orchestrator.scenarios import schema as S
from orchestrator.scenarios import system

__all__ = ["Recording", "record", "replay", "compare", "random_inputs", "BoardController",
           "BoardControllerComponent", "BOARD_MODES", "board_law_config", "check_board_control",
           "BoardControlArgs", "make_board_controller"]


@dataclass
class Recording:
    """One closed-loop run's controller inputs and the model's commands, per control tick.

    Arrays: ``t`` (T,), ``x, y, vx, vy, delivered`` (T, K), ``z`` (T, N) in the law's node
    order; ``metrics`` is the run's metrics (orchestrator.scenarios.metrics) as a dict."""
    scenario: str
    law: str
    seed: int
    config: LawConfig
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    delivered: np.ndarray
    z: np.ndarray
    metrics: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t)

    def inputs(self, k: int):
        return self.t[k], self.x[k], self.y[k], self.vx[k], self.vy[k], self.delivered[k]

    def until(self, t_end: float) -> "Recording":
        """The ticks up to ``t_end`` (s)."""
        n = int(np.searchsorted(self.t, t_end + 1e-9, side="right"))
        return Recording(self.scenario, self.law, self.seed, self.config, self.t[:n], self.x[:n], self.y[:n],
                         self.vx[:n], self.vy[:n], self.delivered[:n], self.z[:n], self.metrics)

    def whole(self, after: float = 1.0) -> "Recording":
        """The run up to its end of interest, plus ``after`` s: the tick every object is
        delivered, else the convergence metric's rest time; the whole recording if neither."""
        done = np.flatnonzero(np.all(self.delivered >= 0.5, axis=1))
        if done.size:
            return self.until(float(self.t[done[0]]) + after)
        rest = self.metrics.get("rest_time_s")
        if self.metrics.get("converged") and rest is not None:
            return self.until(float(rest) + after)
        return self

    def changes(self) -> int:
        """Ticks whose inputs differ from the previous tick's (sets a 'changed' PIL sends)."""
        a = np.concatenate([self.x, self.y, self.vx, self.vy, self.delivered], axis=1)
        return int(1 + np.count_nonzero(np.any(a[1:] != a[:-1], axis=1))) if len(a) else 0


def record(scenario, law: str | None = None, seed: int | None = None, stop_time: float | None = None,
           overrides=(), board=None) -> Recording:
    """Run ``scenario`` (a name, path or loaded Scenario) in-process with the model law and
    record its controller's inputs and commands at every control tick.

    ``law`` and ``stop_time`` override the scenario's (``controller.law``, ``run.stop_time``);
    ``overrides`` are more ``field=value`` assignments, as on the command line. With ``board``
    (a callable taking the run's LawConfig and returning a runner of ``hardware.boardlaw``:
    ``SilLaw``, ``PilLaw``), that runner is the controller instead, in the loop: at each
    control tick it gets the controller's inputs and its heights (float32, as LAW_OUTPUT
    carries them) go to the actuator model, which applies its own resolution (the prototype's
    firmware model rounds to 0.1 mm, as the board does when it drives its actuators); ``z``
    then holds its heights."""
    sc = scenario if isinstance(scenario, S.Scenario) else S.load(scenario)
    sets = list(overrides)
    if law is not None:
        sets.append(f"controller.law='{law}'")
    if stop_time is not None:
        sets.append(f"run.stop_time={float(stop_time)!r}")
    if sets:
        sc = S.apply_overrides(sc, sets)
    seed = sc["run.seed"] if seed is None else seed

    x0, y0 = S.initial_positions(sc, seed)
    tm = S.timing(sc)
    comps, conns, order = system.assemble(sc, "inprocess")
    st = system.structure_of(sc)
    params = system.parameters_of(sc, x0, y0)
    config = LawConfig.from_controller(st, params["controller"])
    block = Recorder(st) if board is None else BoardController(st, board, model=False)
    comps["controller"] = BlockComponent(block, "controller")
    for name, p in params.items():
        comps[name].set_parameters(p)
    dec = {"controller": tm.dec_controller, "actuators": tm.dec_plant, "plant": tm.dec_plant}
    if "camera" in comps:
        dec["camera"] = tm.dec_camera
    cfg = CosimConfig(base_step=tm.base_step, stop_time=tm.stop_time, decimation=dec, order=order,
                      method=sc["run.method"])
    K = len(x0)
    names = [f"plant.obj[{k}].{f}" for f in ("x", "y", "vx", "vy", "delivered") for k in range(1, K + 1)]
    names += ["plant.max_nonplanarity", "actuators.travel", "actuators.max_error"]
    rec = MemoryRecorder(names, every=tm.dec_controller)
    cosim = Cosimulation(list(comps.values()), conns, cfg, [rec])
    try:
        cosim.setup()
        status = cosim.run()
    finally:
        if board is not None:
            block.close()
    metrics = system.measure(sc, seed, x0, y0, rec, source="plant", nonplanarity="plant.max_nonplanarity",
                             decimation=dec, z_time=np.array([]), z=np.zeros((0, 0)), wall=0.0,
                             mode="inprocess", status=status).metrics.as_dict()
    cols = list(zip(*block.log))
    t, x, y, vx, vy, dl, z = (np.array(c, float) for c in cols)
    return Recording(sc["name"], sc["controller.law"], seed, config, t, x, y, vx, vy, dl, z, metrics)


class Recorder(ControllerBlock):
    """The controller FMU's block, keeping what each sample read and commanded."""

    def initialize(self, buf, t0):
        super().initialize(buf, t0)
        self.log = []

    def step(self, buf, t, h):
        n = buf[self._is]
        super().step(buf, t, h)
        if buf[self._is] != n:
            i = self._in
            self.log.append((t, *(buf[i[k]].copy() for k in ("x", "y", "vx", "vy", "delivered")),
                             buf[self._cmd].copy()))


class BoardController(Recorder):
    """The controller FMU's variables, parameters and sampling, the board's law behind them.

    ``make_runner(config)`` gives the runner (``SilLaw``, ``PilLaw``) for the run's LawConfig,
    which is built at initialisation from the parameter values the block holds then (the
    scenario's, set like the FMU's). At each control tick the runner gets the controller's
    inputs and its heights (float32, as LAW_OUTPUT carries them) are the outputs ``z_cmd``;
    with ``model``, the model law (``ModelLaw``, the controller FMU's own block) runs alongside
    on the same inputs and ``comparison`` holds the differences (``hardware.boardlaw.Comparison``).
    A law the board does not run, or a layout no board fits, is a ConfigError naming it.
    """

    def __init__(self, structure, make_runner, model: bool = True):
        super().__init__(structure)
        self.structure = dict(structure)
        self.make_runner = make_runner
        self.with_model = model
        self.runner = self.model = self.comparison = self.config = None

    def initialize(self, buf, t0):
        super().initialize(buf, t0)
        params = {v.name: float(buf[self.index(v.name)]) for v in self.vars if v.causality == "parameter"}
        self.close()
        try:
            self.config = LawConfig.from_controller(self.structure, params)
        except LawError as e:
            raise ConfigError(f"the board's law: {e}") from None
        self.runner = self.make_runner(self.config)
        self.runner.start(t0)
        if self.with_model:
            self.model = ModelLaw(self.config)
            self.model.start(t0)
            self.comparison = Comparison(self.config.layout)

    def step(self, buf, t, h):
        if not self.sampler.due(t):
            return
        i = self._in
        args = [buf[i[k]].copy() for k in ("x", "y", "vx", "vy", "delivered")]
        cmd = np.asarray(self.runner.step(t, *args), float)
        if self.model is not None:
            self.comparison.add(self.model.step(t, *args), cmd)
        buf[self._cmd] = cmd
        d1, d2 = _differences(self.grid0, cmd)
        buf[self._d1] = d1
        buf[self._d2] = d2
        buf[self._is] += 1
        self.log.append((t, *args, cmd))

    def board_block(self) -> dict:
        """summary.json's ``board`` block: PIL's (timing, RAM, flash, bytes on the target) or
        SIL's (the law and its arithmetic), with the comparison against the model."""
        r = self.runner
        if hasattr(r, "board_block"):
            return r.board_block(self.comparison)
        block = {"law": self.config.law, "mode": "sil", "arithmetic": "float32" if r.real == "float" else "float64"}
        if self.comparison is not None:
            block.update(self.comparison.summary())
        return block

    def close(self) -> None:
        if self.runner is not None and hasattr(self.runner, "close"):
            self.runner.close()
        self.runner = None


class BoardControllerComponent(BlockComponent):
    """A :class:`BoardController` as a component: at the end of the run (terminate) it keeps
    the ``board`` block, read from the board before it is shut down (``summary_blocks``)."""

    def __init__(self, block: BoardController, name: str = "controller"):
        super().__init__(block, name)
        self.blocks: dict = {}

    def terminate(self) -> None:
        b = self.block
        try:
            if b.runner is not None and not self.blocks:
                self.blocks = {"board": b.board_block()}
        finally:
            b.close()

    def summary_blocks(self) -> dict:
        return dict(self.blocks)


#: the ``--board-control`` modes: processor in the loop (the firmware in simavr) and software
#: in the loop (the same C law on the host, in float32 as on the board)
BOARD_MODES = ("pil", "sil")


def board_law_config(rs: system.ResolvedScenario) -> LawConfig:
    """The LawConfig of a resolved scenario's controller (its structure and parameters, as the
    FMU gets them); a ConfigError naming what the board cannot run (a law, a layout)."""
    try:
        return LawConfig.from_controller(rs.structure, rs.params["controller"])
    except LawError as e:
        raise ConfigError(f"--board-control: {e}") from None


def check_board_control(rs: system.ResolvedScenario, mode: str) -> LawConfig:
    """Everything ``--board-control MODE`` needs, checked before anything runs: a law the board
    runs, the tools (hardware/install_debian_deps.sh), and for PIL an AVR the firmware fits.
    One-line ConfigErrors naming what is wrong."""
    if mode not in BOARD_MODES:
        raise ConfigError(f"--board-control must be one of {', '.join(BOARD_MODES)}, got {mode!r}")
    config = board_law_config(rs)
    missing = missing_tools(firmware=mode == "pil")
    if missing:
        raise ConfigError(f"--board-control {mode} needs {', '.join(missing)}, not found on this machine "
                          "(hardware/install_debian_deps.sh installs them)")
    if mode == "pil":
        try:
            choose_mcu(config)
        except LawError as e:
            raise ConfigError(f"--board-control pil: {e}") from None
    return config


@dataclass(frozen=True)
class BoardControlArgs:
    """The board's law as a co-simulation's controller (``morphsurf run --board-control``):
    the FMUs' ``structure`` (system.structure_of), ``mode`` (one of BOARD_MODES) and, for PIL,
    the pty path of the simulated board's link (default: one of its own)."""
    structure: dict
    mode: str
    link_path: str | None = None
    name: str = "controller"


def make_board_controller(a: BoardControlArgs) -> BoardControllerComponent:
    """The controller component running the board's law (PIL: the firmware in simavr over its
    serial bytes; SIL: the same C law on the host in float32), the model law alongside."""
    if a.mode == "pil":
        def make(config):
            return PilLaw(config, link_path=a.link_path)
    elif a.mode == "sil":
        def make(config):
            return SilLaw(config, "float")
    else:
        raise ConfigError(f"board_control must be one of {', '.join(BOARD_MODES)}, got {a.mode!r}")
    return BoardControllerComponent(BoardController(a.structure, make), a.name)


def _differences(grid, cmd):
    """dZ1 per column and dZ2 per row of node heights ``cmd`` (Grid.nodes order), from a pair of
    present nodes of each line (the board's commands are separable to its rounding)."""
    Z = np.full((grid.n + 1, grid.m + 1), np.nan)
    ia, ja = grid.node_index
    Z[ia, ja] = cmd
    d1 = np.zeros(grid.n)
    d2 = np.zeros(grid.m)
    for i in range(grid.n):
        j = next(j for j in range(grid.m + 1) if np.isfinite(Z[i, j]) and np.isfinite(Z[i + 1, j]))
        d1[i] = Z[i, j] - Z[i + 1, j]
    for j in range(grid.m):
        i = next(i for i in range(grid.n + 1) if np.isfinite(Z[i, j]) and np.isfinite(Z[i, j + 1]))
        d2[j] = Z[i, j] - Z[i, j + 1]
    return d1, d2


def replay(runner, rec: Recording, ticks: int | None = None, start: bool = True) -> np.ndarray:
    """The heights ``runner`` (ModelLaw, SilLaw, PilLaw) gives on the recorded inputs, (T, N)."""
    T = len(rec) if ticks is None else min(ticks, len(rec))
    if start:
        runner.start(float(rec.t[0]) if T else 0.0)
    out = np.empty((T, rec.z.shape[1]))
    for k in range(T):
        out[k] = runner.step(*rec.inputs(k))
    return out


def compare(rec: Recording, z_board: np.ndarray) -> Comparison:
    """The board's heights against the model's commands of the recording, tick by tick."""
    c = Comparison(rec.config.layout)
    for k in range(len(z_board)):
        c.add(rec.z[k], z_board[k])
    return c


def random_inputs(cfg: LawConfig, rng: np.random.Generator, ticks: int):
    """Per tick: t, x, y, vx, vy, delivered over the whole grid, with objects at rest, on cell
    lines, at the walls, and delivered ones mixed in."""
    g = cfg.grid()
    K = cfg.layout.objects
    period = cfg.params["period"]
    for k in range(ticks):
        x = rng.uniform(0, g.n * g.W, K)
        y = rng.uniform(0, g.m * g.L, K)
        vx = rng.normal(0, 0.3 * g.W, K)
        vy = rng.normal(0, 0.3 * g.L, K)
        r = rng.random(K)
        vx[r < 0.15] = 0.0                                        # at rest
        x[(r > 0.15) & (r < 0.25)] = np.round(x[(r > 0.15) & (r < 0.25)] / g.W) * g.W   # on a column line
        y[r > 0.9] = g.m * g.L                                    # at the north wall
        delivered = rng.random(K) < 0.1
        yield k * period, x, y, vx, vy, delivered
