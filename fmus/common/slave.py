"""pythonfmu adapter for any :class:`~.block.Block`: declares its variables, copies values.

Values live in one float buffer (index = value reference), so get_real/set_real are single
numpy fancy-index operations instead of pythonfmu's per-scalar getters (~1 µs each).
"""
from __future__ import annotations

import sys
import traceback
from xml.etree.ElementTree import Element, SubElement

import numpy as np
from pythonfmu import Fmi2Slave, Integer, Real
from pythonfmu.enums import Fmi2Causality, Fmi2Initial, Fmi2Status, Fmi2Variability

from .block import Block, BlockError

__all__ = ["BlockSlave"]

_DICT_REFS: list = []

_CAUS = {"parameter": Fmi2Causality.parameter, "input": Fmi2Causality.input,
         "output": Fmi2Causality.output}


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
    """Fmi2Slave over a Block; a generated subclass sets BLOCK (the class) and STRUCTURE."""

    BLOCK: type[Block] = Block
    STRUCTURE: dict = {}
    author = "morphsurf"
    license = "MIT"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        # pythonfmu 0.7's findClass releases a borrowed reference to the slave module's
        # __dict__ on every fmi2Instantiate (Py_DECREF after PyModule_GetDict). The generated
        # module holds a few spare references (_GLOBALS_REFS) and each instance gives one
        # back here, so the dict is never freed however often the FMU is instantiated.
        module = sys.modules.get(type(self).__module__)
        if module is not None:
            _DICT_REFS.append(module.__dict__)
        block = self.BLOCK(self.STRUCTURE)
        self.block = block
        self.modelName = block.model_name
        self.description = block.description
        self.buf = block.start_values()
        n = len(block.vars)
        self._idx_cache: dict = {}
        self._settable = np.zeros(n, dtype=bool)
        self._is_real = np.zeros(n, dtype=bool)
        for k, v in enumerate(block.vars):
            caus = _CAUS[v.causality]
            if v.causality == "parameter":
                var, init = Fmi2Variability.fixed, Fmi2Initial.exact
            elif v.causality == "input":
                var, init = Fmi2Variability.continuous, None
            else:
                var, init = Fmi2Variability.continuous, Fmi2Initial.exact
            getter = (lambda k=k: self.buf[k])
            setter = (lambda x, k=k: self._set_one(k, x)) if v.causality != "output" else None
            if v.kind == "integer":
                sv = Integer(v.name, causality=caus, variability=Fmi2Variability.fixed,
                             initial=init, description=v.description,
                             getter=lambda k=k: int(self.buf[k]), setter=setter)
            else:
                sv = _Real(v.name, unit=v.unit, causality=caus, variability=var, initial=init,
                           description=v.description, getter=getter, setter=setter)
                self._is_real[k] = True
            self.register_variable(sv, nested=False)
            self._settable[k] = v.causality != "output"

    # --- model description with units ----------------------------------------------------
    def to_xml(self, model_options=dict()):
        root = super().to_xml(model_options)
        used = {v.unit for v in self.block.vars if v.unit}
        if used:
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
        return root

    # --- vectorised access ---------------------------------------------------------------
    # An importer asks for the same value-reference lists every step: their index arrays are
    # built and checked once (keyed by the tuple of references) and reused.
    def _index(self, vrs, real: bool, setting: bool) -> np.ndarray:
        key = (tuple(vrs), real, setting)
        idx = self._idx_cache.get(key)
        if idx is None:
            idx = np.asarray(vrs, dtype=np.intp)
            if idx.size and (idx.min() < 0 or idx.max() >= self.buf.size):
                raise ValueError(self._error(f"unknown value reference in {list(vrs)[:8]}"))
            wrong = self._is_real[idx] != real
            if wrong.any():
                kind = "Real" if real else "Integer"
                raise TypeError(self._error(f"value reference {int(idx[wrong][0])} is not {kind}"))
            if setting and not self._settable[idx].all():
                name = self.block.vars[int(idx[~self._settable[idx]][0])].name
                raise ValueError(self._error(f"{name} is an output and cannot be set"))
            if len(self._idx_cache) < 256:
                self._idx_cache[key] = idx
        return idx

    def get_real(self, vrs):
        return self.buf[self._index(vrs, True, False)].tolist()

    def set_real(self, vrs, values):
        # A non-finite input is stored and refused by the next doStep with fmi2Error and a
        # log message naming it (an exception here would surface as fmi2Fatal).
        self.buf[self._index(vrs, True, True)] = values

    def get_integer(self, vrs):
        return [int(v) for v in self.buf[self._index(vrs, False, False)]]

    def set_integer(self, vrs, values):
        self.buf[self._index(vrs, False, True)] = values

    def _set_one(self, k, x):
        self._index([k], bool(self._is_real[k]), True)
        self.buf[k] = x

    def _error(self, msg: str) -> str:
        self.log(msg, Fmi2Status.error)
        return msg

    # --- FMI calls -------------------------------------------------------------------------
    def exit_initialization_mode(self):
        try:
            self.block.initialize(self.buf, getattr(self, "_t0", 0.0))
        except BlockError as e:
            raise ValueError(self._error(str(e))) from None
        except Exception as e:
            raise RuntimeError(self._error(f"{type(e).__name__}: {e}\n{traceback.format_exc()}")) from None

    def setup_experiment(self, start_time, stop_time, tolerance):
        self._t0 = float(start_time)

    def do_step(self, current_time, step_size):
        # refuse a step that does not start where the previous one ended (FMI 2.0 §4.2.2)
        expect = getattr(self, "_t_next", getattr(self, "_t0", current_time))
        if abs(current_time - expect) > 1e-9 * max(1.0, abs(expect)) or not step_size > 0:
            self._error(f"doStep at t = {current_time!r} with h = {step_size!r}: expected a step "
                        f"starting at t = {expect!r} with h > 0")
            return False
        self._t_next = current_time + step_size
        try:
            self.block.check_inputs(self.buf)
            self.block.step(self.buf, current_time, step_size)
        except BlockError as e:
            self._error(f"t = {current_time:g}: {e}")
            return False
        except Exception as e:  # the importer only sees a status: keep the reason in the log
            self._error(f"t = {current_time:g}: {type(e).__name__}: {e}\n{traceback.format_exc()}")
            return False
        return True
