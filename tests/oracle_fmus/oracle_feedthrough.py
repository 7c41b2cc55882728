"""Oracle FMU: sample-and-hold feedthrough. doStep copies the inputs to the outputs.

Outputs are updated in doStep (not on read), so a consumer sees the input it was given at the
start of its last step: y[i] = u[i], obj[1].v = obj[1].x. Structured names test name parsing.
"""
from pythonfmu import Fmi2Causality, Fmi2Slave, Real

N = 3


class OracleFeedthrough(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.u = [0.0] * N
        self.y = [0.0] * N
        self.ox = 0.0
        self.ov = 0.0
        for i in range(N):
            self.register_variable(Real(
                f"u[{i + 1}]", causality=Fmi2Causality.input, start=0.0,
                getter=lambda i=i: self.u[i], setter=lambda v, i=i: self.u.__setitem__(i, v)))
        for i in range(N):
            self.register_variable(Real(
                f"y[{i + 1}]", causality=Fmi2Causality.output, initial="exact", start=0.0,
                getter=lambda i=i: self.y[i]), nested=False)
        self.register_variable(Real(
            "obj[1].x", causality=Fmi2Causality.input, start=0.0,
            getter=lambda: self.ox, setter=lambda v: setattr(self, "ox", v)), nested=False)
        self.register_variable(Real(
            "obj[1].v", causality=Fmi2Causality.output, initial="exact", start=0.0,
            getter=lambda: self.ov), nested=False)

    def do_step(self, current_time, step_size):
        self.y = list(self.u)
        self.ov = self.ox
        return True
