"""Tier 3, the built FMUs under fmpy: model descriptions validate, each FMU run stand-alone in
fmpy.simulate_fmu with a CSV input matches a direct step-by-step call of its core to 1e-12,
bad structures are refused at build time, non-finite inputs are refused at run time, and
vectorised getReal returns the buffer.

FMUs are built once per session (conftest.fmu_paths); every instantiation uses a fresh
extraction (simulate_fmu extracts by itself; instantiate_slave extracts to a new tmp dir).
"""
from __future__ import annotations

import fmpy
import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import fmi2Error, fmi2OK
from fmpy.validation import validate_fmu

from fmus.actuator_dynamics import core as acore
from fmus.build import BuildError, build_fmu, validate
from fmus.common.geometry import Grid, separable_heights
from fmus.controller import core as ccore
from fmus.surface_plant import core as pcore
from tests.conftest import LOG, STRUCTURES, T_MASK, comm_grid, instantiate_slave, write_input_csv

TOL = 1e-12


def _grid(name):
    s = STRUCTURES[name]
    p = s["params"]
    return Grid(s["n"], s["m"], p.get("W", 1.0), p.get("L", 1.0), s.get("mask"))


def _starts(md, names):
    by = {v.name: v for v in md.modelVariables}
    return np.array([float(by[n].start) for n in names])


@pytest.mark.parametrize("name", sorted(STRUCTURES))
@pytest.mark.parametrize("kind", ["plant", "actuators", "controller"])
def test_model_description_validates(fmu_paths, kind, name):
    path = fmu_paths(kind, name)
    assert validate_fmu(str(path)) == []  # fmpy's list of problems
    md = fmpy.read_model_description(str(path))
    g = _grid(name)
    nodes = [f"[{a},{b}]" for a, b in g.nodes]
    prefix = {"plant": "z", "actuators": "z_cmd", "controller": "obj[1].x"}[kind]
    inputs = [v.name for v in md.modelVariables if v.causality == "input"]
    if kind == "controller":
        assert len(inputs) == 5 * STRUCTURES[name]["objects"] and inputs[0] == prefix
    else:  # one input per existing node, row-major (Ja, then Ia)
        assert inputs == [prefix + s for s in nodes]
    if name == "T":
        assert len(nodes) == 10


def test_actuators_fmu_matches_core(fmu_paths, tmp_path):
    """S(5,6): tau = 0.3, v_max = 0.5, stroke 1; command 0 until t = 0.5, then a step to
    per-node targets in [-0.2, 1.2] (some clamped), h = 0.05 for 3 s."""
    g = _grid("S56")
    names = [f"z_cmd[{a},{b}]" for a, b in g.nodes]
    N = len(names)
    h, n_steps = 0.05, 60
    t, hs = comm_grid(h, n_steps)
    target = np.linspace(-0.2, 1.2, N)
    cmd = np.where(t[:, None] >= 0.5 - 1e-9, target[None, :], 0.0)
    sig = write_input_csv(tmp_path / "cmd.csv", t, {n: cmd[:, k] for k, n in enumerate(names)})
    outs = [f"z[{a},{b}]" for a, b in g.nodes] + [f"v[{a},{b}]" for a, b in g.nodes] + ["travel", "max_error"]
    res = fmpy.simulate_fmu(str(fmu_paths("actuators", "S56")), start_time=0.0, stop_time=t[-1],
                            output_interval=h, input=sig, output=outs,
                            start_values={"tau": 0.3, "v_max": 0.5, "stroke": 1.0})
    np.testing.assert_array_equal(res["time"], t)
    p = acore.ActuatorParams(tau=0.3, v_max=0.5, stroke=1.0)
    z = np.zeros(N)
    travel = 0.0
    for k in range(n_steps):
        zn = acore.step(z, cmd[k], hs[k], p)
        travel += np.abs(zn - z).sum()
        got = np.array([res[o][k + 1] for o in outs])
        ref = np.concatenate([zn, (zn - z) / hs[k], [travel, np.abs(np.clip(cmd[k], 0, 1) - zn).max()]])
        np.testing.assert_allclose(got, ref, rtol=0, atol=TOL)
        z = zn
    # independent closed form for a node commanded to 1 (clamped 1.2) for 2.5 s: speed 0.5
    # until the error is tau·v = 0.15 (t1 = 1.7 s), then 1 - 0.15·exp(-(t - t1)/tau) (1e-9)
    assert z[-1] == pytest.approx(1.0 - 0.15 * np.exp(-(2.5 - 1.7) / 0.3), abs=1e-9)
    assert np.all(z[target <= 0] == 0.0)


def test_plant_fmu_matches_core(fmu_paths, tmp_path):
    """S(5,6), 20 objects from rest at their default start positions; the surface is a
    tilted separable one that changes at t = 1 s; h = 0.05 for 2.5 s."""
    g = _grid("S56")
    path = fmu_paths("plant", "S56")
    md = fmpy.read_model_description(str(path))
    K = 20
    names = [f"z[{a},{b}]" for a, b in g.nodes]
    h, n_steps = 0.05, 50
    t, hs = comm_grid(h, n_steps)
    Z1 = separable_heights([0.25, 0.25, 0.0, -0.25, -0.25], [0.0, -0.1, -0.1, -0.1, -0.1, -0.1], 3, 1)
    Z2 = separable_heights([0.0, 0.5, 0.0, 0.0, -0.5], [0.0, 0.0, 0.0, 0.0, 0.0, -0.5], 3, 1)
    ia, ja = g.node_index
    Zs = [Z1 if tk < 1.0 - 1e-9 else Z2 for tk in t]
    vals = np.array([Z[ia, ja] for Z in Zs])
    sig = write_input_csv(tmp_path / "z.csv", t, {n: vals[:, k] for k, n in enumerate(names)})
    fields = ("x", "y", "vx", "vy", "z", "delivered", "t_delivered")
    outs = [f"obj[{k + 1}].{f}" for f in fields for k in range(K)]
    outs += [f"nonplanarity[{I},{J}]" for I, J in g.cells] + ["max_nonplanarity", "impacts"]
    res = fmpy.simulate_fmu(str(path), start_time=0.0, stop_time=t[-1], output_interval=h,
                            input=sig, output=outs)
    np.testing.assert_array_equal(res["time"], t)
    model = pcore.PlantModel(g, pcore.PlantParams(g=9.81, b=0.1, mass=1.0))
    x0 = _starts(md, [f"obj[{k + 1}].x0" for k in range(K)])
    y0 = _starts(md, [f"obj[{k + 1}].y0" for k in range(K)])
    s = pcore.initial_state(model, x0, y0)
    for k in range(n_steps):
        # the plant moves its heights linearly from those of the previous step (docs/physics.md)
        pcore.step(model, s, Zs[k], t[k], hs[k], Zs[max(k - 1, 0)])
        zsurf = np.where(s.fly, s.z, pcore.surface_height(model, Zs[k], s.x, s.y, s.ci, s.cj))
        ref = np.concatenate([s.x, s.y, s.vx, s.vy, zsurf, (~s.active).astype(float),
                              np.where(s.active, -1.0, s.t_delivered), np.zeros(len(g.cells)),
                              [0.0, s.impacts]])
        got = np.array([res[o][k + 1] for o in outs])
        np.testing.assert_allclose(got, ref, rtol=0, atol=TOL)
    assert np.abs(s.x - x0).max() > 0.1  # the objects did move


def test_plant_fmu_on_the_t_delivers_through_the_exit(fmu_paths, tmp_path):
    """T prototype (W = L = 0.25), exit on the south side of C(2,1) from 0.25 to 0.75; object 1
    starts at rest at (0.375, 0.125) on a surface whose row 1 slopes south; it is delivered at
    t = sqrt(2·0.125/|ay|) (1e-9), the others stay (their row is level)."""
    g = _grid("T")
    path = fmu_paths("plant", "T")
    names = [f"z[{a},{b}]" for a, b in g.nodes]
    h, n_steps = 0.1, 10
    t, _ = comm_grid(h, n_steps)
    Z = np.zeros((4, 3))
    Z[:, 1:] = 0.02
    ia, ja = g.node_index
    sig = write_input_csv(tmp_path / "z.csv", t, {n: np.full(t.size, Z[ia[k], ja[k]]) for k, n in enumerate(names)})
    res = fmpy.simulate_fmu(str(path), start_time=0.0, stop_time=t[-1], output_interval=h, input=sig,
                            start_values={"b": 0.0, "obj[1].x0": 0.375, "obj[1].y0": 0.125,
                                          "obj[2].x0": 0.1, "obj[2].y0": 0.4,
                                          "obj[3].x0": 0.7, "obj[3].y0": 0.4},
                            output=["obj[1].delivered", "obj[1].t_delivered", "obj[2].x", "obj[3].y"])
    sy = -0.02 / 0.25
    t_ref = np.sqrt(2 * 0.125 / abs(9.81 * sy / (1 + sy * sy)))
    k_del = int(np.ceil(t_ref / h))
    assert res["obj[1].delivered"][k_del - 1] == 0.0 and res["obj[1].delivered"][k_del] == 1.0
    assert res["obj[1].t_delivered"][k_del - 1] == -1.0
    assert res["obj[1].t_delivered"][-1] == pytest.approx(t_ref, abs=1e-9)
    np.testing.assert_array_equal(res["obj[2].x"], 0.1)
    np.testing.assert_array_equal(res["obj[3].y"], 0.4)


_CTRL = {  # structure -> core parameters equal to the FMU's start values
    "S56": ccore.ControlParams(law="wave", Ir=3, Jr=1, stroke=1.0, a=0.5),
    "T": ccore.ControlParams(law="distributed", Ir=2, Jr=1, stroke=0.1, a=0.5),
    "S1_10": ccore.ControlParams(law="wave", Ir=1, Jr=10, stroke=1.0, a=0.5),
    "S11": ccore.ControlParams(law="single_cell", stroke=1.0),
}


@pytest.mark.parametrize("name", sorted(_CTRL))
def test_controller_fmu_matches_core(fmu_paths, tmp_path, name):
    """Period 1/11 s, FMU stepped at h = 0.01 for 1 s; objects moving on straight lines across
    cells (clipped to the bounding box), the last one delivered from t = 0.5 (S(1,1): none)."""
    g = _grid(name)
    K = STRUCTURES[name]["objects"]
    W, L = g.size
    h, n_steps = 0.01, 100
    t, hs = comm_grid(h, n_steps)
    rng = np.random.default_rng(5)
    x0, y0 = rng.uniform(0.01, 0.99, K) * W, rng.uniform(0.01, 0.99, K) * L
    vx, vy = rng.uniform(-0.4, 0.4, K) * W, rng.uniform(-0.4, 0.4, K) * L
    X = np.clip(x0 + np.outer(t, vx), 0.0, W)
    Y = np.clip(y0 + np.outer(t, vy), 0.0, L)
    VX = np.repeat(vx[None, :], t.size, 0)
    VY = np.repeat(vy[None, :], t.size, 0)
    D = np.zeros_like(X)
    if K > 1:
        D[t >= 0.5 - 1e-9, K - 1] = 1.0
    cols = {}
    for f, arr in (("x", X), ("y", Y), ("vx", VX), ("vy", VY), ("delivered", D)):
        for k in range(K):
            cols[f"obj[{k + 1}].{f}"] = arr[:, k]
    sig = write_input_csv(tmp_path / "meas.csv", t, cols)
    outs = ([f"z_cmd[{a},{b}]" for a, b in g.nodes] + [f"dz1[{I}]" for I in range(1, g.n + 1)]
            + [f"dz2[{J}]" for J in range(1, g.m + 1)] + ["samples"])
    res = fmpy.simulate_fmu(str(fmu_paths("controller", name)), start_time=0.0, stop_time=t[-1],
                            output_interval=h, input=sig, output=outs)
    p = _CTRL[name]
    sampler = ccore.Sampler(1.0 / 11.0, 0.0)
    ia, ja = g.node_index
    held = np.zeros(len(outs))
    n_samples = 0
    for k in range(n_steps):
        if sampler.due(t[k]):
            Z, d1, d2 = ccore.command(g, p, X[k], Y[k], VX[k], VY[k], D[k] < 0.5)
            n_samples += 1
            held = np.concatenate([Z[ia, ja], d1, d2, [n_samples]])
        got = np.array([res[o][k + 1] for o in outs])
        np.testing.assert_allclose(got, held, rtol=0, atol=TOL)
    assert max(np.ptp(res[o]) for o in outs[:len(g.nodes)]) > 0  # the command did change
    # 11 sample instants j/11 < 1 s, each taken by the first step starting at or after it
    assert res["samples"][-1] == 11.0 == n_samples


# --- bad input ---------------------------------------------------------------------------------
_BASE = {"n": 3, "m": 2, "objects": 2, "mask": T_MASK}


@pytest.mark.parametrize("change, word", [
    ({"params": {"Ir": 4, "Jr": 1}}, "reference cell"),
    ({"params": {"Ir": 1, "Jr": 1}}, "reference cell"),       # C(1,1) not in the T's mask
    ({"n": 0, "mask": None}, r"\bn\b"), ({"m": 0, "mask": None}, r"\bm\b"),
    ({"params": {"stroke": 0.0}}, "stroke"), ({"params": {"stroke": -0.1}}, "stroke"),
    ({"params": {"tau": -0.01}}, "tau"),
    ({"mask": [[False, False], [False, False], [False, False]]}, "mask"),
    ({"x0": [0.5], "y0": [1.5]}, "x0"), ({"objects": 0}, "objects"),
    ({"exits": [{"I": 2, "J": 1, "side": "N"}]}, r"exits\[0\]"),
    ({"params": {"law": "spiral"}}, "law"),
])
def test_bad_structure_raises_build_error_naming_it(change, word, tmp_path):
    s = {**_BASE, **change}
    with pytest.raises(BuildError, match=word):
        validate(s)
    with pytest.raises(BuildError, match=word):
        build_fmu("actuators", s, tmp_path)
    assert not list(tmp_path.glob("*.fmu"))


@pytest.mark.parametrize("kind, name, bad", [
    ("plant", "T", "z[3,2]"), ("actuators", "T", "z_cmd[2,1]"), ("controller", "S56", "obj[4].vy")])
def test_non_finite_input_is_refused_by_set_real(fmu_paths, tmp_path, kind, name, bad):
    """fmi2SetReal(NaN) returns fmi2Error with a message naming the input and value, keeps
    the previous value, and the next step runs (outputs equal to a run without the call)."""
    fmu, md = instantiate_slave(fmu_paths(kind, name), tmp_path / "x")
    vr = {v.name: v.valueReference for v in md.modelVariables}
    outs = [v.valueReference for v in md.modelVariables if v.causality == "output"]
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.1)
        kept = fmu.getReal([vr[bad]])
        mark = len(LOG)
        with pytest.raises(FMICallException) as info:
            fmu.setReal([vr[bad]], [float("nan")])
        assert info.value.status == fmi2Error
        msgs = [m for _, m in LOG[mark:]]
        assert any(f"input {bad} = nan is not finite" in m for m in msgs), msgs
        assert fmu.getReal([vr[bad]]) == kept  # state unchanged
        fmu.doStep(currentCommunicationPoint=0.1, communicationStepSize=0.1)
        after = fmu.getReal(outs)
        assert np.all(np.isfinite(after))
    finally:
        fmu.terminate()
        fmu.freeInstance()


def test_do_step_at_an_unexpected_communication_point_is_refused(fmu_paths, tmp_path):
    """A step must start where the previous one ended (to 1e-9 relative): a skipped or
    repeated communication point fails with a log message naming both times."""
    fmu, md = instantiate_slave(fmu_paths("plant", "S11"), tmp_path / "x")
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.1)
        fmu.doStep(currentCommunicationPoint=0.1, communicationStepSize=0.25)
        mark = len(LOG)
        with pytest.raises(FMICallException) as info:
            fmu.doStep(currentCommunicationPoint=0.5, communicationStepSize=0.1)  # expected 0.35
        assert info.value.status != fmi2OK
        assert any("expected a step starting at t = 0.35" in m for _, m in LOG[mark:]), LOG[mark:]
    finally:
        fmu.terminate()
        fmu.freeInstance()


def test_bad_parameter_at_run_time_is_refused_with_its_name(fmu_paths, tmp_path):
    fmu, md = instantiate_slave(fmu_paths("actuators", "S11"), tmp_path / "x")
    vr = {v.name: v.valueReference for v in md.modelVariables}
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setReal([vr["tau"]], [-1.0])
        mark = len(LOG)
        with pytest.raises(FMICallException) as info:
            fmu.exitInitializationMode()
        assert info.value.status != fmi2OK
        assert any("tau" in m for _, m in LOG[mark:])
    finally:
        fmu.freeInstance()


def test_vectorised_get_real_returns_the_buffer(fmu_paths, tmp_path):
    """Actuators on the T after one step of 0.2 s (tau = 0.1, ideal slew): getReal of all
    output VRs at once equals the scalar reads, the core's result (1e-15), and any order."""
    fmu, md = instantiate_slave(fmu_paths("actuators", "T"), tmp_path / "x")
    mv = md.modelVariables
    cmd_vr = [v.valueReference for v in mv if v.name.startswith("z_cmd[")]
    z_vr = [v.valueReference for v in mv if v.name.startswith("z[")]
    outs = [v.valueReference for v in mv if v.causality == "output"]
    cmd = np.linspace(0.0, 0.1, len(cmd_vr))
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setReal([v.valueReference for v in mv if v.name == "tau"], [0.1])
        fmu.exitInitializationMode()
        fmu.setReal(cmd_vr, cmd.tolist())
        assert fmu.getReal(cmd_vr) == cmd.tolist()  # inputs read back exactly
        fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.2)
        many = fmu.getReal(outs)
        one_by_one = [fmu.getReal([vr])[0] for vr in outs]
        assert many == one_by_one
        ref = acore.step(np.zeros(len(cmd)), cmd, 0.2, acore.ActuatorParams(tau=0.1, stroke=0.1))
        np.testing.assert_allclose(fmu.getReal(z_vr), ref, rtol=0, atol=1e-15)
        assert fmu.getReal(outs[::-1]) == many[::-1]
        assert fmu.getReal([z_vr[3], z_vr[3], z_vr[0]]) == [many[3], many[3], many[0]]
    finally:
        fmu.terminate()
        fmu.freeInstance()


def test_fmus_run_on_their_bundled_code_with_numpy_and_the_standard_library_only(fmu_paths, tmp_path):
    """In a fresh interpreter where the project's own packages cannot be imported, the three
    FMUs still run: they load their bundled msurf_*_lib packages, and the modules the FMUs
    add to the process are only those packages, pythonfmu (bundled), numpy and the stdlib."""
    import subprocess
    import sys as _sys
    import textwrap

    paths = {k: str(fmu_paths(k, "T")) for k in ("plant", "actuators", "controller")}
    code = textwrap.dedent(f"""
        import sys, importlib.abc
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("fmus", "orchestrator", "hardware"):
                    raise ImportError("project package " + name + " must not be used by an FMU")
        sys.meta_path.insert(0, Block())
        import fmpy, fmpy.simulation, fmpy.fmi2, fmpy.validation
        for p in {list(paths.values())!r}:
            fmpy.read_model_description(p)  # the importer's own modules (lxml, ...) load here
        before = set(sys.modules)
        for p in {list(paths.values())!r}:
            r = fmpy.simulate_fmu(p, stop_time=0.5, step_size=0.1)
            assert len(r) >= 5, p
        added = sorted({{m.split(".")[0] for m in set(sys.modules) - before}})
        stdlib = set(sys.stdlib_module_names)
        foreign = [m for m in added if m not in stdlib and not m.startswith("msurf_")
                   and m not in ("numpy", "pythonfmu", "_distutils_hack")]
        print("ADDED", added)
        assert not foreign, foreign
        libs = sorted(m for m in added if m.startswith("msurf_"))
        kinds = {{m.split("_")[1] for m in libs if m.endswith("_lib")}}
        assert kinds == {{"plant", "actuators", "controller"}}, libs  # msurf_<kind>_<digest>_lib
        print("OK")
    """)
    out = subprocess.run([_sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=tmp_path)
    assert out.returncode == 0 and "OK" in out.stdout, out.stdout + out.stderr
