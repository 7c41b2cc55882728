"""Build the three FMUs for one surface structure with pythonfmu.

The structure (n, m, mask, number of objects, exits, length unit) is baked into each FMU;
parameters become FMI parameters whose start values come from ``structure['params']``.
Each FMU bundles the pure-Python code it needs as a package of its own name
(``msurf_plant_lib``, ...), so FMUs of different structures load side by side in one process.
"""
from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import zipfile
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
_COMMON = ("__init__.py", "geometry.py", "block.py", "slave.py", "runtime.py")
_LAYER = "fmi2_layer.c"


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
        if s.get("plant_engine") == "mujoco":
            from .surface_plant.mujoco_block import MujocoPlantBlock
            MujocoPlantBlock(s)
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


def _stage_library(kind: str, dest: Path, variant: str = "") -> str:
    sub = KINDS[kind][0]
    # a variant (the MuJoCo plant) gets a package of its own: a plant FMU loaded and freed
    # before leaves msurf_plant_lib in sys.modules pointing at its deleted resources
    lib = f"msurf_{kind}{variant}_lib"
    root = dest / lib
    (root / "common").mkdir(parents=True)
    (root / sub).mkdir()
    (root / "__init__.py").write_text('"""Bundled morphsurf model code."""\n')
    for f in _COMMON:
        shutil.copy2(HERE / "common" / f, root / "common" / f)
    for f in sorted((HERE / sub).glob("*.py")):  # every block of the kind (e.g. the MuJoCo plant)
        shutil.copy2(f, root / sub / f.name)
    return lib


def _digest(kind: str, s: dict, extra: str = "") -> str:
    h = hashlib.sha1(repr(sorted(s.items())).encode() + extra.encode())
    sub = KINDS[kind][0]
    for f in ([HERE / "common" / f for f in _COMMON + (_LAYER,)]
              + sorted((HERE / sub).glob("*.py"))):
        h.update(f.read_bytes())
    return h.hexdigest()[:10]


def _python_link() -> dict[str, str]:
    """Include directory, library directory, library name and shared-library path of the
    running Python (what fmi2_layer.c is compiled and linked against)."""
    cv = sysconfig.get_config_var
    inc = sysconfig.get_paths()["include"]
    libdir = cv("LIBDIR") or ""
    ver = cv("LDVERSION") or cv("py_version_short")
    soname = cv("INSTSONAME") or f"libpython{ver}.so"
    cands = [Path(libdir) / soname, Path(libdir) / f"libpython{ver}.so",
             Path(cv("LIBPL") or libdir) / f"libpython{ver}.so"]
    lib = next((p for p in cands if p.exists()), None)
    if lib is None or not (Path(inc) / "Python.h").exists():
        raise BuildError(f"the FMI binary needs Python's headers and shared library "
                         f"(looked for {inc}/Python.h and {cands[0]}): install the "
                         f"python{ver} development files")
    return {"include": inc, "libdir": str(lib.parent), "lib": f"python{ver}",
            "libpython": str(lib.resolve())}


def fmi_binary() -> Path:
    """The project's FMI 2.0 binary (fmi2_layer.c) compiled for the running Python; cached
    per source and interpreter in ``$XDG_CACHE_HOME/morphsurf`` (or ~/.cache/morphsurf)."""
    src = HERE / "common" / _LAYER
    link = _python_link()
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise BuildError("the FMI binary needs a C compiler (cc or gcc on PATH, or $CC)")
    flags = ["-O2", "-g", "-shared", "-fPIC", "-fvisibility=hidden", "-Wall", "-Wextra",
             "-Wno-unused-parameter", f"-I{link['include']}"]
    libs = [f"-L{link['libdir']}", f"-l{link['lib']}", f"-Wl,-rpath,{link['libdir']}", "-ldl",
            "-lpthread", "-lm"]
    key = hashlib.sha1(src.read_bytes() + repr((cc, flags, libs, link, sys.version)).encode())
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "morphsurf"
    out = cache / f"fmi2_layer_{key.hexdigest()[:12]}.so"
    if out.exists():
        return out
    cache.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".{os.getpid()}.tmp")
    cmd = [*cc.split(), *flags, str(src), "-o", str(tmp), *libs]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise BuildError(f"compiling {src.name} failed ({' '.join(cmd)}):\n{r.stderr.strip()}")
    os.replace(tmp, out)  # atomic: parallel builds may race, each writes a whole file
    return out


def build_fmu(kind: str, structure: dict, out_dir: str | Path, *,
              step_size: float | None = None, stop_time: float | None = None) -> Path:
    """Build one FMU (``kind`` in :data:`KINDS`) into ``out_dir``; returns its path.

    ``step_size``/``stop_time`` become the DefaultExperiment (default step: the
    controller's sample period)."""
    from pythonfmu.builder import FmuBuilder

    if kind not in KINDS:
        raise BuildError(f"kind must be one of {sorted(KINDS)}, got {kind!r}")
    s = validate(structure)
    for label, v in (("step_size", step_size), ("stop_time", stop_time)):
        if v is not None and not (np.isfinite(v) and v > 0):
            raise BuildError(f"{label} must be finite and > 0, got {v!r}")
    if step_size is None:
        step_size = float(s["params"].get("period", 1.0 / 11.0))
    binary = fmi_binary()
    sub, block_cls, model = KINDS[kind]
    block_mod = "block"
    if kind == "plant" and s.get("plant_engine") == "mujoco":  # the MuJoCo-backed plant
        block_mod, block_cls = "mujoco_block", "MujocoPlantBlock"
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="msurf_build_") as tmp:
        tmp = Path(tmp)
        lib = _stage_library(kind, tmp, "_mujoco" if block_mod == "mujoco_block" else "")
        module = f"msurf_{kind}_{_digest(kind, s, repr((step_size, stop_time)))}"
        entry = tmp / f"{module}_entry.py"
        entry.write_text(
            f'"""Run-time entry of {model} for S({s["n"]},{s["m"]}), {s["objects"]} objects: '
            'the FMI binary calls instantiate()."""\n'
            f"from {lib}.common.runtime import BlockRuntime\n"
            f"from {lib}.{sub}.{block_mod} import {block_cls} as BLOCK\n\n"
            f"STRUCTURE = {s!r}\n\n\n"
            "def instantiate(guid, instance_name):\n"
            "    return BlockRuntime(BLOCK, STRUCTURE)\n")
        script = tmp / f"{module}.py"
        script.write_text(
            f'"""Generated by morphsurf build: the model description of {model} (pythonfmu)."""\n'
            f"from {lib}.common.slave import BlockSlave\n"
            f"from {module}_entry import BLOCK, STRUCTURE\n\n\n"
            f"class {model}(BlockSlave):\n"
            "    BLOCK = BLOCK\n"
            "    STRUCTURE = STRUCTURE\n"
            f"    STEP_SIZE = {float(step_size)!r}\n"
            f"    STOP_TIME = {None if stop_time is None else float(stop_time)!r}\n")
        dest = out_dir / f"{model}.fmu"
        if dest.exists():
            dest.unlink()
        raw = tmp / f"{model}.pythonfmu.fmu"
        FmuBuilder.build_FMU(script, dest=raw, project_files=[tmp / lib, entry],
                             needsExecutionTool=False)
        _finish_archive(raw, dest, model, module, binary)
    log.info("built %s", dest)
    return dest


def _finish_archive(raw: Path, dest: Path, model: str, module: str, binary: Path) -> None:
    """pythonfmu's archive with the project's FMI binary in place of pythonfmu's, without
    pythonfmu's own sources and Windows binary (unused at run time), and with the settings
    the binary reads (Python installation, entry module, GUID)."""
    import xml.etree.ElementTree as ET

    link = _python_link()
    with zipfile.ZipFile(raw) as zin:
        guid = ET.fromstring(zin.read("modelDescription.xml")).get("guid")
        settings = (f"executable={sys.executable}\nlibpython={link['libpython']}\n"
                    f"module={module}_entry\nguid={guid}\n")
        tmp = dest.with_suffix(".fmu.tmp")
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zout:
            for item in zin.infolist():
                name = item.filename
                if name.startswith(("binaries/", "resources/pythonfmu/")):
                    continue
                out = zipfile.ZipInfo(name, date_time=item.date_time)
                out.external_attr = item.external_attr
                out.compress_type = zipfile.ZIP_DEFLATED  # pythonfmu stores them uncompressed
                zout.writestr(out, zin.read(name))
            zout.writestr("resources/morphsurf_python.txt", settings)
            info = zipfile.ZipInfo(f"binaries/linux64/{model}.so", date_time=(2024, 1, 1, 0, 0, 0))
            info.external_attr = 0o755 << 16  # executable, as hosts that exec-check expect
            info.compress_type = zipfile.ZIP_DEFLATED
            zout.writestr(info, binary.read_bytes())
    os.replace(tmp, dest)


def build_all(structure: dict, out_dir: str | Path,
              step_sizes: dict[str, float] | None = None,
              stop_time: float | None = None) -> dict[str, Path]:
    """Build the plant, actuator and controller FMUs; returns kind -> path.

    ``step_sizes`` (kind -> s) and ``stop_time`` go into each DefaultExperiment."""
    validate(structure)
    steps = step_sizes or {}
    return {kind: build_fmu(kind, structure, out_dir, step_size=steps.get(kind), stop_time=stop_time)
            for kind in KINDS}
