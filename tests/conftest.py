"""Shared fixtures of the model-core and FMU tests (issue 2): reference structures, FMUs built
once per session, CSV inputs for fmpy, and a process-lifetime FMU logger."""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np
import pytest

from hardware.prototype import load_prototype

#: the T-shaped prototype: C(1,2), C(2,2), C(3,2) in a row and C(2,1) below the middle
#: (mask[I-1][J-1], from the one definition in hardware/prototype.toml)
T_MASK = load_prototype().mask.tolist()

#: the four reference structures of issue 2 (docs/scenarios.md), by name
STRUCTURES = {
    "S56": {"n": 5, "m": 6, "objects": 20,
            "params": {"W": 2.0, "L": 2.0, "stroke": 1.0, "Ir": 3, "Jr": 1, "law": "wave"}},
    "S1_10": {"n": 1, "m": 10, "objects": 10,
              "params": {"W": 2.0, "L": 2.0, "stroke": 1.0, "Ir": 1, "Jr": 10}},
    "S11": {"n": 1, "m": 1, "objects": 1,
            "params": {"W": 1.0, "L": 1.0, "stroke": 1.0, "law": "single_cell"}},
    "T": {"n": 3, "m": 2, "objects": 3, "mask": T_MASK,
          "exits": [{"I": 2, "J": 1, "side": "S", "lo": 0.25, "hi": 0.75}],
          "params": {"W": 0.25, "L": 0.25, "stroke": 0.1, "Ir": 2, "Jr": 1,
                     "law": "distributed", "length_unit": "m"}},
}
# length_unit is a structure key, not a parameter
STRUCTURES["T"]["params"].pop("length_unit")


@pytest.fixture(scope="session")
def fmu_paths(tmp_path_factory):
    """kind, structure name -> FMU path; each FMU is built once per session, on first use."""
    from fmus.build import build_fmu

    root = tmp_path_factory.mktemp("fmus")
    cache: dict[tuple[str, str], Path] = {}

    def get(kind: str, name: str) -> Path:
        key = (kind, name)
        if key not in cache:
            cache[key] = build_fmu(kind, STRUCTURES[name], root / name)
        return cache[key]

    return get


def write_input_csv(path: Path, times, columns: dict[str, np.ndarray]) -> np.ndarray:
    """Write a CSV file (``time`` + one column per input) and read it back with
    fmpy.util.read_csv.

    fmpy's read_csv splits the header on every comma, so structured names such as
    ``z[1,2]`` are written with ';' for ',' and renamed after reading.
    """
    from fmpy.util import read_csv

    names = list(columns)
    data = np.column_stack([np.asarray(times, float)] + [np.asarray(columns[n], float) for n in names])
    with open(path, "w") as f:
        f.write(",".join(["time"] + [n.replace(",", ";") for n in names]) + "\n")
        for row in data:
            f.write(",".join(repr(float(v)) for v in row) + "\n")
    sig = read_csv(path)
    sig.dtype.names = [n.replace(";", ",") for n in sig.dtype.names]
    return sig


def comm_grid(h: float, n_steps: int):
    """Communication points and step sizes exactly as fmpy.simulate_fmu computes them
    (t_k = start + k·h, step t_{k+1} - t_k) for start 0."""
    t = np.array([k * h for k in range(n_steps + 1)])
    return t, np.diff(t)


# --- a logger that lives as long as the process ------------------------------------------------
# fmpy's logger proxy keeps ONE global target; a callback freed while it is the target would
# crash the next message of any instance, so this one is never freed (see orchestrator).
LOG: list[tuple[int, str]] = []


def _collect(env, instance_name, status, category, message):
    LOG.append((int(status), message.decode() if isinstance(message, bytes) else str(message)))


_LOGGER_FN = None
_CALLBACKS = None
_KEEP: list = []


def instantiate_slave(fmu_path: Path, tmp_dir: Path):
    """A fresh extraction of ``fmu_path`` instantiated as fmpy FMU2Slave with logging on and
    the process-lifetime logger; returns (fmu, model_description)."""
    global _LOGGER_FN, _CALLBACKS
    from fmpy import calloc, extract, free, read_model_description
    from fmpy.fmi2 import (
        FMU2Slave,
        fmi2CallbackAllocateMemoryTYPE,
        fmi2CallbackFreeMemoryTYPE,
        fmi2CallbackFunctions,
        fmi2CallbackLoggerTYPE,
    )
    from fmpy.logging import addLoggerProxy

    if _CALLBACKS is None:
        _LOGGER_FN = fmi2CallbackLoggerTYPE(_collect)
        _CALLBACKS = fmi2CallbackFunctions()
        _CALLBACKS.logger = _LOGGER_FN
        alloc, release = fmi2CallbackAllocateMemoryTYPE(calloc), fmi2CallbackFreeMemoryTYPE(free)
        _KEEP.extend((alloc, release))
        _CALLBACKS.allocateMemory = alloc
        _CALLBACKS.freeMemory = release
    addLoggerProxy(ctypes.byref(_CALLBACKS))
    md = read_model_description(str(fmu_path))
    unzip = extract(str(fmu_path), str(tmp_dir))
    fmu = FMU2Slave(guid=md.guid, modelIdentifier=md.coSimulation.modelIdentifier,
                    unzipDirectory=unzip, instanceName="test")
    fmu.instantiate(callbacks=_CALLBACKS, loggingOn=True)
    return fmu, md




# --- a real Dask cluster: `dask scheduler` and two `dask worker` processes -------------------------
@pytest.fixture
def dask_processes(tmp_path):
    """`dask scheduler` and two single-threaded `dask worker` processes on 127.0.0.1 with
    ephemeral ports, each in a session of its own (so a signal to a test's sweep does not reach
    them); returns (address, worker processes); every group is killed whatever the test does."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    from distributed import Client

    tests = Path(__file__).resolve().parent
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(tests.parent), str(tests)] +
                                        [p for p in [env.get("PYTHONPATH")] if p])
    env["DASK_DISTRIBUTED__SCHEDULER__WORKER_SATURATION"] = "1.0"  # one task per worker thread
    dask = str(Path(sys.executable).parent / "dask")
    sched_file = tmp_path / "scheduler.json"
    procs = []
    log = open(tmp_path / "dask.log", "w")
    common = dict(env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=log,
                  stdin=subprocess.DEVNULL)
    try:
        procs.append(subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0",
                                       "--dashboard-address", "127.0.0.1:0", "--scheduler-file",
                                       str(sched_file)], **common))
        deadline = time.monotonic() + 60
        while not sched_file.exists() or not sched_file.stat().st_size:
            assert time.monotonic() < deadline, "dask scheduler did not start"
            time.sleep(0.1)
        workers = []
        for i in range(2):
            workers.append(subprocess.Popen(
                [dask, "worker", "--scheduler-file", str(sched_file), "--host", "127.0.0.1",
                 "--nthreads", "1", "--nworkers", "1", "--no-dashboard", "--name", f"w{i}",
                 "--local-directory", str(tmp_path / f"w{i}")], **common))
            procs.append(workers[-1])
        address = json.loads(sched_file.read_text())["address"]
        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=90)
        yield address, workers
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()
        log.close()
