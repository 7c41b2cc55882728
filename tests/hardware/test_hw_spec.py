"""One layout definition: the spec is consistent, and the C header built from it agrees."""
from __future__ import annotations

import shutil
import subprocess

import pytest

from hardware import protocol as P
from hardware.lawspec import default_config, generate_law_header
from hardware.prototype import PROTOTYPE_PATH
from hardware.spec import SPEC_PATH, generate_header, load_spec


def test_actuator_order_is_row_major_over_the_present_nodes_of_the_T():
    s = load_spec()
    # cells row-major (J, then I), as the simulation's Grid numbers them
    assert s.cells == ((2, 1), (1, 2), (2, 2), (3, 2))
    expected = sorted({(i + di, j + dj) for i, j in s.cells for di in (0, 1) for dj in (0, 1)},
                      key=lambda n: (n[1], n[0]))
    assert list(s.actuators) == expected and len(expected) == 10
    # C(2,1): Z1 = (2,1), Z2 = (3,1), Z3 = (3,2), Z4 = (2,2)
    assert s.cell_corners[0] == tuple(s.actuators.index(n) for n in [(2, 1), (3, 1), (3, 2), (2, 2)])


def test_header_in_the_build_is_the_one_the_spec_generates(artifacts):
    assert artifacts.header.read_text() == generate_header()
    assert f"#define MS_SPEC_HASH 0x{load_spec().hash:08X}UL" in artifacts.header.read_text()
    # and the law header the one the default law config generates
    assert artifacts.law_header.read_text() == generate_law_header(default_config())
    assert f"#define MS_LAW_HASH 0x{default_config().layout.hash:08X}UL" in artifacts.law_header.read_text()


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a host C compiler")
@pytest.mark.parametrize("layout", ["default", "scenario A"])
def test_c_struct_offsets_equal_the_python_layout(artifacts, tmp_path, layout):
    """Compile the generated headers on the host (packed, so the same as on the AVR) and compare
    every field's offset and size with the Python struct layout; the messages sized by the law
    layout for the default build's (one object, ten nodes) and scenario A's (blocks of eight
    objects, 42 nodes)."""
    from hardware.build import build_sil
    from hardware.lawspec import LawLayout
    lay = default_config().layout if layout == "default" else \
        LawLayout(5, 6, tuple(tuple([True] * 6) for _ in range(5)), 20, "m")
    law_dir = build_sil(lay).parent                            # holds this layout's law_gen.h
    lines = ['#include <stdio.h>', '#include <stddef.h>', '#include "protocol_gen.h"', '#include "law_gen.h"',
             'int main(void){']
    expect = []
    for m in lay.messages().values():
        off = 0
        for f in m.fields:
            cname = f"ms_{m.name.lower()}_t"
            lines.append(f'printf("%zu %zu\\n", offsetof({cname}, {f.name}), sizeof((({cname}*)0)->{f.name}));')
            expect.append(f"{off} {f.size}")
            off += f.size
        assert off == m.size
    lines.append("return 0;}")
    src = tmp_path / "layout.c"
    src.write_text("\n".join(lines))
    exe = tmp_path / "layout"
    subprocess.run(["cc", "-std=c11", "-I", str(law_dir), str(src), "-o", str(exe)], check=True)
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[:-1] == expect


def test_dataclasses_pack_to_the_spec_sizes():
    assert len(P.SetHeights((0,) * 10).pack()) == load_spec().messages["SET_HEIGHTS"].size == 20
    # 77 bytes of protocol 2, a ninth rejection counter and the law's 19 bytes
    assert len(P.Status(0, 0, 0, 0, (0,) * 10, (0,) * 10, 0, 0, 0, (0,) * 9, 0, 0, 0, 0).pack()) == 77 + 2 + 19
    # 28 parameters of 4 bytes after 10 bytes of header fields
    assert len(default_config().start_law().pack()) == 10 + 4 * 28
    # sized by the layout: a block of 8 objects (16 bytes each after 9), 42 nodes (4 bytes after 15)
    v = (0.0,) * 8
    assert len(P.Positions(0, 0, 0, 8, 0, v, v, v, v).pack()) == 9 + 16 * 8
    assert len(P.LawOutput(0, 0, 0, 0, 0, (0.0,) * 42).pack()) == 15 + 4 * 42
    with pytest.raises(P.ProtocolError, match="y has 7 values"):
        P.Positions(0, 0, 0, 8, 0, v, v[:7], v, v).pack()


def test_inconsistent_spec_is_refused(tmp_path):
    bad = tmp_path / "prototype.toml"
    bad.write_text(PROTOTYPE_PATH.read_text().replace("[1, 3], [2, 3], [3, 3], [4, 3]]",
                                                      "[1, 3], [2, 3], [3, 3], [1, 1]]"))
    with pytest.raises(ValueError, match="present nodes"):
        load_spec(SPEC_PATH, bad)
    # a layout entry written in the protocol spec as well is a second definition: refused
    twice = tmp_path / "spec.toml"
    twice.write_text(SPEC_PATH.read_text().replace("watchdog_ms = 500", "watchdog_ms = 500\nslew_rate = 230"))
    with pytest.raises(ValueError, match="slew_rate.*belong to"):
        load_spec(twice)


def test_readme_tables_are_the_generated_ones():
    from hardware.spec import markdown_tables
    text = (SPEC_PATH.parent / "README.md").read_text()
    begin, end = "<!-- spec-tables:begin -->\n", "<!-- spec-tables:end -->"
    assert text[text.index(begin) + len(begin):text.index(end)] == markdown_tables()


def test_install_script_does_nothing_when_everything_is_installed(artifacts, tmp_path):
    """The packages are present (the build just used them): the script must not call apt."""
    fake = tmp_path / "apt-get"
    fake.write_text("#!/bin/sh\necho apt-get called >&2\nexit 97\n")
    fake.chmod(0o755)
    script = SPEC_PATH.parent / "install_debian_deps.sh"
    assert script.stat().st_mode & 0o111
    import os
    env = dict(os.environ, PATH=f"{tmp_path}:{os.environ['PATH']}")
    res = subprocess.run(["bash", str(script)], env=env, capture_output=True, text=True,
                         stdin=subprocess.DEVNULL, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "apt-get called" not in res.stderr
