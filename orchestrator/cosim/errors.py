"""The engine's error types, and the family's root re-exported: every morphsurf error derives from
:class:`MorphsurfError` (fmus/common/errors.py), which the CLI maps by type to one line and an
exit code (docs/errors.md).
"""
from __future__ import annotations

import difflib
import importlib
from typing import Iterable

from fmus.common.errors import MorphsurfError

__all__ = ["MorphsurfError", "UnknownVariableError", "StepError", "ConfigError", "MissingExtra", "require"]


class UnknownVariableError(MorphsurfError, KeyError):
    """A variable name that the component does not have.

    Parameters
    ----------
    component : str
        Name of the component that was asked.
    name : str
        The unknown variable name.
    candidates : iterable of str, optional
        Known names, used to suggest close matches.
    """

    def __init__(self, component: str, name: str, candidates: Iterable[str] = ()):
        self.component = component
        self.name = name
        close = difflib.get_close_matches(name, list(candidates), n=3, cutoff=0.6)
        msg = f"component {component!r} has no variable {name!r}"
        if close:
            msg += "; did you mean " + ", ".join(repr(c) for c in close) + "?"
        self.message = msg
        super().__init__(msg)

    def __str__(self) -> str:  # KeyError would repr() the message
        return self.message


class StepError(MorphsurfError, RuntimeError):
    """A component failed to take a step.

    Parameters
    ----------
    component : str
        Name of the failing component.
    t : float
        Start time of the failed step.
    message : str
        What went wrong (for an FMU: the status and its log messages).
    """

    def __init__(self, component: str, t: float, message: str):
        self.component = component
        self.t = t
        self.message = message
        super().__init__(f"component {component!r} failed to step at t = {t!r}: {message}")


class ConfigError(MorphsurfError, ValueError):
    """An inconsistent co-simulation set-up (connections, decimation, order, step sizes)."""


class MissingExtra(MorphsurfError, ImportError):
    """A feature whose packages come with an extra of pyproject.toml that is not installed."""


def require(extra: str, feature: str, *modules: str) -> None:
    """Import ``modules`` (the packages ``feature`` needs); if one cannot be imported, raise
    :class:`MissingExtra` naming the feature and the extra that brings it, in one line:
    "--cluster needs the 'cluster' extra (no module 'distributed'): pip install 'morphsurf[cluster]'"."""
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError as e:
            raise MissingExtra(f"{feature} needs the {extra!r} extra (no module {name!r}): "
                               f"pip install 'morphsurf[{extra}]'") from e
