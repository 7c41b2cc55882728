"""Issue 28's additions to the hostile-input corpus (tests/hostile_corpus.py, the same Case and
run_case): values whose derived quantities were not finite (a rate of 1e-300 Hz divided by zero
in the timing, rc 70; a mass of 1e-320 kg ran and died mid-way), SSP times the float cannot
resolve and base steps the runner ignored, and commands whose cost grew past the run's. Each is
stated by hand with the one line it must give; run by tests/test_hostile_inputs.py.
"""
from __future__ import annotations

from hostile_corpus import SHORT, Case


def _set(name, scenario, assignment, names, **kw):
    """``run SCENARIO --set ASSIGNMENT...``: refused at load, naming the field and its range."""
    more = assignment.split()
    return Case("value", name, lambda root, b: ["run", scenario, "--inprocess", "--set", *SHORT, *more,
                                                "--out", "OUT"], names, **kw)


_SI = "paper_grid_si"
VALUES = [
    # before: rc 70, ZeroDivisionError in scenarios/schema.py:timing
    _set("rate-1e-300", _SI, "controller.rate_hz=1e-300", "controller.rate_hz = 1e-300 must be in [0.001, 1e+06]"),
    _set("rate-1.7e308", _SI, "controller.rate_hz=1.7e308", "controller.rate_hz = 1.7e+308 must be in [0.001, 1e+06]"),
    _set("camera-rate-1e-5", _SI, "measurement.rate_hz=1e-5", "measurement.rate_hz = 1e-05 must be 0 or in [0.001, 1e+06]"),
    # before: accepted, the run died at its first step with the NaN blamed on the controller's input
    _set("mass-1e-320", _SI, "objects.mass=1e-320", "objects.mass = 1e-320 must be in [1e-06, 1e+06]"),
    _set("cell-1e-300", _SI, "surface.W=1e-300", "surface.W = 1e-300 must be in [1e-06, 1e+06]"),
    _set("stroke-1e30", _SI, "surface.stroke=1e30", "surface.stroke = 1e+30 must be in [1e-06, 1e+06]"),
    _set("gravity-1e300", _SI, "objects.g=1e300", "objects.g = 1e+300 must be in [1e-06, 1e+16]"),
    _set("tau-1e-320", _SI, "actuators.tau=1e-320", "actuators.tau = 1e-320 must be 0 or in [1e-06, 1e+06]"),
    _set("predict-1e300", _SI, "controller.predict=1e300", "controller.predict = 1e+300 must be in [0, 1000]"),
    _set("stop-1.7e308", _SI, "run.stop_time=1.7e308", "run.stop_time = 1.7e+308 must be in (0, 1e+09]"),
    _set("z-start-over-stroke", _SI, "actuators.z_start=2.0",
         "actuators.z_start = 2.0 must be <= surface.stroke = 1.0"),
    _set("firmware-tick-1e-300", _SI, "actuators.model='firmware' actuators.update_period=1e-300",
         "actuators.update_period = 1e-300 must be in [1e-06, 1000]"),
    _set("firmware-resolution-1e-320", _SI, "actuators.model='firmware' actuators.resolution=1e-320",
         "actuators.resolution = 1e-320 must be 0 or in [1e-06, 1e+06]"),
]

CASES = VALUES
