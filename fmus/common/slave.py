"""Model description of a :class:`~.block.Block` FMU, generated at build time with pythonfmu.

pythonfmu's Fmi2Slave declares the block's variables and writes the XML skeleton; ``to_xml``
then sets what pythonfmu cannot express: round-trip start values, ``initial="calculated"``
outputs, output dependencies and InitialUnknowns, the CoSimulation capabilities of the
project's own FMI binary (fmi2_layer.c) and the DefaultExperiment. Nothing here runs inside
a simulation: at run time the binary drives :class:`~.runtime.BlockRuntime`.
"""
from __future__ import annotations

from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Fmi2Slave, Integer, Real
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Causality, Fmi2Initial, Fmi2Variability

from .block import Block

__all__ = ["BlockSlave"]

_CAUS = {"parameter": Fmi2Causality.parameter, "input": Fmi2Causality.input,
         "output": Fmi2Causality.output}

#: CoSimulation attributes of the project's FMI binary (see docs/fmi.md)
CAPABILITIES = {
    # false: the model is in the FMU (its code in resources/, run by the binary); no tool that
    # generated it is needed. What it needs is a run-time library, a CPython with numpy:
    # FMI 2.0's documentation/externalDependencies.html says which and how it is found.
    "needsExecutionTool": "false",
    "canHandleVariableCommunicationStepSize": "true",
    "canInterpolateInputs": "false",
    "maxOutputDerivativeOrder": "0",
    "canRunAsynchronuously": "false",
    "canBeInstantiatedOnlyOncePerProcess": "false",
    "canNotUseMemoryManagementFunctions": "false",
    "canGetAndSetFMUstate": "true",
    "canSerializeFMUstate": "true",
    "providesDirectionalDerivative": "false",
}


def generation_tool() -> str:
    """The truthful generationTool: the binary and model code are morphsurf's, the model
    description's skeleton pythonfmu's."""
    try:
        from importlib.metadata import version
        ours, theirs = version("morphsurf"), version("pythonfmu")
    except Exception:  # not installed as distributions (a source checkout)
        ours, theirs = "source", "?"
    return f"morphsurf {ours} (fmi2_layer.c; model description skeleton by PythonFMU {theirs})"


class _Real(Real):
    """pythonfmu's Real with a ``unit`` attribute."""

    def __init__(self, name, unit=None, **kw):
        super().__init__(name, **kw)
        self.unit = unit

    def to_xml(self):
        node = super().to_xml()
        if self.unit:
            node.find("Real").set("unit", self.unit)
        return node


class BlockSlave(Fmi2Slave):
    """Fmi2Slave over a Block; a generated subclass sets BLOCK, STRUCTURE and STEP_SIZE."""

    BLOCK: type[Block] = Block
    STRUCTURE: dict = {}
    #: DefaultExperiment stepSize (s): the scenario's step of this component
    STEP_SIZE: float | None = None
    #: DefaultExperiment stopTime (s)
    STOP_TIME: float | None = None
    author = "morphsurf"
    license = "MIT"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        block = self.BLOCK(self.STRUCTURE)
        self.block = block
        self.modelName = block.model_name
        self.description = block.description
        self.buf = block.start_values()
        if self.STEP_SIZE is not None:
            self.default_experiment = DefaultExperiment(start_time=0.0, stop_time=self.STOP_TIME,
                                                        step_size=self.STEP_SIZE)
        for k, v in enumerate(block.vars):
            caus = _CAUS[v.causality]
            if v.causality == "parameter":
                var, init = Fmi2Variability.fixed, Fmi2Initial.exact
            elif v.causality == "input":
                var, init = Fmi2Variability.continuous, None
            else:  # computed by fmi2ExitInitializationMode from parameters and inputs
                var, init = Fmi2Variability.continuous, Fmi2Initial.calculated
            getter = (lambda k=k: self.buf[k])  # noqa: E731 (pythonfmu takes a getter callable)
            if v.kind == "integer":
                sv = Integer(v.name, causality=caus, variability=Fmi2Variability.fixed,
                             initial=init, description=v.description, getter=getter)
            else:
                sv = _Real(v.name, unit=v.unit, causality=caus, variability=var, initial=init,
                           description=v.description, getter=getter)
            self.register_variable(sv, nested=False)

    # Fmi2Slave's Python interface (pythonfmu reads start values through get_real while it
    # writes the XML); in an FMU the project's binary drives BlockRuntime instead.
    def exit_initialization_mode(self):
        self.block.initialize(self.buf, 0.0)

    def do_step(self, current_time, step_size):
        self.block.step(self.buf, current_time, step_size)
        return True

    def get_real(self, vrs):
        return [float(self.buf[k]) for k in vrs]

    def get_integer(self, vrs):
        return [int(self.buf[k]) for k in vrs]

    def to_xml(self, model_options=dict()):  # noqa: B006 (pythonfmu's signature; never mutated)
        root = super().to_xml(model_options)
        block = self.block
        root.set("generationTool", generation_tool())
        cs = root.find("CoSimulation")
        for key, value in CAPABILITIES.items():
            cs.set(key, value)
        self._units(root)
        # pythonfmu writes starts with 16 significant digits; 17 (repr) round-trip a float
        for k, node in enumerate(root.find("ModelVariables")):
            v = block.vars[k]
            typed = node[0]
            if v.causality == "output":
                typed.attrib.pop("start", None)
            else:
                typed.set("start", str(int(v.start)) if v.kind == "integer" else repr(float(v.start)))
        # Outputs change only in fmi2DoStep: no output depends on an input at the same
        # communication point (empty dependencies), so hosts see no algebraic loop.
        ms = root.find("ModelStructure")
        for child in list(ms):
            ms.remove(child)
        outs = [k for k, v in enumerate(block.vars) if v.causality == "output"]
        if outs:
            node = SubElement(ms, "Outputs")
            for k in outs:
                SubElement(node, "Unknown", index=str(k + 1), dependencies="")
            deps = block.initial_dependencies()
            node = SubElement(ms, "InitialUnknowns")
            for k in outs:
                attrs = {"index": str(k + 1)}
                d = None if deps is None else deps.get(k)
                if d is not None:  # without the attribute: depends on every known
                    attrs["dependencies"] = " ".join(str(i + 1) for i in sorted(d))
                SubElement(node, "Unknown", attrs)
        return root

    def _units(self, root):
        used = {v.unit for v in self.block.vars if v.unit}
        if not used:
            return
        defs = Element("UnitDefinitions")
        base = {name: attrs for name, attrs in self.block.units.values()}
        for u in sorted(used):
            unit = SubElement(defs, "Unit", name=u)
            attrs = {k: v for k, v in base.get(u, {}).items() if k != "factor" or v != "1.0"}
            if attrs:
                SubElement(unit, "BaseUnit", attrs)
        # UnitDefinitions comes right after CoSimulation (FMI 2.0 schema order)
        pos = list(root).index(root.find("CoSimulation")) + 1
        root.insert(pos, defs)
