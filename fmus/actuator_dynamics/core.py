"""Linear actuators at the grid nodes (eq. 4, docs/model.md): pure numpy core.

Per node: first-order lag tau·zd + z = z_cmd with the rate limited to the slew speed, the
command clamped to the stroke [0, l], and injected faults (stuck at a height, dead =
retracted). The update is the exact solution over any step h, so the result does not depend
on how a time span is cut into communication steps. :func:`firmware_step` is the other model:
the prototype firmware's coordinated straight-line motion, tick by tick.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..common import params as table
from ..common.geometry import clip
from ..common.lag import lag_slew

__all__ = ["ActuatorParams", "FAULT_NONE", "FAULT_STUCK", "FAULT_DEAD", "step",
           "MODELS", "MODEL_LAG", "MODEL_FIRMWARE", "FirmwareMotion", "firmware_step", "ticks_in"]

FAULT_NONE, FAULT_STUCK, FAULT_DEAD = 0, 1, 2
#: actuator model names (scenario field actuators.model) -> code (FMI parameter ``model``)
MODELS = table.codes("actuators.model")
MODEL_LAG, MODEL_FIRMWARE = MODELS["lag"], MODELS["firmware"]
#: the firmware's position fixed point: 1/256 of the command resolution
_Q = 256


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

    # defaults and ranges: the table (fmus/common/params.py)
    tau: float = table.start("actuators", "tau")
    v_max: float = table.start("actuators", "v_max")
    stroke: float = table.start("actuators", "stroke")

    def __post_init__(self):
        for name in ("tau", "v_max", "stroke"):
            table.check("actuators", name, getattr(self, name))



def _with_faults(znew, z, fault_mode, fault_z, stroke: float) -> np.ndarray:
    """The heights after a step, clipped to [0, stroke], with the faulty actuators' own:
    a stuck one stays at ``fault_z`` (default: where it was, ``z``), a dead one drops to 0."""
    if fault_mode is not None:
        fm = np.asarray(fault_mode)
        if fm.any():
            fz = clip(np.asarray(fault_z, float), 0.0, stroke) if fault_z is not None else z
            znew = np.where(fm == FAULT_STUCK, fz, znew)
            znew = np.where(fm == FAULT_DEAD, 0.0, znew)
    return clip(znew, 0.0, stroke)

def step(z: np.ndarray, cmd: np.ndarray, h: float, p: ActuatorParams,
         fault_mode: np.ndarray | None = None, fault_z: np.ndarray | None = None) -> np.ndarray:
    """Positions after a step h with the command held; returns a new array.

    The command is clamped to [0, l], then followed by the lag with the slew limit
    (:func:`fmus.common.lag.lag_slew`, exact over the step). Faulted nodes ignore the command:
    FAULT_STUCK holds ``fault_z`` (clamped), FAULT_DEAD is retracted to 0.
    """
    if not h > 0:
        raise ValueError(f"step size must be > 0, got {h!r}")
    z = np.asarray(z, float)
    target = clip(np.asarray(cmd, float), 0.0, p.stroke)
    znew = lag_slew(z, target, h, p.tau, p.v_max)
    return _with_faults(znew, z, fault_mode, fault_z, p.stroke)


@dataclass(frozen=True)
class FirmwareMotion:
    """The prototype firmware's motion law (hardware/firmware/morphsurf_fw.ino, control_tick).

    Parameters
    ----------
    slew : float
        Speed of the farthest-moving actuator [length/s]; 0: no limit (the target at the next tick).
    period : float
        Control tick [s], > 0: positions change only at t = k·period (one pulse frame).
    resolution : float
        Command resolution [length] (0.1 mm on the wire); positions are kept in 1/256 of it
        and the step per tick is truncated to that grid, as in the firmware's integers. 0: no
        quantisation (the same law in floating point).
    stroke : float
        Commands are clamped to [0, stroke] (after rounding to the resolution).
    """

    slew: float
    period: float
    resolution: float
    stroke: float

    def __post_init__(self):
        for name, fmi in (("slew", "slew"), ("period", "update_period"), ("resolution", "resolution"),
                          ("stroke", "stroke")):
            table.check("actuators", fmi, getattr(self, name), label=name)


#: tolerance of a tick instant, as a fraction of the period: hosts round time (libcosim's
#: integer nanoseconds put the k-th step of 1/11 s k·0.9 ns early, 9 ns at t = 1 s), and a step
#: that ends just before a tick must take it; 1e-3 covers 10^4 s of such rounding at 20 ms
TICK_TOL = 1e-3


def ticks_in(t: float, h: float, period: float) -> int:
    """Number of ticks k·period (k >= 1) in the step (t, t + h], each tick within
    :data:`TICK_TOL` of a period early counted as reached."""
    return int(np.floor((t + h) / period + TICK_TOL)) - int(np.floor(t / period + TICK_TOL))


def firmware_step(z: np.ndarray, cmd: np.ndarray, t: float, h: float, m: FirmwareMotion,
                  fault_mode: np.ndarray | None = None, fault_z: np.ndarray | None = None) -> np.ndarray:
    """Positions after the step (t, t + h] under the firmware's law, command held; a new array.

    At every tick in the step all actuators move along the straight line from the current
    pose to the target (the command rounded to ``resolution`` and clamped to the stroke), the
    farthest by slew·period, or onto the target when it is nearer than that. A convex
    combination of two flat poses is flat, so cells stay flat on the way. With a resolution
    the arithmetic is the firmware's: integer positions in resolution/256, the step per tick
    truncated, each actuator's share d·step/dmax truncated toward zero. Faults as in
    :func:`step`.
    """
    if not h > 0:
        raise ValueError(f"step size must be > 0, got {h!r}")
    z = np.asarray(z, float)
    n = ticks_in(t, h, m.period)
    if m.resolution > 0:
        res = m.resolution
        top = int(np.floor(m.stroke / res + 1e-9))
        target = np.clip(np.rint(np.asarray(cmd, float) / res), 0, top).astype(np.int64) * _Q
        pos = np.rint(z / res * _Q).astype(np.int64)
        step_q = int(np.floor(m.slew / res * _Q * m.period + 1e-9)) if m.slew > 0 else None
        for _ in range(n):
            d = target - pos
            dmax = int(np.abs(d).max())
            if dmax == 0:
                break
            if step_q is None or dmax <= step_q:
                pos = target.copy()
                break
            pos = pos + np.sign(d) * (np.abs(d) * step_q // dmax)   # C division: toward zero
        znew = pos * (res / _Q)
    else:
        target = clip(np.asarray(cmd, float), 0.0, m.stroke)
        znew = z.copy()
        step = m.slew * m.period
        for _ in range(n):
            d = target - znew
            dmax = np.abs(d).max()
            if dmax == 0.0:
                break
            if m.slew == 0 or dmax <= step:
                znew = target.copy()
                break
            znew = znew + d * (step / dmax)
    return _with_faults(znew, z, fault_mode, fault_z, m.stroke)
