#!/usr/bin/env bash
# The "receiving machines" of tests/test_receiving_machine.py: fresh venvs of the other CPython
# versions on this machine, with only what a user who receives our FMUs would install (numpy and
# the hosts: fmpy, ecospy, libcosimpy; one venv without numpy). Cached (idempotent): created once
# in ${XDG_CACHE_HOME:-~/.cache}/morphsurf/receiving, each marked done only when complete.
# Run by scripts/test.sh and by the test itself when a venv is missing. Prints the folder.
#   receiving_venvs.sh            create what is missing
#   receiving_venvs.sh --list     print NAME PYTHON for the venvs this machine can have
set -euo pipefail
root="${XDG_CACHE_HOME:-$HOME/.cache}/morphsurf/receiving"
# name, interpreter (found by version), packages (the tested versions)
specs=(
    "py3.10|3.10|numpy==2.2.6 fmpy==0.3.32 ecospy==0.7.2 libcosimpy==0.0.4"
    "py3.12|3.12|numpy==2.4.6 fmpy==0.3.32 ecospy==0.7.2 libcosimpy==0.0.6"
    "py3.13|3.13|numpy==2.4.6 fmpy==0.3.32 ecospy==0.7.2 libcosimpy==0.0.6"
    "py3.9|3.9|numpy==2.0.2"
    "py3.12-nonumpy|3.12|ecospy==0.7.2 libcosimpy==0.0.6"
)
find_python() {  # a CPython X.Y with a shared libpython: pyenv's, then PATH's
    local v="$1" p
    for p in /root/.pyenv/versions/"$v".*/bin/python"$v" "$HOME"/.pyenv/versions/"$v".*/bin/python"$v" \
             "$(command -v python"$v" 2>/dev/null || true)"; do
        [ -x "$p" ] || continue
        "$p" -c 'import sysconfig, sys; sys.exit(0 if sysconfig.get_config_var("Py_ENABLE_SHARED") else 1)' \
            2>/dev/null && { echo "$p"; return 0; }
    done
    return 1
}
if [ "${1:-}" = "--list" ]; then
    for s in "${specs[@]}"; do
        IFS='|' read -r name ver pkgs <<<"$s"
        py="$(find_python "$ver" || true)"
        [ -n "$py" ] && echo "$name $py"
    done
    exit 0
fi
mkdir -p "$root"
for s in "${specs[@]}"; do
    IFS='|' read -r name ver pkgs <<<"$s"
    d="$root/$name"
    [ -f "$d/.complete" ] && continue
    py="$(find_python "$ver" || true)"
    if [ -z "$py" ]; then
        echo "receiving_venvs.sh: no CPython $ver with a shared libpython here; $name skipped" >&2
        continue
    fi
    rm -rf "$d"
    "$py" -m venv "$d"
    # shellcheck disable=SC2086
    "$d/bin/python" -m pip install --disable-pip-version-check -q $pkgs </dev/null 2> >(grep -v "is ignored: it is neither" >&2)
    touch "$d/.complete"
done
echo "$root"
