#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite; arguments go to pytest (-m "not slow": the fast
# tier, docs/testing.md).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$here/scripts/setup.sh"
bash "$here/scripts/install_test_deps.sh"
# the receiving machines of tests/test_receiving_machine.py (cached venvs of other CPythons)
bash "$here/scripts/receiving_venvs.sh" >/dev/null
# the Windows CPython of tests/test_fmu_safety.py's Wine tests (cached: the embeddable 3.13, numpy)
bash "$here/scripts/windows_python.sh" "$here/.venv/bin/python" >/dev/null
cd "$here"
# two pytest-xdist workers, one per core of the CI machine: the suite in about 0.6 of its
# serial time (docs/testing.md); a later -n 0 (or -n N) given here wins
exec .venv/bin/python -m pytest -n 2 "$@"
