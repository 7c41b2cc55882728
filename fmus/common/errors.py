"""The root of every morphsurf error, and the one BuildError.

Every exception class the project defines (in fmus/, orchestrator/ and hardware/) derives from
:class:`MorphsurfError`, defined here in the bottom layer so that the FMU blocks, the hardware
package and the orchestrator share one family; the CLI maps the family by type to its rc and its
one-line message. docs/errors.md is the family tree and the CLI's table
(tests/test_error_family.py fails when a class leaves the family or the page).
"""
from __future__ import annotations

__all__ = ["MorphsurfError", "BuildError"]


class MorphsurfError(Exception):
    """Base class of all morphsurf errors."""


class BuildError(MorphsurfError):
    """Something could not be built: an FMU's structure or parameter (fmus/build.py), or the
    firmware, harness or law library (hardware/build.py: make failed, or the firmware does not
    fit, :class:`hardware.build.DoesNotFit`); the message names what."""
