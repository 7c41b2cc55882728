#!/usr/bin/env bash
# Install the Debian packages the firmware build and the simavr harness need (idempotent,
# non-interactive). Called by scripts/setup.sh; does nothing when everything is present.
set -euo pipefail

pkgs=(simavr libsimavr-dev libsimavr2 libsimavrparts1 gcc-avr avr-libc binutils-avr
      arduino-core-avr arduino-mk libelf-dev pkg-config gcc make)

missing=()
for p in "${pkgs[@]}"; do
    if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q '^install ok installed$'; then
        missing+=("$p")
    fi
done

as_root() {
    if [ "$(id -u)" -eq 0 ]; then "$@"
    elif command -v sudo >/dev/null 2>&1; then sudo -n "$@"
    else echo "install_debian_deps.sh: need root to run: $*" >&2; return 1
    fi
}

if [ "${#missing[@]}" -gt 0 ]; then
    echo "install_debian_deps.sh: installing ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    as_root apt-get update -q </dev/null
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends \
        "${missing[@]}" </dev/null
fi

# make's built-in '%: %.cpp' rule can delete the packaged core header 'new' (seen on Debian's arduino-mk);
# restore it from the package when it is gone.
core=/usr/share/arduino/hardware/arduino/avr/cores/arduino
if [ ! -f "$core/new" ]; then
    echo "install_debian_deps.sh: $core/new missing, reinstalling arduino-core-avr"
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --reinstall \
        --no-install-recommends arduino-core-avr </dev/null
fi
