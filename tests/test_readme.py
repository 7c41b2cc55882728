"""The README's commands run as written: each `morphsurf` line parses with the real parser
and its scenario and --set fields load (running them all would take minutes; the commands'
behaviour is tested elsewhere)."""
from __future__ import annotations

import shlex
from pathlib import Path

import pytest

from orchestrator.cli.main import build_parser
from orchestrator.cli.support import flat_sets
from orchestrator.scenarios.schema import load

README = Path(__file__).resolve().parent.parent / "README.md"


def _commands():
    out = []
    for line in README.read_text().splitlines():
        s = line.strip()
        if s.startswith(".venv/bin/morphsurf "):
            out.append(shlex.split(s.split("  #")[0], comments=True)[1:])
    return out


def test_readme_has_commands():
    assert len(_commands()) >= 10


@pytest.mark.parametrize("args", _commands(), ids=lambda a: " ".join(a)[:60])
def test_readme_command_parses_and_its_scenario_loads(args):
    a = build_parser().parse_args(args)   # SystemExit (a usage error) fails the test
    scen = getattr(a, "scenario", None)
    if scen and not scen.endswith(".ssp") and a.cmd != "report":
        sc = load(scen)
        over = flat_sets(getattr(a, "set", None))
        if getattr(a, "controller", None):
            over.append(f"controller.law='{a.controller}'")
        sc.with_overrides(over)


def test_readme_scripts_exist():
    text = README.read_text()
    for script in ("./scripts/main.sh", "./scripts/test.sh"):
        assert script in text and (README.parent / script).is_file()


def test_readme_and_help_state_the_measured_times():
    """The main job's time, its stop-time margins and the big compare's duration: README,
    `morphsurf --help` and `main --help` all state the figures measured (orchestrator/cli/mainjob.py,
    where each is recorded with the load it was measured at)."""
    import contextlib
    import io

    from orchestrator.cli import mainjob
    from orchestrator.cli.main import main

    text = " ".join(README.read_text().split())
    assert mainjob.measured() in text
    for name, units in (("paper_grid", "paper units"), ("paper_grid_si", "SI")):
        margin = mainjob.TABLE_STOP[name] - mainjob.SLOWEST_S[name]
        assert f"{margin:.1f} s" in text and f"{mainjob.SLOWEST_S[name]} s" in text, (name, margin)
    for argv in (["--help"], ["main", "--help"]):
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            assert main(argv) == 0
        assert mainjob.measured() in " ".join(buf.getvalue().split()), argv
    assert "about a minute" not in text and "about two minutes" not in text
    # the big compare's figures, pool and LocalCluster, from their one record (experiments.py
    # MEASURED_RUNS, measured by benchmarks/bench_estimates.py --record)
    from orchestrator.sweeps.experiments import measured_runs
    for phrase in measured_runs():
        assert phrase in text, phrase
    assert "47 s" not in text and "~36 min" not in text  # the figures before the record


def test_the_calibration_the_hil_examples_read_is_the_one_calibrate_writes():
    # the README's and docs/hil.md's `hil --calibration FILE` read what their `calibrate --out
    # FILE` writes (reference: the same file name; cam.yml against cam.yaml was issue 30's drift)
    import re

    for page in (README, README.parent / "docs" / "hil.md"):
        text = page.read_text()
        written = set(re.findall(r"calibrate [^`]*?--out (\S+?)`?\s", text))
        read = set(re.findall(r"--calibration (\S+?)\]?\s", text))
        assert written and read and read <= written, (page.name, read, written)


def test_the_main_jobs_margin_line_adds_up_to_the_stop_time():
    # by hand: 330 - 214.5 = 115.5 and 160 - 121.5 = 38.5; a slowest time of 214.54 s prints as
    # 214.5 s and its margin from that printed time (it printed "115 s" against the README's
    # "116 s" before: issue 30's drift)
    from orchestrator.cli.mainjob import slowest_line

    assert slowest_line("paper_grid", 214.54, "funnel") == \
        "slowest settled layout: funnel at 214.5 s, 115.5 s before the stop time"
    assert slowest_line("paper_grid_si", 121.4545, "wave") == \
        "slowest settled layout: wave at 121.5 s, 38.5 s before the stop time"
