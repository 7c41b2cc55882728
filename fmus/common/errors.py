"""The root of every morphsurf error.

Every exception class the project defines (in fmus/, orchestrator/ and hardware/) derives from
:class:`MorphsurfError`, defined here in the bottom layer so that the FMU blocks, the hardware
package and the orchestrator share one family; the CLI maps the family by type to its rc and its
one-line message (docs/errors.md).
"""
from __future__ import annotations

__all__ = ["MorphsurfError"]


class MorphsurfError(Exception):
    """Base class of all morphsurf errors."""
