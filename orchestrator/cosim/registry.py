"""A small registry of component kinds: a new kind of component is a new module that registers
a factory here, not a new branch in an assembler.

A factory takes a context dict (scenario, structure, devices, options) and returns a Component.
"""
from __future__ import annotations

from typing import Callable

from orchestrator.cosim.component import Component
from orchestrator.cosim.errors import ConfigError

__all__ = ["register", "create", "kinds"]

_FACTORIES: dict[str, Callable[[dict], Component]] = {}


def register(kind: str):
    """Decorator: ``@register("plant_inprocess") def make(ctx): ...``."""
    def deco(factory):
        if kind in _FACTORIES and _FACTORIES[kind] is not factory:
            raise ConfigError(f"component kind {kind!r} is registered twice")
        _FACTORIES[kind] = factory
        return factory
    return deco


def create(kind: str, ctx: dict) -> Component:
    """A new component of ``kind``; ConfigError naming the kind when it is unknown."""
    try:
        factory = _FACTORIES[kind]
    except KeyError:
        raise ConfigError(f"no component kind {kind!r}; known: {', '.join(sorted(_FACTORIES))}") from None
    return factory(ctx)


def kinds() -> list[str]:
    return sorted(_FACTORIES)
