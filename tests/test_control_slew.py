"""A slew limit brings command shaping and, where a law needs it, the look-ahead by default
(docs/control.md); the user's own --set values win."""
from __future__ import annotations

import csv
import subprocess
import sys

from orchestrator.scenarios.schema import load
from orchestrator.sweeps import experiments as ex


def _tasks(slew, keep, base=None):
    seen = []

    def runner(tasks, label):
        seen.extend(tasks)
        return [None] * len(tasks)

    sc = base or load("paper_grid_si")
    ex.lag_sweep(sc, [0.2], [0], slew, laws=["wave", "distributed", "funnel", "blend", "track"],
                 runner=runner, keep=keep)
    return {t[0]["controller.law"]: t[0] for t in seen}


def test_slew_brings_shaping_and_the_look_ahead():
    got = _tasks(0.23, set())
    for law, s in got.items():
        assert s["actuators.v_max"] == 0.23
        assert s["controller.shape"] == 1, law
        # look-ahead 0.5 s for the occupancy laws, none for the funnel and track
        assert s["controller.predict"] == (0.5 if law in ("wave", "distributed", "blend") else 0.0), law


def test_user_settings_override_the_slew_defaults():
    base = load("paper_grid_si").with_overrides({"controller.shape": 0, "controller.predict": 0.2})
    got = _tasks(0.23, {"controller.shape", "controller.predict"}, base)
    assert all(s["controller.shape"] == 0 and s["controller.predict"] == 0.2 for s in got.values())
    # without a slew limit nothing is added
    got = _tasks(None, set())
    assert all(s["controller.shape"] == 0 and s["controller.predict"] == 0.0 for s in got.values())


def test_sweep_command_passes_the_users_set_fields_through(tmp_path):
    # the command line as the issue writes it, one short run per law: shaping is on (the
    # largest non-planarity of every law stays below 1 % of the 1 m stroke) and --set wins
    def sweep(name, *sets):
        out = tmp_path / name
        cmd = [sys.executable, "-m", "orchestrator.cli.main", "sweep", "paper_grid_si", "--laws", "wave,track",
               "--taus", "0.2", "--seeds", "1", "--slew", "0.23", "--mode", "inprocess",
               "--set", "run.stop_time=3.0", *sets, "--out", str(out)]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        # the table's non-planarity column names its unit (the scenario's length unit, m)
        header = next(ln for ln in r.stdout.splitlines() if ln.startswith("law "))
        assert header.split()[-3:] == ["max", "nonplanarity", "m"], header
        with open(out / "lag_sweep.csv", newline="") as f:
            return {row["law"]: float(row["max_nonplanarity"]) for row in csv.DictReader(f)}

    shaped = sweep("on")
    # the report rebuilt from the store prints the same header
    r = subprocess.run([sys.executable, "-m", "orchestrator.cli.main", "report", str(tmp_path / "on" / "store"),
                        "--out", str(tmp_path / "rep")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert any(ln.startswith("law ") and ln.split()[-3:] == ["max", "nonplanarity", "m"]
               for ln in r.stdout.splitlines()), r.stdout
    assert set(shaped) == {"wave", "track"}
    assert max(shaped.values()) < 0.01, shaped
    # --set controller.shape=0 turns it off: the slew then warps cells by centimetres
    raw = sweep("off", "--set", "controller.shape=0")
    assert min(raw.values()) > 0.02, raw
