"""The CLI imports on first use (issue 30): ``morphsurf --help`` and every sub-command's
``--help`` import none of the numerical or optional packages, nor the project's modules that
pull them in (the FMU builder, the system, the master, the sweeps, the plots); each command
imports what it runs. Not timed: the cause of a slow start is counted in ``sys.modules`` of a
child process (benchmarks/bench_cli_start.py prints the times)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: third-party packages (top-level import names) a parser must not import
HEAVY_PACKAGES = {"numpy", "matplotlib", "fmpy", "pythonfmu", "pyarrow", "duckdb", "control", "scipy",
                  "dask", "distributed", "bokeh", "serial", "cv2", "mujoco", "PIL", "lxml", "ziglang"}
#: the project's modules that import them (each one's first lines)
HEAVY_MODULES = {"fmus.build", "fmus.controller.core", "orchestrator.scenarios.system",
                 "orchestrator.scenarios.schema", "orchestrator.scenarios.plots",
                 "orchestrator.cosim.master", "orchestrator.cosim.observers",
                 "orchestrator.sweeps.experiments", "orchestrator.sweeps.store",
                 "orchestrator.design.control_design", "orchestrator.ssp.export", "orchestrator.hil.system"}
#: what --help may import of them: nothing (the reference, written by hand)
ALLOWED: list[str] = []

CHILD = """
import contextlib, io, json, sys
from orchestrator.cli.main import main
with contextlib.redirect_stdout(io.StringIO()) as out:
    rc = main(json.loads(sys.argv[1]))
heavy = sorted(m for m in sys.modules
               if m.split(".")[0] in json.loads(sys.argv[2]) or m in json.loads(sys.argv[3]))
print(json.dumps({"rc": rc, "heavy": heavy, "chars": len(out.getvalue())}))
"""

COMMANDS = ["build", "run", "compare", "sweep", "report", "ssp", "main", "calibrate", "stability",
            "bound", "hil"]


def _imported(argv: list[str]) -> dict:
    r = subprocess.run([sys.executable, "-c", CHILD, json.dumps(argv), json.dumps(sorted(HEAVY_PACKAGES)),
                        json.dumps(sorted(HEAVY_MODULES))], cwd=ROOT, capture_output=True, text=True,
                       stdin=subprocess.DEVNULL, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("argv", [["--help"]] + [[c, "--help"] for c in COMMANDS])
def test_help_imports_no_heavy_module(argv):
    got = _imported(argv)
    assert got["rc"] == 0 and got["chars"] > 200, got  # the help was printed
    assert got["heavy"] == ALLOWED, got["heavy"]


def test_a_usage_error_imports_no_heavy_module():
    # a malformed option is refused by the parser alone: rc 2 and nothing numerical loaded
    got = _imported(["run", "single_cell", "--seed", "-1", "--out", "never"])
    assert got["rc"] == 2 and got["heavy"] == ALLOWED, got
    assert not (ROOT / "never").exists()


def test_the_check_sees_a_heavy_import():
    # the check itself can fail: a command that runs imports the numerical modules
    got = _imported(["bound", "single_cell", "--seeds", "1"])
    assert got["rc"] == 0
    assert {"numpy", "orchestrator.scenarios.schema"} <= set(got["heavy"]), got["heavy"]
