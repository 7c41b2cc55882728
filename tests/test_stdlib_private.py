"""No private attribute of the standard library's executors, processes and threads anywhere in
the project (issue 29): an AST scan of every Python file for ``x._name``, ``def _name`` in a
subclass of one of those classes, and ``getattr(x, "_name")``, where ``_name`` is a private
attribute of concurrent.futures' executors and futures, multiprocessing's processes, contexts,
pools, queues and connections, subprocess.Popen or threading.Thread (taken from the classes and
from live instances, so a new Python's names are in it too).

A name the project gives its own objects (``self._send = ...`` in hil/, a method ``_closed`` of
its own class) is the project's, not the library's: a file that defines the name for itself is
not flagged for it, unless it defines it in a subclass of one of those classes (an override).
"""
from __future__ import annotations

import ast
import subprocess
import threading
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures import _base as futures_base
from multiprocessing import connection, context, pool, process, queues
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("fmus", "orchestrator", "hardware", "tests", "benchmarks", "scripts")

CLASSES = (ProcessPoolExecutor, ThreadPoolExecutor, futures_base.Executor, futures_base.Future,
           process.BaseProcess, context.ForkProcess, context.SpawnProcess, context.BaseContext,
           pool.Pool, queues.Queue, connection.Connection, subprocess.Popen, threading.Thread)


def _private(obj) -> set[str]:
    return {n for n in dir(obj) if n.startswith("_") and not n.startswith("__")}


def private_names() -> set[str]:
    """The private attribute names of :data:`CLASSES` and of live instances of them."""
    names = set().union(*map(_private, CLASSES))
    for ex in (ProcessPoolExecutor(1), ThreadPoolExecutor(1)):
        names |= _private(ex)
        ex.shutdown()
    names |= _private(context.ForkProcess()) | _private(threading.Thread())
    p = subprocess.Popen(["true"])
    p.wait()
    return names | _private(p)


def findings(source: str, names: set[str], where: str = "<source>") -> list[str]:
    """``where:line: name`` of each use of a private name of the library in ``source``."""
    tree = ast.parse(source)
    stdlib = {c.__name__ for c in CLASSES}
    own, override = set(), {}
    for cls in [n for n in ast.walk(tree) if isinstance(n, ast.ClassDef)]:
        bases = {b.attr if isinstance(b, ast.Attribute) else getattr(b, "id", "") for b in cls.bases}
        for item in cls.body:
            if isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef)) and item.name in names:
                if bases & stdlib:
                    override[item] = item.name
                else:
                    own.add(item.name)
    for n in ast.walk(tree):  # self._x = ... / obj._x = ...: the file's own attribute
        if isinstance(n, ast.Attribute) and isinstance(n.ctx, ast.Store):
            own.add(n.attr)
        elif isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n not in override:
            own.add(n.name)
    out = [f"{where}:{n.lineno}: def {name} overrides the library's" for n, name in override.items()]
    for n in ast.walk(tree):
        if isinstance(n, ast.Attribute) and n.attr in names and n.attr not in own:
            out.append(f"{where}:{n.lineno}: .{n.attr}")
        elif (isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
              and n.func.id in ("getattr", "hasattr", "setattr") and len(n.args) >= 2
              and isinstance(n.args[1], ast.Constant) and n.args[1].value in names
              and n.args[1].value not in own):
            out.append(f"{where}:{n.lineno}: {n.func.id}(..., {n.args[1].value!r})")
    return sorted(out)


def test_the_scan_finds_what_the_pool_used_to_do():
    """Reference: the two uses of issue 29's audit (sweeps/pool.py before it), stated by hand."""
    old = '''
class _Pool(ProcessPoolExecutor):
    def _spawn_process(self):
        super()._spawn_process()

def stop(pool):
    for p in list((getattr(pool, "_processes", None) or {}).values()):
        p.terminate()
    return pool._max_workers
'''
    assert findings(old, private_names()) == [
        "<source>:3: def _spawn_process overrides the library's",
        "<source>:4: ._spawn_process",
        "<source>:7: getattr(..., '_processes')",
        "<source>:9: ._max_workers"]


def test_no_private_attribute_of_the_standard_library_in_the_project():
    """Reference: no finding at all (tolerance 0)."""
    names = private_names()
    assert {"_processes", "_spawn_process", "_max_workers", "_popen"} <= names
    found = []
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            if ".venv" in path.parts:
                continue
            found += findings(path.read_text(), names, str(path.relative_to(ROOT)))
    assert found == []
