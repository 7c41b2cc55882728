"""Benchmark (run by hand, not a test): a run whose FMUs are built against one whose FMUs come
from the FMU cache (fmus/build.py, docs/fmi.md "The build cache"), issue 30's "a second run of
the same scenario builds nothing".

    .venv/bin/python benchmarks/bench_fmu_cache.py [--repeat 3] [SCENARIO [ARGS...]]

Default: ``morphsurf run paper_grid_si --controller funnel``. Each repeat makes a fresh cache
folder (XDG_CACHE_HOME) holding copies of the compiled FMI binaries only, runs the command once
(the FMUs built: "first") and again into another folder (the FMUs copied: "second"), each a
fresh process; it prints the wall time of each command, the FMU builds and copies it made
(fmus.build.BUILDS) and the command's own set-up and stepping, with the load average before and
after. tests/test_fmu_cache.py holds the count (no build in the second run) without timing.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

CHILD = """
import json, sys
import fmus.build as b
from orchestrator.cli.main import main
rc = main(sys.argv[1:])
print(json.dumps({"rc": rc, **b.BUILDS}))
"""


def _load() -> str:
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


def _once(args: list[str], out: Path, env: dict) -> tuple[float, dict, str]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", CHILD, *args, "--out", str(out)], cwd=ROOT, env=env,
                       capture_output=True, text=True, stdin=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        sys.exit(r.stderr)
    lines = r.stdout.strip().splitlines()
    m = re.search(r"set-up [0-9.]+ s, stepping [0-9.]+ s", r.stdout)
    return wall, json.loads(lines[-1]), m.group(0) if m else ""


def main() -> int:
    from fmus import build

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="fresh caches (default 3)")
    ap.add_argument("command", nargs="*", default=["paper_grid_si", "--controller", "funnel"],
                    help="the arguments of morphsurf run (default paper_grid_si --controller funnel)")
    a = ap.parse_args()
    binaries = [build.fmi_binary(p) for p in build.TARGETS]
    args = ["run", *a.command]
    print(f"morphsurf {' '.join(args)}; {os.cpu_count()} cores; load average before {_load()}")
    rows = []
    for k in range(a.repeat):
        with tempfile.TemporaryDirectory(prefix="msurf_bench_cache_") as tmp:
            tmp = Path(tmp)
            cache = tmp / "xdg" / "morphsurf"
            cache.mkdir(parents=True)
            for b in binaries:
                shutil.copy2(b, cache / b.name)
            env = {**os.environ, "XDG_CACHE_HOME": str(tmp / "xdg"), "PYTHONPATH": str(ROOT)}
            env.pop(build.CACHE_ENV, None)
            for what, out in (("first", tmp / "A"), ("second", tmp / "B")):
                wall, counts, own = _once(args, out, env)
                rows.append((what, wall))
                print(f"{k + 1} {what:<7} {wall:6.2f} s  built {counts['built']}, from the cache "
                      f"{counts['cached']}; {own}")
    for what in ("first", "second"):
        t = sorted(w for name, w in rows if name == what)
        print(f"{what:<7} best {t[0]:.2f} s, median {t[len(t) // 2]:.2f} s of {len(t)}")
    print(f"load average after {_load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
