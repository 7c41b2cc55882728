"""Control design on the scenario's model, pure: designed gains (LQR) and their predictions
(spectral radius, settling), the closed-form lower bound on the convergence time.

Rule: imports numpy, python-control and fmus only (no engine, no hardware); scenarios' assembly
calls it, and checks of a design by simulation live in sweeps.stability_map.
"""
