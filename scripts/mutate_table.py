"""Mutation score of the parameter table's tests: change each default and each bound of
fmus/common/params.py in turn and see whether the table's tests notice.

    python scripts/mutate_table.py                 # the working tree's table and tests
    python scripts/mutate_table.py --rev a5d6242   # a commit's (git archive)
    python scripts/mutate_table.py --list          # the mutants only, nothing run
    python scripts/mutate_table.py --only tau      # mutants whose row name contains 'tau'
    python scripts/mutate_table.py --part 2/4      # the second quarter of the mutants

The tree (the working tree's tracked and unignored files, or a commit's) is copied to a
temporary folder; each mutant appends to the copy's fmus/common/params.py a few lines that
replace one row of TABLE (dataclasses.replace) and rebuild the maps derived from it, so that
every importer, and every FMU built from the copy (they bundle the file), sees the mutated
table as if a developer had edited the row. For each mutant a forked child (the parent has
imported pytest and the third-party libraries, never the project) runs pytest with ``-x`` on
the table's tests (tests/test_table_facts.py first where it exists, then
tests/test_parameters.py), after rewriting the copy's generated docs from the mutated table
(scripts/gen_docs.py, as a developer would); a mutant is killed when a test fails (or the tests fail to
collect), survives when all pass.

The mutations, one per entry of a row (docs/testing.md, "Mutation score of the table"):

- ``default``/``start`` (a number): doubled (an int: +1); halved (-1) if doubling leaves the
  row's range; 0 becomes 0.1 (an int: 1). A named choice: the next choice. A list of numbers:
  each doubled.
- ``lo``: moved down by max(1, |lo|) (0 -> -1, 1e-6 -> about -1, 1 -> 0, -1e6 -> -2e6): a value
  the row refused becomes legal. ``hi``: moved up by max(1, |hi|) (doubled).
- ``lo_open``/``hi_open``/``or_zero`` (set): cleared (the end, or 0, refused or accepted the
  other way round).
- ``choices``: the last choice dropped.
- ``cell_share`` (the derived defaults' share of the cell): doubled.
"""
from __future__ import annotations

import argparse
import importlib.util
import io
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TABLE_PATH = "fmus/common/params.py"
TESTS = ("tests/test_table_facts.py", "tests/test_parameters.py")
PRELOAD = ("numpy", "scipy", "fmpy", "fmpy.fmi2", "pythonfmu", "pytest", "xdist", "hypothesis",
           "execnet", "pygments", "xml.etree.ElementTree", "zipfile", "tomllib")


def copy_tree(rev: str | None) -> Path:
    """A temporary copy of the repository: commit ``rev``, or the working tree's files."""
    dest = Path(tempfile.mkdtemp(prefix="mutate_table_"))
    if rev:
        data = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True,
                              capture_output=True).stdout
        with tarfile.open(fileobj=io.BytesIO(data)) as tar:
            tar.extractall(dest)
        return dest
    files = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z", "--cached", "--others",
                            "--exclude-standard"], check=True, capture_output=True).stdout
    for name in filter(None, files.decode().split("\0")):
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    return dest


def load_table(path: Path):
    """The table module of ``path``, loaded under a private name (the project stays unimported)."""
    spec = importlib.util.spec_from_file_location("_mutated_table_source", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the class is made
    spec.loader.exec_module(mod)
    del sys.modules[spec.name]
    return mod


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _scaled(t, p, v):
    """The mutated value of a default/start ``v`` of row ``p`` (None: no mutation)."""
    if isinstance(v, str):
        if p.choices and v in p.choices:
            return p.choices[(p.choices.index(v) + 1) % len(p.choices)]
        return None  # free text
    if isinstance(v, list):
        return [2 * x for x in v] if v and all(_number(x) for x in v) else None
    if not _number(v):
        return None
    ints = isinstance(v, int) or p.type in ("int", "integer")
    if v == 0:
        return 1 if ints else 0.1
    up, down = (v + 1, v - 1) if ints else (2 * v, v / 2)
    return up if (p.lo is None and p.hi is None) or t.in_range(p, up) else down


def mutants(t) -> list[tuple[str, str, str, object, str]]:
    """(row name, field, what, new value, description) of every mutant of table module ``t``."""
    out = []
    for p in t.TABLE:
        for f in ("default", "start"):
            v = getattr(p, f)
            if v is None:
                continue
            new = _scaled(t, p, v)
            if new is not None:
                out.append((p.name, f, f, new, f"{f} {v!r} -> {new!r}"))
        share = getattr(p, "cell_share", None)  # (a table from before issue 29 has none)
        if share:
            out.append((p.name, "cell_share", "cell_share", 2 * share, f"cell_share {share!r} -> {2 * share!r}"))
        if p.lo is not None:
            new = p.lo - max(1, abs(p.lo))
            out.append((p.name, "lo", "lo", new, f"lo {p.lo!r} -> {new!r}"))
        if p.hi is not None:
            new = p.hi + max(1, abs(p.hi))
            out.append((p.name, "hi", "hi", new, f"hi {p.hi!r} -> {new!r}"))
        for f in ("lo_open", "hi_open", "or_zero"):
            if getattr(p, f):
                out.append((p.name, f, f, False, f"{f} True -> False"))
        if p.choices and len(p.choices) > 1:
            new = tuple(p.choices[:-1])
            out.append((p.name, "choices", "choices", new, f"choices: {p.choices[-1]!r} dropped"))
    return out


PATCH = """

# --- a mutant of scripts/mutate_table.py ---
import dataclasses as _mutant_dc
TABLE = tuple(_mutant_dc.replace(_p, **{{{field!r}: {value!r}}}) if _p.name == {name!r} else _p
              for _p in TABLE)
SCENARIO = {{p.key: p for p in TABLE if p.key}}
FMI_ROWS = {{(c, p.fmi): p for p in TABLE if p.fmi for c in p.to}}
"""


def first_failure(log: Path) -> str:
    """The first failed (or erroring) test of a child's pytest log."""
    for line in log.read_text(errors="replace").splitlines():
        if line.startswith(("FAILED ", "ERROR ")):
            return line.split(" - ")[0]
    return "(no FAILED line; see the log)"


def run_mutant(tree: Path, original: str, mutant, tests: list[str], log: Path) -> bool:
    """Whether the tests kill ``mutant`` (a test fails); run in a forked child."""
    name, field, _, value, _ = mutant
    (tree / TABLE_PATH).write_text(original + PATCH.format(field=field, value=value, name=name))
    pid = os.fork()
    if pid == 0:  # the child: the project imported from the copy, pytest in process
        try:
            fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
            os.dup2(fd, 1)
            os.dup2(fd, 2)
            os.chdir(tree)
            sys.path.insert(0, str(tree))
            # as a developer would after editing the row: the generated docs rewritten from the
            # table (else the docs' staleness test, not a test of the value, kills the mutant)
            sys.path.insert(0, str(tree / "scripts"))
            import gen_docs
            gen_docs.write()
            import pytest
            rc = pytest.main(["-x", "-q", "-rfE", "-n", "0", "-p", "no:cacheprovider", "-W", "ignore",
                              "--rootdir", str(tree), *tests])
        except BaseException:  # noqa: BLE001 - any failure to run counts as "killed", logged
            import traceback
            traceback.print_exc()
            rc = 3
        os._exit(int(rc))
    _, status = os.waitpid(pid, 0)
    rc = os.waitstatus_to_exitcode(status)
    if rc not in (0, 1, 2):  # 1: a test failed, 2: collection failed (both kill the mutant)
        raise SystemExit(f"mutant {mutant[4]} of {name}: pytest ended rc {rc} (not a test failure); "
                         f"see {log}")
    return rc != 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rev", help="a commit to test (default: the working tree)")
    ap.add_argument("--only", default="", help="only the rows whose name contains this")
    ap.add_argument("--list", action="store_true", help="list the mutants, run nothing")
    ap.add_argument("--part", default="1/1", help="K/N: run the K-th of N equal shares of the mutants "
                    "(to split a long run into short ones)")
    a = ap.parse_args(argv)
    tree = copy_tree(a.rev)
    try:
        original = (tree / TABLE_PATH).read_text()
        t = load_table(tree / TABLE_PATH)
        ms = [m for m in mutants(t) if a.only in m[0]]
        k, n = (int(x) for x in a.part.split("/"))
        total = len(ms)
        ms = ms[(k - 1) * total // n:k * total // n]
        if a.list:
            for m in ms:
                print(f"{m[0]:<28} {m[4]}")
            print(f"{len(ms)} mutants")
            return 0
        tests = [x for x in TESTS if (tree / x).exists()]
        os.environ["PYTHONPATH"] = str(tree)  # the tests' subprocesses import the copy too
        os.environ.pop("PYTEST_XDIST_WORKER", None)
        for lib in PRELOAD:  # the third-party libraries, imported once for every child
            try:
                importlib.import_module(lib)
            except ImportError:
                pass
        log = tree / "mutant.log"
        t0 = time.monotonic()
        print(f"{len(ms)} mutants of {a.rev or 'the working tree'}'s table; tests: {' '.join(tests)}")
        if run_mutant(tree, original, (t.TABLE[0].name, "doc", "", t.TABLE[0].doc, "none"), tests, log):
            raise SystemExit("the unmutated table fails its tests: nothing to measure "
                             f"({log.read_text()[-2000:]})")
        print(f"the unmutated table passes ({time.monotonic() - t0:.0f} s)", flush=True)
        survivors, t0 = [], time.monotonic()
        for k, m in enumerate(ms, 1):
            killed = run_mutant(tree, original, m, tests, log)
            if not killed:
                survivors.append(m)
            by = f"  <- {first_failure(log)}" if killed else ""
            print(f"[{k}/{len(ms)}] {'killed  ' if killed else 'SURVIVES'} {m[0]}: {m[4]}{by}", flush=True)
        print(f"\nsurvivors ({len(survivors)}):")
        for m in survivors:
            print(f"  {m[0]}: {m[4]}")
        n = len(ms)
        print(f"score: {n - len(survivors)}/{n} killed ({100 * (n - len(survivors)) / max(n, 1):.0f} %) "
              f"in {time.monotonic() - t0:.0f} s")
        return 0
    finally:
        shutil.rmtree(tree, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
