"""Test support, kept out of the run-time packages: checks of the FMUs and plants against
independent references (the FMI 2.0 conformance table, conformance.py; cross-validation with
MuJoCo and the closed forms, crossval.py).

Used by the tests (tests/test_fmi_conformance.py, test_fmu_safety.py, test_state_checks.py,
test_crossval.py), scripts/stress_fmus.py and benchmarks/crossval_plants.py, which put the
repository's root on sys.path and import ``tests.support``; never by the run code (fmus,
hardware, orchestrator), which tests/test_layout.py checks.
"""
