"""Oracle FMU: stair counter. Each doStep adds 1 to n; t_start and h record the step's arguments.

A parameter fail_at > 0 makes the step that would bring n to fail_at fail: it logs an error
and returns False (fmi2Discard). It does not raise: an exception raised in a pythonfmu 0.7
do_step corrupts reference counts (a later garbage collection segfaults).
"""
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real
from pythonfmu.enums import Fmi2Status


class OracleCounter(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.n = 0.0
        self.t_start = -1.0
        self.h = 0.0
        self.fail_at = 0
        self.register_variable(Integer("fail_at", causality=Fmi2Causality.parameter,
                                       variability=Fmi2Variability.fixed, start=0))
        self.register_variable(Real("n", causality=Fmi2Causality.output, initial="exact", start=0.0))
        self.register_variable(Real("t_start", causality=Fmi2Causality.output, initial="exact",
                                    start=-1.0))
        self.register_variable(Real("h", causality=Fmi2Causality.output, initial="exact", start=0.0))

    def do_step(self, current_time, step_size):
        if self.fail_at > 0 and self.n + 1 >= self.fail_at:
            self.log(f"oracle counter told to fail at n = {self.fail_at}", Fmi2Status.error)
            return False
        self.n += 1.0
        self.t_start = current_time
        self.h = step_size
        return True
