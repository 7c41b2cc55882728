"""The FMUs' FMI 2.0 contract (docs/fmi.md): the conformance table, crash-free consecutive
processes, flat memory over instantiate/free cycles, the model description, sampling under
host time rounding, and the binary in a non-Python host without a libpython preload.

References are independent of the code under test: the FMI 2.0 standard's statuses, the
outputs of a twin instance that never saw the misuse, hand-written expectations of the
model description, and fmpy running the same FMU.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tests.support.conformance import CASES, ERROR, OK, Fmu, format_table, run_table

ROOT = Path(__file__).resolve().parent.parent

# every misuse the issue lists, by the name of its row in the table
REQUIRED = {
    "set_fixed_parameter_after_init", "set_output", "rejected_parameter_at_init", "nan_input",
    "inf_input", "step_size_zero", "step_not_continuing", "step_after_terminate",
    "fmu_state_roundtrip", "absurd_input", "absurd_negative_input", "step_size_inf",
    "fault_z_nan", "fault_time_nan", "fault_time_inf", "fault_time_negative", "step_before_init",
}


def _paths(fmu_paths, name="T"):
    return {k: fmu_paths(k, name) for k in ("plant", "actuators", "controller")}


def test_conformance_table(fmu_paths):
    """Each misuse: the expected status (fmi2Error; fmi2OK for the state round trip), a log
    message naming the variable or value, every variable as before, and the next proper
    step bit for bit equal to a twin instance's (so a refused step did not move the clock)."""
    assert REQUIRED <= {c.name for c in CASES}
    rows = run_table(_paths(fmu_paths))
    failed = [r for r in rows if not r["passed"]]
    assert not failed, format_table(failed)
    # the refusals are fmi2Error, never fmi2Fatal or fmi2Discard: the instance stays usable
    assert {r["status"] for r in rows if r["case"] != "wrong_guid"} == {OK, ERROR}
    assert len({(r["case"], r["kind"]) for r in rows}) == len(rows) >= 90


def test_consecutive_processes_do_not_crash(fmu_paths):
    """6 processes (scripts/stress_fmus.py runs 1000): each makes a failing call of every kind
    on the three FMUs, runs the loop for 20 s with the same instances, frees, exits: exit
    code 0 and final plant outputs equal to those of a process without failing calls."""
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import stress_fmus
    finally:
        sys.path.pop(0)
    d = fmu_paths("plant", "T").parent
    r = stress_fmus.stress(d, "fmpy", count=6, jobs=2, stop=20.0)
    assert r["crashes"] == 0 and r["mismatches"] == 0, r


def test_memory_is_flat_over_instantiate_free_cycles(fmu_paths):
    """RSS growth over 300 instantiate/initialise/step/free cycles of the plant FMU (after 60
    warm-up cycles) is at most 1 KB per cycle (pythonfmu 0.7 leaked 6-8 KB per cycle)."""
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        from tests.support.conformance import memory_per_cycle
        print("PER_CYCLE", memory_per_cycle({str(fmu_paths("plant", "S56"))!r}, 300, 60))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    per = float(next(ln.split()[1] for ln in out.stdout.splitlines() if ln.startswith("PER_CYCLE")))
    assert per <= 1024.0, per


def _md(path):
    with zipfile.ZipFile(path) as z:
        return ET.fromstring(z.read("modelDescription.xml"))


@pytest.mark.parametrize("kind", ["plant", "actuators", "controller"])
def test_model_description_contract(fmu_paths, kind):
    """Outputs initial="calculated" without start; every output listed in Outputs with no
    input dependency (no direct feedthrough) and in InitialUnknowns; the controller's outputs
    depend on nothing at initialisation, the plant's positions on parameters only; the FMU
    state capabilities declared; DefaultExperiment with the step size; starts round-trip."""
    root = _md(fmu_paths(kind, "T"))
    svs = root.find("ModelVariables").findall("ScalarVariable")
    outs = [k + 1 for k, v in enumerate(svs) if v.get("causality") == "output"]
    inputs = {k + 1 for k, v in enumerate(svs) if v.get("causality") == "input"}
    for k in outs:
        v = svs[k - 1]
        assert v.get("initial") == "calculated" and v[0].get("start") is None, v.get("name")
    ms = root.find("ModelStructure")
    o = ms.find("Outputs").findall("Unknown")
    assert [int(u.get("index")) for u in o] == outs and all(u.get("dependencies") == "" for u in o)
    iu = {int(u.get("index")): u.get("dependencies") for u in ms.find("InitialUnknowns").findall("Unknown")}
    assert sorted(iu) == outs
    names = {k + 1: v.get("name") for k, v in enumerate(svs)}
    if kind == "controller":
        assert set(iu.values()) == {""}
    elif kind == "plant":
        x1 = next(k for k in outs if names[k] == "obj[1].x")
        assert iu[x1] and not {int(i) for i in iu[x1].split()} & inputs
        np1 = next(k for k in outs if names[k] == "max_nonplanarity")
        assert inputs <= {int(i) for i in iu[np1].split()}
        # C(2,1) of the T: its corner nodes (2,1), (3,1), (2,2), (3,2), all present
        c21 = next(k for k in outs if names[k] == "nonplanarity[2,1]")
        assert sorted(names[int(i)] for i in iu[c21].split()) == ["z[2,1]", "z[2,2]", "z[3,1]", "z[3,2]"]
        z1 = next(k for k in outs if names[k] == "obj[1].z")
        assert iu[z1] is None  # on the cell the object is on: every known
    cs = root.find("CoSimulation")
    assert cs.get("canGetAndSetFMUstate") == cs.get("canSerializeFMUstate") == "true"
    de = root.find("DefaultExperiment")
    assert float(de.get("stepSize")) == 1.0 / 11.0  # the T's default step: its control period
    if kind == "controller":
        period = next(v for v in svs if v.get("name") == "period")
        assert float(period[0].get("start")) == 1.0 / 11.0  # 17 significant digits


def test_default_experiment_takes_the_scenario_steps(tmp_path):
    from fmus.build import build_fmu
    from tests.conftest import STRUCTURES

    p = build_fmu("plant", STRUCTURES["S11"], tmp_path, step_size=0.01, stop_time=30.0)
    de = _md(p).find("DefaultExperiment")
    assert (float(de.get("stepSize")), float(de.get("stopTime"))) == (0.01, 30.0)


def test_controller_samples_every_step_of_90909090_ns(fmu_paths, tmp_path):
    """libcosim's integer nanoseconds make 1/11 s a step of 90909090 ns: stepping the
    controller (period 1/11 s) 2000 times at t_k = k·0.090909090 s takes a sample on every
    step (each starts k·0.9 ns before instant k), so 'samples' counts k + 1 after step k."""
    f = Fmu(fmu_paths("controller", "S56"), tmp_path / "x")
    i = f.instance()
    try:
        assert i.init() == OK
        h = 90909090e-9
        vr = f.vr["samples"]
        got = []
        for k in range(2000):
            t = k * 90909090 * 1e-9
            assert i.step(t, (k + 1) * 90909090 * 1e-9 - t) == OK, i.since(0)
            got.append(i.get_reals([vr])[1][0])
        np.testing.assert_array_equal(got, np.arange(1, 2001))
        assert abs(h - 1 / 11) > 9e-10  # the rounding really is there
    finally:
        i.free()


def test_binary_runs_in_a_c_host_without_libpython_preload(fmu_paths, tmp_path):
    """A C host (tests/fmi_c_host.c) that dlopens the actuator FMU's binary RTLD_LOCAL, in an
    environment without LD_PRELOAD or PYTHON* variables, gets fmi2Error for a zero step and
    for setting an output, and after 10 steps of 0.1 s with every command at 0.06 m gives
    the outputs fmpy gives for the same FMU and input (1e-15)."""
    cc = shutil.which("cc") or shutil.which("gcc")
    assert cc, "a C compiler is needed to build the FMUs, so it is there for this test too"
    exe = tmp_path / "fmi_c_host"
    subprocess.run([cc, "-O1", "-o", str(exe), str(ROOT / "tests" / "fmi_c_host.c"), "-ldl"], check=True)
    path = fmu_paths("actuators", "T")
    d = tmp_path / "fmu"
    with zipfile.ZipFile(path) as z:
        z.extractall(d)
    root = _md(path)
    svs = root.find("ModelVariables").findall("ScalarVariable")
    ins = [v for v in svs if v.get("causality") == "input"]
    outs = [v for v in svs if v.get("causality") == "output"]
    vrs = [v.get("valueReference") for v in ins + outs]
    so = d / "binaries" / "linux64" / "MorphsurfActuators.so"
    args = [str(exe), str(so), (d / "resources").as_uri(), root.get("guid"), "0.1", "10", "0.06",
            str(len(ins)), *vrs]
    # a user's Python with numpy, named as a user would (the project's venv stands in for it)
    r = subprocess.run(args, capture_output=True, text=True, timeout=300,
                       env={"PATH": "/usr/bin:/bin", "MORPHSURF_FMU_PYTHON": sys.executable})
    assert r.returncode == 0 and "DONE" in r.stdout, r.stdout + r.stderr
    assert "STATUS step0 3" in r.stdout and "STATUS set_output 3" in r.stdout
    got = {ln.split()[1]: float(ln.split()[2]) for ln in r.stdout.splitlines() if ln.startswith("OUT")}
    import fmpy
    sig = np.array([(0.0,) + (0.06,) * len(ins), (1.0,) + (0.06,) * len(ins)],
                   dtype=[("time", float)] + [(v.get("name"), float) for v in ins])
    ref = fmpy.simulate_fmu(str(path), stop_time=1.0, output_interval=0.1, step_size=0.1, input=sig,
                            output=[v.get("name") for v in outs])
    assert ref["travel"][-1] > 0.1  # the actuators did move
    for v in outs:
        assert abs(got[v.get("valueReference")] - ref[v.get("name")][-1]) <= 1e-15, v.get("name")
    # a Python without numpy found as python3 on PATH, or a MORPHSURF_FMU_PYTHON that names no
    # Python: one message naming what is missing, and no instance ("no Python found" at all:
    # tests/test_receiving_machine.py and the Windows binary under Wine)
    for env, expect in (({"PATH": str(_python_without_numpy(tmp_path))}, "numpy cannot be imported"),
                        ({"PATH": "/usr/bin:/bin", "MORPHSURF_FMU_PYTHON": str(tmp_path / "nope")},
                         "MORPHSURF_FMU_PYTHON does not name a usable Python")):
        r = subprocess.run(args, capture_output=True, text=True, timeout=300, env=env)
        logs = [ln for ln in r.stdout.splitlines() if ln.startswith("LOG 3")]
        assert r.returncode == 1 and "instantiate failed" in r.stdout, r.stdout
        assert len(logs) == 1 and expect in logs[0], r.stdout


def _python_without_numpy(tmp_path):
    """A folder whose python3 is a venv of the interpreter under test without numpy."""
    import venv

    d = tmp_path / "bare"
    if not (d / "bin" / "python3").exists():
        venv.EnvBuilder(with_pip=False, symlinks=True).create(d)
        r = subprocess.run([str(d / "bin" / "python3"), "-c", "import numpy"], capture_output=True)
        assert r.returncode != 0, "the bare venv must not see numpy"
    return d / "bin"
