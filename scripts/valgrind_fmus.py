"""Run one stress process (scripts/stress_fmus.py's child: every failing call of the
conformance table on the three FMUs, the closed loop, free, exit) under valgrind's memcheck
and report the invalid reads, writes and frees, split into those whose stack passes through
an FMU binary and the others (by hand; needs valgrind).

    .venv/bin/python scripts/valgrind_fmus.py [--fmus DIR] [--stop 2]

PYTHONMALLOC=malloc makes Python use malloc directly, so valgrind sees every allocation
(with Python's own allocator it reports false invalid reads). Exit code 1 when an error
is attributed to an FMU binary.
"""
from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

KINDS = ("Invalid read", "Invalid write", "Invalid free", "Mismatched free", "Source and destination overlap")


def analyse(log: str, binaries=("Morphsurf", "fmi2_layer")) -> dict:
    """Count memcheck errors by kind, and those with an FMU binary in their stack."""
    blocks = re.split(r"\n==\d+== \n", log)
    res = {"errors": 0, "in_fmu": 0, "kinds": {}, "examples": []}
    for b in blocks:
        kind = next((k for k in KINDS if k in b), None)
        if kind is None:
            continue
        res["errors"] += 1
        res["kinds"][kind] = res["kinds"].get(kind, 0) + 1
        if any(x in b for x in binaries):
            res["in_fmu"] += 1
            if len(res["examples"]) < 3:
                res["examples"].append(b[:3000])
    m = re.search(r"ERROR SUMMARY: (\d+) errors", log)
    res["summary"] = int(m.group(1)) if m else None
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fmus", type=Path, help="directory with the three FMUs (default: build the T's)")
    ap.add_argument("--stop", type=float, default=2.0)
    a = ap.parse_args()
    vg = shutil.which("valgrind")
    if not vg:
        sys.exit("valgrind is not installed (apt-get install valgrind)")
    fmu_dir = a.fmus
    if fmu_dir is None:
        from fmus.build import build_all
        from tests.conftest import STRUCTURES
        fmu_dir = Path(tempfile.mkdtemp(prefix="msurf_vg_"))
        build_all(STRUCTURES["T"], fmu_dir)
    log = Path(tempfile.mkdtemp(prefix="msurf_vg_log_")) / "memcheck.log"
    cmd = [vg, "--tool=memcheck", "--error-limit=no", f"--log-file={log}", "--num-callers=30",
           sys.executable, str(ROOT / "scripts" / "stress_fmus.py"), "--child", str(fmu_dir),
           "--host", "fmpy", "--stop", str(a.stop)]
    env = {**__import__("os").environ, "PYTHONMALLOC": "malloc"}
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    res = analyse(log.read_text())
    print(f"exit code {r.returncode}; memcheck: {res['summary']} errors in total, "
          f"{res['errors']} invalid read/write/free ({res['kinds'] or 'none'}), "
          f"{res['in_fmu']} with an FMU binary in the stack; log: {log}")
    for e in res["examples"]:
        print("---\n" + e)
    if r.returncode not in (0,):
        print(r.stdout[-2000:], r.stderr[-2000:])
    sys.exit(1 if res["in_fmu"] or r.returncode else 0)


if __name__ == "__main__":
    main()
