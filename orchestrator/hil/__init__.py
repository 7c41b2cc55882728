"""Hardware in the loop: the plant FMU replaced by the prototype (actuators over serial, camera and
tracker), the simulated rig, and the HIL system assembled from a scenario.

Rule: imports cosim/, scenarios/ and hardware; never sweeps/, ssp/, cli/.
"""
