"""Oracle FMU: Dahlquist test equation x' = -k*x, explicit Euler with internal step dt.

With k = 1 and dt = 0.1 every internal step multiplies x by (1 - k*dt) = 0.9 exactly, so after
n internal steps x = 0.9**n by repeated multiplication, bit for bit.
"""
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real


class OracleDahlquist(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.k = 1.0
        self.dt = 0.1
        self.x0 = 1.0
        self.x = 1.0
        self.register_variable(Real("k", causality=Fmi2Causality.parameter,
                                    variability=Fmi2Variability.fixed, start=1.0))
        self.register_variable(Real("dt", causality=Fmi2Causality.parameter,
                                    variability=Fmi2Variability.fixed, start=0.1))
        self.register_variable(Real("x0", causality=Fmi2Causality.parameter,
                                    variability=Fmi2Variability.fixed, start=1.0))
        self.register_variable(Real("x", causality=Fmi2Causality.output, initial="exact", start=1.0))

    def exit_initialization_mode(self):
        self.x = self.x0

    def do_step(self, current_time, step_size):
        n = round(step_size / self.dt)
        if abs(n * self.dt - step_size) > 1e-9 * step_size:
            self.log(f"step {step_size} is not a multiple of dt = {self.dt}")
            return False
        factor = 1.0 - self.k * self.dt
        x = self.x
        for _ in range(n):
            x = x * factor
        self.x = x
        return True
