"""Per-step master overhead at the S(5,6)/20-object interface size (124 reals each way).

Builds a pass-through oracle FMU and measures, in one run: one transfer (get 124 outputs + set
124 inputs) through FmuComponent's prebuilt arrays, fmpy's getReal/setReal and ArrayComponent,
then whole ticks source -> pass-through -> sink. Run: .venv/bin/python benchmarks/bench_master_overhead.py
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator.cosim.component import ArrayComponent  # noqa: E402
from orchestrator.cosim.fmu_component import FmuComponent  # noqa: E402
from orchestrator.cosim.master import CosimConfig, Cosimulation  # noqa: E402

N = 124
U = [f"u[{i + 1}]" for i in range(N)]
Y = [f"y[{i + 1}]" for i in range(N)]


class FmpyFmuComponent(FmuComponent):
    """Same FMU, transfers through fmpy's own getReal/setReal (arrays rebuilt per call)."""

    def resolve_inputs(self, names):
        return [self._vars[n].valueReference for n in names]

    def resolve_outputs(self, names):
        return [self._vars[n].valueReference for n in names]

    def set_inputs(self, handle, values):
        self._fmu.setReal(handle, values.tolist())

    def get_outputs(self, handle):
        return np.array(self._fmu.getReal(handle))


class ArrayPassthrough(ArrayComponent):
    inputs, outputs = U, Y

    def step(self, t, h):
        self.y[:] = self.u


class Source(ArrayComponent):
    outputs = Y

    def initialize(self, start_time, stop_time):
        self.y[:] = np.arange(N, dtype=float)

    def step(self, t, h):
        pass


class Sink(ArrayComponent):
    inputs = U

    def step(self, t, h):
        pass


def best_us(fn, reps: int, repeat: int = 5) -> float:
    """Best of ``repeat`` runs of ``reps`` calls, in microseconds per call."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        best = min(best, time.perf_counter() - t0)
    return best / reps * 1e6


def transfer_us(comp, reps: int) -> float:
    hin, hout = comp.resolve_inputs(U), comp.resolve_outputs(Y)
    comp.setup(0.0, None)
    try:
        return best_us(lambda: comp.set_inputs(hin, comp.get_outputs(hout)), reps)
    finally:
        comp.terminate()


def raw_variants_us(fmu_path: Path, reps: int) -> tuple[float, float]:
    """fmpy's wrapped fmi2GetReal/fmi2SetReal vs the bare ctypes functions, same arrays."""
    comp = FmuComponent(fmu_path, name="p")
    hin, hout = comp.resolve_inputs(U), comp.resolve_outputs(Y)
    comp.setup(0.0, None)
    fmu, c = comp._fmu, comp._fmu.component
    try:
        def wrapped():
            fmu.fmi2GetReal(c, hout.vr, hout.n, hout.buf)
            hin.array[:] = hout.array
            fmu.fmi2SetReal(c, hin.vr, hin.n, hin.buf)
        get, put = fmu.dll.fmi2GetReal, fmu.dll.fmi2SetReal

        def bare():
            get(c, hout.vr, hout.n, hout.buf)
            hin.array[:] = hout.array
            put(c, hin.vr, hin.n, hin.buf)
        return best_us(wrapped, reps), best_us(bare, reps)
    finally:
        comp.terminate()


def tick_us(middle, ticks: int) -> float:
    comps = [Source("src"), middle, Sink("dst")]
    conns = [(f"src.{y}", f"p.{u}") for y, u in zip(Y, U)]
    conns += [(f"p.{y}", f"dst.{u}") for y, u in zip(Y, U)]
    cs = Cosimulation(comps, conns, CosimConfig(0.001, ticks * 0.001))
    cs.setup()
    try:
        cs.step_ticks(ticks // 10)  # warm-up
        t0 = time.perf_counter()
        cs.step_ticks(ticks - ticks // 10)
        dt = time.perf_counter() - t0
    finally:
        cs.close()
    return dt / (ticks - ticks // 10) * 1e6


def do_step_us(fmu_path: Path, reps: int) -> float:
    comp = FmuComponent(fmu_path, name="p")
    comp.setup(0.0, None)
    k = iter(range(10**9))
    try:
        return best_us(lambda: comp.do_step(next(k) * 0.001, 0.001), reps)
    finally:
        comp.terminate()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5000, help="calls per timing (best of 5)")
    ap.add_argument("--ticks", type=int, default=20000, help="ticks per co-simulation timing")
    args = ap.parse_args(argv)
    from pythonfmu.builder import FmuBuilder
    with tempfile.TemporaryDirectory(prefix="morphsurf_bench_") as tmp:
        fmu_path = FmuBuilder.build_FMU(ROOT / "tests" / "oracle_fmus" / "oracle_passthrough.py",
                                        dest=tmp, needsExecutionTool=False)
        fast = transfer_us(FmuComponent(fmu_path, name="p"), args.reps)
        slow = transfer_us(FmpyFmuComponent(fmu_path, name="p"), args.reps)
        arr = transfer_us(ArrayPassthrough("p"), args.reps)
        wrapped, bare = raw_variants_us(fmu_path, args.reps)
        step = do_step_us(fmu_path, args.reps)
        t_fast = tick_us(FmuComponent(fmu_path, name="p"), args.ticks)
        t_slow = tick_us(FmpyFmuComponent(fmu_path, name="p"), args.ticks)
        t_arr = tick_us(ArrayPassthrough("p"), args.ticks)

    print(f"one transfer = get {N} outputs + set {N} inputs (best of 5 x {args.reps})")
    print(f"  FmuComponent (prebuilt arrays, bare ctypes) {fast:8.2f} us")
    print(f"  fmpy getReal/setReal                        {slow:8.2f} us   "
          f"{slow / fast:5.2f}x the fast path")
    print(f"  ArrayComponent in-process                   {arr:8.2f} us")
    print(f"  (prebuilt arrays via fmpy's fmi2GetReal/fmi2SetReal wrappers {wrapped:.2f} us, "
          f"bare ctypes {bare:.2f} us)")
    print(f"  pass-through FMU fmi2DoStep alone           {step:8.2f} us")
    print(f"tick = source -> pass-through -> sink, 2 grouped transfers of {N} "
          f"({args.ticks} ticks)")
    print(f"  pass-through as FmuComponent                {t_fast:8.2f} us/tick  "
          f"{t_fast / t_arr:5.2f}x in-process")
    print(f"  pass-through as FMU via fmpy getReal/setReal {t_slow:7.2f} us/tick  "
          f"{t_slow / t_arr:5.2f}x in-process")
    print(f"  pass-through as ArrayComponent              {t_arr:8.2f} us/tick  (floor)")


if __name__ == "__main__":
    main()
