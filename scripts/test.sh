#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$here/scripts/setup.sh"
bash "$here/scripts/install_test_deps.sh"
# the receiving machines of tests/test_receiving_machine.py (cached venvs of other CPythons)
bash "$here/scripts/receiving_venvs.sh" >/dev/null
cd "$here"
exec .venv/bin/python -m pytest "$@"
