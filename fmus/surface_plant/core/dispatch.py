"""The one place that picks per-object (Python float) or array (numpy) code for a pass.

A numpy operation costs 1-2 µs whatever its size, the same operation on Python floats some
50 ns: for the few objects an event or a pass concerns, float code is several times faster.
Every pass that has both forms asks :func:`per_object` which to run; the thresholds are in
:data:`FEW`. The float forms use the laws the array forms use where one expression serves
both, and otherwise the same operations in the same order: they give the array forms'
results to the bit (tests/test_plant_fast.py), except the one-object Runge-Kutta pass
(sliding._rough1, friction._accel1), a law of its own that the physics digests hold
(tests/test_physics_reference.py), as they hold every choice made here.
"""
from __future__ import annotations

__all__ = ["SPEC_ONLY", "FEW", "per_object"]

#: True: step with the vectorised event loop alone (no step cache, no closed-form shortcuts,
#: no one-object crossing roots or 3-D pass set-up), the code the shortcuts are held to bit for
#: bit (tests/test_plant_fast.py sets it)
SPEC_ONLY = False

#: law -> up to how many objects its pass runs one by one on Python floats
FEW = {
    "root": 8,     # the time an object reaches a cell line (closed._root: _root1 or _root_v)
    "rk4": 4,      # Runge-Kutta substeps on rough cells (sliding._rough: _rough1;
                   # friction._rk4_any: _rk4_1 or _rk4)
    "slide3d": 4,  # the 3-D sliding pass's set-up (sliding._slide: _slide_few)
    "paper": 32,   # the paper model's pass on a held surface (paper._paper_pass:
                   # _paper_scalar; stepping._run leaves out the level pass then)
}
#: the choices SPEC_ONLY turns off (the others are part of the reference itself)
_SHORTCUTS = frozenset({"root", "slide3d"})


def per_object(law: str, n: int) -> bool:
    """True when ``law``'s pass over ``n`` objects runs one by one on Python floats."""
    return n <= FEW[law] and not (SPEC_ONLY and law in _SHORTCUTS)
