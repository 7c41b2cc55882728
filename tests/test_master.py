"""The co-simulation master on tiny oracle FMUs (built here with pythonfmu) and in-process twins.

Every expected sequence is written out; comparisons are exact (bit-for-bit) unless stated.
Grid used throughout: base step 0.1 s, 7 ticks (stop 0.7 s), decimations 1, 2, 3 together.
"""
from __future__ import annotations

import csv
import io
from pathlib import Path

import pytest

from orchestrator.cosim.component import ArrayComponent
from orchestrator.cosim.errors import ConfigError, MorphsurfError, StepError, UnknownVariableError
from orchestrator.cosim.fmu_component import FmuComponent
from orchestrator.cosim.master import Connection, CosimConfig, Cosimulation, split_name
from orchestrator.cosim.observers import CsvRecorder, MemoryRecorder, Observer, ProgressBar

ORACLES = Path(__file__).parent / "oracle_fmus"
H = 0.1
STOP = 0.7  # 7 ticks: the last macro steps of d = 2 (tick 6) and d = 3 (tick 6) are not taken


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    from pythonfmu.builder import FmuBuilder
    out = tmp_path_factory.mktemp("oracle_fmus")
    return {name: FmuBuilder.build_FMU(ORACLES / f"oracle_{name}.py", dest=out,
                                       needsExecutionTool=False)
            for name in ("dahlquist", "counter", "feedthrough")}


def powers(n, base=0.9):
    """[1, 0.9, 0.9*0.9, ...] by repeated multiplication, as the Euler loop computes it."""
    p = [1.0]
    for _ in range(n):
        p.append(p[-1] * base)
    return p


P = powers(8)


# -- in-process twins of the oracle FMUs (same arithmetic, same variable names) -----------------
class ArrayDahlquist(ArrayComponent):
    outputs = ["x"]
    parameters = {"k": 1.0, "dt": 0.1, "x0": 1.0}

    def initialize(self, start_time, stop_time):
        self.y[0] = self.params["x0"]

    def step(self, t, h):
        factor = 1.0 - self.params["k"] * self.params["dt"]
        x = self.y[0]
        for _ in range(round(h / self.params["dt"])):
            x = x * factor
        self.y[0] = x


class ArrayCounter(ArrayComponent):
    outputs = ["n", "t_start", "h"]
    parameters = {"fail_at": 0}

    def initialize(self, start_time, stop_time):
        self.y[:] = [0.0, -1.0, 0.0]

    def step(self, t, h):
        if self.params["fail_at"] > 0 and self.y[0] + 1 >= self.params["fail_at"]:
            raise RuntimeError("told to fail")
        self.y[:] = [self.y[0] + 1.0, t, h]


class ArrayFeedthrough(ArrayComponent):
    inputs = ["u[1]", "u[2]", "u[3]", "obj[1].x"]
    outputs = ["y[1]", "y[2]", "y[3]", "obj[1].v"]

    def step(self, t, h):
        self.y[:] = self.u


class Interrupter(ArrayComponent):
    """Raises KeyboardInterrupt in its step at tick ``at`` (as Ctrl-C would)."""
    outputs = ["k"]

    def __init__(self, name, at, exc=KeyboardInterrupt):
        super().__init__(name)
        self.at, self.exc = at, exc

    def step(self, t, h):
        if round(t / H) == self.at:
            raise self.exc("stop here")
        self.y[0] += 1


class StatusSpy(Observer):
    def __init__(self):
        self.calls = []

    def on_start(self, cosim):
        self.calls.append(("start", cosim.tick, cosim.time))

    def on_tick(self, k, t):
        self.calls.append(("tick", k, t))

    def on_end(self, cosim, status):
        self.calls.append(("end", cosim.tick, status))


def make(kind, fmus, name, cls):
    return FmuComponent(fmus[kind], name=name) if cls is None else cls(name)


def multirate(fmus, in_process=False):
    """Dahlquist and counter at decimations 1, 2, 3 in one co-simulation."""
    dq = ArrayDahlquist if in_process else None
    ct = ArrayCounter if in_process else None
    comps = [make("dahlquist", fmus, f"x{d}", dq) for d in (1, 2, 3)]
    comps += [make("counter", fmus, f"c{d}", ct) for d in (1, 2, 3)]
    dec = {f"x{d}": d for d in (1, 2, 3)} | {f"c{d}": d for d in (1, 2, 3)}
    names = [f"x{d}.x" for d in (1, 2, 3)] + [f"c{d}.{v}" for d in (1, 2, 3)
                                             for v in ("n", "t_start", "h")]
    rec = MemoryRecorder(names)
    Cosimulation(comps, [], CosimConfig(H, STOP, decimation=dec), [rec]).run()
    return rec


# Recorded value at tick k = state after all steps starting before tick k. A component with
# decimation d that stepped at tick j shows its t_{j+d} value from tick j+1 on.
EXPECTED_X = {
    1: [P[0], P[1], P[2], P[3], P[4], P[5], P[6], P[7]],
    2: [P[0], P[2], P[2], P[4], P[4], P[6], P[6], P[6]],  # steps at 0, 2, 4; not 6 (6+2 > 7)
    3: [P[0], P[3], P[3], P[3], P[6], P[6], P[6], P[6]],  # steps at 0, 3; not 6 (6+3 > 7)
}
EXPECTED_N = {
    1: [0, 1, 2, 3, 4, 5, 6, 7],
    2: [0, 1, 1, 2, 2, 3, 3, 3],
    3: [0, 1, 1, 1, 2, 2, 2, 2],
}
# t_start: the start time the master passed, t_j = 0.0 + j * 0.1 (start value -1 before a step)
EXPECTED_T = {
    1: [-1.0] + [j * 0.1 for j in range(7)],
    2: [-1.0, 0.0, 0.0, 2 * 0.1, 2 * 0.1, 4 * 0.1, 4 * 0.1, 4 * 0.1],
    3: [-1.0, 0.0, 0.0, 0.0, 3 * 0.1, 3 * 0.1, 3 * 0.1, 3 * 0.1],
}
EXPECTED_H = {d: [0.0] + [d * 0.1] * 7 for d in (1, 2, 3)}


@pytest.mark.parametrize("in_process", [False, True], ids=["fmu", "in-process"])
def test_multirate_exact_sequences(fmus, in_process):
    rec = multirate(fmus, in_process)
    # time column: t_k = 0.0 + k * 0.1 exactly (computed from k, not accumulated)
    assert rec.time.tolist() == [k * 0.1 for k in range(8)]
    for d in (1, 2, 3):
        assert rec[f"x{d}.x"].tolist() == EXPECTED_X[d], d  # exact: 0.9**n by multiplication
        assert rec[f"c{d}.n"].tolist() == EXPECTED_N[d], d
        assert rec[f"c{d}.t_start"].tolist() == EXPECTED_T[d], d
        assert rec[f"c{d}.h"].tolist() == EXPECTED_H[d], d


def test_in_process_twin_is_bit_identical_to_fmu(fmus):
    a, b = multirate(fmus, in_process=False), multirate(fmus, in_process=True)
    assert a.values.tobytes() == b.values.tobytes()  # tolerance: none, bit for bit
    assert a.time.tobytes() == b.time.tobytes()


def test_deterministic(fmus):
    a, b = multirate(fmus), multirate(fmus)
    assert a.values.tobytes() == b.values.tobytes()


def chain(fmus, method, d_src, d_dst, order=("cnt", "ft"), in_process=False):
    cnt = ArrayCounter("cnt") if in_process else FmuComponent(fmus["counter"], name="cnt")
    ft = ArrayFeedthrough("ft") if in_process else FmuComponent(fmus["feedthrough"], name="ft")
    rec = MemoryRecorder(["cnt.n", "ft.y[1]", "ft.y[2]", "ft.obj[1].v"])
    cfg = CosimConfig(H, STOP, decimation={"cnt": d_src, "ft": d_dst}, order=list(order),
                      method=method)
    conns = [Connection("cnt.n", "ft.u[1]"),
             Connection("cnt.h", "ft.u[2]"),
             Connection("cnt.t_start", "ft.obj[1].x")]
    Cosimulation([cnt, ft], conns, cfg, [rec]).run()
    return rec


# (method, d_src, d_dst, order) -> ft.y[1] at ticks 0..7 (ft copies its inputs in doStep)
CHAIN_CASES = {
    # same rate: Gauss-Seidel passes n within the tick, Jacobi lags one tick
    ("gauss-seidel", 1, 1, ("cnt", "ft")): [0, 1, 2, 3, 4, 5, 6, 7],
    ("jacobi", 1, 1, ("cnt", "ft")): [0, 0, 1, 2, 3, 4, 5, 6],
    # Gauss-Seidel with the consumer first behaves like Jacobi
    ("gauss-seidel", 1, 1, ("ft", "cnt")): [0, 0, 1, 2, 3, 4, 5, 6],
    # slow consumer (steps at 0, 3): sees n after (GS) or before (Jacobi) the producer's step
    ("gauss-seidel", 1, 3, ("cnt", "ft")): [0, 1, 1, 1, 4, 4, 4, 4],
    ("jacobi", 1, 3, ("cnt", "ft")): [0, 0, 0, 0, 3, 3, 3, 3],
    # slow producer (steps at 0, 3 -> n = 1, 2): held between its steps
    ("gauss-seidel", 3, 1, ("cnt", "ft")): [0, 1, 1, 1, 2, 2, 2, 2],
    ("jacobi", 3, 1, ("cnt", "ft")): [0, 0, 1, 1, 1, 2, 2, 2],
}


@pytest.mark.parametrize("in_process", [False, True], ids=["fmu", "in-process"])
@pytest.mark.parametrize("case", list(CHAIN_CASES), ids=lambda c: f"{c[0]}-d{c[1]}{c[2]}-{c[3][0]}")
def test_feedthrough_chain(fmus, case, in_process):
    method, d_src, d_dst, order = case
    rec = chain(fmus, method, d_src, d_dst, order, in_process)
    assert rec["ft.y[1]"].tolist() == CHAIN_CASES[case]  # exact
    # the grouped transfer moves all three connections together: h and t_start ride along
    n_seen = rec["ft.y[1]"]
    h_seen, t_seen = rec["ft.y[2]"], rec["ft.obj[1].v"]
    assert h_seen.tolist() == [0.0 if n == 0 else d_src * 0.1 for n in n_seen]
    # ft's start value 0.0 at tick 0; cnt's start value -1.0 if ft copied it before cnt stepped
    assert t_seen.tolist() == [0.0] + [-1.0 if n == 0 else (n - 1) * d_src * 0.1
                                       for n in n_seen[1:]]


def test_jacobi_and_gauss_seidel_differ_by_exactly_one_tick(fmus):
    gs, ja = chain(fmus, "gauss-seidel", 1, 1), chain(fmus, "jacobi", 1, 1)
    assert gs["cnt.n"].tolist() == ja["cnt.n"].tolist() == list(range(8))  # producer unaffected
    assert ja["ft.y[1]"][1:].tolist() == gs["ft.y[1]"][:-1].tolist()  # exact shift by one tick


def test_unknown_variable_names_are_reported(fmus):
    cnt = FmuComponent(fmus["counter"], name="cnt")
    ft = FmuComponent(fmus["feedthrough"], name="ft")
    cs = Cosimulation([cnt, ft], [("cnt.n", "ft.u[4]")], CosimConfig(H, STOP))
    with pytest.raises(UnknownVariableError) as err:
        cs.run()
    assert (err.value.component, err.value.name) == ("ft", "u[4]")
    assert "'ft'" in str(err.value) and "'u[4]'" in str(err.value) and "'u[1]'" in str(err.value)
    assert cnt._fmu is None and ft._fmu is None  # failed before anything was instantiated

    cs = Cosimulation([cnt, ft], [("cnt.count", "ft.u[1]")], CosimConfig(H, STOP))
    with pytest.raises(UnknownVariableError, match=r"'cnt' has no variable 'count'"):
        cs.setup()
    with pytest.raises(UnknownVariableError, match=r"did you mean 'fail_at'"):
        FmuComponent(fmus["counter"], name="c").set_parameters({"fail_ad": 3})
    with pytest.raises(UnknownVariableError, match=r"'arr' has no variable 'u\[7\]'"):
        ArrayFeedthrough("arr").resolve_inputs(["u[1]", "u[7]"])
    with pytest.raises(ConfigError, match="no component named 'cnd'"):
        Cosimulation([cnt, ft], [("cnd.n", "ft.u[1]")], CosimConfig(H, STOP)).setup()
    with pytest.raises(UnknownVariableError, match="'ft' has no variable 'y'"):
        Cosimulation([ft], [], CosimConfig(H, STOP)).read(["ft.y"])


def test_configuration_errors(fmus):
    ft = ArrayFeedthrough("ft")
    c = ArrayCounter("cnt")
    with pytest.raises(ConfigError, match=r"ft.u\[1\] is connected twice"):
        Cosimulation([c, ft], [("cnt.n", "ft.u[1]"), ("cnt.h", "ft.u[1]")],
                     CosimConfig(H, STOP)).setup()
    with pytest.raises(ConfigError, match="integer multiple"):
        Cosimulation([c], [], CosimConfig(0.3, 1.0))
    Cosimulation([c], [], CosimConfig(0.1, 0.7 + 1e-12))  # within 1e-9 relative: accepted
    with pytest.raises(ConfigError, match="integer >= 1"):
        Cosimulation([c], [], CosimConfig(H, STOP, decimation={"cnt": 0}))
    with pytest.raises(ConfigError, match="integer >= 1"):
        Cosimulation([c], [], CosimConfig(H, STOP, decimation={"cnt": 2.0}))
    with pytest.raises(ConfigError, match="every component exactly once"):
        Cosimulation([c, ft], [], CosimConfig(H, STOP, order=["cnt"]))
    with pytest.raises(ConfigError, match="method"):
        Cosimulation([c], [], CosimConfig(H, STOP, method="newton"))
    with pytest.raises(ConfigError, match="component.variable"):
        Connection("cnt", "ft.u[1]")
    assert split_name("plant.obj[4].x") == ("plant", "obj[4].x")  # split on the first dot


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


@pytest.mark.parametrize("in_process", [False, True], ids=["fmu", "in-process"])
def test_step_error_stops_run_and_csv_is_complete(fmus, tmp_path, in_process):
    cnt = ArrayCounter("cnt") if in_process else FmuComponent(fmus["counter"], name="cnt")
    cnt.set_parameters({"fail_at": 4})  # steps at ticks 0, 1, 2 give n = 1, 2, 3; tick 3 fails
    x = FmuComponent(fmus["dahlquist"], name="x")
    path = tmp_path / "run.csv"
    spy = StatusSpy()
    rec = CsvRecorder(path, ["cnt.n", "x.x"], flush_seconds=3600.0)  # only the final flush
    cs = Cosimulation([x, cnt], [], CosimConfig(H, STOP), [rec, spy])
    with pytest.raises(StepError) as err:
        cs.run()
    assert err.value.component == "cnt" and err.value.t == 3 * 0.1
    if not in_process:
        assert "returned discard" in str(err.value) and "told to fail at n = 4" in str(err.value)
    rows = read_csv(path)
    assert rows[0] == ["time", "cnt.n", "x.x"]
    # ticks 0..3 are complete (x stepped at tick 3 before cnt failed, but tick 3 never ended)
    assert [[float(v) for v in r] for r in rows[1:]] == [
        [k * 0.1, float(k), P[k]] for k in range(4)]  # exact: repr() round-trips
    assert spy.calls[-1] == ("end", 3, "error")
    assert x._fmu is None and cs.status == "error"  # components terminated


def test_keyboard_interrupt_leaves_valid_csv(fmus, tmp_path):
    path = tmp_path / "run.csv"
    spy = StatusSpy()
    x = FmuComponent(fmus["dahlquist"], name="x")
    cs = Cosimulation([x, Interrupter("stop", at=5)], [], CosimConfig(H, STOP),
                      [CsvRecorder(path, ["x.x", "stop.k"], every=2), spy])
    with pytest.raises(KeyboardInterrupt):
        cs.run()
    rows = read_csv(path)
    assert [[float(v) for v in r] for r in rows[1:]] == [
        [0.0, P[0], 0.0], [2 * 0.1, P[2], 2.0], [4 * 0.1, P[4], 4.0]]  # every=2: ticks 0, 2, 4
    assert spy.calls[-1] == ("end", 5, "interrupted")
    assert x._fmu is None


def test_csv_streams_rows_while_running(fmus, tmp_path):
    path = tmp_path / "stream.csv"

    class CsvPeek(ArrayComponent):
        outputs = ["rows"]

        def step(self, t, h):  # count the data rows on disk at this tick
            self.y[0] = len(read_csv(path)) - 1

    peek = CsvPeek("peek")
    rec = MemoryRecorder(["peek.rows"])
    Cosimulation([peek], [], CosimConfig(H, STOP),
                 [CsvRecorder(path, ["peek.rows"], flush_seconds=0.0), rec]).run()
    # at its step in tick k the rows of ticks 0..k are on disk; shown from tick k+1
    assert rec["peek.rows"].tolist() == [0.0] + [float(k + 1) for k in range(7)]
    assert len(read_csv(path)) == 1 + 8


def test_observer_calls_and_incremental_stepping(fmus):
    spy = StatusSpy()
    x = FmuComponent(fmus["dahlquist"], name="x")
    with Cosimulation([x], [], CosimConfig(H, STOP), [spy]) as cs:
        assert cs.read(["x.x"]).tolist() == [P[0]]
        assert cs.step_ticks(3) == 3
        assert cs.tick == 3 and cs.time == 3 * 0.1
        assert cs.read(["x.x", "x.k"]).tolist() == [P[3], 1.0]  # locals/parameters readable
        assert cs.step_ticks(100) == 4  # never past the stop tick
    assert spy.calls == ([("start", 0, 0.0)] + [("tick", k, k * 0.1) for k in range(1, 8)]
                         + [("end", 7, "completed")])
    assert x._fmu is None


def test_parameters_and_unconnected_inputs(fmus):
    x = FmuComponent(fmus["dahlquist"], name="x")
    x.set_parameters({"x0": 2.0, "k": 5.0})  # factor 1 - 5 * 0.1 = 0.5 exactly
    ft = FmuComponent(fmus["feedthrough"], name="ft")
    ft.set_parameters({"u[3]": 4.25})  # an unconnected input keeps its start value
    rec = MemoryRecorder(["x.x", "ft.y[3]", "ft.y[1]"])
    Cosimulation([x, ft], [("x.x", "ft.u[1]")], CosimConfig(H, 0.3), [rec]).run()
    assert rec["x.x"].tolist() == [2.0, 1.0, 0.5, 0.25]
    assert rec["ft.y[3]"].tolist() == [0.0, 4.25, 4.25, 4.25]
    assert rec["ft.y[1]"].tolist() == [0.0, 1.0, 0.5, 0.25]  # Gauss-Seidel, x first


def test_recorder_sampling_every(fmus):
    rec = MemoryRecorder(["x.x"], every=3)
    Cosimulation([ArrayDahlquist("x")], [], CosimConfig(H, STOP), [rec]).run()
    assert rec.time.tolist() == [0.0, 3 * 0.1, 6 * 0.1]
    assert rec["x.x"].tolist() == [P[0], P[3], P[6]]


def test_progress_bar():
    out = io.StringIO()
    Cosimulation([ArrayDahlquist("x")], [], CosimConfig(H, STOP),
                 [ProgressBar(min_seconds=0.0, stream=out, force=True, interval=0.0)]).run()
    last = out.getvalue().rsplit("\r", 1)[-1]
    assert last.startswith("100.0%") and "t = 0.700 s" in last and last.endswith("completed\n")
    quiet = io.StringIO()  # not a TTY and not forced: nothing
    Cosimulation([ArrayDahlquist("x")], [], CosimConfig(H, STOP),
                 [ProgressBar(min_seconds=0.0, stream=quiet, interval=0.0)]).run()
    assert quiet.getvalue() == ""


def test_progress_reporter_lines_in_place_and_silent():
    """The one progress reporter (cosim.progress) behind the run's bar, the sweeps' runs, the
    stability map and the HIL line: off a terminal a new line when due (here every update) and
    no repeat at the end; in place, a redraw per update and the last line ended; with no
    interval off a terminal, nothing. Reference: the lines written out by hand."""
    from orchestrator.cosim.progress import Progress, runs
    out = io.StringIO()
    p = runs("sweep", 3, out, every=0.0)
    p.update(1)
    p.update(1, failed=1)
    p.close()
    lines = out.getvalue().splitlines()
    assert [ln.split(", ")[:2] for ln in lines] == [["sweep: 1/3 done", "0 failed"], ["sweep: 2/3 done", "1 failed"]]
    assert all("runs/s, ETA" in ln and ln.endswith("s elapsed") for ln in lines)
    live = io.StringIO()
    q = Progress(lambda p: f"{p.done}/{p.total}", 2, live, in_place=True)
    q.update(1)
    q.update(1)
    q.close(" ok")
    assert live.getvalue() == "\r1/2\r2/2\r2/2 ok\n"
    quiet = io.StringIO()
    r = runs("x", 2, quiet, every=None)
    r.update(2)
    r.close()
    assert quiet.getvalue() == ""


def test_fmu_component_errors(fmus):
    x = FmuComponent(fmus["dahlquist"], name="x")
    x.setup(0.0, 1.0)
    try:
        with pytest.raises(StepError, match="not a multiple of dt"):  # the FMU's log message
            x.do_step(0.0, 0.15)
    finally:
        x.terminate()
        x.terminate()  # idempotent
    with pytest.raises(ConfigError, match="only Real"):
        FmuComponent(fmus["counter"], name="c").resolve_outputs(["fail_at"])
    with pytest.raises(ConfigError, match="cannot be used as an input"):
        FmuComponent(fmus["counter"], name="c").resolve_inputs(["n"])
    with pytest.raises(ConfigError, match="Integer"):
        FmuComponent(fmus["counter"], name="c").set_parameters({"fail_at": 2.5})
    assert isinstance(StepError("a", 0.0, "m"), (MorphsurfError, RuntimeError))
    assert issubclass(UnknownVariableError, KeyError) and issubclass(ConfigError, ValueError)


def test_fmu_log_messages_reach_their_own_instance(fmus):
    # fmpy's C logger proxy has one global target: messages must still land per instance
    a = FmuComponent(fmus["counter"], name="a")
    b = FmuComponent(fmus["counter"], name="b")
    a.set_parameters({"fail_at": 2})
    b.set_parameters({"fail_at": 3})
    a.setup(0.0, None)
    b.setup(0.0, None)
    try:
        a.do_step(0.0, H)
        b.do_step(0.0, H)
        b.do_step(H, H)
        with pytest.raises(StepError, match="fail at n = 2"):
            a.do_step(H, H)
        with pytest.raises(StepError, match="fail at n = 3"):
            b.do_step(2 * H, H)
        assert [m for _, m in a.messages if "fail" in m] == ["oracle counter told to fail at n = 2"]
        assert [m for _, m in b.messages if "fail" in m] == ["oracle counter told to fail at n = 3"]
    finally:
        a.terminate()
        b.terminate()
