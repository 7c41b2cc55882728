"""The ``documentation/`` folder of every FMU (FMI 2.0, section 2.1.8): what a user who receives
the FMU must know to run it, written from its model description at build time."""
from __future__ import annotations

import html

__all__ = ["index_html", "external_dependencies", "REQUIREMENTS", "PYTHON_SEARCH", "WHEN_MISSING"]

#: what the FMU needs on the machine that runs it (the FMI binary checks each at instantiation)
REQUIREMENTS = [
    "A 64-bit Linux with glibc 2.17 or later (binaries/linux64), or 64-bit Windows "
    "(binaries/win64).",
    "CPython 3.9 to 3.13 with numpy installed (any numpy that installs on that Python). On "
    "Linux it must be built with its shared library (libpython3.X.so.1.0; Debian's, the "
    "python.org installers' and pyenv's with --enable-shared are); on Windows, python3X.dll "
    "lies beside python.exe in every CPython installation and in the embeddable distribution.",
    "Nothing else: the model code is in resources/ and uses only numpy and the standard library.",
]

#: where the binary looks for that Python, in order (fmus/common/fmi2_layer.c)
PYTHON_SEARCH = [
    "In a Python host (FMPy, PyFMI, ecospy, libcosimpy): the host's own interpreter, if it "
    "is CPython 3.9-3.13 (any other version is refused, by name).",
    "Otherwise (the Ecos CLI, OMSimulator, a C or C++ program) the FMU starts one: the "
    "python executable named by the environment variable MORPHSURF_FMU_PYTHON (a venv's "
    "python too; if it is set and unusable, that is the error);",
    "else, on Linux, python3 and then python3.13 ... python3.9 in each folder of PATH, then "
    "/usr/local/bin, /usr/bin and /bin; on Windows, python.exe in each folder of PATH. The "
    "first usable candidate is taken; each one refused (another version, no shared library, "
    "no standard library) is named with its reason in the message of a later failure.",
]

#: what a host sees when the Python cannot be had
WHEN_MISSING = (
    "fmi2Instantiate returns NULL after one message, to the host's logger and to stderr, that "
    "names what is missing (no Python found, an unsupported version, numpy that does not "
    "import, model code that does not run), every candidate refused and how to provide it. A "
    "host that ignores that NULL and reads outputs anyway (Ecos does) reads NaN for every Real, "
    "never a plausible number.")


def external_dependencies() -> str:
    """documentation/externalDependencies.html (FMI 2.0.5, section 2.3: the external resources
    needed to load or simulate the FMU, and how to provide them)."""
    e = html.escape
    items = "".join(f"<li>{e(r)}</li>" for r in REQUIREMENTS)
    found = "".join(f"<li>{e(r)}</li>" for r in PYTHON_SEARCH)
    return ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>External dependencies</title>"
            "</head><body><h1>External dependencies</h1><p>The model is inside this FMU: its "
            "code is in resources/ and the binary in binaries/ runs it; no tool that generated "
            "it is needed (<code>needsExecutionTool=\"false\"</code>). What it needs on the "
            "machine that runs it is a run-time library: a CPython interpreter with numpy, "
            "which the FMU does not carry.</p><h2>Requirements</h2><ul>" + items +
            "</ul><h2>How the Python is found</h2><ol>" + found + "</ol><h2>When it is "
            "missing</h2><p>" + e(WHEN_MISSING) + "</p></body></html>\n")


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
    req = "".join(f"<li>{e(r)}</li>" for r in REQUIREMENTS + PYTHON_SEARCH)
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
<p>{e(WHEN_MISSING)} A refused call returns fmi2Error with a message naming the variable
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
