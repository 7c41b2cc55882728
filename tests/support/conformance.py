"""FMI 2.0 conformance table of the three FMUs: call sequence -> status, message, state kept.

Each case drives one instance through a misuse (raw FMI calls through fmpy's loader, so
statuses come back as numbers, not exceptions), checks the status and that the log message
names the variable or value, then checks that nothing changed: every variable reads back as
before and the next proper step gives bit for bit the outputs of a twin instance that never
saw the misuse. Used by tests/test_fmi_conformance.py and scripts/stress_fmus.py.
"""
from __future__ import annotations

import ctypes
import itertools
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fmus.common import params as table

__all__ = ["Case", "CASES", "Instance", "Fmu", "run_table", "run_chain", "format_table"]

OK, WARNING, DISCARD, ERROR, FATAL = 0, 1, 2, 3, 4
STATUS = ["OK", "Warning", "Discard", "Error", "Fatal", "Pending"]

# fmpy's logger proxy keeps one global target: one process-lifetime logger dispatching on
# the componentEnvironment (a callback freed while it is the target would crash).
_MESSAGES: dict[int, list[tuple[int, str]]] = {}
_ENV = itertools.count(1)
_CB = None


def _callbacks(env: int):
    global _CB
    from fmpy import calloc, free
    from fmpy.fmi2 import (
        fmi2CallbackAllocateMemoryTYPE,
        fmi2CallbackFreeMemoryTYPE,
        fmi2CallbackFunctions,
        fmi2CallbackLoggerTYPE,
    )
    from fmpy.logging import addLoggerProxy

    if _CB is None:
        def collect(e, name, status, category, message):
            _MESSAGES.setdefault(int(e or 0), []).append(
                (int(status), message.decode("utf-8", "replace") if message else ""))
        _CB = (fmi2CallbackLoggerTYPE(collect), fmi2CallbackAllocateMemoryTYPE(calloc),
               fmi2CallbackFreeMemoryTYPE(free))
    cb = fmi2CallbackFunctions()
    cb.logger, cb.allocateMemory, cb.freeMemory = _CB
    cb.componentEnvironment = env
    addLoggerProxy(ctypes.byref(cb))
    return cb


class Fmu:
    """An FMU extracted once; :meth:`instance` loads its binary and instantiates it."""

    def __init__(self, path, workdir=None):
        from fmpy import extract, read_model_description

        self.path = Path(path)
        self.md = read_model_description(str(path))
        self._own = workdir is None
        self.dir = tempfile.mkdtemp(prefix="msurf_conf_") if workdir is None else str(workdir)
        extract(str(path), self.dir)
        self.vars = {v.name: v for v in self.md.modelVariables}
        self.vr = {n: v.valueReference for n, v in self.vars.items()}
        self.reals = [v.valueReference for v in self.md.modelVariables if v.type == "Real"]
        self.ints = [v.valueReference for v in self.md.modelVariables if v.type == "Integer"]
        self.outputs = [v.valueReference for v in self.md.modelVariables if v.causality == "output"]

    def instance(self, guid: str | None = None) -> "Instance":
        return Instance(self, guid)

    def close(self):
        if self._own:
            shutil.rmtree(self.dir, ignore_errors=True)


class Instance:
    """One FMI instance with raw calls that return the status (no exceptions)."""

    def __init__(self, fmu: Fmu, guid: str | None = None):
        from fmpy.fmi2 import FMU2Slave

        self.fmu = fmu
        self.env = next(_ENV)
        self.cb = _callbacks(self.env)
        _MESSAGES[self.env] = []
        md = fmu.md
        self.slave = FMU2Slave(guid=md.guid, modelIdentifier=md.coSimulation.modelIdentifier,
                               unzipDirectory=fmu.dir, instanceName=f"conf{self.env}")
        self.dll = self.slave.dll
        resources = Path(fmu.dir, "resources").as_uri()
        self.c = self.dll.fmi2Instantiate(f"conf{self.env}".encode(), 1,
                                          (guid if guid is not None else md.guid).encode(),
                                          resources.encode(), ctypes.byref(self.cb), 0, 1)

    @property
    def messages(self) -> list[tuple[int, str]]:
        return _MESSAGES.get(self.env, [])

    def mark(self) -> int:
        return len(self.messages)

    def since(self, mark: int) -> str:
        return " | ".join(m for _, m in self.messages[mark:])

    # raw calls ---------------------------------------------------------------------------
    def setup(self, t0=0.0):
        return self.dll.fmi2SetupExperiment(self.c, 0, 0.0, t0, 0, 0.0)

    def enter(self):
        return self.dll.fmi2EnterInitializationMode(self.c)

    def exit(self):
        return self.dll.fmi2ExitInitializationMode(self.c)

    def init(self, params: dict | None = None, t0=0.0):
        s = [self.setup(t0), self.enter()]
        for k, v in (params or {}).items():
            s.append(self.set(k, v))
        s.append(self.exit())
        return max(s)

    def step(self, t, h):
        return self.dll.fmi2DoStep(self.c, t, h, 1)

    def terminate(self):
        return self.dll.fmi2Terminate(self.c)

    def free(self):
        if self.c:
            self.dll.fmi2FreeInstance(self.c)
            self.c = None
        self.slave.freeLibrary()

    def set(self, name, value):
        return self.set_vr(self.fmu.vr[name], value, self.fmu.vars[name].type == "Integer")

    def set_vr(self, vr, value, integer=False):
        from fmpy.fmi2 import fmi2Integer, fmi2Real, fmi2ValueReference
        v = (fmi2ValueReference * 1)(vr)
        if integer:
            return self.dll.fmi2SetInteger(self.c, v, 1, (fmi2Integer * 1)(int(value)))
        return self.dll.fmi2SetReal(self.c, v, 1, (fmi2Real * 1)(value))

    def get_reals(self, vrs):
        from fmpy.fmi2 import fmi2Real, fmi2ValueReference
        out = (fmi2Real * len(vrs))()
        s = self.dll.fmi2GetReal(self.c, (fmi2ValueReference * len(vrs))(*vrs), len(vrs), out)
        return s, np.array(out[:])

    def get_ints(self, vrs):
        from fmpy.fmi2 import fmi2Integer, fmi2ValueReference
        out = (fmi2Integer * len(vrs))()
        s = self.dll.fmi2GetInteger(self.c, (fmi2ValueReference * len(vrs))(*vrs), len(vrs), out)
        return s, np.array(out[:])

    def snapshot(self):
        """Every Real and Integer value (None where the FMU refuses to be read)."""
        s1, r = self.get_reals(self.fmu.reals)
        s2, i = self.get_ints(self.fmu.ints) if self.fmu.ints else (OK, np.zeros(0))
        return (r, i) if max(s1, s2) == OK else None


@dataclass
class Case:
    """One row of the table: ``run(inst, ctx)`` makes the misuse after ``prep`` brought the
    instance (and its twin) to the starting state; returns (status, extra check ok)."""

    name: str
    sequence: str
    expect: int
    words: tuple[str, ...]
    prep: str  # "instantiated", "init" (in initialization mode) or "step" (after one step)
    run: object
    kinds: tuple[str, ...] = ("plant", "actuators", "controller")


H = 0.1


def _vars(fmu: Fmu, kind: str) -> dict:
    md = fmu.md.modelVariables
    first = lambda c: next(v.name for v in md if v.causality == c and v.type == "Real")  # noqa: E731
    bad_param = {"plant": ("mass", 0.0), "actuators": ("tau", -1.0), "controller": ("period", 0.0)}[kind]
    return {"param": {"plant": "g", "actuators": "tau", "controller": "Kx"}[kind],
            "input": first("input"), "output": first("output"), "bad_param": bad_param}


def _set(role, value):
    def run(i, ctx):
        return i.set(ctx[role], value), True
    return run


def _bad_param_then_fix(i, ctx):
    name, bad = ctx["bad_param"]
    s1 = i.set(name, bad)
    s = i.exit()
    # still in initialization mode: the good value is accepted and initialisation completes
    ok = s1 == OK and i.set(name, ctx["start"][name]) == OK and i.exit() == OK
    return s, ok


def _refused_then_fixed(i, name, bad, good):
    """Set ``bad`` (accepted until initialisation), exitInit refuses it; ``good`` then passes."""
    s1 = i.set(name, bad)
    s = i.exit()
    return s, s1 == OK and i.set(name, good) == OK and i.exit() == OK


def _model_failure(i, ctx):
    """Plant with g = 1e16 (its largest) under heights of 1e11: the step would take an object
    across more cell lines than its budget allows (g = 1e300 made it overflow to NaN before the
    table bounded g, issue 28), the instance enters its error state (further steps refused),
    fmi2Reset makes it usable again."""
    s1 = [i.set("g", 1e16), i.exit()]
    zs = [v for n, v in i.fmu.vr.items() if i.fmu.vars[n].causality == "input"]
    s1 += [i.set_vr(vr, 1e11 * (k + 1) / len(zs)) for k, vr in enumerate(zs)]
    s = i.step(0.0, H)
    mark = i.mark()
    again = i.step(H, H)
    refused = again == ERROR and "not allowed in error" in i.since(mark)
    back = i.dll.fmi2Reset(i.c) == OK and max(i.setup(0.0), i.enter()) == OK
    return s, max(s1) == OK and refused and back


def _state_roundtrip(i, ctx):
    """Get the state after the first step, step twice, restore it, step twice again: the
    outputs repeat bit for bit; a serialised copy restores the same."""
    from fmpy.fmi2 import fmi2FMUstate
    st = fmi2FMUstate()
    s = [i.dll.fmi2GetFMUstate(i.c, ctypes.byref(st))]
    s += [i.step(H, H), i.step(2 * H, H)]
    first = i.get_reals(i.fmu.outputs)[1]
    size = ctypes.c_size_t()
    s.append(i.dll.fmi2SerializedFMUstateSize(i.c, st, ctypes.byref(size)))
    buf = (ctypes.c_char * size.value)()
    s.append(i.dll.fmi2SerializeFMUstate(i.c, st, buf, size))
    s.append(i.dll.fmi2SetFMUstate(i.c, st))
    s += [i.step(H, H), i.step(2 * H, H)]
    again = i.get_reals(i.fmu.outputs)[1]
    st2 = fmi2FMUstate()
    s.append(i.dll.fmi2DeSerializeFMUstate(i.c, buf, size, ctypes.byref(st2)))
    s.append(i.dll.fmi2SetFMUstate(i.c, st2))
    s += [i.step(H, H), i.step(2 * H, H)]
    third = i.get_reals(i.fmu.outputs)[1]
    s.append(i.dll.fmi2SetFMUstate(i.c, st))  # back to t = H for the common final check
    s += [i.dll.fmi2FreeFMUstate(i.c, ctypes.byref(st)), i.dll.fmi2FreeFMUstate(i.c, ctypes.byref(st2))]
    return max(s), bool(np.array_equal(first, again) and np.array_equal(first, third))


def _raw(fn):
    return lambda i, ctx: (fn(i, ctx), True)


CASES: list[Case] = [
    Case("set_fixed_parameter_after_init", "init; doStep; fmi2SetReal(parameter)", ERROR,
         ("fixed parameter", "{param}"), "step", _set("param", 0.5)),
    Case("set_output", "init; doStep; fmi2SetReal(output)", ERROR, ("is an output", "{output}"), "step",
         _set("output", 0.5)),
    Case("set_output_before_init", "fmi2SetReal(output) in initialization mode", ERROR,
         ("is an output", "{output}"), "init", _set("output", 0.5)),
    Case("rejected_parameter_at_init", "enterInit; set bad parameter; exitInit", ERROR,
         ("{bad_param}", "still in initialization mode"), "init", _bad_param_then_fix),
    Case("non_finite_parameter", "fmi2SetReal(parameter = NaN) in initialization mode", ERROR,
         ("{param}", "nan", "not finite"), "init", _set("param", math.nan)),
    Case("nan_input", "init; doStep; fmi2SetReal(input = NaN)", ERROR, ("{input}", "nan", "not finite"),
         "step", _set("input", math.nan)),
    Case("inf_input", "init; doStep; fmi2SetReal(input = -inf)", ERROR, ("{input}", "-inf"), "step",
         _set("input", -math.inf)),
    Case("absurd_input", "init; doStep; fmi2SetReal(input = 1e308)", ERROR,
         ("{input}", "1e+308", "outside"), "step", _set("input", 1e308)),
    Case("absurd_negative_input", "init; doStep; fmi2SetReal(input = -1e308)", ERROR,
         ("{input}", "-1e+308"), "step", _set("input", -1e308)),
    Case("step_size_zero", "doStep(t, h = 0)", ERROR, ("h = 0", "clock kept"), "step",
         _raw(lambda i, c: i.step(H, 0.0))),
    Case("step_size_negative", "doStep(t, h = -0.1)", ERROR, ("h = -0.1",), "step",
         _raw(lambda i, c: i.step(H, -0.1))),
    Case("step_size_inf", "doStep(t, h = inf)", ERROR, ("h = inf",), "step",
         _raw(lambda i, c: i.step(H, math.inf))),
    Case("step_size_nan", "doStep(t, h = NaN)", ERROR, ("h = nan",), "step",
         _raw(lambda i, c: i.step(H, math.nan))),
    Case("step_not_continuing", "doStep(t + 0.05, h) after a step ending at t", ERROR,
         ("expected a step starting at t = 0.1",), "step", _raw(lambda i, c: i.step(H + 0.05, H))),
    Case("step_repeated", "doStep(0, h) again after the step from 0", ERROR,
         ("expected a step starting at t = 0.1",), "step", _raw(lambda i, c: i.step(0.0, H))),
    Case("step_before_init", "fmi2DoStep in initialization mode", ERROR, ("not allowed in initialization mode",),
         "init", _raw(lambda i, c: i.step(0.0, H))),
    Case("step_after_terminate", "init; doStep; terminate; doStep", ERROR, ("not allowed in terminated",),
         "step", lambda i, c: (lambda st: (i.step(H, H), st == OK))(i.terminate())),
    Case("get_before_init", "fmi2GetReal right after fmi2Instantiate", ERROR,
         ("before fmi2EnterInitializationMode",), "instantiated",
         _raw(lambda i, c: i.get_reals([i.fmu.vr[c["output"]]])[0])),
    Case("unknown_value_reference", "fmi2GetReal(vr = 10**6)", ERROR, ("unknown value reference 1000000",),
         "step", _raw(lambda i, c: i.get_reals([10 ** 6])[0])),
    Case("set_unknown_value_reference", "fmi2SetReal(vr = 10**6)", ERROR, ("unknown value reference",),
         "step", _raw(lambda i, c: i.set_vr(10 ** 6, 0.0))),
    Case("wrong_type", "fmi2GetInteger of a Real", ERROR, ("{output}", "is a Real"), "step",
         _raw(lambda i, c: i.get_ints([i.fmu.vr[c["output"]]])[0])),
    Case("boolean_access", "fmi2SetBoolean(vr 0)", ERROR, ("no variable of that type",), "step",
         _raw(lambda i, c: i.dll.fmi2SetBoolean(i.c, (ctypes.c_uint * 1)(0), 1, (ctypes.c_int * 1)(1)))),
    Case("setup_after_init", "fmi2SetupExperiment in step mode", ERROR, ("fmi2SetupExperiment: not allowed",),
         "step", _raw(lambda i, c: i.setup(5.0))),
    Case("enter_init_twice", "fmi2EnterInitializationMode twice", ERROR,
         ("fmi2EnterInitializationMode: not allowed",), "init", _raw(lambda i, c: i.enter())),
    Case("exit_init_without_enter", "fmi2ExitInitializationMode right after instantiate", ERROR,
         ("call fmi2EnterInitializationMode first",), "instantiated", _raw(lambda i, c: i.exit())),
    Case("directional_derivative", "fmi2GetDirectionalDerivative", ERROR, ("not provided",), "step",
         _raw(lambda i, c: i.dll.fmi2GetDirectionalDerivative(i.c, None, 0, None, 0, None, None))),
    Case("cancel_step", "fmi2CancelStep", ERROR, ("synchronous",), "step",
         _raw(lambda i, c: i.dll.fmi2CancelStep(i.c))),
    Case("fmu_state_roundtrip", "get state; 2 steps; set state; 2 steps; (de)serialise; set; 2 steps", OK,
         (), "step", _state_roundtrip),
    Case("reset", "init; doStep; fmi2Reset; init; doStep (then like a fresh instance)", OK, (), "step",
         lambda i, c: (max(i.dll.fmi2Reset(i.c), i.init(), i.step(0.0, H)), True)),
    Case("model_failure", "g = 1e16, heights 1e11: doStep over its step budget; doStep again; fmi2Reset",
         ERROR, ("StepBudgetError", "step budget", "error state"), "init", _model_failure, ("plant",)),
    Case("fault_z_nan", "fmi2SetReal(fault_z[.] = NaN)", ERROR, ("fault_z", "nan"), "init",
         lambda i, c: (i.set(c["fault_z"], math.nan), True), ("actuators",)),
    Case("fault_time_nan", "fmi2SetReal(fault_time[.] = NaN)", ERROR, ("fault_time", "nan"), "init",
         lambda i, c: (i.set(c["fault_time"], math.nan), True), ("actuators",)),
    Case("fault_time_inf", "fmi2SetReal(fault_time[.] = inf)", ERROR, ("fault_time", "inf"), "init",
         lambda i, c: (i.set(c["fault_time"], math.inf), True), ("actuators",)),
    Case("fault_time_negative", "set fault_time[.] = -1; exitInit", ERROR, ("fault_time", "-1"), "init",
         lambda i, c: _refused_then_fixed(i, c["fault_time"], -1.0, 0.0), ("actuators",)),
]


def _prepare(i: Instance, prep: str):
    s = [OK]
    if prep in ("init", "step"):
        s += [i.setup(0.0), i.enter()]
    if prep == "step":
        s += [i.exit(), i.step(0.0, H)]
    return max(s)


def run_case(case: Case, fmu: Fmu, kind: str) -> dict:
    """One row: status, message, whether the state was kept (twin comparison)."""
    ctx = _vars(fmu, kind)
    ctx["start"] = {n: float(v.start) for n, v in fmu.vars.items() if v.start is not None}
    if kind == "actuators":
        ctx["fault_z"] = next(n for n in fmu.vars if n.startswith("fault_z["))
        ctx["fault_time"] = next(n for n in fmu.vars if n.startswith("fault_time["))
    a, b = fmu.instance(), fmu.instance()
    try:
        if not (a.c and b.c):
            return dict(case=case.name, kind=kind, status=FATAL, message="instantiate failed", kept=False,
                        passed=False, sequence=case.sequence, expect=case.expect)
        prep = _prepare(a, case.prep) + _prepare(b, case.prep)
        before = a.snapshot() if case.prep != "instantiated" else None
        mark = a.mark()
        status, extra = case.run(a, ctx)
        msg = a.since(mark)
        words = [w.format(**{k: (v[0] if isinstance(v, tuple) else v) for k, v in ctx.items()
                             if isinstance(v, (str, tuple))}) for w in case.words]
        named = all(w in msg for w in words)
        # state kept: same values as before (where readable), then the same proper continuation
        kept = True
        if before is not None and case.name not in ("rejected_parameter_at_init", "fault_time_negative",
                                                    "step_after_terminate", "model_failure"):
            now = a.snapshot()
            kept = now is not None and all(np.array_equal(x, y, equal_nan=True) for x, y in zip(before, now))
        if case.name != "step_after_terminate":
            for i in (a, b):  # continue both the same way to t = 2H
                if case.prep == "instantiated":
                    i.setup(0.0), i.enter(), i.exit(), i.step(0.0, H)
                elif case.prep == "init":
                    if case.name not in ("rejected_parameter_at_init", "fault_time_negative") or i is b:
                        i.exit()  # (model_failure's reset left it in initialization mode)
                    i.step(0.0, H)
            sa, sb = a.step(H, H), b.step(H, H)
            va, vb = a.snapshot(), b.snapshot()
            kept = kept and sa == sb == OK and va is not None and vb is not None and all(
                np.array_equal(x, y) for x, y in zip(va, vb))
        else:
            kept = kept and b.step(H, H) == OK
        passed = prep == OK and status == case.expect and named and kept and bool(extra)
        return dict(case=case.name, kind=kind, sequence=case.sequence, expect=case.expect, status=status,
                    message=msg, kept=kept, passed=passed)
    finally:
        a.free()
        b.free()


def run_table(paths: dict[str, Path]) -> list[dict]:
    """Every case on every FMU it applies to (``paths``: kind -> .fmu)."""
    fmus = {k: Fmu(p) for k, p in paths.items()}
    try:
        rows = [run_case(c, fmus[k], k) for c in CASES for k in c.kinds if k in fmus]
        # a wrong GUID is refused by fmi2Instantiate (NULL) with a message
        for k, f in fmus.items():
            i = f.instance(guid="{00000000-0000-0000-0000-000000000000}")
            msg = i.since(0)
            ok = not i.c and "does not match" in msg
            rows.append(dict(case="wrong_guid", kind=k, sequence="fmi2Instantiate(wrong GUID)",
                             expect="NULL", status="NULL" if not i.c else "instance", message=msg,
                             kept=True, passed=ok))
            i.free()
        return rows
    finally:
        for f in fmus.values():
            f.close()


def format_table(rows: list[dict]) -> str:
    def st(s):
        return STATUS[s] if isinstance(s, int) else str(s)
    lines = [f"{'case':<32}{'fmu':<12}{'expect':<8}{'got':<8}{'kept':<6}{'ok':<4}message"]
    for r in rows:
        msg = r["message"].replace("\n", " ")[:110]
        lines.append(f"{r['case']:<32}{r['kind']:<12}{st(r['expect']):<8}{st(r['status']):<8}"
                     f"{'yes' if r['kept'] else 'NO':<6}{'ok' if r['passed'] else 'FAIL':<4}{msg}")
    return "\n".join(lines)


# --- a closed loop in the host ----------------------------------------------------------------
def run_chain(fmus: dict[str, Fmu], stop: float = 20.0, h: float = table.start("controller", "period"),
              inst: dict[str, Instance] | None = None, free: bool = True) -> np.ndarray:
    """Controller -> actuators -> plant -> controller, all stepped at ``h`` (Jacobi) with
    raw FMI calls from t = 0; returns the plant's outputs at ``stop``. ``inst``: instances
    already initialised (default: fresh ones); ``free``: free them at the end."""
    if inst is None:
        inst = {k: f.instance() for k, f in fmus.items()}
        for k, i in inst.items():
            if not i.c or i.init() != OK:
                raise RuntimeError(f"{k}: instantiate/initialise failed: {i.since(0)}")
    try:
        ctl, act, pl = fmus["controller"], fmus["actuators"], fmus["plant"]
        c2a = [(ctl.vr[n], act.vr[n]) for n in act.vars if n.startswith("z_cmd[")]
        a2p = [(act.vr[n], pl.vr[n]) for n in pl.vars if n.startswith("z[")]
        p2c = [(pl.vr[n], ctl.vr[n]) for n in ctl.vars
               if ctl.vars[n].causality == "input" and n in pl.vars]
        links = [(inst["controller"], inst["actuators"], c2a), (inst["actuators"], inst["plant"], a2p),
                 (inst["plant"], inst["controller"], p2c)]
        from fmpy.fmi2 import fmi2Real, fmi2ValueReference
        arrays = []
        for src, dst, pairs in links:
            n = len(pairs)
            arrays.append((src, dst, (fmi2ValueReference * n)(*[p[0] for p in pairs]),
                           (fmi2ValueReference * n)(*[p[1] for p in pairs]), (fmi2Real * n)(), n))
        n_steps = int(round(stop / h))
        for k in range(n_steps):
            t = k * h
            vals = []
            for src, dst, vs, vd, buf, n in arrays:
                if src.dll.fmi2GetReal(src.c, vs, n, buf) != OK:
                    raise RuntimeError(f"fmi2GetReal failed at t = {t}: {src.since(0)}")
                vals.append(buf[:])
            for (src, dst, vs, vd, buf, n), v in zip(arrays, vals):
                buf[:] = v
                if dst.dll.fmi2SetReal(dst.c, vd, n, buf) != OK:
                    raise RuntimeError(f"fmi2SetReal failed at t = {t}: {dst.since(0)}")
            for name, i in inst.items():
                if i.step(t, (k + 1) * h - t) != OK:
                    raise RuntimeError(f"{name}: fmi2DoStep failed at t = {t}: {i.since(0)}")
        return inst["plant"].get_reals(pl.outputs)[1]
    finally:
        if free:
            for i in inst.values():
                i.terminate()
                i.free()


def misuse_all(fmu: Fmu, kind: str) -> tuple[Instance, list[str]]:
    """One instance taken through one failing call of every kind in :data:`CASES` (each
    refused call leaves it as it was), ending initialised at t = 0 in step mode; returns it
    and the list of calls whose status or message was not the expected one."""
    ctx = _vars(fmu, kind)
    start = {n: float(v.start) for n, v in fmu.vars.items() if v.start is not None}
    bad: list[str] = []
    wrong = fmu.instance(guid="{00000000-0000-0000-0000-000000000000}")
    if wrong.c or "does not match" not in wrong.since(0):
        bad.append("wrong_guid")
    wrong.free()
    i = fmu.instance()
    if not i.c:
        raise RuntimeError(f"{kind}: fmi2Instantiate failed: {i.since(0)}")

    def expect(name, status, *words):
        mark = i.mark()
        got = status() if callable(status) else status
        msg = i.since(mark)
        if got != ERROR or not all(w in msg for w in words):
            bad.append(f"{name}: {STATUS[got] if isinstance(got, int) else got}: {msg}")

    vr_out, vr_in = fmu.vr[ctx["output"]], fmu.vr[ctx["input"]]
    expect("get_before_init", lambda: i.get_reals([vr_out])[0], "before fmi2Enter")
    expect("exit_init_without_enter", i.exit, "fmi2EnterInitializationMode first")
    if i.setup(0.0) != OK or i.enter() != OK:
        bad.append("setup/enter failed")
    expect("set_output_before_init", lambda: i.set(ctx["output"], 0.5), "is an output")
    expect("non_finite_parameter", lambda: i.set(ctx["param"], math.nan), "not finite")
    expect("step_before_init", lambda: i.step(0.0, H), "not allowed in initialization mode")
    expect("enter_init_twice", i.enter, "not allowed")
    if kind == "actuators":
        fz = next(n for n in fmu.vars if n.startswith("fault_z["))
        ft = next(n for n in fmu.vars if n.startswith("fault_time["))
        expect("fault_z_nan", lambda: i.set(fz, math.nan), "fault_z")
        expect("fault_time_nan", lambda: i.set(ft, math.nan), "fault_time")
        expect("fault_time_inf", lambda: i.set(ft, math.inf), "fault_time")
        i.set(ft, -1.0)
        expect("fault_time_negative", i.exit, "fault_time")
        i.set(ft, 0.0)
    name, value = ctx["bad_param"]
    i.set(name, value)
    expect("rejected_parameter_at_init", i.exit, name, "still in initialization mode")
    if i.set(name, start[name]) != OK or i.exit() != OK:
        bad.append(f"exitInit after fixing {name} failed: {i.since(0)}")
    expect("set_fixed_parameter_after_init", lambda: i.set(ctx["param"], 0.5), "fixed parameter")
    expect("set_output", lambda: i.set(ctx["output"], 0.5), "is an output")
    for label, v in (("nan_input", math.nan), ("inf_input", -math.inf), ("absurd_input", 1e308),
                     ("absurd_negative_input", -1e308)):
        expect(label, lambda v=v: i.set_vr(vr_in, v), ctx["input"])
    for label, h in (("step_size_zero", 0.0), ("step_size_negative", -H), ("step_size_inf", math.inf),
                     ("step_size_nan", math.nan)):
        expect(label, lambda h=h: i.step(0.0, h), "must be finite and > 0")
    expect("step_not_continuing", lambda: i.step(0.05, H), "expected a step starting at t = 0")
    expect("unknown_value_reference", lambda: i.get_reals([10 ** 6])[0], "unknown value reference")
    expect("set_unknown_value_reference", lambda: i.set_vr(10 ** 6, 0.0), "unknown value reference")
    expect("wrong_type", lambda: i.get_ints([vr_out])[0], "is a Real")
    expect("boolean_access", lambda: i.dll.fmi2SetBoolean(i.c, (ctypes.c_uint * 1)(0), 1, (ctypes.c_int * 1)(1)),
           "no variable")
    expect("setup_after_init", lambda: i.setup(5.0), "not allowed")
    expect("directional_derivative", lambda: i.dll.fmi2GetDirectionalDerivative(i.c, None, 0, None, 0, None, None),
           "not provided")
    expect("cancel_step", lambda: i.dll.fmi2CancelStep(i.c), "synchronous")
    # FMU state: get at t = 0, step, restore: back at t = 0 for the run that follows
    from fmpy.fmi2 import fmi2FMUstate
    st = fmi2FMUstate()
    s = [i.dll.fmi2GetFMUstate(i.c, ctypes.byref(st)), i.step(0.0, H), i.dll.fmi2SetFMUstate(i.c, st),
         i.dll.fmi2FreeFMUstate(i.c, ctypes.byref(st))]
    if max(s) != OK:
        bad.append(f"fmu_state: {s}: {i.since(0)}")
    return i, bad


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def memory_per_cycle(path, cycles: int = 1000, warmup: int = 100) -> float:
    """Resident memory growth in bytes per fmi2Instantiate / SetupExperiment / Enter / Exit /
    DoStep / FreeInstance cycle of one FMU, measured after ``warmup`` cycles (allocator
    pools and caches filled) over ``cycles`` more, with the binary loaded once."""
    import gc

    fmu = Fmu(path)
    keep = fmu.instance()  # keeps the library loaded; its dll makes the raw calls
    dll, cb = keep.dll, keep.cb
    uri = Path(fmu.dir, "resources").as_uri().encode()
    guid = fmu.md.guid.encode()

    def cycle():
        c = dll.fmi2Instantiate(b"mem", 1, guid, uri, ctypes.byref(cb), 0, 0)
        s = [dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0), dll.fmi2EnterInitializationMode(c),
             dll.fmi2ExitInitializationMode(c), dll.fmi2DoStep(c, 0.0, 0.1, 1), dll.fmi2Terminate(c)]
        dll.fmi2FreeInstance(c)
        if not c or max(s) != OK:
            raise RuntimeError(f"cycle failed: {s}: {keep.since(0)}")

    try:
        for _ in range(warmup):
            cycle()
        gc.collect()
        before = _rss()
        for _ in range(cycles):
            cycle()
        gc.collect()
        return (_rss() - before) / cycles
    finally:
        keep.free()
        fmu.close()
