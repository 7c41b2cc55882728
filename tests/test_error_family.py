"""One error family (issue 29): every exception class of fmus/, orchestrator/ and hardware/ under
MorphsurfError, one BuildError, and docs/errors.md (the tree, and the CLI's rc per class) in
step with the code.

The classes are found by reading the source (ast), not by importing: a module nobody imports
is scanned too. Each base is resolved through the module's own names and imports to a project
class, a builtin or a third-party class (imported to see whether it is an exception); a base
that cannot be resolved fails the scan rather than being skipped. The scan's verdict is then
checked against the imported classes (their real MRO)."""
from __future__ import annotations

import ast
import builtins
import importlib
import re
from pathlib import Path

import pytest

from fmus.common.errors import BuildError, MorphsurfError

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("fmus", "orchestrator", "hardware")

#: the hand-written reference: the one root of every project exception class
EXPECTED_ROOTS = {"fmus.common.errors.MorphsurfError"}
#: outside the family on purpose: a signal, not an error. It derives from KeyboardInterrupt so that
#: ``except Exception`` (the cleanup and error paths) lets it through, as Ctrl-C itself
SIGNALS = {"orchestrator.cosim.signals.Interrupted"}
#: classes the scan must find (reference: read by hand from the source), each reached another way:
#: through a base of the same module, an imported base, a base re-exported by another module, a
#: base of another package, and the signal; 37 classes in all on 2026-12-25
KNOWN = {"hardware.protocol.CobsError", "hardware.build.DoesNotFit", "hardware.link_errors.LinkTimeout",
         "orchestrator.cli.hil.HilRunError", "orchestrator.scenarios.schema.ScenarioError",
         "orchestrator.cli.support.MaskError", "fmus.common.procs.LockHeld", "orchestrator.cosim.signals.Interrupted"}


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _absolute(module: str, is_package: bool, level: int, target: str | None) -> str:
    if level == 0:
        return target or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([target] if target else []))


def _statements(node):
    for name in ("body", "orelse", "finalbody", "handlers", "cases"):
        for child in getattr(node, name, ()):
            yield child


class _Module:
    def __init__(self, path: Path):
        self.path = path
        self.name = _module_name(path)
        self.tree = ast.parse(path.read_text(), str(path))
        package = path.name == "__init__.py"
        self.classes: dict[str, ast.ClassDef] = {}   # qualified name in the module -> node
        self.imports: dict[str, tuple[str, str | None]] = {}  # local name -> (module, attribute)

        def visit(node, prefix):   # statements only: a class is never inside an expression
            for child in _statements(node):
                if isinstance(child, ast.ClassDef):
                    self.classes[prefix + child.name] = child
                    visit(child, prefix + child.name + ".")
                elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    visit(child, prefix + child.name + ".<locals>.")
                elif isinstance(child, (ast.Import, ast.ImportFrom)):
                    if prefix:  # an import inside a function: never a base of a module-level class
                        continue
                    if isinstance(child, ast.Import):
                        for a in child.names:
                            self.imports[a.asname or a.name.split(".")[0]] = (a.asname and a.name or a.name.split(".")[0], None)
                    else:
                        mod = _absolute(self.name, package, child.level, child.module)
                        for a in child.names:
                            self.imports[a.asname or a.name] = (mod, a.name)
                elif isinstance(child, ast.Assign) and not prefix:
                    # a module-level value (e.g. a multiprocessing context) whose attribute may
                    # be a base: resolved by importing the module (_external)
                    for t in child.targets:
                        if isinstance(t, ast.Name):
                            self.values.add(t.id)
                else:
                    visit(child, prefix)

        self.values: set[str] = set()
        visit(self.tree, "")


def _modules() -> dict[str, _Module]:
    mods = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            m = _Module(p)
            mods[m.name] = m
    return mods


class _Scan:
    """Every class of the project, resolved to its bases: ("project", qualified name),
    ("builtin", name) or ("external", module, name)."""

    def __init__(self):
        self.mods = _modules()
        self.bases: dict[str, list[tuple]] = {}
        for m in self.mods.values():
            for qual, node in m.classes.items():
                self.bases[f"{m.name}.{qual}"] = [self._resolve(m, b, qual) for b in node.bases]

    def _lookup(self, module: str, name: str, seen=()) -> tuple:
        """``name`` as seen from project module ``module`` (following re-exports)."""
        m = self.mods.get(module)
        if m is None:  # a third-party module, or a submodule imported as a name
            return ("external", module, name)
        if name in m.classes:
            return ("project", f"{module}.{name}")
        if name in m.values:
            return ("external", module, name)
        if name in m.imports:
            mod, attr = m.imports[name]
            if attr is None:
                return ("module", mod)
            if f"{mod}.{attr}" in self.mods:
                return ("module", f"{mod}.{attr}")
            assert (mod, attr) not in seen, f"import cycle resolving {name} in {module}"
            return self._lookup(mod, attr, seen + ((mod, attr),))
        if hasattr(builtins, name):
            return ("builtin", name)
        raise AssertionError(f"{module}: base {name!r} is neither defined, imported nor a builtin")

    def _resolve(self, m: _Module, expr: ast.expr, qual: str) -> tuple:
        if isinstance(expr, ast.Name):
            scope = qual.rsplit(".", 1)[0] + "." if "." in qual else ""
            if scope and scope + expr.id in m.classes:  # a sibling in the same class body
                return ("project", f"{m.name}.{scope}{expr.id}")
            return self._lookup(m.name, expr.id)
        if isinstance(expr, ast.Attribute) and isinstance(expr.value, ast.Name):
            head = self._lookup(m.name, expr.value.id)
            assert head[0] in ("module", "external"), f"{m.name}.{qual}: cannot resolve {ast.unparse(expr)}"
            mod = head[1] if head[0] == "module" else f"{head[1]}.{head[2]}"
            return self._lookup(mod, expr.attr)
        raise AssertionError(f"{m.name}.{qual}: base {ast.unparse(expr)} is not a name (cannot resolve it)")

    def is_exception(self, cls: str, memo=None) -> bool:
        memo = {} if memo is None else memo
        if cls not in memo:
            memo[cls] = False
            out = False
            for b in self.bases[cls]:
                if b[0] == "project":
                    out |= self.is_exception(b[1], memo)
                elif b[0] == "builtin":
                    out |= isinstance(getattr(builtins, b[1]), type) and issubclass(getattr(builtins, b[1]), BaseException)
                elif b[0] == "external":
                    obj = _external(b[1], b[2])
                    out |= isinstance(obj, type) and issubclass(obj, BaseException)
                else:
                    raise AssertionError(f"{cls}: a base is a module ({b[1]})")
            memo[cls] = out
        return memo[cls]

    def exceptions(self) -> dict[str, list[tuple]]:
        memo: dict = {}
        return {c: b for c, b in self.bases.items() if self.is_exception(c, memo)}


def _external(dotted: str, name: str):
    """The object ``dotted.name``: the longest importable prefix of ``dotted``, then attributes
    (a base such as ``_FORK.Process``, with ``_FORK`` a module's value)."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:] + [name]:
            obj = getattr(obj, attr)
        return obj
    raise AssertionError(f"cannot import {dotted}.{name}")


@pytest.fixture(scope="module")
def scan():
    return _Scan()


def _short(c: str) -> str:
    return c.rsplit(".", 1)[1]


def _module_of(scan, c: str) -> str:
    return next(m for m in sorted(scan.mods, key=len, reverse=True) if c.startswith(m + "."))


def _imported(scan, c: str):
    module = _module_of(scan, c)
    obj = importlib.import_module(module)
    for part in c[len(module) + 1:].split("."):
        obj = getattr(obj, part)
    return obj


def _roots(exc: dict[str, list[tuple]]) -> set[str]:
    """The classes with no project class among their bases."""
    return {c for c, bases in exc.items() if not any(b[0] == "project" for b in bases)}


def _ancestors(exc, cls) -> set[str]:
    out = set()
    for b in exc[cls]:
        if b[0] == "project":
            out |= {b[1]} | _ancestors(exc, b[1])
    return out


def test_every_exception_class_of_the_project_is_a_morphsurf_error(scan):
    """Reference: the hand-written set of roots {MorphsurfError} (and the one signal class);
    tolerance: none, set equality. Each class found in the source is then imported and must be a
    subclass of the one MorphsurfError (identity of the class objects)."""
    exc = scan.exceptions()
    assert KNOWN <= set(exc), sorted(KNOWN - set(exc))   # the scan sees through imports and bases
    roots = _roots(exc)
    assert roots == EXPECTED_ROOTS | SIGNALS, sorted(roots)
    outside = {c for c in exc if c not in EXPECTED_ROOTS and not _ancestors(exc, c) & EXPECTED_ROOTS}
    assert outside == SIGNALS, sorted(outside)
    for c in exc:   # the imported classes agree with the scan
        assert "<locals>" not in c, f"{c}: an exception class defined in a function (define it in the module)"
        obj = _imported(scan, c)
        assert isinstance(obj, type) and issubclass(obj, BaseException), c
        assert issubclass(obj, MorphsurfError) == (c not in outside), c


def test_the_scan_sees_a_class_outside_the_family(tmp_path, monkeypatch):
    """The scan itself can fail: a module written with ``class Stray(RuntimeError)`` and one
    with ``class Deep(Stray)`` are found as a second root (reference: the hand-written root
    set {orchestrator.stray_probe.Stray}, compared exactly)."""
    s = _Scan.__new__(_Scan)
    s.mods = {}
    for name, text in (("orchestrator.stray_probe", "class Stray(RuntimeError):\n    pass\n"),
                       ("orchestrator.deep_probe", "from orchestrator.stray_probe import Stray\n\n"
                                                   "class Deep(Stray):\n    pass\n")):
        p = tmp_path / (name.rsplit(".", 1)[1] + ".py")
        p.write_text(text)
        m = _Module.__new__(_Module)
        m.path, m.name, m.tree = p, name, ast.parse(text)
        m.classes = {n.name: n for n in m.tree.body if isinstance(n, ast.ClassDef)}
        m.values = set()
        m.imports = {a.asname or a.name: (n.module, a.name) for n in m.tree.body
                     if isinstance(n, ast.ImportFrom) for a in n.names}
        s.mods[name] = m
    s.bases = {f"{m.name}.{q}": [s._resolve(m, b, q) for b in node.bases]
               for m in s.mods.values() for q, node in m.classes.items()}
    exc = s.exceptions()
    assert set(exc) == {"orchestrator.stray_probe.Stray", "orchestrator.deep_probe.Deep"}
    assert _roots(exc) == {"orchestrator.stray_probe.Stray"}


def test_one_build_error(scan):
    """Reference: one definition of BuildError in the source (count 1, exact), the FMU builder's
    and the firmware builder's being that class (identity); DoesNotFit under it."""
    from fmus import build as fmu_build
    from hardware import build as hw_build

    defined = [c for c in scan.bases if c.rsplit(".", 1)[1] == "BuildError"]
    assert defined == ["fmus.common.errors.BuildError"]
    assert fmu_build.BuildError is BuildError and hw_build.BuildError is BuildError
    assert issubclass(hw_build.DoesNotFit, BuildError)
    # both builders' refusals are caught as the one class, with their messages
    with pytest.raises(BuildError, match=r"^n must be >= 1, got 0$"):
        fmu_build.validate({"n": 0, "m": 1, "objects": 1})
    with pytest.raises(BuildError, match=r"^mcu must be one of \['atmega2560', 'atmega328p'\], got 'z80'$"):
        hw_build.build(mcu="z80")


# --- docs/errors.md ---------------------------------------------------------------------------
DOC = ROOT / "docs" / "errors.md"
_TREE = re.compile(r"^(?P<indent> *)- `(?P<name>\w+)` \((?P<where>[\w/.]+)(?:, also (?P<also>\w+))?\)"
                   r" rc (?P<rc>\d+): \S")
_ROW = re.compile(r"^\| `(?P<name>\w+)` \| (?P<rc>\d+) \|")


def _doc_tree():
    """name -> (parent name or None, file, builtin base or None, rc), from the nested list."""
    out, stack = {}, []
    for line in DOC.read_text().splitlines():
        m = _TREE.match(line)
        if not m:
            continue
        depth = len(m["indent"]) // 2
        stack = stack[:depth] + [m["name"]]
        assert m["name"] not in out, f"docs/errors.md lists {m['name']} twice"
        out[m["name"]] = (stack[depth - 1] if depth else None, m["where"], m["also"], int(m["rc"]))
    return out


def test_docs_errors_md_is_the_family_tree_and_the_cli_table(scan):
    """docs/errors.md against the code (the page is the reference for a reader; both must say
    the same, exactly): every class of the family once with its parent, file, builtin base and
    the rc the CLI gives it, and the CLI's table row for row."""
    from orchestrator.cli.support import ERRORS

    exc = scan.exceptions()
    doc = _doc_tree()
    names = {_short(c): c for c in exc if c not in SIGNALS}
    assert len(names) == len(exc) - len(SIGNALS), "two classes of one name: the page names classes by name"
    assert set(doc) == set(names), (sorted(set(names) - set(doc)), sorted(set(doc) - set(names)))
    for name, (parent, where, also, rc) in doc.items():
        c = names[name]
        proj = [b[1].rsplit(".", 1)[1] for b in exc[c] if b[0] == "project"]
        built = [b[1] for b in exc[c] if b[0] == "builtin" and (proj or b[1] != "Exception")]  # the root's own
        assert (proj[:1] or [None])[0] == parent, (name, proj, parent)
        module = _module_of(scan, c)
        assert scan.mods[module].path.relative_to(ROOT).as_posix() == where, (name, where)
        assert (built[:1] or [None])[0] == (None if also is None else also), (name, built, also)
        obj = _imported(scan, c)
        assert next(ERRORS[k][0] for k in obj.__mro__ if k in ERRORS) == rc, name
    rows = {m["name"]: int(m["rc"]) for m in map(_ROW.match, DOC.read_text().splitlines()) if m}
    table = {k.__name__: v[0] for k, v in ERRORS.items()}
    assert {k: rows.get(k) for k in table} == table, rows
