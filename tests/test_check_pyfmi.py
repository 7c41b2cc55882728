"""scripts/check_pyfmi.py, the PyFMI check of docs/hosts.md, refuses to run without PyFMI: a
missing or broken PyFMI is one line saying how to build it, rc 2, never a silent skip. (The
check itself needs PyFMI and FMI Library built from source outside the repository, so it is a
script with recorded figures, not a suite test.)"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "check_pyfmi.py"


def _run(*args, **env):
    base = {k: v for k, v in os.environ.items() if k != "PYFMI_PYTHON"}
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=120,
                          env={**base, **env}, stdin=subprocess.DEVNULL)


@pytest.mark.parametrize("args, env, says", [
    ((), {}, "no PyFMI given (--pyfmi-python or PYFMI_PYTHON)"),
    (("--pyfmi-python", "/nonexistent/python"), {}, "--pyfmi-python /nonexistent/python is not an executable"),
    ((), {"PYFMI_PYTHON": sys.executable}, f"PyFMI does not import in {sys.executable} "),
    (("--stop", "-1", "--pyfmi-python", sys.executable), {}, "--stop must be finite and > 0, got -1.0"),
    (("--stop", "nan"), {}, "--stop must be finite and > 0, got nan"),
])
def test_without_a_usable_pyfmi_the_check_fails_in_one_line_saying_how_to_build_it(args, env, says):
    r = _run(*args, **env)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and r.stdout == "", (r.returncode, r.stdout, r.stderr)
    assert len(lines) == 1 and lines[0].startswith(f"check_pyfmi: {says}"), lines
    if "stop" not in says:
        assert "scripts/build_pyfmi.sh" in lines[0]
