"""Linear actuators at the grid nodes (eq. 4, DESIGN.md §4): pure numpy core.

Per node: first-order lag tau·zd + z = z_cmd with the rate limited to the slew speed, the
command clamped to the stroke [0, l], and injected faults (stuck at a height, dead =
retracted). The update is the exact solution over any step h, so the result does not depend
on how a time span is cut into communication steps.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ActuatorParams", "FAULT_NONE", "FAULT_STUCK", "FAULT_DEAD", "step"]

FAULT_NONE, FAULT_STUCK, FAULT_DEAD = 0, 1, 2


@dataclass(frozen=True)
class ActuatorParams:
    """Actuator parameters shared by all nodes.

    Parameters
    ----------
    tau : float
        Time constant [s], >= 0; 0 follows the command at once (the paper's ideal actuators).
    v_max : float
        Slew limit [length/s]; 0 means no limit.
    stroke : float
        Stroke l [length], > 0; positions stay in [0, l].
    """

    tau: float = 0.0
    v_max: float = 0.0
    stroke: float = 1.0

    def __post_init__(self):
        if not np.isfinite(self.tau) or self.tau < 0:
            raise ValueError(f"tau must be finite and >= 0, got {self.tau!r}")
        if not np.isfinite(self.v_max) or self.v_max < 0:
            raise ValueError(f"v_max must be finite and >= 0 (0 = no slew limit), got {self.v_max!r}")
        if not np.isfinite(self.stroke) or self.stroke <= 0:
            raise ValueError(f"stroke l must be finite and > 0, got {self.stroke!r}")


def step(z: np.ndarray, cmd: np.ndarray, h: float, p: ActuatorParams,
         fault_mode: np.ndarray | None = None, fault_z: np.ndarray | None = None) -> np.ndarray:
    """Positions after a step h with the command held; returns a new array.

    The command is clamped to [0, l]. With the slew limit v and lag tau the rate is
    min(|cmd - z|/tau, v): the node moves at v until |cmd - z| = tau·v, then decays as
    exp(-t/tau); both phases are solved exactly. Faulted nodes ignore the command:
    FAULT_STUCK holds ``fault_z`` (clamped), FAULT_DEAD is retracted to 0.
    """
    if not h > 0:
        raise ValueError(f"step size must be > 0, got {h!r}")
    z = np.asarray(z, float)
    target = np.clip(np.asarray(cmd, float), 0.0, p.stroke)
    e = target - z
    if p.v_max > 0:
        ae = np.abs(e)
        knee = p.tau * p.v_max          # error below which the lag is slower than the slew
        t_sat = np.maximum(ae - knee, 0.0) / p.v_max
        moved = np.minimum(t_sat, h) * p.v_max
        e_rest = ae - moved             # remaining |error| after the saturated phase
        t_lin = h - np.minimum(t_sat, h)
        if p.tau > 0:
            e_rest = e_rest * np.exp(-t_lin / p.tau)
        else:
            e_rest = np.where(t_sat < h, 0.0, e_rest)
        znew = target - np.sign(e) * e_rest
    elif p.tau > 0:
        znew = target - e * np.exp(-h / p.tau)
    else:
        znew = target.copy()
    if fault_mode is not None:
        fm = np.asarray(fault_mode)
        if fm.any():
            fz = np.clip(np.asarray(fault_z, float), 0.0, p.stroke) if fault_z is not None else z
            znew = np.where(fm == FAULT_STUCK, fz, znew)
            znew = np.where(fm == FAULT_DEAD, 0.0, znew)
    return np.clip(znew, 0.0, p.stroke)
