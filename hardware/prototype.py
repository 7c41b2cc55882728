"""The prototype "T" as one definition, read from ``hardware/prototype.toml``.

Cells, mask, actuator channels (node and pin of each), stroke, speeds, cell size and exits; the
conversion between a controller's ``z_cmd`` vector (the simulation's node order, the scenario's
length unit) and the link's heights (channel order, mm). Pure Python + numpy: no serial port.
"""
from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Sequence

import numpy as np

from fmus.common.errors import MorphsurfError
from fmus.common.geometry import Grid
from fmus.common.inputs import read_text_input

__all__ = ["PROTOTYPE_PATH", "PrototypeError", "Prototype", "load_prototype", "MM_PER_UNIT",
           "scenario_fields", "fill_scenario"]

PROTOTYPE_PATH = Path(__file__).with_name("prototype.toml")
REPO_ROOT = Path(__file__).resolve().parent.parent
#: the largest prototype file read (the shipped one is 3 kB)
PROTOTYPE_BYTES = 256 * 1024

#: millimetres per scenario length unit
MM_PER_UNIT = {"m": 1000.0, "cm": 10.0, "mm": 1.0}


class PrototypeError(MorphsurfError, ValueError):
    """The prototype file is inconsistent, or a vector does not fit it; the message says which."""


def _corners(cell: tuple[int, int]) -> tuple[tuple[int, int], ...]:
    i, j = cell
    return ((i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1))  # Z1..Z4, counter-clockwise from SW


@dataclass(frozen=True, eq=False)
class Prototype:
    """The prototype's layout and limits (lengths in mm).

    Attributes
    ----------
    cells : present cells (I, J), 1-based, row-major (J, then I): the order of ``Grid.cells``
        and of the firmware's cell index.
    nodes : node (Ia, Ja) of each actuator channel, in channel order ("spec order": the order
        of the heights on the wire and in STATUS).
    pins : Uno pin of each channel.
    cell_corners : channel index of each cell's corners Z1..Z4.
    update_period_s : the firmware's control tick (one pulse frame).
    """

    name: str
    n: int
    m: int
    W_mm: float
    L_mm: float
    mask: np.ndarray                 # [I-1, J-1], True where the cell exists
    cells: tuple[tuple[int, int], ...]
    nodes: tuple[tuple[int, int], ...]
    pins: tuple[int, ...]
    cell_corners: tuple[tuple[int, int, int, int], ...]
    exits: tuple[dict, ...]
    actuator_model: str
    stroke_mm: float
    speed_mm_s: float
    pulse_min_us: int
    pulse_max_us: int
    frame_us: int
    resolution_mm: float
    slew_mm_s: float
    safe_height_mm: float
    flat_tolerance_mm: float
    raw: dict

    @property
    def n_channels(self) -> int:
        return len(self.nodes)

    @property
    def update_period_s(self) -> float:
        return self.frame_us * 1e-6

    def grid(self, length_unit: str = "mm") -> Grid:
        """The surface as a :class:`Grid` with cell sizes in ``length_unit``."""
        f = _unit(length_unit)
        return Grid(self.n, self.m, self.W_mm / f, self.L_mm / f, self.mask)

    def channel(self, node: tuple[int, int]) -> int:
        """Channel index of node (Ia, Ja)."""
        try:
            return self.nodes.index(tuple(node))
        except ValueError:
            raise PrototypeError(f"node {tuple(node)} has no actuator (nodes: {list(self.nodes)})") from None

    def channel_names(self, prefix: str = "z_cmd") -> list[str]:
        """FMI-style variable names ``prefix[Ia,Ja]`` in channel order."""
        return [f"{prefix}[{ia},{ja}]" for ia, ja in self.nodes]

    def _perm(self, nodes: Sequence[tuple[int, int]] | None) -> np.ndarray:
        """perm[k] = position of channel k's node in ``nodes`` (default: the grid's order)."""
        order = [tuple(x) for x in (self.grid().nodes if nodes is None else nodes)]
        if sorted(order) != sorted(self.nodes) or len(order) != len(self.nodes):
            raise PrototypeError(f"node order {order} is not the prototype's nodes {sorted(self.nodes)}")
        return np.array([order.index(node) for node in self.nodes], dtype=np.intp)

    def to_channels(self, z, length_unit: str = "mm",
                    nodes: Sequence[tuple[int, int]] | None = None) -> np.ndarray:
        """Heights in mm, channel order, from a vector ``z`` in the simulation's node order.

        ``z`` follows ``nodes`` (default ``Grid.nodes``: row-major Ja, then Ia, the order of the
        FMUs' ``z_cmd[Ia,Ja]``) in ``length_unit``. Values are converted, not clamped or
        rounded: the firmware clamps, and the link refuses values it cannot send.
        """
        z = np.asarray(z, dtype=float)
        if z.shape != (self.n_channels,):
            raise PrototypeError(f"need {self.n_channels} heights, got shape {z.shape}")
        return z[self._perm(nodes)] * _unit(length_unit)

    def from_channels(self, heights_mm, length_unit: str = "mm",
                      nodes: Sequence[tuple[int, int]] | None = None) -> np.ndarray:
        """Inverse of :meth:`to_channels`: channel-order mm to the simulation's node order."""
        h = np.asarray(heights_mm, dtype=float)
        if h.shape != (self.n_channels,):
            raise PrototypeError(f"need {self.n_channels} heights, got shape {h.shape}")
        out = np.empty_like(h)
        out[self._perm(nodes)] = h / _unit(length_unit)
        return out

    def non_planarity_mm(self, heights_mm) -> np.ndarray:
        """|Z1 - Z2 + Z3 - Z4| of every cell (in ``cells`` order) for channel-order heights."""
        h = np.asarray(heights_mm, dtype=float)
        return np.array([abs(h[a] - h[b] + h[c] - h[d]) for a, b, c, d in self.cell_corners])


def _unit(length_unit: str) -> float:
    try:
        return MM_PER_UNIT[length_unit]
    except KeyError:
        raise PrototypeError(f"length unit must be one of {sorted(MM_PER_UNIT)}, got {length_unit!r}") from None


def _need(d: dict, key: str, where: str, typ):
    if key not in d:
        raise PrototypeError(f"{where}: missing {key}")
    v = d[key]
    if typ is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, typ) or isinstance(v, bool):
        raise PrototypeError(f"{where}: {key} = {v!r} must be of type {typ.__name__}")
    if typ is float and not (np.isfinite(v) and v >= 0):
        raise PrototypeError(f"{where}: {key} = {v!r} must be finite and >= 0")
    return v


@lru_cache(maxsize=8)
def load_prototype(path: str | Path = PROTOTYPE_PATH) -> Prototype:
    """Read and check the prototype file; PrototypeError names the field that is wrong."""
    path = Path(path)
    text = read_text_input(path, str(path), PROTOTYPE_BYTES, PrototypeError)
    try:
        raw = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, RecursionError) as e:
        raise PrototypeError(f"{path}: not valid TOML ({e})") from None
    where = str(path)
    s, a, mo = (raw.get(k, {}) for k in ("surface", "actuators", "motion"))
    n, m = _need(s, "cols", f"{where} [surface]", int), _need(s, "rows", f"{where} [surface]", int)
    rows = _need(s, "mask", f"{where} [surface]", list)
    if len(rows) != m or any(not isinstance(r, list) or len(r) != n for r in rows):
        raise PrototypeError(f"{where}: surface.mask must be {m} rows of {n} cells, got {rows!r}")
    rows = np.asarray(rows, dtype=bool)
    mask = rows[::-1].T.copy()                   # rows north to south -> [I-1, J-1]
    mask.setflags(write=False)
    grid = Grid(n, m, 1.0, 1.0, mask)
    nodes = tuple(tuple(int(v) for v in x) for x in _need(a, "nodes", f"{where} [actuators]", list))
    if sorted(nodes) != sorted(grid.nodes) or len(set(nodes)) != len(nodes):
        raise PrototypeError(f"{where}: actuators.nodes {list(nodes)} are not exactly the present nodes "
                             f"{grid.nodes} (one channel per node touched by a present cell)")
    pins = tuple(_need(a, "pins", f"{where} [actuators]", list))
    if len(pins) != len(nodes) or len(set(pins)) != len(pins):
        raise PrototypeError(f"{where}: actuators.pins needs one distinct pin per channel ({len(nodes)})")
    cells = tuple(grid.cells)
    corners = tuple(tuple(nodes.index(c) for c in _corners(cell)) for cell in cells)
    exits = tuple(dict(e) for e in s.get("exits", []))
    for k, e in enumerate(exits):
        if not {"I", "J", "side"} <= set(e) or not grid.has_cell(e["I"], e["J"]) or e["side"] not in "WESN":
            raise PrototypeError(f"{where}: surface.exits[{k}] = {e!r} needs I, J of a present cell and side W/E/S/N")
    stroke = _need(a, "stroke_mm", f"{where} [actuators]", float)
    res = _need(mo, "resolution_mm", f"{where} [motion]", float)
    proto = Prototype(
        name=raw.get("name", path.stem), n=n, m=m,
        W_mm=_need(s, "W_mm", f"{where} [surface]", float), L_mm=_need(s, "L_mm", f"{where} [surface]", float),
        mask=mask, cells=cells, nodes=nodes, pins=pins, cell_corners=corners, exits=exits,
        actuator_model=a.get("model", ""), stroke_mm=stroke,
        speed_mm_s=_need(a, "speed_mm_s", f"{where} [actuators]", float),
        pulse_min_us=_need(a, "pulse_min_us", f"{where} [actuators]", int),
        pulse_max_us=_need(a, "pulse_max_us", f"{where} [actuators]", int),
        frame_us=_need(a, "frame_us", f"{where} [actuators]", int),
        resolution_mm=res, slew_mm_s=_need(mo, "slew_mm_s", f"{where} [motion]", float),
        safe_height_mm=_need(mo, "safe_height_mm", f"{where} [motion]", float),
        flat_tolerance_mm=_need(mo, "flat_tolerance_mm", f"{where} [motion]", float), raw=raw)
    for name in ("W_mm", "L_mm", "stroke_mm", "slew_mm_s", "resolution_mm", "frame_us"):
        if not getattr(proto, name) > 0:
            raise PrototypeError(f"{where}: {name} must be > 0, got {getattr(proto, name)!r}")
    if not 0 <= proto.safe_height_mm <= stroke:
        raise PrototypeError(f"{where}: motion.safe_height_mm = {proto.safe_height_mm} must be within the stroke")
    return proto


# --- scenarios -------------------------------------------------------------------------------
def scenario_fields(proto: Prototype, length_unit: str) -> dict[str, object]:
    """The scenario fields the prototype defines (dotted name -> value in ``length_unit``):
    the surface, and the firmware's motion law (slew, control tick, command resolution) that
    ``actuators.model = "firmware"`` uses."""
    f = _unit(length_unit)
    rows = proto.mask.T[::-1].tolist()
    return {
        "surface.cols": proto.n, "surface.rows": proto.m,
        "surface.W": proto.W_mm / f, "surface.L": proto.L_mm / f,
        "surface.stroke": proto.stroke_mm / f,
        "surface.mask": rows, "surface.exits": [copy.deepcopy(e) for e in proto.exits],
        "actuators.slew": proto.slew_mm_s / f,
        "actuators.update_period": proto.update_period_s,
        "actuators.resolution": proto.resolution_mm / f,
    }


def resolve_path(value: str) -> Path:
    """A ``surface.prototype`` value: absolute, or relative to the repository root."""
    p = Path(value)
    return p if p.is_absolute() else REPO_ROOT / p


def fill_scenario(data: dict, source: str = "scenario") -> None:
    """Fill a scenario's fields from the prototype named by ``surface.prototype`` (in place).

    A field the prototype defines may be written in the scenario only with the prototype's
    value (so an override that contradicts the prototype is refused, not silently ignored).
    Raises PrototypeError naming the field.
    """
    ref = (data.get("surface") or {}).get("prototype")
    if ref is None:
        return
    if not isinstance(ref, str):
        raise PrototypeError(f"{source}: surface.prototype = {ref!r} must be a path (e.g. 'hardware/prototype.toml')")
    path = resolve_path(ref)
    if not path.exists():
        raise PrototypeError(f"{source}: surface.prototype = {ref!r}: no such file {path}")
    if not path.is_file():
        raise PrototypeError(f"{source}: surface.prototype = {ref!r}: {path} is not a regular file")
    proto = load_prototype(path)
    unit = data.get("length_unit", "m")
    for dotted, value in scenario_fields(proto, unit).items():
        sec, key = dotted.split(".")
        have = data.setdefault(sec, {}).get(key)
        if have is None:
            data[sec][key] = value
        elif not _same(have, value):
            raise PrototypeError(f"{source}: {dotted} = {have!r} contradicts surface.prototype = {ref!r} "
                                 f"(which gives {value!r}); remove {dotted} or surface.prototype")


def _same(a, b) -> bool:
    if isinstance(b, float):
        return isinstance(a, (int, float)) and not isinstance(a, bool) and abs(a - b) <= 1e-9 * max(1.0, abs(b))
    return a == b
