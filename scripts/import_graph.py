"""The import graph of a checkout, at module and folder level (run by hand; the suite holds the
rules with import-linter, tests/test_layout.py):

    python scripts/import_graph.py [TREE]

Prints the modules of fmus, hardware and orchestrator, their import edges (lazy imports
inside functions included), the module cycles, and how many module edges go from each folder
to each other one. In a tree from before issue 19's layout (a flat orchestrator/, e.g. a
``git archive 5e2f983``) each module counts in the folder it moved to (marked ``*``).
"""
from __future__ import annotations

import ast
import collections
import sys
from pathlib import Path

PACKAGES = ("orchestrator", "fmus", "hardware")
#: where each module of the flat orchestrator went in issue 19: old name -> (folder, new name)
MAP = {
    # cosim: the engine
    "component": ("cosim", "component"), "master": ("cosim", "master"),
    "fmu_component": ("cosim", "fmu_component"), "inprocess": ("cosim", "inprocess"),
    "observers": ("cosim", "observers"), "pacing": ("cosim", "pacing"),
    "signals": ("cosim", "signals"), "registry": ("cosim", "registry"),
    # scenarios
    "scenario": ("scenarios", "schema"), "guards": ("scenarios", "guards"),
    "system": ("scenarios", "system"), "metrics": ("scenarios", "metrics"),
    "outputs": ("scenarios", "outputs"), "plots": ("scenarios", "plots"),
    # sweeps
    "experiments": ("sweeps", "experiments"), "distributed": ("sweeps", "distributed"),
    "store": ("sweeps", "store"), "report": ("sweeps", "report"),
    # ssp
    "ssp": ("ssp", "export"), "ssp_run": ("ssp", "run"), "archive": ("ssp", "archive"),
    "hosts": ("ssp", "hosts"),
    # hil
    "hil_camera": ("hil", "camera"), "hil_components": ("hil", "components"),
    "hil_rig": ("hil", "rig"), "hil_system": ("hil", "system"),
    "hil_vision_adapter": ("hil", "vision_adapter"),
    # design
    "control_design": ("design", "control_design"), "stability_map": ("design", "stability_map"),
    # validation
    "crossval": ("validation", "crossval"),
    # cli
    "cli": ("cli", "main"), "cli_hil": ("cli", "hil"), "cli_support": ("cli", "support"),
    "mainjob": ("cli", "mainjob"),
}


def modules(root: Path) -> dict[str, Path]:
    mods = {}
    for p in root.rglob("*.py"):
        rel = p.relative_to(root)
        if rel.parts[0] in PACKAGES and ".venv" not in rel.parts:
            name = ".".join(rel.with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = p
    return mods


def edges(mods: dict[str, Path]) -> dict[str, set[str]]:
    def resolve(t: str) -> str:
        while t and t not in mods:
            t = t.rsplit(".", 1)[0] if "." in t else ""
        return t

    out = collections.defaultdict(set)
    for name, p in mods.items():
        pkg = name if p.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(p.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = pkg.split(".")[:len(pkg.split(".")) - (node.level - 1)]
                    base = ".".join(parts + ([node.module] if node.module else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            for t in targets:
                r = resolve(t)
                if r and r != name:
                    out[name].add(r)
    return out


def cycles(graph: dict[str, set[str]], nodes) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    sys.setrecursionlimit(10000)
    index, low, stack, on, found, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in nodes:
        if v not in index:
            visit(v)
    return found


def folder(root: Path, module: str) -> str:
    parts = module.split(".")
    if parts[0] != "orchestrator":
        return parts[0]
    if len(parts) == 1:
        return "orchestrator"
    if (root / "orchestrator" / parts[1]).is_dir():
        return f"orchestrator.{parts[1]}"
    if parts[1] in MAP:
        return f"orchestrator.{MAP[parts[1]][0]}*"
    return f"orchestrator.{parts[1]}"


def main(argv) -> int:
    root = Path(argv[1] if len(argv) > 1 else Path(__file__).resolve().parents[1])
    mods = modules(root)
    graph = edges(mods)
    found = cycles(graph, list(mods))
    print(f"modules {len(mods)}, import edges {sum(len(v) for v in graph.values())}, "
          f"module cycles {len(found)}: {found}")
    counts = collections.Counter()
    for a, targets in graph.items():
        for b in targets:
            fa, fb = folder(root, a), folder(root, b)
            if fa != fb:
                counts[(fa, fb)] += 1
    print("folder -> folder (module edges):")
    for (a, b), n in sorted(counts.items()):
        print(f"  {a} -> {b}: {n}")
    both = sorted({tuple(sorted(k)) for k in counts if (k[1], k[0]) in counts})
    print("folder pairs importing each other:", both or "none")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
