"""Build the three FMUs for one surface structure with pythonfmu.

The structure (n, m, mask, number of objects, exits, length unit) is baked into each FMU;
parameters become FMI parameters whose start values come from ``structure['params']``.
Each FMU bundles the pure-Python code it needs as a package of its own name
(``msurf_plant_lib``, ...), so FMUs of different structures load side by side in one process.
"""
from __future__ import annotations

import hashlib
import logging
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .common.block import BlockError
from .common.geometry import GeometryError, Grid

__all__ = ["KINDS", "BuildError", "normalize_structure", "validate", "build_fmu", "build_all"]

log = logging.getLogger(__name__)
HERE = Path(__file__).resolve().parent

#: kind -> (subpackage, block class, model name)
KINDS = {
    "plant": ("surface_plant", "PlantBlock", "MorphsurfPlant"),
    "actuators": ("actuator_dynamics", "ActuatorBlock", "MorphsurfActuators"),
    "controller": ("controller", "ControllerBlock", "MorphsurfController"),
}
_COMMON = ("__init__.py", "geometry.py", "block.py", "slave.py")


class BuildError(ValueError):
    """A structure or parameter cannot be built; the message names it."""


def normalize_structure(structure: dict) -> dict:
    """Plain-Python copy of a structure with the mask as nested lists of bools."""
    s = dict(structure)
    for key in ("n", "m", "objects"):
        if key not in s:
            raise BuildError(f"structure is missing {key!r}")
        v = s[key]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) != v:
            raise BuildError(f"{key} must be an integer, got {v!r}")
        s[key] = int(v)
    if s.get("mask") is not None:
        mask = np.asarray(s["mask"], dtype=bool)
        s["mask"] = mask.tolist()
    s["params"] = {k: (v if isinstance(v, str) else float(v) if not isinstance(v, (int, np.integer)) else int(v))
                   for k, v in dict(s.get("params", {})).items()}
    s["exits"] = [dict(e) for e in s.get("exits", [])]
    for key in ("x0", "y0"):
        if s.get(key) is not None:
            s[key] = [float(v) for v in s[key]]
    s.setdefault("length_unit", "m")
    return s


def validate(structure: dict) -> dict:
    """Validate a structure and its parameter start values; BuildError names what is wrong."""
    s = normalize_structure(structure)
    try:
        for name in ("n", "m"):
            if s[name] < 1:
                raise BuildError(f"{name} must be >= 1, got {s[name]}")
        if s["objects"] < 1:
            raise BuildError(f"objects must be >= 1, got {s['objects']}")
        p = s["params"]
        grid = Grid(s["n"], s["m"], p.get("W", 1.0), p.get("L", 1.0), s.get("mask"))
        for key in ("x0", "y0"):
            if s.get(key) is not None and len(s[key]) != s["objects"]:
                raise BuildError(f"{key} has {len(s[key])} values but objects = {s['objects']}")
        if "Ir" in p or "Jr" in p:
            grid.check_cell(int(p.get("Ir", 1)), int(p.get("Jr", 1)), "reference cell (Ir, Jr)")
        for name, lo, strict in (("stroke", 0.0, True), ("tau", 0.0, False), ("v_max", 0.0, False),
                                 ("W", 0.0, True), ("L", 0.0, True), ("g", 0.0, True),
                                 ("mass", 0.0, True), ("b", 0.0, False), ("period", 0.0, True)):
            if name in p:
                v = float(p[name])
                if not np.isfinite(v) or (v <= lo if strict else v < lo):
                    label = "l (stroke)" if name == "stroke" else name
                    raise BuildError(f"{label} must be {'>' if strict else '>='} {lo:g}, got {v!r}")
        # the blocks check the rest of the structure (exits, mask, object count) when declared
        from .actuator_dynamics.block import ActuatorBlock
        from .controller import core as ccore
        from .controller.block import ControllerBlock
        from .surface_plant.block import PlantBlock
        for block in (PlantBlock, ActuatorBlock):
            block(s)
        if "law" in p and isinstance(p["law"], str) and p["law"] not in ccore.LAWS:
            raise BuildError(f"law must be one of {sorted(ccore.LAWS)}, got {p['law']!r}")
        if s.get("x0") is not None and s.get("y0") is not None:
            bad = np.flatnonzero(~grid.inside(s["x0"], s["y0"]))
            if bad.size:
                k = int(bad[0])
                raise BuildError(f"obj[{k + 1}] start ({s['x0'][k]:g}, {s['y0'][k]:g}) is not on a present cell")
        ControllerBlock(s)  # after the law-name check: it maps the name to its code
    except (GeometryError, BlockError) as e:
        raise BuildError(str(e)) from None
    return s


def _stage_library(kind: str, dest: Path) -> str:
    sub = KINDS[kind][0]
    lib = f"msurf_{kind}_lib"
    root = dest / lib
    (root / "common").mkdir(parents=True)
    (root / sub).mkdir()
    (root / "__init__.py").write_text('"""Bundled morphsurf model code."""\n')
    for f in _COMMON:
        shutil.copy2(HERE / "common" / f, root / "common" / f)
    for f in ("__init__.py", "core.py", "block.py"):
        shutil.copy2(HERE / sub / f, root / sub / f)
    return lib


def _digest(kind: str, s: dict) -> str:
    h = hashlib.sha1(repr(sorted(s.items())).encode())
    sub = KINDS[kind][0]
    for f in [HERE / "common" / f for f in _COMMON] + [HERE / sub / f for f in ("core.py", "block.py")]:
        h.update(f.read_bytes())
    return h.hexdigest()[:10]


def build_fmu(kind: str, structure: dict, out_dir: str | Path) -> Path:
    """Build one FMU (``kind`` in :data:`KINDS`) into ``out_dir``; returns its path."""
    from pythonfmu.builder import FmuBuilder

    if kind not in KINDS:
        raise BuildError(f"kind must be one of {sorted(KINDS)}, got {kind!r}")
    s = validate(structure)
    sub, block_cls, model = KINDS[kind]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="msurf_build_") as tmp:
        tmp = Path(tmp)
        lib = _stage_library(kind, tmp)
        module = f"msurf_{kind}_{_digest(kind, s)}"
        script = tmp / f"{module}.py"
        script.write_text(
            f'"""Generated by morphsurf build: {model} for S({s["n"]},{s["m"]}), '
            f'{s["objects"]} objects."""\n'
            f"from {lib}.common.slave import BlockSlave\n"
            f"from {lib}.{sub}.block import {block_cls}\n\n"
            "# pythonfmu 0.7 drops a reference to this module's globals on every instantiation\n"
            "# before the slave exists; these keep them alive until BlockSlave balances it.\n"
            "_GLOBALS_REFS = [globals()] * 8\n\n\n"
            f"class {model}(BlockSlave):\n"
            f"    BLOCK = {block_cls}\n"
            f"    STRUCTURE = {s!r}\n")
        dest = out_dir / f"{model}.fmu"
        if dest.exists():
            dest.unlink()
        FmuBuilder.build_FMU(script, dest=dest, project_files=[tmp / lib],
                             needsExecutionTool=False)
    log.info("built %s", dest)
    return dest


def build_all(structure: dict, out_dir: str | Path) -> dict[str, Path]:
    """Build the plant, actuator and controller FMUs; returns kind -> path."""
    validate(structure)
    return {kind: build_fmu(kind, structure, out_dir) for kind in KINDS}
