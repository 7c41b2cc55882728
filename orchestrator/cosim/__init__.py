"""The co-simulation engine: the component protocol and its errors, the multi-rate master, the FMU
and in-process components, observers, real-time pacing, signals and the component registry.

Rule: imports nothing from orchestrator outside cosim/, and from the rest of the project only fmus.
"""
