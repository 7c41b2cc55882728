#!/usr/bin/env bash
# One-time (idempotent) set-up: Debian packages the project needs, the .venv and the package.
# Sourced by scripts/main.sh and scripts/test.sh; safe to run again.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
if [ -x hardware/install_debian_deps.sh ]; then
    bash hardware/install_debian_deps.sh
fi
py="${PYTHON:-python3.11}"
command -v "$py" >/dev/null 2>&1 || py=python3
if [ ! -x .venv/bin/python ]; then
    "$py" -m venv .venv
fi
stamp=.venv/.morphsurf-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    .venv/bin/python -m pip install --disable-pip-version-check -q --upgrade pip
    .venv/bin/python -m pip install --disable-pip-version-check -q -e '.[test]'
    touch "$stamp"
fi
