"""The run API of a checkout, by the layout that checkout has: benchmarks and scripts run the
code of an older commit (a ``git archive`` export) beside this one.

Since issue 19 the modules are ``orchestrator.scenarios.{system,schema}`` and
``orchestrator.cosim.{master,observers}``; before it (5e2f983 and the issue-21 baseline) they
were ``orchestrator.{system,scenario,master,observers}``. The layout is read from the tree, not
found by trying the new names: in an old tree an import of a new name would be answered by this
checkout's editable install, silently mixing the two codes.
"""
from __future__ import annotations

import importlib
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = {"system": "orchestrator.scenarios.system", "schema": "orchestrator.scenarios.schema",
          "master": "orchestrator.cosim.master", "observers": "orchestrator.cosim.observers"}
FLAT = {"system": "orchestrator.system", "schema": "orchestrator.scenario",
        "master": "orchestrator.master", "observers": "orchestrator.observers"}


def modules(tree: Path | str | None = None) -> SimpleNamespace:
    """``system``, ``schema``, ``master`` and ``observers`` of ``tree`` (default: this checkout),
    which must be first on sys.path already."""
    root = Path(tree) if tree else ROOT
    names = LAYOUT if (root / "orchestrator" / "scenarios" / "__init__.py").is_file() else FLAT
    mods = SimpleNamespace(**{k: importlib.import_module(v) for k, v in names.items()})
    got = Path(mods.system.__file__).resolve()
    if root.resolve() not in got.parents:
        raise RuntimeError(f"{names['system']} came from {got}, not from the tree {root}")
    return mods
