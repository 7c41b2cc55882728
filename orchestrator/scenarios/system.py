"""Assemble a scenario into components and connections, run it, and measure it.

``mode='fmu'`` co-simulates the three built FMUs on fmpy; ``mode='inprocess'`` runs the same
blocks without FMI (the reference run). Both share every connection name and parameter.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fmus.actuator_dynamics.block import ActuatorBlock
from fmus.actuator_dynamics.core import MODELS as ACTUATOR_MODELS
from fmus.build import build_all
from fmus.controller.block import ControllerBlock
from fmus.controller.core import LAWS
from fmus.surface_plant.block import PlantBlock
from orchestrator.cosim import registry, signals
from orchestrator.cosim.errors import ConfigError
from orchestrator.cosim.fmu_component import FmuComponent
from orchestrator.cosim.inprocess import BlockComponent, Camera
from orchestrator.cosim.master import Connection, CosimConfig, Cosimulation
from orchestrator.cosim.observers import CsvRecorder, MemoryRecorder, ProgressBar
from orchestrator.scenarios.metrics import Metrics, compute_metrics, inside_cell, near_point
from orchestrator.scenarios.schema import Scenario, _exit_side, initial_positions, timing

__all__ = ["structure_of", "parameters_of", "plant_parameters", "plant_block", "build_fmus", "assemble", "RunResult", "run"]

_FIELDS = ("x", "y", "vx", "vy", "delivered")


def structure_of(sc: Scenario) -> dict:
    """The build-time structure of a scenario's FMUs (what FMI cannot resize)."""
    s = sc.data["surface"]
    g = sc.grid()
    st = {"n": g.n, "m": g.m, "mask": g.mask.tolist(), "objects": sc["objects.count"],
          "exits": [dict(e) for e in s["exits"]], "length_unit": sc["length_unit"]}
    if sc["plant.model"] == "mujoco":  # another plant block, chosen at build time
        st["plant_engine"] = "mujoco"
        st["shape"] = sc["objects.shape"]
    return st


def parameters_of(sc: Scenario, x0, y0) -> dict[str, dict[str, float]]:
    """FMI parameter values of every component for one run."""
    s, o, a, c = (sc.data[k] for k in ("surface", "objects", "actuators", "controller"))
    plant = {"W": s["W"], "L": s["L"], "g": o["g"], "b": o["b"], "mass": o["mass"],
             "mu_s": o["mu_s"], "mu_k": o["mu_k"], "h_max": o["h_max"], **plant_parameters(sc)}
    for k in range(len(x0)):
        plant[f"obj[{k + 1}].x0"] = float(x0[k])
        plant[f"obj[{k + 1}].y0"] = float(y0[k])
    act = {"tau": a["tau"], "v_max": a["v_max"], "stroke": s["stroke"], "z_start": a["z_start"],
           "model": ACTUATOR_MODELS[a["model"]], "slew": a["slew"], "update_period": a["update_period"],
           "resolution": a["resolution"]}
    xr, yr = (c["target_point"] if c.get("target_point") else
              ((c["reference"][0] - 0.5) * s["W"], (c["reference"][1] - 0.5) * s["L"]))
    ctrl = {"law": LAWS[c["law"]], "Ir": c["reference"][0], "Jr": c["reference"][1],
            "exit_side": _exit_side(sc.data), "W": s["W"], "L": s["L"], "stroke": s["stroke"],
            "a": c["a"], "period": 1.0 / c["rate_hz"], "exit_tilt": c["exit_tilt"], "blend": c["blend"],
            "predict": c["predict"],
            "xr": xr, "yr": yr, **{k: c[k] for k in ("Kx", "Ky", "Mx", "My", "Dx", "Dy", "Fx", "Fy", "band")},
            "tau": a["tau"], "v_max": a["v_max"], "z_start": a["z_start"], "shape": c["shape"],
            "mu_s": o["mu_s"], "mu_k": o["mu_k"]}
    from orchestrator.design.control_design import designed_gains  # python-control, imported only when designing
    ctrl.update(designed_gains(sc))
    return {"plant": plant, "actuators": act, "controller": ctrl}


def plant_parameters(sc: Scenario) -> dict[str, float]:
    """The plant-physics FMI parameters of a scenario (docs/physics.md)."""
    from fmus.surface_plant import core as pcore
    pl = sc.data["plant"]
    out = {"restitution": pl["restitution"], "radius": sc["objects.radius"]}
    if pl["model"] != "mujoco":
        out.update({"physics": pcore.MODELS.index(pl["model"]), "crease": pcore.CREASES.index(pl["crease"]),
                    "moving_surface": int(pl["surface"] == "moving"),
                    "landing_restitution": pl["landing_restitution"]})
    return out


def build_fmus(sc: Scenario, out_dir) -> dict[str, Path]:
    """Build the scenario's three FMUs into ``out_dir`` (each DefaultExperiment carries the
    scenario's stop time and that component's step)."""
    tm = timing(sc)
    steps = {"controller": tm.base_step * tm.dec_controller, "actuators": tm.base_step * tm.dec_plant,
             "plant": tm.base_step * tm.dec_plant}
    return build_all(structure_of(sc), out_dir, step_sizes=steps, stop_time=tm.stop_time)


def plant_block(structure: dict):
    """The plant block a structure asks for: the point-mass plant, or the MuJoCo plant."""
    if structure.get("plant_engine") == "mujoco":
        from fmus.surface_plant.mujoco_block import MujocoPlantBlock
        return MujocoPlantBlock(structure)
    return PlantBlock(structure)


def assemble(sc: Scenario, mode: str = "fmu", fmu_paths: dict | None = None):
    """Components (controller, actuators, plant[, camera]) and their connections."""
    st = structure_of(sc)
    K = st["objects"]
    if mode == "fmu":
        if fmu_paths is None:
            raise ConfigError("mode 'fmu' needs fmu_paths (see build_fmus)")
        comps = {k: FmuComponent(fmu_paths[k], name=k) for k in ("controller", "actuators", "plant")}
    elif mode == "inprocess":
        comps = {"controller": BlockComponent(ControllerBlock(st), "controller"),
                 "actuators": BlockComponent(ActuatorBlock(st), "actuators"),
                 "plant": BlockComponent(plant_block(st), "plant")}
    else:
        raise ConfigError(f"mode must be 'fmu' or 'inprocess', got {mode!r}")
    g = sc.grid()
    conns = [Connection(f"controller.z_cmd[{i},{j}]", f"actuators.z_cmd[{i},{j}]") for i, j in g.nodes]
    conns += [Connection(f"actuators.z[{i},{j}]", f"plant.z[{i},{j}]") for i, j in g.nodes]
    order = ["controller", "actuators", "plant"]
    meas = "plant"
    if sc["measurement.rate_hz"] > 0:
        comps["camera"] = Camera("camera", K, sc["measurement.noise"], sc["run.seed"])
        conns += [Connection(f"plant.obj[{k}].{f}", f"camera.obj[{k}].{f}")
                  for f in _FIELDS for k in range(1, K + 1)]
        order = ["camera"] + order
        meas = "camera"
    conns += [Connection(f"{meas}.obj[{k}].{f}", f"controller.obj[{k}].{f}")
              for f in _FIELDS for k in range(1, K + 1)]
    return comps, conns, order


@dataclass
class RunResult:
    """What one run produced: resolved scenario, metrics, trajectories, timings."""

    scenario: dict
    x0: np.ndarray
    y0: np.ndarray
    metrics: Metrics
    time: np.ndarray
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    delivered: np.ndarray
    z_time: np.ndarray
    z: np.ndarray
    wall_time: float
    """Wall time of the stepping (set-up excluded, see extra['setup_time_s'])."""
    mode: str
    status: str
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {"scenario": self.scenario, "mode": self.mode, "status": self.status,
                "initial_positions": {"x": self.x0.tolist(), "y": self.y0.tolist()},
                **self.metrics.as_dict(), "simulated_time_s": self.simulated_time,
                "wall_time_s": self.wall_time, **self.extra,
                "real_time_factor": self.real_time_factor}

    @property
    def simulated_time(self) -> float:
        """Simulated time reached, s (the stop time unless the run was stopped early)."""
        return float(self.time[-1]) if len(self.time) else 0.0

    @property
    def real_time_factor(self) -> float | None:
        """Simulated time reached over the wall time of set-up and stepping."""
        w = self.wall_time + self.extra.get("setup_time_s", 0.0)
        return self.simulated_time / w if w > 0 else None


def run(sc: Scenario, *, seed: int | None = None, mode: str = "fmu", fmu_paths: dict | None = None,
        out_dir: str | Path | None = None, progress: bool = False, record_z: bool = True,
        ssp=None, transfer: str = "every-tick", replace: dict | None = None) -> RunResult:
    """Run a scenario once; with ``out_dir``, stream ``results.csv`` there as it goes.

    With ``ssp`` (an :class:`~orchestrator.ssp.run.SspSystem` whose ``meta`` holds ``sc``), the
    archive's FMUs, connections, parameter set and step sizes are run instead of the scenario's
    own assembly (mode "ssp"); ``transfer`` is the master's transfer rule (see CosimConfig).
    ``replace`` maps a component's name to ``(kind, ctx)``: that component is made by the
    registry's factory of ``kind`` instead (ctx gets the structure and the name), with the same
    connections and parameters (``morphsurf run --board-control``). A component with a
    ``summary_blocks()`` method adds what it returns, after the run, to the result's extra.
    """
    seed = sc["run.seed"] if seed is None else seed
    x0, y0 = initial_positions(sc, seed)
    tm = timing(sc)
    if ssp is None:
        comps, conns, order = assemble(sc, mode, fmu_paths)
        for name, (kind, ctx) in (replace or {}).items():
            comps[name] = registry.create(kind, {**ctx, "structure": structure_of(sc), "name": name})
        params = parameters_of(sc, x0, y0)
        dec = {"controller": tm.dec_controller, "actuators": tm.dec_plant, "plant": tm.dec_plant}
        if "camera" in comps:
            dec["camera"] = tm.dec_camera
    else:
        mode = "ssp"
        comps = {n: FmuComponent(p, name=n, label=f"{ssp.path}: member "
                                 f"{Path(p).relative_to(ssp.workdir).as_posix()}")
                 for n, p in ssp.fmus.items()}
        conns, params, dec = ssp.connections, ssp.parameters, ssp.decimation(tm.base_step)
        order = [n for n in ssp.meta.get("order", []) if n in comps] or list(comps)
    for name, p in params.items():
        comps[name].set_parameters(p)
    K = len(x0)
    g = sc.grid()
    start = 0.0 if ssp is None else ssp.start_time  # the SSD's start (scenario_of: its duration)
    if ssp is not None:
        transfer = ssp.transfer
    cfg = CosimConfig(base_step=tm.base_step, start_time=start, stop_time=start + tm.stop_time,
                      decimation=dec, order=order, method=sc["run.method"], transfer=transfer)
    names = [f"plant.obj[{k}].{f}" for f in _FIELDS for k in range(1, K + 1)]
    extra_names = ["plant.max_nonplanarity", "actuators.travel", "actuators.max_error"]
    every = sc["run.record_every"]
    # Metrics and plots sample at the control instants, whatever the plant's substeps: the
    # convergence time is then a property of the physics, not of the recording rate (an object
    # resting a few µm from the reference cell's edge would otherwise flip it with the rate).
    rec = MemoryRecorder(names + extra_names, every=tm.dec_controller)
    z_names = [f"actuators.z[{i},{j}]" for i, j in g.nodes]
    zrec = MemoryRecorder(z_names, every=tm.dec_controller) if record_z else None
    observers = [rec] + ([zrec] if zrec else [])
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        observers.append(CsvRecorder(out_dir / "results.csv", names + extra_names, every=every))
    if progress:
        observers.append(ProgressBar())
    # a signal stops the run between ticks, never inside an FMU call (orchestrator/cosim/signals.py)
    observers.append(signals.StopObserver())
    cosim = Cosimulation(list(comps.values()), conns, cfg, observers)
    t0 = t1 = time.perf_counter()
    with signals.deferred():
        try:
            cosim.setup()  # instantiation and initialisation, timed apart from the stepping
            t1 = time.perf_counter()
            status = cosim.run()
        except KeyboardInterrupt as e:  # the recorders hold every tick done: a partial result
            e.partial = _result(sc, seed, tm, dec, params, g, rec, zrec, z_names, x0, y0,
                                time.perf_counter() - t1, mode, "interrupted", t1 - t0) \
                if len(rec.time) else None
            raise
    wall = time.perf_counter() - t1
    r = _result(sc, seed, tm, dec, params, g, rec, zrec, z_names, x0, y0, wall, mode, status, t1 - t0)
    for c in comps.values():
        r.extra.update(c.summary_blocks() if hasattr(c, "summary_blocks") else {})
    return r


def _result(sc, seed, tm, dec, params, g, rec, zrec, z_names, x0, y0, wall, mode, status,
            setup_time) -> RunResult:
    """Metrics and trajectories from what the recorders hold (all of a run, or a stopped one's)."""
    K = len(x0)
    V = rec.values
    cols = {f: V[:, i * K:(i + 1) * K] for i, f in enumerate(_FIELDS)}
    resolved = json.loads(json.dumps(sc.data))
    resolved["run"]["seed"] = seed
    resolved["run"]["base_step"] = tm.base_step
    resolved["run"]["decimation"] = dec
    resolved["run"]["stop_time"] = tm.stop_time
    if sc["controller.law"] == "single_cell":
        c = params["controller"]
        tol = sc["controller.target_tolerance"] or 0.02 * min(g.W, g.L)
        resolved["controller"]["target_tolerance"] = tol
        inside = near_point(cols["x"], cols["y"], (c["xr"], c["yr"]), tol)
    else:
        inside = inside_cell(g, cols["x"], cols["y"], sc["controller.reference"])
    vbound = sc.speed_bound
    resolved["run"]["speed_bound"] = vbound
    metrics = compute_metrics(rec.time, inside, cols["delivered"] > 0.5, V[:, 5 * K], V[:, 5 * K + 1],
                              vx=cols["vx"], vy=cols["vy"], hold_time=sc["run.hold_time"],
                              speed_bound=vbound)
    return RunResult(resolved, x0, y0, metrics, rec.time, cols["x"], cols["y"], cols["vx"], cols["vy"],
                     cols["delivered"] > 0.5, zrec.time if zrec else np.array([]),
                     zrec.values if zrec else np.zeros((0, len(z_names))), wall, mode, status,
                     {"setup_time_s": setup_time})
