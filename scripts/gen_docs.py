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
FOLDERS = ["cosim", "design", "scenarios", "sweeps", "ssp", "hil", "cli"]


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


def _table():
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from fmus.common import params
    return params


def _value(v) -> str:
    if isinstance(v, str):
        return f"`{v}`" if v else "empty"
    if isinstance(v, list):
        return ", ".join(_value(x) for x in v) if v else "none"
    return f"{v:g}" if isinstance(v, float) else str(v)


def _unit(p, params) -> str:
    return p.doc_unit or params.DOC_UNITS.get(p.unit, p.unit) or "-"


def scenario_fields() -> str:
    """The table of docs/scenarios.md: every scenario field of the table of parameters."""
    params = _table()
    out = ["| field | unit | default | range | FMI parameter (FMUs) | meaning |", "|---|---|---|---|---|---|"]
    for p in params.TABLE:
        if not p.key:
            continue
        default = p.doc_default or (params.cell_share_text(p) if p.cell_share else
                                    "required" if p.required else
                                    "-" if p.default is None else _value(p.default))
        fmi = "-"
        if p.fmi:
            conv = " = 1 / value" if p.reciprocal else " (its code)" if p.codes else ""
            fmi = f"`{p.fmi}`{conv} ({', '.join(p.to)})"
        out.append(f"| `{p.key}` | {_unit(p, params)} | {default} | {params.range_text(p) or '-'} "
                   f"| {fmi} | {p.doc} |")
    out += ["", "FMI parameters that no field sets directly: the scenario derives them (Ir, Jr "
            "from `controller.reference`, `exit_side` from `surface.exits`, `xr`, `yr` from "
            "`controller.target_point`) or the gain design sets them (docs/control.md).", "",
            "| FMI parameter (FMUs) | unit | start | range | meaning |", "|---|---|---|---|---|"]
    for p in params.TABLE:
        if p.fmi and not p.key:
            out.append(f"| `{p.fmi}` ({', '.join(p.to)}) | {_unit(p, params)} | {_value(p.start)} "
                       f"| {params.range_text(p, fmi=True) or '-'} | {p.doc} |")
    return "\n".join(out) + "\n"


def metrics_defaults() -> str:
    """docs/metrics.md's table of the fields of convergence, their defaults from the table."""
    params = _table()
    out = ["| field | unit | default |", "|---|---|---|"]
    for key, unit, note in (("controller.target_tolerance", "length unit", ""),
                            ("run.hold_time", "s", "a run shorter than this cannot converge"),
                            ("run.speed_bound", "length unit / s", "")):
        p = params.row(key)
        if p.cell_share:
            u = " per second" if p.unit == "length/s" else ""
            m, cm = params.cell_default(key, 2.0, 2.0), params.cell_default(key, 200.0, 200.0)
            default = (f"{params.cell_share_text(p)} ({m:g} m{'/s' if u else ''} for 2 m cells, "
                       f"{cm:g} cm{'/s' if u else ''} for the paper's 200 cm cells)")
        else:
            default = _value(p.default)
        out.append(f"| `{key}` | {unit} | {default}{f' ({note})' if note else ''} |")
    return "\n".join(out) + "\n"


def fmu_parameters(component: str):
    """The parameter table of one FMU's README, from the table of parameters."""
    def make() -> str:
        params = _table()
        out = ["| parameter | type | unit | start | range | scenario field | meaning |",
               "|---|---|---|---|---|---|---|"]
        for p in params.fmi_rows(component):
            start = p.fmi_start
            start = f"{start:.6g}" if isinstance(start, float) else str(start)
            out.append(f"| `{p.fmi}` | {'Real' if p.fmi_kind == 'real' else 'Integer'} "
                       f"| {params.DOC_UNITS.get(p.unit, '-') if p.unit else '-'} | {start} "
                       f"| {params.range_text(p, fmi=True) or '-'} | {f'`{p.key}`' if p.key else '-'} "
                       f"| {p.fmi_doc} |")
        return "\n".join(out) + "\n"
    return make


SECTIONS = {"layout": ("docs/layout.md", layout),
            "scenario_fields": ("docs/scenarios.md", scenario_fields),
            "metrics_defaults": ("docs/metrics.md", metrics_defaults),
            "plant_parameters": ("fmus/surface_plant/README.md", fmu_parameters("plant")),
            "actuator_parameters": ("fmus/actuator_dynamics/README.md", fmu_parameters("actuators")),
            "controller_parameters": ("fmus/controller/README.md", fmu_parameters("controller"))}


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
