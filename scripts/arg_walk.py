"""The walk of ``morphsurf hil``'s arguments through the code, from the command's entry to the
start of the loop (run by hand; issue 29's measure of how HIL is wired):

    python scripts/arg_walk.py [--tree TREE] [-v] [-- HIL ARGUMENTS]

default arguments: ``prototype_t --simulated`` (the controller FMU on the simulated rig); the
output folder is a temporary one. ``--tree`` measures another checkout (e.g. a ``git archive``
of an older commit unpacked outside the repository) with the same definition: the walk runs
in a child process whose ``PYTHONPATH`` is that tree.

Definition
----------
The command line is parsed (``orchestrator.cli.main.build_parser``); then
``orchestrator.cli.hil.cmd_hil(args)`` is called under ``sys.setprofile`` until the first call
of ``Cosimulation.setup`` (the start of the loop: the components' instantiation), where the
walk stops (that call raises, the run is abandoned).

- A *carrier* is an object that holds the command's arguments: the parsed
  ``argparse.Namespace``, a ``Scenario`` (orchestrator/scenarios/schema.py), a ``HilOptions``;
  and any dict, list, tuple or object whose ``__dict__`` holds a carrier, up to two levels
  down (a context dict holding the options, a dataclass holding the scenario).
- A *step* of the walk is a call of a Python function defined in one of the tree's packages
  (fmus/, hardware/, orchestrator/), on the main thread, with a carrier among its explicit
  arguments: ``self`` and ``cls`` do not count (``sc["run.seed"]`` is not a step, passing
  ``sc`` to ``timing(sc)`` is). Steps are taken in call order, at any depth.
- A *stay* is a maximal run of consecutive steps in one file; *files* is the number of
  distinct files of the steps; a *return* is a stay in a file that an earlier stay was in
  (so returns = stays - files). ``schema entries`` counts the stays in
  orchestrator/scenarios/schema.py.
- With ``--all`` every call of a function of the tree's packages on the main thread is a step,
  carrier or not (the walk of the control, not of the arguments; a check that the typed
  arguments did not merely hide the walk from the definition above).

Prints one line of figures (and with ``-v`` the walk, one stay a line with its steps).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fmus", "hardware", "orchestrator")
DEFAULT = ["prototype_t", "--simulated"]


class _Reached(BaseException):
    """Raised by the patched Cosimulation.setup: the loop is about to start."""


def _is_carrier(v, roots, depth: int = 2, seen=None) -> bool:
    if isinstance(v, roots):
        return True
    if depth == 0 or v is None or isinstance(v, (str, bytes, int, float, bool)):
        return False
    seen = set() if seen is None else seen
    if id(v) in seen:
        return False
    seen.add(id(v))
    if isinstance(v, dict):
        items = list(v.values())[:200]
    elif isinstance(v, (list, tuple)):
        items = list(v)[:200]
    else:
        d = getattr(v, "__dict__", None)
        if not isinstance(d, dict) or type(v).__module__.split(".")[0] not in PACKAGES:
            return False  # objects of the project's own types only (not numpy's, not modules)
        items = list(d.values())[:200]
    return any(_is_carrier(x, roots, depth - 1, seen) for x in items)


def walk(tree: Path, argv: list[str], every: bool = False) -> dict:
    """The walk in this process (``tree`` must be the one on sys.path)."""
    import orchestrator
    from orchestrator.cli import hil as cli_hil
    from orchestrator.cli.main import build_parser
    from orchestrator.cosim.master import Cosimulation
    from orchestrator.scenarios.schema import Scenario

    if Path(orchestrator.__file__).resolve().parents[1] != tree.resolve():
        raise SystemExit(f"orchestrator imported from {orchestrator.__file__}, not {tree}")
    try:
        from orchestrator.hil.system import HilOptions
    except ImportError:  # a tree without it
        HilOptions = ()
    roots = (argparse.Namespace, Scenario) + ((HilOptions,) if HilOptions else ())
    prefixes = tuple(str(tree.resolve() / p) + os.sep for p in PACKAGES)
    steps: list[tuple[str, str]] = []

    def profile(frame, event, arg):
        if event != "call":
            return
        f = frame.f_code.co_filename
        if not f.startswith(prefixes):
            return
        code = frame.f_code
        n = code.co_argcount + code.co_kwonlyargcount
        n += bool(code.co_flags & 0x04) + bool(code.co_flags & 0x08)   # *args, **kwargs
        names = [a for a in code.co_varnames[:n] if a not in ("self", "cls")]
        loc = frame.f_locals
        if every or any(_is_carrier(loc.get(a), roots) for a in names):
            steps.append((os.path.relpath(f, tree), code.co_name))

    def setup(self, *a, **k):
        raise _Reached

    Cosimulation.setup = setup
    with tempfile.TemporaryDirectory(prefix="argwalk-") as d:
        a = build_parser().parse_args(["hil", *argv, "--out", str(Path(d) / "out")])
        sys.setprofile(profile)
        try:
            cli_hil.cmd_hil(a)
        except _Reached:
            reached = True
        else:
            reached = False
        finally:
            sys.setprofile(None)
    stays: list[list] = []
    for f, fn in steps:
        if stays and stays[-1][0] == f:
            stays[-1][1].append(fn)
        else:
            stays.append([f, [fn]])
    files, returns, seen = set(), 0, set()
    for f, _ in stays:
        returns += f in seen
        seen.add(f)
        files.add(f)
    return {"arguments": argv, "reached_the_loop": reached, "steps": len(steps), "stays": len(stays),
            "files": len(files), "returns": returns,
            "schema_entries": sum(f == "orchestrator/scenarios/schema.py" for f, _ in stays),
            "walk": stays}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tree", type=Path, default=ROOT, help="the checkout to measure (default this one)")
    p.add_argument("-v", action="store_true", help="print the walk")
    p.add_argument("--all", action="store_true", help="every call of the tree's functions is a step")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("hil", nargs="*", help="the hil command's arguments (default: prototype_t --simulated)")
    a = p.parse_args()
    argv = a.hil or DEFAULT
    if a.child:
        print(json.dumps(walk(a.tree, argv, a.all)))
        return 0
    env = dict(os.environ, PYTHONPATH=str(a.tree.resolve()))
    r = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", "--tree", str(a.tree),
                        *(["--all"] if a.all else []), "--", *argv], env=env, cwd=a.tree, capture_output=True, text=True)
    if r.returncode != 0:
        sys.stderr.write(r.stderr[-4000:])
        return r.returncode
    w = json.loads(r.stdout.strip().splitlines()[-1])
    if a.v:
        for f, fns in w["walk"]:
            print(f"  {f}: {', '.join(fns)}")
    print(f"hil {' '.join(argv)} [{a.tree}]{' (--all)' if a.all else ''}: {w['stays']} stays in {w['files']} files, {w['returns']} returns "
          f"to a file already left, the scenario schema entered {w['schema_entries']} times "
          f"({w['steps']} steps; loop reached: {w['reached_the_loop']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
