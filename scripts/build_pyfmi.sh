#!/usr/bin/env bash
# Build FMI Library and PyFMI from their public sources OUTSIDE this repository, for the FMI
# Library host check (scripts/check_pyfmi.py, docs/hosts.md "PyFMI"). Nothing of their code
# enters the project; the package index's PyFMI is 2.5 (2018) and no package carries FMI Library.
#
#   build_pyfmi.sh DIR [FMIL_SRC PYFMI_SRC]
#
# DIR receives a venv (DIR/venv: CPython 3.12 with cmake, Cython, numpy, scipy from the package
# index), FMI Library's install (DIR/fmil) and PyFMI installed into that venv. Without FMIL_SRC
# and PYFMI_SRC the two repositories are cloned at the commits below (the ones checked).
# PyFMI's four Assimulo interface modules (Model Exchange solvers) are left out of the build:
# they need Assimulo's Cython headers, and co-simulation FMUs never use them; so PyFMI is
# installed without its declared dependencies (Assimulo, matplotlib: neither is used here). Then run
#   DIR/venv/bin/python scripts/check_pyfmi.py
set -euo pipefail
FMIL_COMMIT=1599ab1e61eeb224db307a0d8893ee284168beff   # fmi-library main, 2026-07-03
PYFMI_COMMIT=b704ebd099f4cd988fd2c6845808528498f2de1d  # PyFMI main (2.21.0+), 2026-04-08
dir="${1:?usage: build_pyfmi.sh DIR [FMIL_SRC PYFMI_SRC]}"
mkdir -p "$dir"
dir="$(cd "$dir" && pwd)"
py="${PYFMI_PYTHON:-$(command -v python3.12 || command -v python3)}"
fetch() {  # name, url, commit -> a source folder of that commit
    local name="$1" url="$2" commit="$3" d="$dir/src-$1"
    if [ ! -d "$d/.git" ]; then
        rm -rf "$d"
        git clone -q "$url" "$d"
    fi
    git -C "$d" checkout -q "$commit"
    echo "$d"
}
fmil_src="${2:-$(fetch fmi-library https://github.com/modelon-community/fmi-library.git "$FMIL_COMMIT")}"
pyfmi_src="${3:-$(fetch PyFMI https://github.com/modelon-community/PyFMI.git "$PYFMI_COMMIT")}"
[ -x "$dir/venv/bin/python" ] || "$py" -m venv "$dir/venv"
"$dir/venv/bin/python" -m pip install -q --disable-pip-version-check cmake "Cython>=3" numpy scipy \
    setuptools wheel </dev/null 2> >(grep -v "is ignored: it is neither" >&2)
# FMI Library: its bundled expat, zlib and minizip; no tests, no documentation
rm -rf "$dir/fmil-build" "$dir/fmil"
mkdir -p "$dir/fmil-build"
(cd "$dir/fmil-build" &&
    "$dir/venv/bin/cmake" -DCMAKE_INSTALL_PREFIX="$dir/fmil" -DFMILIB_BUILD_TESTS=OFF \
        -DFMILIB_GENERATE_DOXYGEN_DOC=OFF -DCMAKE_BUILD_TYPE=Release "$fmil_src" >/dev/null &&
    "$dir/venv/bin/cmake" --build . --parallel 2 --target install >/dev/null)
# PyFMI: a copy of its source without the Assimulo interface extensions, linked to that FMIL
rm -rf "$dir/pyfmi-build"
cp -r "$pyfmi_src" "$dir/pyfmi-build"
rm -rf "$dir/pyfmi-build/.git"
"$dir/venv/bin/python" - "$dir/pyfmi-build/setup.py" <<'EOF'
import re, sys
p = sys.argv[1]
s = open(p).read()
s2, n = re.subn(r'^    ext_list \+= cythonize\(\[os\.path\.join\("src", "pyfmi", "simulation", '
                r'"assimulo_interface[a-z0-9_]*\.pyx"\)\],\n[^\n]*\n[^\n]*\n', "", s, flags=re.M)
if n != 4:
    sys.exit(f"build_pyfmi.sh: expected 4 Assimulo extensions in {p}, found {n}")
open(p, "w").write(s2)
EOF
(cd "$dir/pyfmi-build" && FMIL_HOME="$dir/fmil" "$dir/venv/bin/python" -m pip install -q \
    --disable-pip-version-check --no-build-isolation --no-deps . </dev/null 2> >(grep -v "is ignored: it is neither" >&2))
# the wheel carries FMI Library as libfmilib_shared.so.3.0, its extensions need the soname .so.3
# (found through their RUNPATH $ORIGIN)
pkg="$("$dir/venv/bin/python" -c "import importlib.util as u, os; print(os.path.dirname(u.find_spec('pyfmi').origin))")"
[ -e "$pkg/libfmilib_shared.so.3" ] || ln -s libfmilib_shared.so.3.0 "$pkg/libfmilib_shared.so.3"
"$dir/venv/bin/python" -c "import pyfmi, sys; print('PyFMI', pyfmi.__version__, 'in', sys.executable)"
