"""Scenario files (TOML): surface, objects, actuators, controller, measurement, run.

:func:`load` validates every field and names the offending one with its value;
:func:`resolve` turns a scenario plus a seed into the fully resolved dictionary that is run
and written to ``summary.json`` (initial object positions included).
"""
from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from fmus.common.geometry import GeometryError, Grid
from fmus.common.inputs import read_text_input
from fmus.controller.core import LAWS
from hardware.prototype import PrototypeError, fill_scenario
from orchestrator.cosim.errors import ConfigError
from orchestrator.scenarios import guards
from orchestrator.scenarios.metrics import default_speed_bound

__all__ = ["ScenarioError", "Scenario", "load", "SCENARIO_DIR", "find", "apply_overrides",
           "random_layout", "Timing", "timing"]

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "scenarios"


class ScenarioError(ConfigError):
    """A scenario field is missing or invalid; the message names field and value."""


#: plant models a scenario can select (plant.model)
PLANT_MODELS = ("physical", "paper", "mujoco")


# field -> (type, default, check) ; check returns an error string or None
def _pos(v):
    return None if v > 0 else "must be > 0"


def _nonneg(v):
    return None if v >= 0 else "must be >= 0"


def _unit(v):
    return None if 0 <= v <= 1 else "must be in [0, 1]"


_SCHEMA = {
    "name": (str, None, None),
    "description": (str, "", None),
    "units": (str, "SI", lambda v: None if v in ("SI", "paper") else "must be 'SI' or 'paper'"),
    "length_unit": (str, "m", lambda v: None if v in ("m", "cm", "mm") else "must be 'm', 'cm' or 'mm'"),
    "surface.cols": (int, None, lambda v: None if v >= 1 else "must be >= 1"),
    "surface.rows": (int, None, lambda v: None if v >= 1 else "must be >= 1"),
    "surface.W": (float, None, _pos),
    "surface.L": (float, None, _pos),
    "surface.stroke": (float, None, _pos),
    "surface.mask": (list, None, None),
    "surface.exits": (list, [], None),
    "surface.note": (str, "", None),
    "surface.prototype": (str, None, None),   # a prototype file defining the surface fields
    "objects.count": (int, None, lambda v: None if v >= 1 else "must be >= 1"),
    "objects.layout": (str, "random_cover",
                       lambda v: None if v in ("random_cover", "random", "cell_centres", "explicit")
                       else "must be one of random_cover, random, cell_centres, explicit"),
    "objects.x0": (list, None, None),
    "objects.y0": (list, None, None),
    "objects.margin": (float, 0.0, _nonneg),
    "objects.mass": (float, 1.0, _pos),
    "objects.b": (float, 0.1, _nonneg),
    "objects.g": (float, 9.81, _pos),
    "objects.mu_s": (float, 0.0, _nonneg),
    "objects.mu_k": (float, 0.0, _nonneg),
    "objects.h_max": (float, 1e-3, _pos),
    "objects.radius": (float, 0.0, _nonneg),
    "objects.shape": (str, "sphere", lambda v: None if v in ("sphere", "box") else "must be 'sphere' or 'box'"),
    # plant physics (docs/physics.md): "paper" is eq. 14 as published, "physical" the 3-D
    # point-mass/disk model, "mujoco" the MuJoCo-backed plant
    "plant.model": (str, "physical", lambda v: None if v in PLANT_MODELS else f"must be one of {list(PLANT_MODELS)}"),
    "plant.crease": (str, "smooth", lambda v: None if v in ("smooth", "inelastic") else "must be 'smooth' or 'inelastic'"),
    "plant.surface": (str, "moving", lambda v: None if v in ("moving", "held") else "must be 'moving' or 'held'"),
    "plant.restitution": (float, 1.0, _unit),
    "plant.landing_restitution": (float, 0.0, _unit),
    "actuators.tau": (float, 0.0, _nonneg),
    "actuators.v_max": (float, 0.0, _nonneg),
    "actuators.z_start": (float, 0.0, _nonneg),
    "actuators.model": (str, "lag", lambda v: None if v in ("lag", "firmware") else "must be 'lag' or 'firmware'"),
    "actuators.slew": (float, 0.0, _nonneg),          # firmware model: farthest actuator's speed
    "actuators.update_period": (float, 0.02, _pos),    # firmware model: control tick [s]
    "actuators.resolution": (float, 0.0, _nonneg),    # firmware model: command resolution
    "controller.law": (str, "wave", lambda v: None if v in LAWS else f"must be one of {sorted(LAWS)}"),
    "controller.reference": (list, None, None),
    "controller.a": (float, 0.5, _unit),
    "controller.rate_hz": (float, 11.0, _pos),
    "controller.Kx": (float, 0.25, _nonneg),
    "controller.Ky": (float, 0.25, _nonneg),
    "controller.Mx": (float, 1.0, _nonneg),
    "controller.My": (float, 1.0, _nonneg),
    "controller.Dx": (float, 0.0, _nonneg),
    "controller.Dy": (float, 0.0, _nonneg),
    "controller.exit_tilt": (float, 0.0, lambda v: None if 0 <= v < 1 else "must be in [0, 1)"),
    "controller.target_point": (list, None, None),
    "controller.blend": (float, 0.5, _unit),
    "controller.predict": (float, 0.0, _nonneg),
    "controller.target_tolerance": (float, 0.0, _nonneg),
    # lag feedback gains, command shaping and the gain design (docs/control.md)
    "controller.Fx": (float, 0.0, None),
    "controller.Fy": (float, 0.0, None),
    "controller.band": (float, 0.0, _nonneg),
    "controller.shape": (int, 0, lambda v: None if v in (0, 1) else "must be 0 or 1"),
    "controller.design": (str, "auto", lambda v: None if v in ("auto", "none", "lqr")
                          else "must be 'auto', 'none' or 'lqr'"),
    "measurement.rate_hz": (float, 0.0, _nonneg),
    "measurement.noise": (float, 0.0, _nonneg),
    "run.stop_time": (float, 300.0, _pos),
    "run.plant_substeps": (int, 1, lambda v: None if v >= 1 else "must be >= 1"),
    "run.method": (str, "gauss-seidel",
                   lambda v: None if v in ("gauss-seidel", "jacobi") else "must be 'gauss-seidel' or 'jacobi'"),
    "run.seed": (int, 0, None),
    "run.record_every": (int, 1, lambda v: None if v >= 1 else "must be >= 1"),
    "run.snapshots": (list, [0.0, 10.0, 30.0, 60.0], None),
    # convergence (docs/metrics.md): every object at its goal and at rest for hold_time s;
    # speed_bound in length unit / s, default 1 % of the smaller cell side per second
    "run.hold_time": (float, 5.0, _nonneg),
    "run.speed_bound": (float, None, _pos),
    "run.settle_note": (str, "", None),
}
_SECTIONS = {"surface", "objects", "plant", "actuators", "controller", "measurement", "run"}
# fields that are not in the schema but are easily guessed: say what to use instead
_HINTS = {f"controller.{k}": " (the single-cell law's target is controller.target_point = [x, y])"
          for k in ("xr", "yr")}


def _get(d: dict, dotted: str):
    cur = d
    for part in dotted.split("."):
        if not isinstance(cur, dict) or part not in cur:
            return None
        cur = cur[part]
    return cur


def _set(d: dict, dotted: str, value):
    parts = dotted.split(".")
    cur = d
    for part in parts[:-1]:
        cur = cur.setdefault(part, {})
    cur[parts[-1]] = value


@dataclass
class Scenario:
    """A validated scenario: ``data`` holds every field (defaults filled in), ``path`` its file."""

    data: dict
    path: Path | None = None

    def __getitem__(self, dotted: str):
        return _get(self.data, dotted)

    @property
    def name(self) -> str:
        return self.data["name"]

    def grid(self) -> Grid:
        s = self.data["surface"]
        return Grid(s["cols"], s["rows"], s["W"], s["L"], _mask(s))

    def with_overrides(self, assignments: list[str] | dict) -> "Scenario":
        return apply_overrides(self, assignments)

    def initial_positions(self, seed: int):
        """The objects' start positions (x, y) of layout ``seed`` (:func:`initial_positions`)."""
        return initial_positions(self, seed)

    @property
    def speed_bound(self) -> float:
        """``run.speed_bound``, or its default from the cell size (docs/metrics.md)."""
        s = self.data["surface"]
        return self["run.speed_bound"] or default_speed_bound(s["W"], s["L"])


def _mask(s: dict):
    m = s.get("mask")
    if m is None:
        return None
    # scenario files write the mask as rows from north (top) to south, columns west to east
    rows = np.asarray(m, dtype=bool)
    return rows[::-1].T.copy()


def validate(data: dict, source: str = "scenario") -> Scenario:
    """Fill defaults and check every field; ScenarioError names field and value."""
    def fail(msg):
        raise ScenarioError(f"{source}: {msg}")

    if not isinstance(data, dict):
        fail(f"a scenario must be a table of sections, got {type(data).__name__}")
    guards.check_depth(data, fail)  # before anything recurses into it
    data = copy.deepcopy(data)
    guards.check_top_level(data, _SECTIONS, fail)
    try:  # the prototype's fields first, so the checks below see them
        fill_scenario(data, source)
    except PrototypeError as e:
        raise ScenarioError(str(e)) from None
    for sec in _SECTIONS:
        for key in data.get(sec, {}):
            if f"{sec}.{key}" not in _SCHEMA:
                fail(f"unknown field {sec}.{key}{_HINTS.get(f'{sec}.{key}', '')}")
    for field, (typ, default, check) in _SCHEMA.items():
        v = _get(data, field)
        if v is None:
            if default is None and field in ("name", "surface.cols", "surface.rows", "surface.W",
                                             "surface.L", "surface.stroke", "objects.count",
                                             "controller.reference"):
                raise ScenarioError(f"{source}: missing required field {field}")
            if default is not None:
                _set(data, field, copy.deepcopy(default))
            continue
        if typ is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
            _set(data, field, v)
        if typ is int and isinstance(v, float) and v == int(v):
            v = int(v)
            _set(data, field, v)
        if not isinstance(v, typ) or isinstance(v, bool):
            raise ScenarioError(f"{source}: {field} = {v!r} must be of type {typ.__name__}")
        if typ is float and not math.isfinite(v):
            raise ScenarioError(f"{source}: {field} = {v!r} must be finite")
        lim = guards.MAX_SEED if field == "run.seed" else guards.MAX_INT
        if typ is int and not -lim <= v <= lim:
            raise ScenarioError(f"{source}: {field} = {v!r} is out of range (|value| <= {lim})")
        if check is not None:
            msg = check(v)
            if msg:
                raise ScenarioError(f"{source}: {field} = {v!r} {msg}")
    guards.check_mask(data["surface"], fail)
    guards.check_fields(data, fail)
    sc = Scenario(data)
    try:
        tm = timing(sc)  # rates must fit one base step, the stop time a whole number of them
    except ScenarioError as e:
        fail(str(e))
    guards.check_cost(data, tm.base_step, tm.dec_controller, fail)
    try:
        grid = sc.grid()
    except GeometryError as e:
        raise ScenarioError(f"{source}: surface: {e}") from None
    ref = data["controller"]["reference"]
    if len(ref) != 2 or not all(isinstance(r, int) for r in ref):
        raise ScenarioError(f"{source}: controller.reference = {ref!r} must be [I, J]")
    try:
        grid.check_cell(ref[0], ref[1], "controller.reference")
    except GeometryError as e:
        raise ScenarioError(f"{source}: {e} (value {ref!r})") from None
    if data["controller"]["law"] == "single_cell" and (grid.n, grid.m) != (1, 1):
        raise ScenarioError(f"{source}: controller.law = 'single_cell' needs surface.cols = rows = 1")
    o = data["objects"]
    if o["layout"] == "explicit":
        for k in ("x0", "y0"):
            if o.get(k) is None or len(o[k]) != o["count"]:
                raise ScenarioError(f"{source}: objects.{k} must list objects.count = {o['count']} "
                                    f"values for layout 'explicit', got {o.get(k)!r}")
        bad = np.flatnonzero(~grid.inside(o["x0"], o["y0"]))
        if bad.size:
            k = int(bad[0])
            raise ScenarioError(f"{source}: objects.x0/y0[{k}] = ({o['x0'][k]}, {o['y0'][k]}) is not on a present cell")
    for k, e in enumerate(data["surface"]["exits"]):
        if not isinstance(e, dict) or not {"I", "J", "side"} <= set(e):
            raise ScenarioError(f"{source}: surface.exits[{k}] = {e!r} needs I, J and side")
    r = o["radius"]
    if r > 0 and 2 * r >= min(grid.W, grid.L):
        raise ScenarioError(f"{source}: objects.radius = {r!r} must be less than half the cell size "
                            f"({min(grid.W, grid.L):g})")
    if data["plant"]["model"] == "paper" and r > 0:
        raise ScenarioError(f"{source}: objects.radius = {r!r} needs plant.model 'physical' or "
                            f"'mujoco' (the paper's objects are points)")
    if o["mu_k"] > o["mu_s"]:
        raise ScenarioError(f"{source}: objects.mu_k = {o['mu_k']} must not exceed objects.mu_s = {o['mu_s']}")
    if o["layout"] == "random_cover":
        need = guards.min_cover(grid.mask.tolist())
        if o["count"] < need:
            fail(f"objects.count = {o['count']} cannot put an object in every row and column of "
                 f"the present cells (needs at least {need}): raise objects.count or use "
                 "objects.layout = 'random'")
    return sc


def _exit_side(data) -> int:
    """Side code (1..4: W, E, S, N) of the first exit on the reference cell, 0 if none."""
    ref = data["controller"]["reference"]
    for e in data["surface"]["exits"]:
        if [e["I"], e["J"]] == list(ref):
            return {"W": 1, "E": 2, "S": 3, "N": 4}[e["side"]]
    return 0


#: the largest scenario file read (the shipped ones are 1-3 kB)
SCENARIO_BYTES = 1 * 2**20


def load(path: str | Path) -> Scenario:
    """Read and validate a scenario file (a name in ``scenarios/`` or a path): a regular file
    of at most :data:`SCENARIO_BYTES`, UTF-8 text, valid TOML nested at most
    :data:`~orchestrator.scenarios.guards.MAX_DEPTH` deep."""
    p = find(path)
    text = read_text_input(p, str(p), SCENARIO_BYTES, ScenarioError)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{p}: not valid TOML: {e}") from None
    except RecursionError:
        raise ScenarioError(f"{p}: nested too deeply for a scenario (at most "
                            f"{guards.MAX_DEPTH} levels)") from None
    data.setdefault("name", p.stem)
    sc = validate(data, str(p))
    sc.path = p
    return sc


def find(name: str | Path) -> Path:
    p = Path(name)
    if p.exists():
        return p
    for cand in (SCENARIO_DIR / p, SCENARIO_DIR / f"{p}.toml"):
        if cand.exists():
            return cand
    known = sorted(q.stem for q in SCENARIO_DIR.glob("*.toml"))
    raise ScenarioError(f"scenario {str(name)!r} not found (known: {', '.join(known)})")


def _parse_value(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text
    except RecursionError:
        raise ScenarioError(f"--set value {text[:40]!r}...: nested too deeply") from None


def apply_overrides(sc: Scenario, assignments) -> Scenario:
    """``["actuators.tau=0.1", "controller.law='funnel'"]`` or a dict -> new validated Scenario."""
    data = copy.deepcopy(sc.data)
    items = assignments.items() if isinstance(assignments, dict) else None
    if items is None:
        items = []
        for a in assignments:
            if "=" not in a:
                raise ScenarioError(f"--set {a!r}: expected key=value")
            k, v = a.split("=", 1)
            items.append((k.strip(), _parse_value(v.strip())))
    for k, v in items:
        if k not in _SCHEMA:
            import difflib
            close = difflib.get_close_matches(k, list(_SCHEMA), n=3, cutoff=0.75)
            hint = _HINTS.get(k) or (f" (did you mean {', '.join(close)}?)" if close else
                                     " (the fields are listed in docs/scenarios.md)")
            raise ScenarioError(f"--set {k}: unknown field{hint}")
        _set(data, k, v)
    out = validate(data, f"{sc.path or sc.name} with overrides")
    out.path = sc.path
    return out


# --- layouts ----------------------------------------------------------------------------------
def random_layout(grid: Grid, count: int, rng: np.random.Generator, cover: bool, margin: float = 0.0):
    """Random positions on present cells (uniform over area); with ``cover`` at least one object
    in every column and every row that has a present cell (rejection sampling)."""
    cells = np.array(grid.cells) - 1
    all_cols, all_rows = set(cells[:, 0].tolist()), set(cells[:, 1].tolist())
    for _ in range(10000):
        pick = cells[rng.integers(0, len(cells), count)]
        u = rng.uniform(margin, 1 - margin, count)
        v = rng.uniform(margin, 1 - margin, count)
        x = (pick[:, 0] + u) * grid.W
        y = (pick[:, 1] + v) * grid.L
        if not cover:
            return x, y
        if set(pick[:, 0].tolist()) >= all_cols and set(pick[:, 1].tolist()) >= all_rows:
            return x, y
    raise ScenarioError(f"objects.count = {count}: 10000 random layouts missed a row or column of "
                        "the present cells; raise objects.count or use objects.layout = 'random'")


def initial_positions(sc: Scenario, seed: int):
    o = sc.data["objects"]
    grid = sc.grid()
    if o["layout"] == "explicit":
        return np.array(o["x0"], float), np.array(o["y0"], float)
    if o["layout"] == "cell_centres":
        cells = grid.cells
        x = np.array([(cells[k % len(cells)][0] - 0.5) * grid.W for k in range(o["count"])])
        y = np.array([(cells[k % len(cells)][1] - 0.5) * grid.L for k in range(o["count"])])
        return x, y
    rng = np.random.default_rng(seed)
    return random_layout(grid, o["count"], rng, o["layout"] == "random_cover", o["margin"])


# --- timing -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Timing:
    base_step: float
    dec_controller: int
    dec_camera: int
    dec_plant: int
    stop_time: float


def timing(sc: Scenario) -> Timing:
    """One base step for the controller and measurement rates: base = 1 / (lcm of rates ·
    plant_substeps) for rates that are (close to) rational with small denominators."""
    rc = Fraction(sc["controller.rate_hz"]).limit_denominator(1000)
    rm = sc["measurement.rate_hz"]
    rates = [rc] + ([Fraction(rm).limit_denominator(1000)] if rm > 0 else [])
    for r, name in zip(rates, ("controller.rate_hz", "measurement.rate_hz")):
        if abs(float(r) - (sc["controller.rate_hz"] if name.startswith("c") else rm)) > 1e-9:
            raise ScenarioError(f"{name} must be a rational rate (p/q with q <= 1000)")
    # base frequency: smallest frequency of which every rate is an integer fraction
    num = math.lcm(*[r.numerator for r in rates])
    den = math.gcd(*[r.denominator for r in rates])
    base_rate = Fraction(num, den) * sc["run.plant_substeps"]
    base = 1.0 / float(base_rate)
    dec_c = int(base_rate / rc)
    dec_m = int(base_rate / rates[1]) if rm > 0 else dec_c
    stop = sc["run.stop_time"]
    q = stop / base
    ticks = round(q)
    if ticks < dec_c:
        raise ScenarioError(f"run.stop_time = {stop!r} s is shorter than one control period "
                            f"(1 / controller.rate_hz = {1 / float(rc):.6g} s)")
    if abs(q - ticks) > 1e-9 * max(1.0, q):
        lo, hi = math.floor(q) * base, math.ceil(q) * base
        raise ScenarioError(f"run.stop_time = {stop!r} s is not a whole number of base steps "
                            f"({base:.6g} s, from the rates and run.plant_substeps): use "
                            f"{lo:.10g} or {hi:.10g}")
    return Timing(base, dec_c, dec_m, 1, ticks * base)
