"""Oracle FMU for the overhead benchmark: N = 124 real inputs u[i] copied to outputs y[i].

get_real/set_real are vectorised over numpy arrays (pythonfmu's per-scalar path costs ~1 us a
value and would hide the master's own overhead).
"""
import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Real

N = 124


class OraclePassthrough(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.values = np.zeros(2 * N)  # [u, y]; value reference i -> values[i]
        for i in range(N):
            self.register_variable(Real(f"u[{i + 1}]", causality=Fmi2Causality.input, start=0.0,
                                        getter=lambda i=i: self.values[i],
                                        setter=lambda v, i=i: self.values.__setitem__(i, v)))
        for i in range(N):
            self.register_variable(Real(f"y[{i + 1}]", causality=Fmi2Causality.output,
                                        initial="exact", start=0.0,
                                        getter=lambda i=i: self.values[N + i]), nested=False)

    def get_real(self, vrs):
        return self.values[vrs].tolist()

    def set_real(self, vrs, values):
        self.values[vrs] = values

    def do_step(self, current_time, step_size):
        self.values[N:] = self.values[:N]
        return True
