"""What a sweep runs: a run's spec (scenario, seed, mode, store key), the FMU bundle that Dask
workers receive, and the execution of one spec in the process that calls it.

Every backend of the runner (orchestrator/sweeps/backends.py) ends in :func:`execute_run`: a
pool process calls it for one run, a Dask worker's run process for each run of its task
(orchestrator/sweeps/child.py), so one run gives one result whichever backend ran it.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

from fmus.common.errors import MorphsurfError
from orchestrator.scenarios.schema import Scenario, timing
from orchestrator.sweeps.store import code_version, flatten, run_key

__all__ = ["SweepError", "RunSpec", "make_specs", "FmuBundle", "BUNDLES", "bundle_paths", "worker_name",
           "execute_run", "RESULT"]


class SweepError(MorphsurfError):
    """A sweep cannot go on (no scheduler, interrupted); the runs finished so far are stored."""


@dataclass
class RunSpec:
    """One run: the validated scenario data, the layout seed, the mode and its store key."""

    scenario: dict
    seed: int
    mode: str
    key: str

    def params(self) -> dict:
        """The resolved parameters as store columns (scenario fields flattened, timing)."""
        p = flatten(self.scenario)
        tm = timing(Scenario(self.scenario))
        p["run.base_step"] = tm.base_step
        p["run.stop_time"] = tm.stop_time
        p["run.dec_controller"] = tm.dec_controller
        p["run.dec_camera"] = tm.dec_camera
        return p


def make_specs(tasks, version: str | None = None) -> list[RunSpec]:
    """RunSpecs of ``(scenario, seed, mode, fmu_paths)`` tasks, keyed with ``version``."""
    version = version or code_version()
    return [RunSpec(sc.data, int(seed), mode, run_key(sc.data, seed, mode, version))
            for sc, seed, mode, _ in tasks]


#: what compare and the lag sweep take of a run's result, in this order
RESULT = ("convergence_time_s", "max_nonplanarity", "wall_time_s", "entry_time_s")


@dataclass
class FmuBundle:
    """The built FMUs of one structure as bytes: kind -> (file name, content)."""

    files: dict
    digest: str = ""

    @classmethod
    def from_paths(cls, paths: dict) -> "FmuBundle":
        files = {k: (Path(p).name, Path(p).read_bytes()) for k, p in sorted(paths.items())}
        h = hashlib.sha256()
        for k, (n, b) in files.items():
            h.update(k.encode() + b"\0" + n.encode() + b"\0" + b)
        return cls(files, h.hexdigest()[:16])

    def write(self, root) -> dict:
        """Write the FMUs under ``root/<digest>`` (atomically, once); kind -> path."""
        d = Path(root) / self.digest
        d.mkdir(parents=True, exist_ok=True)
        out = {}
        for k, (n, b) in self.files.items():
            p = d / n
            if not p.exists() or p.stat().st_size != len(b):
                tmp = d / f".{n}.{os.getpid()}.tmp"
                tmp.write_bytes(b)
                os.replace(tmp, p)
            out[k] = p
        return out


#: digest -> FMU paths on this worker process (filled by the Dask plugin's setup)
BUNDLES: dict[str, dict] = {}


def worker_name() -> str:
    """The Dask worker's address, or ``pool:HOST:PID`` in a pool process (which does not import
    distributed for it: a Dask worker has it imported, and the import cost each pool process
    about 0.5 s on its first run)."""
    try:
        if "distributed" not in sys.modules:
            raise ImportError("not a Dask worker")
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"pool:{os.uname().nodename}:{os.getpid()}"


def bundle_paths(fmus, where: str):
    """``fmus`` as FMU paths: a bundle digest is looked up among the bundles shipped to this
    worker (a MorphsurfError naming the worker if it was not), anything else is returned."""
    if not isinstance(fmus, str):
        return fmus
    if fmus not in BUNDLES:
        raise MorphsurfError(f"FMU bundle {fmus} was not shipped to worker {where}")
    return BUNDLES[fmus]


def execute_run(spec: RunSpec, fmus, hook=None, strict: bool = False) -> dict:
    """Run one spec in this process; a failing run is a result (status 'failed'), or with
    ``strict`` its exception goes on up (the store-less callers: run_many, the stability map).

    ``fmus`` is a kind -> path dict, a bundle digest (Dask workers) or None (inprocess mode);
    ``hook(spec)`` is called first (fault injection and instrumentation).
    """
    from orchestrator.scenarios import system

    t0, c0 = time.perf_counter(), time.thread_time()
    out = {"worker": worker_name(), "worker_pid": os.getpid(), "worker_code_version": code_version()}
    try:
        if hook is not None:
            hook(spec)
        r = system.run(Scenario(spec.scenario), seed=spec.seed, mode=spec.mode,
                       fmu_paths=bundle_paths(fmus, out["worker"]),
                       record_z=False)
        out.update(status="ok", error=None, cosim_status=r.status, wall_time_s=r.wall_time,
                   setup_time_s=r.extra.get("setup_time_s"),
                   **{"initial.x": json.dumps(r.x0.tolist()), "initial.y": json.dumps(r.y0.tolist())},
                   **flatten(r.metrics.as_dict()))
    except Exception as e:  # a failing run is a result, not the end of the sweep
        if strict:
            raise
        tb = traceback.extract_tb(e.__traceback__)
        where = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
        out.update(status="failed", error=f"{type(e).__name__}: {e}".splitlines()[0] + where)
    out["task_time_s"] = time.perf_counter() - t0
    out["task_cpu_s"] = time.thread_time() - c0  # CPU of this thread: the run without waiting
    return out
