"""Component protocol of the co-simulation master and an in-process base class (errors: cosim.errors).

The master only talks to :class:`Component`; an FMU, an in-process numpy core and a hardware
adapter are interchangeable behind it. Handles are resolved once, at set-up, never per step.
"""
from __future__ import annotations

import abc
from typing import Any, Sequence

import numpy as np

from orchestrator.cosim.errors import ConfigError, StepError, UnknownVariableError

__all__ = [
    "Handle",
    "Component",
    "ArrayComponent",
]

Handle = Any
"""Opaque token returned by ``resolve_inputs``/``resolve_outputs``; only its component reads it."""


class Component(abc.ABC):
    """A co-simulation participant.

    Call order: ``set_parameters`` (optional, any number of times), ``resolve_inputs`` /
    ``resolve_outputs`` (allowed before or after ``setup``), ``setup``, then any number of
    ``set_inputs`` / ``do_step`` / ``get_outputs``, and finally ``terminate``.

    Attributes
    ----------
    name : str
        Unique name of the component in a co-simulation (no dot in it).
    """

    name: str

    @abc.abstractmethod
    def input_names(self) -> list[str]:
        """Names of the inputs, in structured FMI naming (``"z[3,2]"``, ``"obj[4].x"``)."""

    @abc.abstractmethod
    def output_names(self) -> list[str]:
        """Names of the outputs, in structured FMI naming."""

    @abc.abstractmethod
    def setup(self, start_time: float, stop_time: float | None) -> None:
        """Instantiate and initialise; parameters set before are already applied."""

    @abc.abstractmethod
    def set_parameters(self, values: dict[str, float]) -> None:
        """Set parameters or start values before ``setup``.

        Raises
        ------
        UnknownVariableError
            For a name the component does not have.
        """

    @abc.abstractmethod
    def resolve_inputs(self, names: Sequence[str]) -> Handle:
        """Return a handle for writing the inputs ``names`` in one call.

        Raises
        ------
        UnknownVariableError
            Naming the component and the first unknown variable.
        """

    @abc.abstractmethod
    def resolve_outputs(self, names: Sequence[str]) -> Handle:
        """Return a handle for reading the outputs ``names`` in one call.

        Raises
        ------
        UnknownVariableError
            Naming the component and the first unknown variable.
        """

    @abc.abstractmethod
    def set_inputs(self, handle: Handle, values: np.ndarray) -> None:
        """Write ``values`` (float64, one per name of ``handle``) to the inputs."""

    @abc.abstractmethod
    def get_outputs(self, handle: Handle) -> np.ndarray:
        """Read the outputs of ``handle``.

        The array may be a buffer owned by the handle: it stays valid until the next
        ``get_outputs`` with the same handle and must not alias state that ``do_step``
        changes. Copy it to keep it.
        """

    @abc.abstractmethod
    def do_step(self, t: float, h: float) -> None:
        """Advance from ``t`` to ``t + h``.

        Raises
        ------
        StepError
            If the step failed; the run stops.
        """

    @abc.abstractmethod
    def terminate(self) -> None:
        """Release all resources; idempotent."""


class ArrayComponent(Component):
    """Base class for in-process components over numpy arrays.

    A subclass declares the class attributes ``inputs`` and ``outputs`` (lists of names) and,
    optionally, ``parameters`` (name -> default), and implements :meth:`step`, which reads
    ``self.u`` and writes ``self.y``. Handles are integer index arrays.

    Parameters
    ----------
    name : str
        Component name.

    Attributes
    ----------
    u : numpy.ndarray
        Input values, ``len(inputs)``; starts at zero unless set by ``set_parameters`` or
        by the subclass.
    y : numpy.ndarray
        Output values, ``len(outputs)``; :meth:`initialize` should set the initial outputs.
    params : dict[str, float]
        Current parameter values (defaults updated by ``set_parameters``).
    """

    inputs: list[str] = []
    outputs: list[str] = []
    parameters: dict[str, float] = {}

    def __init__(self, name: str):
        self.name = name
        self.u = np.zeros(len(self.inputs))
        self.y = np.zeros(len(self.outputs))
        self.params = dict(self.parameters)
        self._in_index = {n: i for i, n in enumerate(self.inputs)}
        self._out_index = {n: i for i, n in enumerate(self.outputs)}
        if len(self._in_index) != len(self.inputs) or len(self._out_index) != len(self.outputs):
            raise ConfigError(f"component {name!r} declares a variable name twice")

    # -- hooks for subclasses ------------------------------------------------------------
    def initialize(self, start_time: float, stop_time: float | None) -> None:
        """Hook called by :meth:`setup`: allocate state and set the initial ``self.y``."""

    @abc.abstractmethod
    def step(self, t: float, h: float) -> None:
        """Advance from ``t`` to ``t + h``: read ``self.u``, write ``self.y``."""

    # -- Component protocol ------------------------------------------------------------
    def input_names(self) -> list[str]:
        return list(self.inputs)

    def output_names(self) -> list[str]:
        return list(self.outputs)

    def set_parameters(self, values: dict[str, float]) -> None:
        for key, value in values.items():
            if key in self.params:
                self.params[key] = value
            elif key in self._in_index:
                self.u[self._in_index[key]] = value
            else:
                raise UnknownVariableError(self.name, key, [*self.params, *self.inputs])

    def setup(self, start_time: float, stop_time: float | None) -> None:
        self.initialize(start_time, stop_time)

    def _resolve(self, names: Sequence[str], index: dict[str, int]) -> np.ndarray:
        try:
            return np.array([index[n] for n in names], dtype=np.intp)
        except KeyError as e:
            raise UnknownVariableError(self.name, e.args[0], index) from None

    def resolve_inputs(self, names: Sequence[str]) -> np.ndarray:
        return self._resolve(names, self._in_index)

    def resolve_outputs(self, names: Sequence[str]) -> np.ndarray:
        return self._resolve(names, self._out_index)

    def set_inputs(self, handle: np.ndarray, values: np.ndarray) -> None:
        self.u[handle] = values

    def get_outputs(self, handle: np.ndarray) -> np.ndarray:
        return self.y[handle]  # fancy indexing copies: safe against the next step

    def do_step(self, t: float, h: float) -> None:
        try:
            self.step(t, h)
        except StepError:
            raise
        except Exception as e:  # KeyboardInterrupt is not an Exception: it passes through
            raise StepError(self.name, t, f"{type(e).__name__}: {e}") from e

    def terminate(self) -> None:
        pass
