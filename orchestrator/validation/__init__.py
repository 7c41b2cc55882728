"""Checks of the FMUs and plants against independent references: cross-validation with MuJoCo
and the closed forms, and the FMI 2.0 conformance table.

Rule: imports cosim/, scenarios/ and fmus; used by tests, scripts and benchmarks, never by the run code.
"""
