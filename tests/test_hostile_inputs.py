"""The hostile-input corpus (tests/hostile_corpus.py, issue 18), one test per input: each is
handled where it enters, with the exit code stated, one line on stderr naming the input, nothing
written outside --out and TMPDIR empty afterwards; a damaged store part is moved aside and the
next compare completes (its runs done again) while report says what it skipped; an impossible
board reply levels the surface. The bounded zip bomb and the SSP loader's fuzz test are here too.
"""
from __future__ import annotations

import os
import resource
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import hostile_corpus as hc
import hostile_corpus28 as hc28
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def bases(tmp_path_factory):
    return hc.Bases(tmp_path_factory.mktemp("hostile-bases"))


@pytest.mark.parametrize("case", hc.CASES, ids=[f"{c.kind}/{c.name}" for c in hc.CASES])
def test_hostile_input_is_refused_where_it_enters(tmp_path, bases, case):
    res = hc.run_case(case, tmp_path / "case", bases)
    assert hc.problems(res) == [], res.stderr[-2000:]


def test_the_corpus_covers_every_door_of_the_issue():
    kinds = {}
    for c in hc.CASES:
        kinds.setdefault(c.kind, []).append(c.name)
    assert set(kinds) == {"archive", "store", "scenario", "option", "calibration", "board"}
    must = {"archive": ["zip-bomb-512MiB", "traversal-member", "fmu-md-garbage", "fmu-md-missing",
                        "fmu-so-shell-script", "fmu-so-missing", "source-is-the-ssd", "deflate64-member",
                        "encrypted-member", "json-bad", "json-list", "json-no-seed", "json-text-seed",
                        "start-time-abc"],
            "store": ["truncated-part"],
            "scenario": ["nested-100000", "not-utf8", "surface-is-5", "prototype-dev-zero"],
            "option": ["first-seed-2**63", "cluster-notaport", "hil-seed-minus-1"],
            "calibration": ["six-identical-views", "fifo-named-png", "30000x30000-png"],
            "board": ["height-6553.5mm", "clamped-low-and-high", "65535-watchdog-trips"]}
    for kind, names in must.items():
        assert set(names) <= set(kinds[kind]), (kind, set(names) - set(kinds[kind]))


# -- the bounded zip bomb ----------------------------------------------------------------------------
#: the most a refused archive may make this command write, in all (the stated bound)
BOMB_DISK_LIMIT = 16 * 2**20


def test_zip_bomb_is_refused_before_extraction_within_a_disk_bound(tmp_path, bases):
    """A 1 MB archive whose member expands to 1 GiB: `morphsurf run` refuses it from the central
    directory. Run under RLIMIT_FSIZE = 16 MiB (a write past that fails with EFBIG) while TMPDIR
    and --out are sampled every 10 ms: rc 2, the one line names the member and the limit, and
    at no sample did the command's files hold more than 16 MiB (measured: nothing at all)."""
    bomb = tmp_path / "bomb.ssp"
    shutil.copy(bases.ssp(), bomb)
    with zipfile.ZipFile(bomb, "a") as z:
        hc.zeros_member(z, "resources/MorphsurfPlant.fmu.bin", 2**30)
    assert bomb.stat().st_size < 2 * 2**20
    tmp, out = tmp_path / "tmp", tmp_path / "out"
    tmp.mkdir()

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (BOMB_DISK_LIMIT, BOMB_DISK_LIMIT))

    env = {**os.environ, "TMPDIR": str(tmp), "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-m", "orchestrator.cli.main", "run", str(bomb), "--out", str(out)],
                         env=env, cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, preexec_fn=limit)
    peak = 0
    while p.poll() is None:
        peak = max(peak, _du(tmp) + _du(out))
        time.sleep(0.01)
    stdout, stderr = p.communicate()
    peak = max(peak, _du(tmp) + _du(out))
    assert p.returncode == 2, stderr
    assert stderr.strip().splitlines() == [
        f"morphsurf: error: {bomb}: member 'resources/MorphsurfPlant.fmu.bin' expands to "
        f"{2**30} bytes, over the limit of {256 * 2**20} per member"]
    assert peak <= BOMB_DISK_LIMIT and peak == 0, peak
    assert os.listdir(tmp) == [] and not out.exists()


def _du(d: Path) -> int:
    n = 0
    for dirpath, _, files in os.walk(d):
        for f in files:
            try:
                n += os.lstat(os.path.join(dirpath, f)).st_size
            except OSError:
                pass
    return n


def test_archive_limits_are_judged_from_the_central_directory(tmp_path):
    """SafeZip with small limits: the total, the count and the ratio are refused before any read
    (the reference: the sizes written here)."""
    from orchestrator.ssp.archive import ArchiveError, Limits, SafeZip

    p = tmp_path / "a.zip"
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED) as z:
        for k in range(3):
            z.writestr(f"m{k}", os.urandom(1000))
        z.writestr("zeros", bytes(200_000))
    with pytest.raises(ArchiveError, match=r"members expand to 203000 bytes in all, over the limit of 100000"):
        SafeZip(p, limits=Limits(total_bytes=100_000))
    with pytest.raises(ArchiveError, match="4 members, over the limit of 3"):
        SafeZip(p, limits=Limits(members=3))
    with pytest.raises(ArchiveError, match=r"member 'zeros' expands \d+-fold"):
        SafeZip(p, limits=Limits(ratio=10, ratio_from=1000))
    with SafeZip(p) as z:
        assert z.read("m1") and len(z.read("zeros")) == 200_000
        with pytest.raises(ArchiveError, match="is 200000 bytes, over the limit of 1000"):
            z.read("zeros", limit=1000)


# -- fuzzing the SSP loader --------------------------------------------------------------------------
MEMBERS = ["SystemStructure.ssd", "resources/morphsurf.json", "resources/MorphsurfPlant.fmu",
           "resources/MorphsurfController.fmu", "resources/MorphsurfActuators.fmu"]
INNER = ["modelDescription.xml", "binary"]


#: values an attribute or a JSON field is set to: empty, text, signs, limits, non-numbers
VALUES = ["", "abc", "-1", "0", "1", "2.5", "1e308", "-1e308", "nan", "inf", "9223372036854775808",
          "plant", "controller", "actuators", "x" * 300, "true", "[1]", "{}", "&amp;", "0x10"]


@st.composite
def mutations(draw):
    """A member (of the archive, or inside the plant FMU) and what is done to it: bytes cut,
    flipped or replaced, the member deleted, duplicated or renamed, and (so that the loader is
    reached past its XML and JSON parsers) an XML attribute's value or a JSON field's value set
    to one of VALUES. ``none`` leaves the archive as it is."""
    where = draw(st.sampled_from(["archive", "archive", "fmu"]))
    member = draw(st.sampled_from(MEMBERS if where == "archive" else INNER))
    kinds = ["truncate", "flip", "garbage", "delete", "none"]
    if where == "archive":
        kinds += ["duplicate-name", "rename"]
    if member.endswith((".ssd", ".xml")):  # most edits keep the document well-formed
        kinds += ["text-edit"] + ["attribute"] * 8
    if member.endswith(".json"):
        kinds += ["text-edit"] + ["json-field"] * 8
    if member == "binary":
        kinds = ["truncate", "garbage", "delete", "none"]  # no flips inside native code run here
    kind = draw(st.sampled_from(kinds))
    blob = draw(st.sampled_from(VALUES).map(str.encode) | st.binary(max_size=64)) \
        if kind in ("attribute", "json-field") else draw(st.binary(min_size=0, max_size=64))
    return where, member, kind, draw(st.integers(0, 2**31 - 1)), blob


def _mutate(data: bytes, kind: str, n: int, blob: bytes) -> bytes | None:
    if kind == "truncate":
        return data[: n % max(1, len(data))]
    if kind == "flip":
        b = bytearray(data)
        if b:
            b[n % len(b)] ^= 1 << (n >> 20) % 8
        return bytes(b)
    if kind == "garbage":
        return blob
    if kind == "text-edit":  # a random stretch replaced by random bytes: attribute values, numbers, tags
        k = n % max(1, len(data))
        return data[:k] + blob + data[k + 1 + (n >> 16) % 16:]
    if kind == "attribute":  # the n-th attribute's value, XML-escaped: the document stays well-formed
        import re
        from xml.sax.saxutils import quoteattr
        spans = [m.span(2) for m in re.finditer(rb'\s[\w:]+=(")([^"]*)"', data)]
        if not spans:
            return data
        a, b = spans[n % len(spans)]
        value = quoteattr(blob.decode("utf-8", "replace"))[1:-1].encode()
        return data[:a] + value + data[b:]
    if kind == "json-field":  # the n-th field (depth first) of the JSON set to a value of VALUES
        import json
        doc = json.loads(data)
        slots = []

        def walk(v):
            if isinstance(v, dict):
                for k in v:
                    slots.append((v, k))
                    walk(v[k])
            elif isinstance(v, list):
                for i in range(len(v)):
                    slots.append((v, i))
                    walk(v[i])
        walk(doc)
        text = blob.decode("utf-8", "replace")
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        holder, key = slots[n % len(slots)]
        holder[key] = value
        return json.dumps(doc).encode()
    return data


def _apply(base: Path, dest: Path, where, member, kind, n, blob) -> Path:
    from fmpy import platform
    if where == "fmu":
        inner = "modelDescription.xml" if member == "modelDescription.xml" else f"binaries/{platform}/MorphsurfPlant.so"
        if kind == "delete":
            return hc.refmu(base, dest, fmu_drop=(inner,))
        return hc.refmu(base, dest, {inner: _mutate(hc._fmu_read(hc.Bases(base.parent, _ssp=base), inner), kind, n, blob)})
    if kind == "delete":
        return hc.rezip(base, dest, drop=(member,))
    if kind == "rename":
        with zipfile.ZipFile(base) as z:
            data = z.read(member)
        return hc.rezip(base, dest, drop=(member,), add=[(member + ".renamed", data)])
    if kind == "duplicate-name":
        p = hc.rezip(base, dest)
        import warnings
        with zipfile.ZipFile(p, "a") as z, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            z.writestr(member, blob)
        return p
    with zipfile.ZipFile(base) as z:
        data = z.read(member)
    return hc.rezip(base, dest, {member: _mutate(data, kind, n, blob)})


@pytest.fixture(scope="module")
def fuzz_base(tmp_path_factory):
    return hc.Bases(tmp_path_factory.mktemp("fuzz")).ssp()


@seed(int(os.environ.get("FUZZ_SEED", 18)))
@settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", 80)), deadline=None, derandomize=False, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(m=mutations())
def test_fuzzed_archives_run_correctly_or_are_refused_in_one_line(tmp_path_factory, fuzz_base, m):
    """80 mutations of a valid archive's members (seed 18; FUZZ_EXAMPLES and FUZZ_SEED explore
    more: 900 examples over seeds 1-3 passed when this was written): each either runs like the archive
    (rc 0, results.csv and summary.json written) or ends with rc 2 and one line naming the
    archive; never a traceback, and TMPDIR is left empty."""
    root = tmp_path_factory.mktemp("fz")
    path = _apply(fuzz_base, root / "m.ssp", *m)
    case = hc.Case("archive", "fuzz", lambda r, b: ["run", str(path), "--out", "OUT"], str(path), rc=-1)
    res = hc.run_case(case, root / "run", None)
    assert not res.traceback, res.stderr
    assert res.tmp_left == [] and res.outside == [], (res.tmp_left, res.outside)
    if res.rc == 0:
        assert (res.out / "results.csv").is_file() and (res.out / "summary.json").is_file()
    else:
        lines = res.stderr.strip().splitlines()
        assert res.rc == 2 and len(lines) == 1, (m[:3], res.rc, res.stderr)
        assert lines[0].startswith(f"morphsurf: error: {path}"), (m[:3], lines[0])


# -- issue 28's cases (tests/hostile_corpus28.py) ----------------------------------------------------
@pytest.mark.parametrize("case", hc28.CASES, ids=[f"{c.kind}/{c.name}" for c in hc28.CASES])
def test_issue_28_input_is_refused_or_survived_in_one_line(tmp_path, bases, case):
    res = hc.run_case(case, tmp_path / "case", bases)
    assert hc.problems(res) == [], res.stderr[-2000:]
