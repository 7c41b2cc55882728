"""A scenario from file to results: the schema and its guards, the system assembled from it
(through cosim.registry), the metrics, the output folder and the plots.

Rule: imports cosim/, design/ (designed gains), fmus and hardware's prototype definition;
never sweeps/, ssp/, hil/, cli/.
"""

from pathlib import Path

#: the scenarios shipped with the project (scenarios/*.toml); here, not in schema, so that the
#: CLI's parser names them without importing numpy (tests/test_cli_start.py)
SCENARIO_DIR = Path(__file__).resolve().parents[2] / "scenarios"
