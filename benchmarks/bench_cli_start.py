"""Benchmark (run by hand, not a test): how long ``morphsurf --help`` takes against a bare
interpreter (``python -c pass``), issue 30's "the CLI starts in <= 5x a bare interpreter".

    .venv/bin/python benchmarks/bench_cli_start.py [--repeat 10] [--before DIR]

Each timing is a fresh process, the two (three with ``--before``) alternating so that a busy
machine weighs on each alike; the best of ``--repeat`` each is printed, with the ratio and the
load average before and after. The command is the installed console script next to this
interpreter (``morphsurf``, else ``python -m orchestrator.cli.main``) on the tree of this file
(PYTHONPATH); ``--before DIR`` times the same script on an older checkout (e.g.
``git archive d4809c2 | tar -x -C DIR``). tests/test_cli_start.py holds the cause (no numerical
module imported by ``--help``) without timing anything.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _load() -> str:
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


def _command() -> list[str]:
    script = Path(sys.executable).parent / "morphsurf"
    return [sys.executable, str(script)] if script.is_file() else [sys.executable, "-m", "orchestrator.cli.main"]


def _time(cmd: list[str], tree: Path | None) -> float:
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   stdin=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=10, help="processes per command (default 10)")
    ap.add_argument("--before", type=Path, help="an older checkout to time too")
    a = ap.parse_args()
    cli = _command() + ["--help"]
    cases = {"python -c pass": ([sys.executable, "-c", "pass"], ROOT),
             "morphsurf --help": (cli, ROOT)}
    if a.before:
        cases["morphsurf --help (before)"] = (cli, a.before.resolve())
    print(f"{os.cpu_count()} cores; load average before {_load()}; best of {a.repeat} processes each")
    best = {name: float("inf") for name in cases}
    for _ in range(a.repeat):
        for name, (cmd, tree) in cases.items():
            best[name] = min(best[name], _time(cmd, tree))
    bare = best["python -c pass"]
    for name, t in best.items():
        print(f"{name:<28} {1e3 * t:7.1f} ms  {t / bare:5.1f}x the bare interpreter")
    print(f"load average after {_load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
