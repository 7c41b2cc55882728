#!/usr/bin/env bash
# Set up (if needed) and run the main job: the paper's scenario co-simulated, results and plots written.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$here/scripts/setup.sh"
cd "$here"
exec .venv/bin/morphsurf main --out "${1:-results/main}"
