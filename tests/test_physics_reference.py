"""The same physics as at 5e2f983 (issue 21), to the bit: the paper model's scenario A in both
unit systems and for the main job's four laws over 20 layouts, and ten scenes of the 3-D
plant, the actuators and the controller, against the digests recorded at that commit
(tests/reference/physics_5e2f983.json, made by scripts/physics_reference.py from an export of
5e2f983; the record is independent of the code under test: it came from the code before the
issue's speed-ups). Tolerance: none, sha256 of the bytes.
"""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
REF = json.loads((ROOT / "tests" / "reference" / "physics_5e2f983.json").read_text())


def _script():
    spec = importlib.util.spec_from_file_location("physics_reference", ROOT / "scripts" / "physics_reference.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # the worker processes find its functions by name
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def now():
    """The record of the code under test (about a minute on two workers)."""
    return _script().record(None, workers=2, seeds=REF["seeds"])


def test_results_csv_of_three_layouts_is_byte_identical(now):
    # 2 unit systems x 4 laws x layouts 0-2: the file `morphsurf run` writes, by sha256
    assert len(REF["csv"]) == 24
    diff = sorted(k for k in REF["csv"] if now["csv"].get(k) != REF["csv"][k])
    assert not diff, f"results.csv differs from 5e2f983's for {diff}"


def test_every_layout_of_every_law_has_the_same_verdict_times_and_trajectory(now):
    # 2 unit systems x 4 laws x 20 layouts: verdict and times equal (not within a control
    # period: equal), and the recorded trajectory bit for bit
    assert len(REF["layouts"]) == 160
    for key, ref in REF["layouts"].items():
        assert now["layouts"][key] == ref, f"{key}: {now['layouts'][key]} != {ref} (5e2f983)"


def test_every_output_of_the_3d_plant_scenes_is_bit_identical(now):
    # every output of plant, actuators and controller at every tick, and the plant's event
    # counters (crossings, impacts, flights, collisions): held and moving 3-D surfaces, disks,
    # Coulomb friction in both models, the prototype T (firmware and lag), single cell, track
    assert set(REF["outputs"]) == set(now["outputs"])
    for name, ref in REF["outputs"].items():
        assert now["outputs"][name] == ref, f"scene {name}: {now['outputs'][name]} != {ref} (5e2f983)"
