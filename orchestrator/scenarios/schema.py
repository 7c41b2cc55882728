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

from fmus.common import params as table
from fmus.common.geometry import GeometryError, Grid
from fmus.common.inputs import read_text_input
from hardware.prototype import PrototypeError, fill_scenario
from orchestrator.cosim.errors import ConfigError
from orchestrator.scenarios import SCENARIO_DIR, guards  # SCENARIO_DIR: defined numpy-free
from orchestrator.scenarios.metrics import default_speed_bound

__all__ = ["ScenarioError", "Scenario", "load", "SCENARIO_DIR", "find", "apply_overrides",
           "random_layout", "Timing", "timing"]


class ScenarioError(ConfigError):
    """A scenario field is missing or invalid; the message names field and value."""


#: plant models a scenario can select (plant.model)
PLANT_MODELS = table.row("plant.model").choices


_TYPES = {"float": float, "int": int, "str": str, "list": list}
# field -> (type, default, check) ; check returns an error string or None. From the table of
# parameters (fmus/common/params.py), in its order.
_SCHEMA = {p.key: (_TYPES[p.type], p.default, table.scenario_check(p)) for p in table.TABLE if p.key}
#: the fields a scenario must give
_REQUIRED = tuple(p.key for p in table.TABLE if p.required)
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
            if default is None and field in _REQUIRED:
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
