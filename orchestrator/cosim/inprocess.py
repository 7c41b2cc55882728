"""In-process components: the FMUs' blocks run directly, and a sampled camera model.

A :class:`BlockComponent` runs the very same Block code that the FMU wraps, over the same
value buffer layout, so a co-simulation and an in-process run with the same steps agree to
the last bit.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from fmus.common.block import Block, BlockError
from fmus.surface_plant.core import SimulationError
from orchestrator.cosim.component import ArrayComponent, Component
from orchestrator.cosim.errors import ConfigError, StepError, UnknownVariableError

__all__ = ["BlockComponent", "Camera"]


class BlockComponent(Component):
    """A :class:`fmus.common.block.Block` as a co-simulation component (no FMI in between)."""

    def __init__(self, block: Block, name: str):
        self.block = block
        self.name = name
        self.buf = block.start_values()
        self._index = {v.name: k for k, v in enumerate(block.vars)}
        self._caus = {v.name: v.causality for v in block.vars}
        self._outs = np.array([k for k, v in enumerate(block.vars) if v.causality == "output"], dtype=np.intp)

    def input_names(self) -> list[str]:
        return self.block.names("input")

    def output_names(self) -> list[str]:
        return self.block.names("output")

    def set_parameters(self, values: dict[str, float]) -> None:
        for k, v in values.items():
            if k not in self._index or self._caus[k] == "output":
                raise UnknownVariableError(self.name, k, [n for n, c in self._caus.items() if c != "output"])
            self.buf[self._index[k]] = float(v)

    def setup(self, start_time: float, stop_time: float | None) -> None:
        try:
            self.block.initialize(self.buf, start_time)
        except BlockError as e:
            raise ConfigError(f"{self.name}: {e}") from None
        bad = self._not_finite()
        if bad:
            raise ConfigError(f"{self.name}: {bad} at initialisation")

    def _not_finite(self) -> str | None:
        """'output NAME = nan is not finite' for the first non-finite output (as the FMUs say
        it, fmus/common/runtime.py), else None: a NaN is named where it arises, not where it
        is read."""
        out = self.buf[self._outs]
        if math.isfinite(float(np.add.reduce(out))):  # one reduction while all is well
            return None
        bad = np.flatnonzero(~np.isfinite(out))
        if not bad.size:
            return None
        k = int(self._outs[bad[0]])
        return f"output {self.block.vars[k].name} = {float(self.buf[k])!r} is not finite"

    def _resolve(self, names: Sequence[str], allowed: tuple[str, ...]) -> np.ndarray:
        out = []
        for n in names:
            if n not in self._index or self._caus[n] not in allowed:
                raise UnknownVariableError(self.name, n, [m for m, c in self._caus.items() if c in allowed])
            out.append(self._index[n])
        return np.array(out, dtype=np.intp)

    def resolve_inputs(self, names: Sequence[str]) -> np.ndarray:
        return self._resolve(names, ("input",))

    def resolve_outputs(self, names: Sequence[str]) -> np.ndarray:
        return self._resolve(names, ("output", "parameter"))

    def set_inputs(self, handle: np.ndarray, values: np.ndarray) -> None:
        self.buf[handle] = values

    def get_outputs(self, handle: np.ndarray) -> np.ndarray:
        return self.buf[handle]

    def do_step(self, t: float, h: float) -> None:
        try:
            self.block.check_inputs(self.buf)
            self.block.step(self.buf, t, h)
        except (BlockError, SimulationError) as e:  # the plant's step budget too, as in its FMU
            raise StepError(self.name, t, str(e)) from None
        bad = self._not_finite()
        if bad:
            raise StepError(self.name, t, bad)

    def terminate(self) -> None:
        pass


class Camera(ArrayComponent):
    """Measurement model: samples object positions (and velocities, delivery flags) when it
    steps, optionally with Gaussian position noise, and holds them until its next step.

    Its decimation in the master sets the frame rate; the sample taken at tick k is the plant
    state at t_k."""

    def __init__(self, name: str, objects: int, noise: float = 0.0, seed: int = 0):
        fields = ("x", "y", "vx", "vy", "delivered")
        self.inputs = [f"obj[{k}].{f}" for f in fields for k in range(1, objects + 1)]
        self.outputs = list(self.inputs)
        super().__init__(name)
        if noise < 0:
            raise ConfigError(f"camera noise must be >= 0, got {noise}")
        self.noise = float(noise)
        self.K = objects
        self.rng = np.random.default_rng(seed)

    def initialize(self, start_time, stop_time):
        self.y[:] = self.u

    def step(self, t: float, h: float) -> None:
        self.y[:] = self.u
        if self.noise > 0:
            self.y[: 2 * self.K] += self.rng.normal(0.0, self.noise, 2 * self.K)
