#!/usr/bin/env bash
# Set up what the main job needs (if not done) and run it: scenario A co-simulated through the
# FMUs for three laws, tables over 20 layouts, plots; results in results/main (or $1).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$here/scripts/setup.sh" --main
cd "$here"
exec .venv/bin/morphsurf main --out "${1:-results/main}"
