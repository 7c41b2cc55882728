"""The actuators' first-order lag with a slew limit, solved exactly over a step: the one copy of
the law, used by the actuator FMU (fmus/actuator_dynamics/core.py) and by the controller's model
of its actuators (fmus/controller/core.py); every FMU bundles fmus/common."""
from __future__ import annotations

import numpy as np

__all__ = ["lag_slew"]


def lag_slew(z, target, h: float, tau: float, v_max: float) -> np.ndarray:
    """Node heights after ``h`` from ``z`` with ``target`` held (already clamped to the stroke;
    the result is not clamped again): tau·zd + z = target with the rate limited to ``v_max``
    (0: no limit). With both, the rate is min(|target - z|/tau, v_max): a node moves at v_max
    until |target - z| = tau·v_max, then decays as exp(-t/tau); both phases are solved exactly,
    so the result does not depend on how a time span is cut into steps."""
    e = target - z
    if v_max > 0:
        ae = np.abs(e)
        knee = tau * v_max              # error below which the lag is slower than the slew
        t_sat = np.maximum(ae - knee, 0.0) / v_max
        moved = np.minimum(t_sat, h) * v_max
        e_rest = ae - moved             # remaining |error| after the saturated phase
        t_lin = h - np.minimum(t_sat, h)
        if tau > 0:
            e_rest = e_rest * np.exp(-t_lin / tau)
        else:
            e_rest = np.where(t_sat < h, 0.0, e_rest)
        return target - np.sign(e) * e_rest
    if tau > 0:
        return target - e * np.exp(-h / tau)
    return target.copy()
