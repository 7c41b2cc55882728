"""Generated sections of the docs: each lives between ``<!-- generated: NAME -->`` and
``<!-- end generated: NAME -->`` in a docs file and is rewritten from the code it describes.

    python scripts/gen_docs.py          # rewrite every generated section
    python scripts/gen_docs.py --check  # exit 1, naming the stale ones (tests/test_layout.py)
"""
from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ["cosim", "design", "scenarios", "sweeps", "ssp", "hil", "validation", "cli"]


def folder_rule(folder: str) -> tuple[str, str]:
    """(summary, rule) of orchestrator/FOLDER from its __init__ docstring."""
    doc = ast.get_docstring(ast.parse((ROOT / "orchestrator" / folder / "__init__.py").read_text()))
    if not doc or "Rule:" not in doc:
        raise SystemExit(f"orchestrator/{folder}/__init__.py: its docstring has no 'Rule:' line")
    summary, rule = doc.split("Rule:", 1)
    return " ".join(summary.split()), " ".join(rule.split())


def module_line(path: Path) -> str:
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    first = " ".join(doc.split("\n\n")[0].split())
    return first if len(first) <= 110 else first[:first.rfind(" ", 0, 107)] + " ..."


def layout() -> str:
    out = ["```text", "orchestrator/"]
    for f in FOLDERS:
        summary, rule = folder_rule(f)
        out.append(f"  {f + '/':<12}{rule}")
    out += ["```", ""]
    for f in FOLDERS:
        summary, rule = folder_rule(f)
        out += [f"### `orchestrator/{f}/`", "", summary, "", f"**Rule:** {rule}", ""]
        for p in sorted((ROOT / "orchestrator" / f).glob("*.py")):
            if p.stem != "__init__":
                out.append(f"- `{p.name}`: {module_line(p)}")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


SECTIONS = {"layout": ("docs/layout.md", layout)}


def _span(name: str) -> re.Pattern:
    return re.compile(rf"(<!-- generated: {name} -->\n)(.*?)(<!-- end generated: {name} -->)", re.S)


def stale() -> list[str]:
    bad = []
    for name, (doc, make) in SECTIONS.items():
        m = _span(name).search((ROOT / doc).read_text())
        if m is None or m.group(2) != make():
            bad.append(f"{doc} ({name})")
    return bad


def write() -> None:
    for name, (doc, make) in SECTIONS.items():
        p = ROOT / doc
        text = p.read_text()
        if not _span(name).search(text):
            raise SystemExit(f"{doc}: no '<!-- generated: {name} -->' section to fill")
        p.write_text(_span(name).sub(lambda m: m.group(1) + make() + m.group(3), text))


if __name__ == "__main__":
    if "--check" in sys.argv[1:]:
        bad = stale()
        if bad:
            print("stale generated docs: " + ", ".join(bad) + "; run python scripts/gen_docs.py")
            sys.exit(1)
    else:
        write()
