"""Convergence metric (docs/metrics.md): at the goal and at rest for the hold time, so that an
object passing through the target, or a run that ends too early to tell, is not converged."""
from __future__ import annotations

import json

import numpy as np
import pytest

from orchestrator.cli.main import main as cli
from orchestrator.scenarios import system
from orchestrator.scenarios.metrics import convergence
from orchestrator.scenarios.schema import load


def _samples(n=11):
    return np.arange(n, dtype=float)  # one sample per second, t = 0 .. 10 s


def test_converged_run_reports_the_entry_time():
    t = _samples()
    at_goal = np.array([0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1], bool)
    slow = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1], bool)
    c = convergence(t, at_goal, slow, hold_time=5.0)
    # at rest from t = 4 s, 6 s before the end >= 5 s hold: converged, time = entry at t = 2 s
    assert (c.converged, c.time, c.rest_time, c.entry_time) == (True, 2.0, 4.0, 2.0)


def test_object_entering_at_speed_at_the_stop_time_is_not_converged():
    t = _samples()
    at_goal = np.zeros(11, bool)
    at_goal[-1] = True                  # crosses into the target at the last sample
    c = convergence(t, at_goal, np.zeros(11, bool), hold_time=0.0)
    assert not c.converged and c.time is None and c.entry_time == 10.0
    assert c.verdict == "at the goal but still moving at the end"


def test_run_ending_before_the_hold_time_is_not_converged():
    t = _samples()
    ok = np.array([0] * 7 + [1] * 4, bool)   # at the goal and at rest from t = 7 s: 3 s < 5 s
    c = convergence(t, ok, ok, hold_time=5.0)
    assert not c.converged and c.time is None and c.rest_time == 7.0
    assert "before the hold time of 5 s" in c.verdict
    # the same samples with a 3 s hold converge (the stretch 7..10 s lasts exactly 3 s)
    assert convergence(t, ok, ok, hold_time=3.0).converged


def test_one_object_leaving_spoils_the_verdict_for_all():
    t = _samples()
    goal = np.ones((11, 2), bool)
    goal[9, 1] = False                       # object 2 is out at t = 9 s, back at 10 s
    c = convergence(t, goal, np.ones((11, 2), bool), hold_time=5.0)
    assert not c.converged and c.entry_time == 10.0


def _track(stop, law="funnel"):
    """S(1,3) track in SI, one object at rest at the centre of C(1,1), reference C(1,3)."""
    return load("single_track_si").with_overrides({
        "surface.rows": 3, "objects.count": 1, "objects.layout": "explicit",
        "objects.x0": [1.0], "objects.y0": [1.0], "controller.reference": [1, 3],
        "controller.law": law, "run.stop_time": stop, "run.snapshots": [0.0]})


def test_object_crossing_the_target_at_speed_at_the_stop_time_is_not_converged():
    """A real run of the plant: find when the object first enters C(1,3) (y >= 4 m), stop the
    run five control periods later. The object is then inside the target at speed, which the
    old metric (at the goal at the last sample) called converged; the new one does not."""
    long = system.run(_track(120.0), mode="inprocess", record_z=False)
    k_in = int(np.argmax(long.y[:, 0] >= 4.0))
    assert k_in > 0
    stop = (k_in + 5) / 11.0
    r = system.run(_track(stop), mode="inprocess", record_z=False)
    speed = np.hypot(r.vx[-1, 0], r.vy[-1, 0])
    assert 4.0 <= r.y[-1, 0] <= 6.0                   # inside the target at the stop time
    assert speed > 10 * r.metrics.speed_bound           # and fast (bound 0.02 m/s)
    assert r.metrics.entry_time_s is not None          # old metric: "converged"
    assert not r.metrics.converged and r.metrics.convergence_time_s is None
    # it was only passing: given two minutes it overshoots, leaves C(1,3) and comes back to
    # rest there much later, which is the converged time
    assert long.y[k_in + 5:, 0].min() < 4.0
    assert long.metrics.converged and long.metrics.convergence_time_s > stop + 10.0


def test_false_convergence_example_is_not_converged(tmp_path, capsys):
    """The issue's example (wave, tau = 1 s, SI layout 1): an object still moves at 2.4 m/s
    at 300 s. Formerly "converged in 300.00 s"; now not converged, with the reason."""
    rc = cli(["run", "paper_grid_si", "--controller", "wave", "--seed", "1", "--set",
              "actuators.tau=1.0", "--inprocess", "--out", str(tmp_path)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "not converged within 300 s: at the goal but still moving at the end" in out
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["converged"] is False and s["convergence_time_s"] is None
    assert s["final_max_speed"] == pytest.approx(2.4, abs=0.05)
    assert s["scenario"]["run"]["speed_bound"] == pytest.approx(0.02, rel=1e-12)
    assert s["scenario"]["run"]["hold_time"] == 5.0


class _Samples:
    """What a MemoryRecorder holds after a run: sample times, variable names, values."""

    def __init__(self, t, columns: dict):
        self.time, self.variables = t, list(columns)
        self.values = np.column_stack(list(columns.values()))


def test_cosimulation_and_hil_runs_get_the_same_metrics_from_the_same_samples():
    """One builder (system.measure) for both: the single-cell law's target-point rule applies in
    the loop too. Samples in closed form: x = 1 + 0.5 exp(-t/2) towards the target (1, 1), so the
    object is within the 0.02 m tolerance from t = 2 ln 25 = 6.44 s (first sample 6.5 s) and at
    rest (speed 0.25 exp(-t/2) <= 0.02 m/s) from 2 ln 12.5 = 5.05 s; the reference cell (the
    whole surface) holds it from t = 0, which the old HIL builder reported."""
    sc = load("single_cell")
    t = np.arange(201) * 0.1
    x, vx = 1.0 + 0.5 * np.exp(-t / 2), -0.25 * np.exp(-t / 2)
    obj = {"x": x, "y": np.ones_like(t), "vx": vx, "vy": np.zeros_like(t), "delivered": np.zeros_like(t)}
    flat, travel = np.linspace(0.0, 0.01, t.size), np.linspace(0.0, 3.0, t.size)
    out = {}
    for source, nonplanarity in (("plant", "plant.max_nonplanarity"), ("vision", "actuators.max_nonplanarity")):
        rec = _Samples(t, {**{f"{source}.obj[1].{f}": v for f, v in obj.items()},
                           nonplanarity: flat, "actuators.travel": travel})
        r = system.measure(sc, 0, [0.3], [1.6], rec, source=source, nonplanarity=nonplanarity,
                           decimation={}, z_time=t, z=np.zeros((t.size, 4)), wall=0.0, mode=source,
                           status="completed")
        out[source] = r.metrics.as_dict()
    assert out["plant"] == out["vision"]
    m = out["vision"]
    assert m["converged"] and m["convergence_time_s"] == pytest.approx(6.5, abs=1e-12)
    assert m["rest_time_s"] == pytest.approx(6.5, abs=1e-12)
    assert (m["max_nonplanarity"], m["actuator_travel"]) == (0.01, 3.0)
