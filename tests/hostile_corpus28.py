"""Issue 28's additions to the hostile-input corpus (tests/hostile_corpus.py, the same Case and
run_case): values whose derived quantities were not finite (a rate of 1e-300 Hz divided by zero
in the timing, rc 70; a mass of 1e-320 kg ran and died mid-way), SSP times the float cannot
resolve and base steps the runner ignored, and commands whose cost grew past the run's. Each is
stated by hand with the one line it must give; run by tests/test_hostile_inputs.py.
"""
from __future__ import annotations

import re

from hostile_corpus import SHORT, Case, _a, _ssd, _ssd_edit, rezip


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



def _two_from_one_source(root, b):
    """The archive with a second actuators component from the same FMU source, unconnected."""
    s = _ssd(b.ssp())
    comp = re.search(r'<ssd:Component name="actuators".*?</ssd:Component>', s, re.S).group(0)
    s = s.replace(comp, comp + comp.replace('name="actuators"', 'name="actuators2"'), 1)
    return rezip(b.ssp(), root / "a.ssp", {"SystemStructure.ssd": s.encode()})


def _same_rows_as_the_archive(root, res):
    """The run with the extra component has the rows of the archive's own run (the extra
    component is connected to nothing)."""
    import subprocess
    import sys

    ref = root / "ref"
    p = subprocess.run([sys.executable, "-m", "orchestrator.cli.main", "run", str(root / "base.ssp"),
                        "--out", str(ref)], capture_output=True, text=True)
    if p.returncode != 0:
        return [f"the archive's own run failed: {p.stderr[-300:]}"]
    same = (res.out / "results.csv").read_bytes() == (ref / "results.csv").read_bytes()
    return [] if same else ["results.csv differs from the archive's own run"]


def _keep_base(fn):
    def make(root, b):
        import shutil
        shutil.copy(b.ssp(), root / "base.ssp")
        return fn(root, b)
    return make


_EXP = 'DefaultExperiment startTime="0.0" stopTime="2.0"'
_BASE_STEP = 'baseStepSize="0.09090909090909091"'
TIMES = [
    # before: rc 0, "run" at 1e17 s over rows of 5 distinct times
    _a("start-time-1e17", _ssd_edit(_EXP, 'DefaultExperiment startTime="1e17" stopTime="100000000000000064"'),
       "ROOT/a.ssp: ssd:DefaultExperiment: startTime 1e+17 s and stopTime 1.0000000000000006e+17 s "
       "cannot be resolved at a step of 0.0909091 s: floats there are 16 s apart"),
    # before: rc 0, the base step silently ignored
    _a("base-step-1e-9", _ssd_edit(_BASE_STEP, 'baseStepSize="1e-9"'),
       "ROOT/a.ssp: osp:FixedStepAlgorithm/@baseStepSize = 1e-09 s is not the base step of the archive's scenario"),
    _a("base-step-1e6", _ssd_edit(_BASE_STEP, 'baseStepSize="1e6"'),
       "ROOT/a.ssp: osp:FixedStepAlgorithm/@baseStepSize = 1000000.0 s is not the base step"),
    # before: "cannot extract member 'resources/MorphsurfActuators.fmu' ... (File exists)"
    Case("archive", "two-components-one-source", _keep_base(lambda root, b: ["run", str(_two_from_one_source(root, b)),
                                                                            "--out", "OUT"]),
         "", rc=0, lines=0, then=_same_rows_as_the_archive),
]



def _says_thinned(root, res):
    want = ("positions.png, velocities.png: 200 of 20000 objects drawn, evenly spaced (the plots are "
            "bounded; results.csv has everything)")
    bad = [] if want in res.stdout.splitlines() else [f"no line {want!r} in {res.stdout[-600:]!r}"]
    return bad + [f"no {f}" for f in ("positions.png", "velocities.png", "surface.png") if not (res.out / f).is_file()]


COSTS = [
    # before: the cost check passed, the simulation took 0.8 s and the plots ran past 45 s
    Case("cost", "20000-objects-one-cell", lambda root, b: [
        "run", "single_cell", "--inprocess", "--set", "objects.count=20000", "objects.layout='random'",
        "run.stop_time=1.0", "--out", "OUT"], "", rc=0, lines=0, then=_says_thinned),
]

CASES = VALUES + TIMES + COSTS
