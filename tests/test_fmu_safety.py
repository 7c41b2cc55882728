"""What a receiving machine and a foreign host can rely on (docs/fmi.md): the shipped binaries
need glibc 2.17 at most and carry no path of this machine; a serialised FMU state is plain data
(a crafted one carrying a pickle payload is refused and runs nothing, a NaN clock too); FMUs
whose bundled code differs each run their own in one process and leave sys.path as they found
it; a plant step that would cost more than its budget answers fmi2Error within a second; the
documentation every FMU carries; the Windows DLL loaded by a C host under Wine fails cleanly
without a Python, refuses a 3.8 by name, and with the embeddable Windows CPython 3.13 and numpy
steps a tilted masked plant to the linux64 values.

References: the ELF headers (readelf/objdump, independent of our build), hand-derived
expectations (a doubled travel, the state header layout of docs/fmi.md), twin instances, and
for the win64 DLL the linux64 binary run by the build Python in a Linux C host.
"""
from __future__ import annotations

import ctypes
import os
import re
import shutil
import struct
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tests.state_bytes import serialized_state
from tests.support.conformance import ERROR, OK, Fmu

ROOT = Path(__file__).resolve().parent.parent
KINDS = ("plant", "actuators", "controller")
MODELS = {"plant": "MorphsurfPlant", "actuators": "MorphsurfActuators", "controller": "MorphsurfController"}
SER_HEADER = 112  # docs/fmi.md: 6 x 4 bytes, GUID 64, t, t0, size


def _machine_paths() -> list[str]:
    """Paths of this machine that must not appear in an FMU: the checkout, the venv, the
    build interpreter's installation and the home folder's caches."""
    out = {str(ROOT), sys.prefix, sys.base_prefix, os.path.realpath(sys.executable),
           str(Path.home() / ".cache")}
    return sorted(p for p in out if len(p) > 4)


@pytest.mark.parametrize("kind", KINDS)
def test_shipped_binary_needs_glibc_2_17_and_names_no_path_of_this_machine(fmu_paths, kind, tmp_path):
    path = fmu_paths(kind, "T")
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
        so = tmp_path / "b.so"
        so.write_bytes(z.read(f"binaries/linux64/{MODELS[kind]}.so"))
        members = {n: z.read(n) for n in names}
    versions = set(re.findall(r"GLIBC_(\d+)\.(\d+)", subprocess.run(
        ["objdump", "-T", str(so)], capture_output=True, text=True, check=True).stdout))
    assert versions and max((int(a), int(b)) for a, b in versions) <= (2, 17), versions
    dyn = subprocess.run(["readelf", "-d", str(so)], capture_output=True, text=True, check=True).stdout
    needed = set(re.findall(r"\(NEEDED\).*\[(.+)\]", dyn))
    assert needed <= {"libc.so.6", "libdl.so.2", "libm.so.6", "libpthread.so.0", "ld-linux-x86-64.so.2"}, needed
    assert "RPATH" not in dyn and "RUNPATH" not in dyn
    sections = subprocess.run(["readelf", "-S", "-W", str(so)], capture_output=True, text=True, check=True).stdout
    assert ".symtab" not in sections and ".debug" not in sections  # stripped
    assert f"binaries/win64/{MODELS[kind]}.dll" in names
    for member, data in members.items():
        for p in _machine_paths():
            assert p.encode() not in data, (member, p)
    md = ET.fromstring(members["modelDescription.xml"])
    assert md.get("generationTool").startswith("morphsurf ")
    assert md.find("CoSimulation").get("needsExecutionTool") == "false"  # the model is inside
    assert "documentation/externalDependencies.html" in names


@pytest.mark.parametrize("kind", KINDS)
def test_every_fmu_documents_its_requirements_variables_and_an_example(fmu_paths, kind):
    with zipfile.ZipFile(fmu_paths(kind, "T")) as z:
        doc = z.read("documentation/index.html").decode()
        deps = z.read("documentation/externalDependencies.html").decode()
        md = ET.fromstring(z.read("modelDescription.xml"))
    # the run-time library the FMU needs, and how it is found (needsExecutionTool is false)
    for phrase in ('needsExecutionTool="false"', "CPython 3.9 to 3.13 with numpy",
                   "MORPHSURF_FMU_PYTHON", "python3 and then python3.13", "python.exe in each folder of PATH",
                   "stderr", "NaN"):
        assert phrase in deps, phrase
    for phrase in ("Requirements", "CPython 3.9 to 3.13", "numpy", "MORPHSURF_FMU_PYTHON",
                   "glibc 2.17", "fmpy.simulate_fmu", "binaries/win64"):
        assert phrase in doc, phrase
    for sv in md.find("ModelVariables"):  # every variable, with its unit
        assert f"<code>{sv.get('name')}</code>" in doc, sv.get("name")
        unit = sv[0].get("unit")
        if unit:
            assert f"<td>{unit}</td>" in doc


_state_bytes = serialized_state


def _restore(i, blob: bytes):
    """(status of deserialise, status of set) for ``blob``."""
    from fmpy.fmi2 import fmi2FMUstate

    st = fmi2FMUstate()
    buf = (ctypes.c_char * len(blob)).from_buffer_copy(blob)
    s1 = i.dll.fmi2DeSerializeFMUstate(i.c, buf, ctypes.c_size_t(len(blob)), ctypes.byref(st))
    s2 = i.dll.fmi2SetFMUstate(i.c, st) if s1 == OK else None
    if s1 == OK:
        i.dll.fmi2FreeFMUstate(i.c, ctypes.byref(st))
    return s1, s2


class _Payload:
    """Unpickling this runs code: it creates the file ``path``."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (str(self.path), "w"))


def test_a_crafted_state_with_a_pickle_payload_is_refused_and_runs_nothing(fmu_paths, tmp_path):
    """A state with this FMU's valid header (GUID, size, version, clock) whose body is a pickle
    that would create a file: deserialising it is allowed (the header is right), setting it is
    refused with fmi2Error, the file is never created, and the instance steps on exactly like a
    twin that never saw it. A NaN or infinite clock in the header is refused at deserialisation;
    a truncated body, an unknown array type and a pickled array at set."""
    import pickle

    f = Fmu(fmu_paths("plant", "T"), tmp_path / "x")
    i, twin = f.instance(), f.instance()
    try:
        for inst in (i, twin):
            assert inst.init() == OK and inst.step(0.0, 0.1) == OK
        good = _state_bytes(i)
        head = bytearray(good[:SER_HEADER])
        assert head[:4] == b"SFSM"  # magic "MSFS" as a little-endian uint32
        marker = tmp_path / "pwned"
        body = pickle.dumps(_Payload(marker))
        crafted = bytes(head[:104]) + struct.pack("<Q", len(body)) + body
        mark = i.mark()
        assert _restore(i, crafted) == (OK, ERROR)
        assert not marker.exists()
        assert "not a state of this FMU" in i.since(mark)
        # the same bytes behind the runtime's own magic, and a real body with a pickled array
        for body in (b"MSPY" + struct.pack("<III", 1, 1, 0) + body,
                     good[SER_HEADER:SER_HEADER + 16 + 8 * 0] + pickle.dumps(np.zeros(3)),
                     good[SER_HEADER:-9]):
            assert _restore(i, bytes(head[:104]) + struct.pack("<Q", len(body)) + body) == (OK, ERROR)
        assert not marker.exists()
        for field, offset in (("t", 88), ("t0", 96)):
            for bad in (float("nan"), float("inf")):
                h = bytearray(good)
                h[offset:offset + 8] = struct.pack("<d", bad)
                assert _restore(i, bytes(h))[0] == ERROR, (field, bad)
        other_guid = bytearray(good)
        other_guid[24:28] = b"zzzz"
        assert _restore(i, bytes(other_guid))[0] == ERROR
        # nothing changed: the next steps are the twin's, bit for bit; the good state restores
        for inst in (i, twin):
            assert inst.step(0.1, 0.1) == OK
        assert np.array_equal(i.snapshot()[1], twin.snapshot()[1])
        assert _restore(i, good) == (OK, OK)
    finally:
        i.free()
        twin.free()


def test_two_fmus_with_different_bundled_code_each_run_their_own_and_leave_sys_path(tmp_path):
    """FMU A is built from this checkout, FMU B from a copy whose actuator block counts every
    metre travelled twice. In one process (fmpy, each extracted to a folder deleted after its
    run), B's travel is twice A's for the same commands (hand-derived), A's equals its own
    first run, and sys.path is the same list before and after."""
    from tests.conftest import STRUCTURES

    copy = tmp_path / "src"
    shutil.copytree(ROOT / "fmus", copy / "fmus", ignore=shutil.ignore_patterns("__pycache__"))
    blk = copy / "fmus" / "actuator_dynamics" / "block.py"
    text = blk.read_text()
    assert "buf[self._itr] += np.abs(dz).sum()" in text
    blk.write_text(text.replace("buf[self._itr] += np.abs(dz).sum()", "buf[self._itr] += 2 * np.abs(dz).sum()"))
    out = {}
    for name, root in (("A", ROOT), ("B", copy)):
        code = (f"import sys; sys.path.insert(0, {str(root)!r}); from fmus.build import build_fmu; "
                f"print(build_fmu('actuators', {STRUCTURES['T']!r}, {str(tmp_path / name)!r}))")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        out[name] = r.stdout.strip().splitlines()[-1]
    code = textwrap.dedent(f"""
        import sys, fmpy
        from fmpy import read_model_description
        before = list(sys.path)
        res = {{}}
        for name, p in (("A", {out['A']!r}), ("B", {out['B']!r}), ("A2", {out['A']!r})):
            md = read_model_description(p)
            ins = [v.name for v in md.modelVariables if v.causality == "input"]
            import numpy as np
            sig = np.array([(0.0,) + (0.06,) * len(ins), (1.0,) + (0.06,) * len(ins)],
                           dtype=[("time", float)] + [(n, float) for n in ins])
            r = fmpy.simulate_fmu(p, stop_time=1.0, step_size=0.1, input=sig, output=["travel"])
            res[name] = float(r["travel"][-1])
        print("TRAVEL", res["A"], res["B"], res["A2"])
        print("SAME_PATH", sys.path == before)
        print("LIBS", sorted({{m.split(".")[0] for m in sys.modules if m.startswith("msurf_actuators_")}}))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("TRAVEL")).split()
    a, b, a2 = (float(v) for v in line[1:])
    assert a > 0.1 and b == pytest.approx(2 * a, rel=1e-12) and a2 == a
    assert "SAME_PATH True" in r.stdout
    libs = next(ln for ln in r.stdout.splitlines() if ln.startswith("LIBS"))
    assert libs.count("_lib") == 2, libs  # two packages, one per code digest


def test_a_plant_step_that_would_cost_too_much_answers_fmi2error_on_its_speed(fmu_paths, tmp_path):
    """An initial speed of 1e12 m/s is refused when set (beyond 1 km/s, the bound), and so is a
    position of 1e300; with g = 1e16 on a cell tilted 1:1 an object reaches ~1e13 m/s within a
    step of 1 ms: the step returns fmi2Error refused by the speed estimate (the cell lines it
    would cross: a count, not the step's 30 s clock, whose message says "event passes"),
    naming the object and its speed, and the instance is in its error state (the next step is
    refused, fmi2Reset recovers)."""
    f = Fmu(fmu_paths("plant", "S11"), tmp_path / "x")
    i = f.instance()
    try:
        assert i.setup() == OK and i.enter() == OK
        mark = i.mark()
        assert i.set("obj[1].vx0", 1e12) == ERROR and "obj[1].vx0" in i.since(mark)
        assert i.set("obj[1].x0", 1e300) == ERROR
        assert i.set("g", 1e16) == OK and i.exit() == OK
        z = {n: (1.0 if n in ("z[2,1]", "z[2,2]") else 0.0) for n in f.vr if n.startswith("z[")}
        for n, v in z.items():
            assert i.set(n, v) == OK
        mark = i.mark()
        assert i.step(0.0, 1e-3) == ERROR
        msg = i.since(mark)
        assert "obj[1]" in msg and "speed" in msg and "step budget" in msg and "error state" in msg, msg
        assert "cell lines" in msg and "event passes" not in msg, msg
        assert i.step(0.0, 1e-3) == ERROR
        assert i.dll.fmi2Reset(i.c) == OK and i.init() == OK and i.step(0.0, 0.1) == OK
    finally:
        i.free()


def test_the_windows_dll_fails_cleanly_in_a_c_host_under_wine(fmu_paths, tmp_path):
    """tests/fmi_c_host.c cross-compiled for 64-bit Windows loads the actuator FMU's win64 DLL
    under Wine (which has no Python): fmi2Instantiate returns NULL after one message saying
    that no Python was found. (With a Windows CPython it runs: the tests below.)"""
    wine = shutil.which("wine64") or next((p for p in ("/usr/lib/wine/wine64",) if os.path.exists(p)), None)
    assert wine, "wine64 is installed by scripts/install_test_deps.sh"
    exe = tmp_path / "host.exe"
    # -O2 as the FMU's DLL (fmus/build.py): zig then reuses the C library it built for that
    # (building mingw-w64's for another optimisation level takes over a minute on a new machine)
    subprocess.run([sys.executable, "-m", "ziglang", "cc", "-target", "x86_64-windows-gnu", "-O2", "-s", "-o",
                    str(exe), str(ROOT / "tests" / "fmi_c_host.c")], check=True, cwd=tmp_path)
    path = fmu_paths("actuators", "T")
    d = tmp_path / "fmu"
    with zipfile.ZipFile(path) as z:
        z.extractall(d)
        guid = ET.fromstring(z.read("modelDescription.xml")).get("guid")
    dll = "Z:" + str(d / "binaries" / "win64" / "MorphsurfActuators.dll").replace("/", "\\")
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "WINEPREFIX": str(_wine_prefix()),
           "WINEDEBUG": "-all"}
    r = subprocess.run([wine, str(exe), dll, "file:///Z:" + str(d / "resources"), guid, "0.1", "2", "0.06",
                        "1", "0", "1"], capture_output=True, text=True, timeout=300, env=env,
                       stdin=subprocess.DEVNULL)
    logs = [ln for ln in r.stdout.splitlines() if ln.startswith("LOG")]
    assert r.returncode == 1 and "instantiate failed" in r.stdout, r.stdout + r.stderr
    assert len(logs) == 1 and logs[0].startswith("LOG 3 chost: fmi2Instantiate: no Python found"), logs


_NULL_HOST = """
import ctypes, math, sys
lib = ctypes.CDLL(sys.argv[1])
LOG = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_char_p)
log = LOG(lambda env, name, status, cat, msg: print("LOG", status, msg.decode()))
class CB(ctypes.Structure):
    _fields_ = [("logger", LOG), ("a", ctypes.c_void_p), ("f", ctypes.c_void_p), ("s", ctypes.c_void_p),
                ("e", ctypes.c_void_p)]
lib.fmi2Instantiate.restype = ctypes.c_void_p
c = lib.fmi2Instantiate(b"x", 1, b"{not-this-fmu}", sys.argv[2].encode(), ctypes.byref(CB(log, None, None, None, None)), 0, 0)
vr = (ctypes.c_uint * 3)(0, 1, 2)
val = (ctypes.c_double * 3)(0.25, 0.5, 0.75)
for _ in range(2):
    print("GET", lib.fmi2GetReal(ctypes.c_void_p(c), vr, ctypes.c_size_t(3), val), [math.isnan(v) for v in val])
"""


def test_reading_from_the_null_of_a_failed_instantiate_gives_nan_and_says_why_on_stderr(fmu_paths, tmp_path):
    """A host that ignores fmi2Instantiate's NULL (Ecos) and reads Reals from it: fmi2Error and
    NaN in every slot (they held 0.25, 0.5, 0.75), the instantiation's reason on stderr, and
    the NULL call said once there, not per call."""
    with zipfile.ZipFile(fmu_paths("actuators", "T")) as z:
        z.extractall(tmp_path / "f")
    so = tmp_path / "f" / "binaries" / "linux64" / "MorphsurfActuators.so"
    r = subprocess.run([sys.executable, "-c", _NULL_HOST, str(so), (tmp_path / "f" / "resources").as_uri()],
                       capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("LOG 3 fmi2Instantiate: GUID {not-this-fmu} does not match this FMU's "), lines
    assert lines[1:] == ["GET 3 [True, True, True]"] * 2, lines
    err = r.stderr.splitlines()
    assert len(err) == 2, err
    assert err[0].startswith("morphsurf FMU x: fmi2Instantiate failed: GUID {not-this-fmu} does not match"), err
    assert err[1].startswith("morphsurf FMU: fmi2GetReal called without an instance (fmi2Instantiate failed: "
                             "GUID {not-this-fmu} does not match"), err
    assert err[1].endswith("): every Real read from it is NaN"), err


def _wine_prefix() -> Path:
    """One Wine prefix per machine, kept (creating it takes seconds)."""
    p = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "morphsurf" / "wine"
    p.parent.mkdir(parents=True, exist_ok=True)
    return p


# --- the win64 DLL with a Windows CPython (scripts/windows_python.sh), under Wine ------------
#: a surface no other test uses: S(4,5) with two cells masked out, 4 objects, tilted
WIN_STRUCTURE = {"n": 4, "m": 5, "objects": 4,
                 "mask": [[1, 1, 1, 1, 1], [1, 0, 1, 1, 1], [1, 1, 1, 0, 1], [1, 1, 1, 1, 1]],
                 "params": {"W": 0.5, "L": 0.4, "stroke": 0.2, "Ir": 1, "Jr": 1}}
WIN_STEP, WIN_STEPS, WIN_TILT = "0.05", "30", "0:0.002"  # z of input i = 0.002 i: a tilted plane


def _wine() -> str:
    wine = shutil.which("wine64") or next((p for p in ("/usr/lib/wine/wine64",) if os.path.exists(p)), None)
    assert wine, "wine64 is installed by scripts/install_test_deps.sh"
    return wine


def _winpath(p: Path) -> str:
    return "Z:" + str(p).replace("/", "\\")


@pytest.fixture(scope="module")
def windows_plant(tmp_path_factory):
    """The Windows CPython folder, the plant FMU of WIN_STRUCTURE extracted, tests/fmi_c_host.c
    built for Windows (zig) and for Linux (cc), and the host arguments after the binary."""
    r = subprocess.run(["bash", str(ROOT / "scripts" / "windows_python.sh"), sys.executable], capture_output=True,
                       text=True, timeout=1200, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr[-2000:]
    winpy = Path(r.stdout.strip().splitlines()[-1])
    assert (winpy / "python.exe").exists() and (winpy / "Lib" / "site-packages" / "numpy").is_dir()
    from fmus.build import build_fmu

    d = tmp_path_factory.mktemp("win")
    fmu = d / "fmu"
    with zipfile.ZipFile(build_fmu("plant", WIN_STRUCTURE, d / "b")) as z:
        z.extractall(fmu)
        root = ET.fromstring(z.read("modelDescription.xml"))
    svs = root.find("ModelVariables").findall("ScalarVariable")
    ins = [v.get("valueReference") for v in svs if v.get("causality") == "input"]
    outs = [v.get("valueReference") for v in svs if v.get("causality") == "output"]
    assert len(ins) == 30 and len(outs) > 20
    exe, native = d / "host.exe", d / "chost"
    subprocess.run([sys.executable, "-m", "ziglang", "cc", "-target", "x86_64-windows-gnu", "-O2", "-s", "-o",
                    str(exe), str(ROOT / "tests" / "fmi_c_host.c")], check=True, cwd=d)
    subprocess.run([shutil.which("cc") or shutil.which("gcc"), "-O1", "-o", str(native),
                    str(ROOT / "tests" / "fmi_c_host.c"), "-ldl"], check=True)
    rest = [root.get("guid"), WIN_STEP, WIN_STEPS, WIN_TILT, str(len(ins)), *ins, *outs]
    return winpy, fmu, exe, native, rest


def _under_wine(exe: Path, args: list[str], tmp: Path, **env) -> subprocess.CompletedProcess:
    """exe under wine64, our prefix, stdio on pipes (Wine 8 gives a Windows Python that writes
    to a plain file an invalid handle)."""
    base = {"PATH": "/usr/bin:/bin", "HOME": str(tmp), "WINEPREFIX": str(_wine_prefix()), "WINEDEBUG": "-all"}
    return subprocess.run([_wine(), str(exe), *args], capture_output=True, text=True, timeout=600,
                          env={**base, **env}, input="")


def _outs(stdout: str) -> dict[str, float]:
    return {ln.split()[1]: float(ln.split()[2]) for ln in stdout.splitlines() if ln.startswith("OUT")}


def test_the_windows_dll_runs_a_tilted_masked_plant_with_a_windows_cpython_as_linux64(windows_plant, tmp_path):
    """The plant's win64 DLL in the Windows C host under Wine, its model run by the embeddable
    CPython 3.13 with numpy 2.1.3 (MORPHSURF_FMU_PYTHON), 30 steps on a tilted S(4,5) with two
    cells masked out: every output equals the linux64 .so's in the Linux C host (build Python)
    to 1e-12, and the objects moved."""
    winpy, fmu, exe, native, rest = windows_plant
    ref = subprocess.run([str(native), str(fmu / "binaries" / "linux64" / "MorphsurfPlant.so"),
                          (fmu / "resources").as_uri(), *rest], capture_output=True, text=True, timeout=300,
                         env={"PATH": "/usr/bin:/bin", "MORPHSURF_FMU_PYTHON": sys.executable})
    assert ref.returncode == 0 and "DONE" in ref.stdout, ref.stdout + ref.stderr
    r = _under_wine(exe, [_winpath(fmu / "binaries" / "win64" / "MorphsurfPlant.dll"),
                          "file:///Z:" + str(fmu / "resources"), *rest], tmp_path,
                    MORPHSURF_FMU_PYTHON=_winpath(winpy / "python.exe"))
    assert r.returncode == 0 and "DONE" in r.stdout, (r.stdout + r.stderr)[-3000:]
    a, b = _outs(ref.stdout), _outs(r.stdout)
    assert a.keys() == b.keys() and len(a) == len(rest) - 5 - 30
    assert max(abs(a[k] - b[k]) for k in a) <= 1e-12, max(abs(a[k] - b[k]) for k in a)
    x = [a[vr] for vr in rest[5 + 30:5 + 30 + 8]]  # obj[1..4].x, obj[1..4].y
    start = [0.25, 0.75, 1.25, 1.75, 0.2, 0.2, 0.2, 0.2]  # the cell centres they start at
    assert max(abs(p - q) for p, q in zip(x, start)) > 0.01, x  # the objects rolled downhill


def test_under_wine_a_python_3_8_is_refused_in_one_sentence_naming_every_candidate(windows_plant, tmp_path):
    """A Windows CPython is judged by the python3X.dll beside its python.exe (the FMU loads
    nothing it refuses, so the two folders hold empty files of those names): MORPHSURF_FMU_PYTHON
    naming a 3.8 is refused by name; with PATH (WINEPATH) holding a 3.8 and then a folder
    without any python3X.dll, the one message names both and why; with the 3.8 and then the
    embeddable 3.13, the 3.8 is passed over and the model runs."""
    winpy, fmu, exe, native, rest = windows_plant
    old, bare = tmp_path / "py38", tmp_path / "bare"
    for d, files in ((old, ("python.exe", "python38.dll")), (bare, ("python.exe",))):
        d.mkdir()
        for f in files:
            (d / f).write_bytes(b"")
    args = [_winpath(fmu / "binaries" / "win64" / "MorphsurfPlant.dll"), "file:///Z:" + str(fmu / "resources"), *rest]
    refused = f"{_winpath(old / 'python.exe')} is Python 3.8 (python38.dll), outside the 3.9-3.13 this FMU needs"
    r = _under_wine(exe, args, tmp_path, MORPHSURF_FMU_PYTHON=_winpath(old / "python.exe"))
    logs = [ln for ln in r.stdout.splitlines() if ln.startswith("LOG")]
    assert r.returncode == 1 and "instantiate failed" in r.stdout, r.stdout + r.stderr
    assert logs == [f"LOG 3 chost: fmi2Instantiate: MORPHSURF_FMU_PYTHON does not name a usable Python "
                    f"({refused}): point it at the python.exe of a CPython 3.9-3.13 with numpy"], logs
    assert refused in r.stderr, r.stderr
    r = _under_wine(exe, args, tmp_path, WINEPATH=f"{_winpath(old)};{_winpath(bare)}")
    logs = [ln for ln in r.stdout.splitlines() if ln.startswith("LOG")]
    assert r.returncode == 1 and len(logs) == 1, r.stdout + r.stderr
    assert logs[0].startswith("LOG 3 chost: fmi2Instantiate: no Python found: "), logs
    assert f"(looked at: {refused}; {_winpath(bare / 'python.exe')} has no python3X.dll beside it " in logs[0], logs
    assert logs[0].count("(") == logs[0].count(")"), logs
    # the 3.8 first on PATH, the embeddable 3.13 next: passed over, and the model runs
    r = _under_wine(exe, args, tmp_path, WINEPATH=f"{_winpath(old)};{_winpath(winpy)}")
    assert r.returncode == 0 and "DONE" in r.stdout, (r.stdout + r.stderr)[-3000:]
    assert len(_outs(r.stdout)) == len(rest) - 5 - 30


@pytest.mark.parametrize("engine", ["point", "mujoco"])
def test_a_plant_state_restored_from_its_bytes_steps_on_bit_for_bit(tmp_path, engine):
    """Both plants (the point-mass core and the MuJoCo block) on the T, heights tilting every
    cell: state after 3 steps serialised, 3 more steps, the state deserialised and set (in a
    fresh instance too), 3 steps again: every variable equal, bit for bit (the objects moved)."""
    from fmus.build import build_fmu
    from tests.conftest import STRUCTURES

    st = dict(STRUCTURES["T"], **({"plant_engine": "mujoco"} if engine == "mujoco" else {}))
    f = Fmu(build_fmu("plant", st, tmp_path / "b"), tmp_path / "x")
    i, j = f.instance(), f.instance()
    try:
        z = {n: 0.02 * int(n[2]) for n in f.vr if n.startswith("z[")}  # rises along x
        for inst in (i, j):
            assert inst.init() == OK
            for n, v in z.items():
                assert inst.set(n, v) == OK
        h = 0.05
        for k in range(3):
            assert i.step(k * h, h) == OK
        blob = _state_bytes(i)
        for k in range(3, 6):
            assert i.step(k * h, h) == OK
        ref = i.snapshot()[1]
        for inst in (i, j):  # the same instance, and a fresh one that never stepped
            assert _restore(inst, blob) == (OK, OK)
            for k in range(3, 6):
                assert inst.step(k * h, h) == OK, inst.since(0)
            assert np.array_equal(inst.snapshot()[1], ref)
        x0, x = i.get_reals([f.vr["obj[1].x0"], f.vr["obj[1].x"]])[1]
        assert abs(x - x0) > 1e-4, (x0, x)  # the object moved downhill
    finally:
        i.free()
        j.free()
