"""Object dynamics on the morphing surface (paper §3.2; docs/physics.md): pure numpy core.

Point masses (optionally disks of a radius) on the bilinear patch of each cell, in 3-D:
gravity with the surface's curvature and vertical motion in the normal force, viscous and
Coulomb friction along the 3-D sliding velocity, walls and creases handled in 3-D with a
stated restitution, flight over ridges, exits. ``PlantParams(model="paper")`` gives the
paper's horizontal model. One event loop calls a small function per effect.

The laws, by module (each imports only the ones above it):

- :mod:`.model`: parameters, structure, state, the step budget and the errors of a step;
- :mod:`.dispatch`: the one place that picks per-object float code or array code for a pass
  (:func:`.dispatch.per_object`, thresholds in ``FEW``) and the reference switch
  ``SPEC_ONLY``;
- :mod:`.closed`: closed forms on one cell (constant acceleration, viscous decay), turn
  times, the time a cell line is reached, the Hermite root of a Runge-Kutta step;
- :mod:`.surface`: heights over a step, the patch under an object (height, gradient, rate),
  ``surface_height``, ``heights``, ``accelerations``, ``energy``;
- :mod:`.walls`: exits, reaching a cell's bound, the impact on a wall;
- :mod:`.flight`: lift-off, ballistic flight, landing, the impulse of a change of the
  surface's vertical velocity;
- :mod:`.friction`: the sliding acceleration (normal force with curvature and surface
  motion), Coulomb friction (3-D and the paper's), Runge-Kutta steps, resting contacts;
- :mod:`.crossings`: the exact crossing pass on flat cells, creases, what happens on a line;
- :mod:`.paper`: the paper model's pass on a held surface (per-cell table);
- :mod:`.sliding`: which sliding objects take the closed form, which Runge-Kutta;
- :mod:`.collisions`: disk collisions (broad phase, impulses in the surface metric);
- :mod:`.stepping`: :func:`step`, its cache, the shortcuts of a held surface, the event loop.

Where the code for few objects differs: a numpy operation costs 1-2 µs whatever its size, the
same on Python floats ~50 ns, so a pass over a few objects runs them one by one on floats.
That choice is made in one place, :func:`.dispatch.per_object`, which every such pass asks.
The laws are written once for floats and arrays where one expression serves both (``_EG``,
``_closed_form``, ``_normal_force``, ``_coulomb_3d``, ``_rk4_increments``); the
passes whose control flow differs keep a float form beside the array form (docs/physics.md,
"The code", lists them and the tests that hold them to each other or to the digests).
"""
from __future__ import annotations

from . import dispatch
from .closed import _advance, _root, _root_v
from .collisions import _COLLIDE_CHUNK
from .model import (
                    CREASES,
                    DEFAULT_BUDGET,
                    MODELS,
                    Exit,
                    PlantModel,
                    PlantParams,
                    PlantState,
                    SimulationError,
                    StepBudget,
                    StepBudgetError,
                    initial_state,
)
from .stepping import StepCache, step
from .surface import accelerations, energy, heights, surface_height
from .walls import _open

__all__ = ["SimulationError", "StepBudgetError", "StepBudget", "DEFAULT_BUDGET", "PlantParams", "Exit",
           "PlantModel", "PlantState", "StepCache", "initial_state", "step", "heights",
           "accelerations", "surface_height", "energy", "MODELS", "CREASES", "dispatch"]
# used by the blocks and the tests: the collision chunk, exits, the closed form and its roots
_PRIVATE = (_COLLIDE_CHUNK, _open, _advance, _root, _root_v)
