"""The code's layout holds: the import-linter contracts (layers, the engine's and the design's
isolation, no cycles), a clean ruff run, every orchestrator folder stating its rule, and the
generated docs up to date."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
sys.path.insert(0, str(ROOT / "scripts"))
import gen_docs  # noqa: E402


def _run(*cmd):
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_import_contracts_are_kept():
    r = _run(str(BIN / "lint-imports"), "--no-cache")
    # five contracts (pyproject.toml), all kept; the report names any broken one
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "Contracts: 5 kept, 0 broken." in r.stdout


def test_ruff_finds_nothing():
    r = _run(str(BIN / "ruff"), "check", "--no-cache", ".")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]


def test_every_orchestrator_folder_is_listed_and_states_its_rule():
    folders = sorted(p.parent.name for p in (ROOT / "orchestrator").glob("*/__init__.py"))
    assert folders == sorted(gen_docs.FOLDERS)
    assert not [p.name for p in (ROOT / "orchestrator").glob("*.py") if p.name != "__init__.py"]
    for f in folders:
        doc = ast.get_docstring(ast.parse((ROOT / "orchestrator" / f / "__init__.py").read_text()))
        assert doc and doc.count("Rule:") == 1, f


def test_generated_docs_are_current():
    assert gen_docs.stale() == []


def test_the_run_time_packages_never_import_the_test_support():
    """tests/support (the conformance table, the cross-validation) is test support: no module
    of fmus, hardware or orchestrator imports ``tests``, and orchestrator has no validation
    folder left (it moved to tests/support, issue 29)."""
    found = []
    for pkg in ("fmus", "hardware", "orchestrator"):
        for p in (ROOT / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(p.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                         [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
                found += [f"{p.relative_to(ROOT)}: {n}" for n in names if n == "tests" or n.startswith("tests.")]
    assert found == []
    assert not (ROOT / "orchestrator" / "validation").exists()
    assert sorted(p.name for p in (ROOT / "tests" / "support").glob("*.py")) == ["__init__.py", "conformance.py", "crossval.py", "waiting.py"]
