"""The morphsurf command line: argument parsing and guards, the run/compare/sweep/ssp/hil commands,
the main job.

Rule: the top: may import any folder of orchestrator; nothing imports cli/.
"""
