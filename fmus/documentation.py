"""The ``documentation/`` folder of every FMU (FMI 2.0, section 2.1.8): what a user who receives
the FMU must know to run it, written from its model description at build time."""
from __future__ import annotations

import html

__all__ = ["index_html", "external_dependencies", "REQUIREMENTS"]

#: what the FMU needs on the machine that runs it (the FMI binary checks each at instantiation)
REQUIREMENTS = [
    "A 64-bit Linux with glibc 2.17 or later (binaries/linux64), or 64-bit Windows "
    "(binaries/win64; built, loaded and checked to fail cleanly under Wine, but never run "
    "with a Windows CPython: untested).",
    "CPython 3.9 to 3.13 with numpy installed. In a Python host (FMPy, ecospy, libcosimpy) the "
    "FMU uses the host's own interpreter. In any other host (the Ecos CLI, a C program) it "
    "starts one: the python executable named by the environment variable "
    "MORPHSURF_FMU_PYTHON, else python3 (then python3.13 ... python3.9) on PATH, /usr/local/bin, "
    "/usr/bin or /bin. That Python must be built with its shared library (libpython3.X.so.1.0; "
    "Debian's, the python.org installers' and pyenv's with --enable-shared are).",
    "Nothing else: the model code is in resources/ and uses only numpy and the standard library.",
]


def external_dependencies() -> str:
    """documentation/externalDependencies.html: why needsExecutionTool is true."""
    items = "".join(f"<li>{html.escape(r)}</li>" for r in REQUIREMENTS)
    return ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>External dependencies</title>"
            "</head><body><h1>External dependencies</h1><p>The model of this FMU is Python code "
            "(in resources/) that its binary runs in a CPython interpreter the FMU does not "
            "contain; hence <code>needsExecutionTool=\"true\"</code>.</p><ul>" + items +
            "</ul></body></html>\n")


def index_html(md, structure: dict, kind: str) -> str:
    """documentation/index.html: requirements, failures, variables with units, an example."""
    e = html.escape
    name = md.get("modelName")
    cs = md.find("CoSimulation")
    ident = cs.get("modelIdentifier") if cs is not None else name
    units = {}
    rows = []
    for sv in md.find("ModelVariables"):
        typed = sv[0]
        unit = typed.get("unit", "")
        units[unit] = True
        rows.append(f"<tr><td>{sv.get('valueReference')}</td><td><code>{e(sv.get('name'))}</code></td>"
                    f"<td>{e(sv.get('causality', ''))}</td><td>{typed.tag}</td><td>{e(unit)}</td>"
                    f"<td>{e(typed.get('start', ''))}</td><td>{e(sv.get('description', ''))}</td></tr>")
    de = md.find("DefaultExperiment")
    step = de.get("stepSize") if de is not None else None
    n, m, K = structure["n"], structure["m"], structure["objects"]
    req = "".join(f"<li>{e(r)}</li>" for r in REQUIREMENTS)
    example = (f"import fmpy\n"
               f"result = fmpy.simulate_fmu('{ident}.fmu', stop_time=1.0"
               + (f", step_size={step}" if step else "") + ")\n"
               "print(result.dtype.names[:5], result[-1])")
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{e(name)}</title></head><body>
<h1>{e(name)}</h1>
<p>{e(md.get('description', ''))}</p>
<p>Built by morphsurf for the surface S({n},{m}) with {K} object(s), length unit
{e(structure.get('length_unit', 'm'))}; the structure is fixed in the FMU, the parameters are
FMI parameters (settable before <code>fmi2ExitInitializationMode</code>). FMI 2.0 co-simulation
only.</p>
<h2>Requirements</h2>
<ul>{req}</ul>
<h2>When something is missing</h2>
<p><code>fmi2Instantiate</code> returns NULL and logs one message that names what is missing
(no Python found, an unsupported version, numpy that does not import, model code that does not
run) and how to provide it. A refused call returns fmi2Error with a message naming the variable
and value, and changes nothing; a failure inside a step (for example a plant step that would
cost more than its budget: 1000 cell lines crossed by one object, 100000 event passes or 30 s)
returns fmi2Error and leaves the instance in its error state until <code>fmi2Reset</code> or
<code>fmi2SetFMUstate</code>. Serialised FMU states are plain data, checked before use.</p>
<h2>Example (FMPy)</h2>
<pre>{e(example)}</pre>
<p>Unconnected inputs read 0. Outputs change only in <code>fmi2DoStep</code> (no direct
feedthrough).</p>
<h2>Variables</h2>
<table border="1" cellspacing="0" cellpadding="3">
<tr><th>vr</th><th>name</th><th>causality</th><th>type</th><th>unit</th><th>start</th><th>description</th></tr>
{''.join(rows)}
</table>
</body></html>
"""
