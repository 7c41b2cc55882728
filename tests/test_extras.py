"""Optional features and their extras (pyproject.toml): a feature whose extra is not installed
stops with rc 2 and one line naming the feature and the extra, and loses nothing; the features
without an extra import none of the extras' packages. Each case runs the CLI in a child process
in which the extra's modules cannot be imported (``sys.modules[name] = None``: ``import name``
raises ImportError there, as when the package is absent)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: the import names each extra brings (pyproject.toml's [project.optional-dependencies])
EXTRAS = {"cluster": ["dask", "distributed", "bokeh"], "hil": ["cv2", "serial"], "mujoco": ["mujoco"]}


def _cli(args: list[str], hidden: list[str]) -> subprocess.CompletedProcess:
    code = (f"import sys\nfor m in {hidden!r}:\n    sys.modules[m] = None\n"
            "from orchestrator.cli.main import main\n"
            f"sys.exit(main({args!r}))\n")
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                          stdin=subprocess.DEVNULL, timeout=600)


def _line(r: subprocess.CompletedProcess) -> str:
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def _need(feature: str, extra: str, module: str) -> str:
    return (f"{feature} needs the '{extra}' extra (no module '{module}'): "
            f"pip install 'morphsurf[{extra}]'")


@pytest.mark.parametrize("cmd", ["compare", "sweep"])
def test_cluster_without_dask_names_the_extra(tmp_path, cmd):
    out = tmp_path / "o"
    r = _cli([cmd, "single_cell", "--seeds", "1", "--cluster", "--out", str(out)], EXTRAS["cluster"])
    assert r.returncode == 2, r.stderr
    assert _line(r) == "morphsurf: error: " + _need(f"morphsurf {cmd} --cluster", "cluster", "distributed")
    assert not out.exists()  # checked before the output folder or the store is made


@pytest.mark.parametrize("module", EXTRAS["hil"])
def test_hil_without_its_extra_names_it(tmp_path, module):
    out = tmp_path / "o"
    r = _cli(["hil", "prototype_t", "--simulated", "--out", str(out)], [module])
    assert r.returncode == 2, r.stderr
    assert _line(r) == "morphsurf: error: " + _need("morphsurf hil", "hil", module)
    assert not out.exists()


@pytest.mark.parametrize("kind", ["pil", "sil"])
def test_run_board_control_without_pyserial_names_the_extra(tmp_path, kind):
    # the board's law runs over a serial link (pyserial, extra 'hil'), PIL and SIL alike
    out = tmp_path / "o"
    r = _cli(["run", "prototype_t", "--board-control", kind, "--out", str(out)], ["serial"])
    assert r.returncode == 2, r.stderr
    assert _line(r) == "morphsurf: error: " + _need(f"morphsurf run --board-control {kind}", "hil", "serial")
    assert not out.exists()


def test_calibrate_without_opencv_names_the_extra(tmp_path):
    png = tmp_path / "board.png"
    r = _cli(["calibrate", "--print-board", str(png)], ["cv2"])
    assert r.returncode == 2, r.stderr
    assert _line(r) == "morphsurf: error: " + _need("morphsurf calibrate", "hil", "cv2")
    assert not png.exists()


def test_mujoco_plant_without_mujoco_names_the_extra(tmp_path):
    """In-process; through the plant FMU the block's error is the same text (the FMU's own
    log line comes before it), so a foreign host shows it too."""
    args = ["run", "single_cell", "--set", "plant.model='mujoco'", "--set", "run.stop_time=1.0"]
    r = _cli([*args, "--inprocess", "--out", str(tmp_path / "a")], ["mujoco"])
    assert r.returncode == 2, r.stderr
    assert _line(r) == "morphsurf: error: plant: " + _need("plant.model = 'mujoco'", "mujoco", "mujoco")
    r = _cli([*args, "--out", str(tmp_path / "b")], ["mujoco"])
    assert r.returncode == 2, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("morphsurf: error: plant: fmi2ExitInitializationMode returned error: ")
    assert _need("plant.model = 'mujoco'", "mujoco", "mujoco") in last, r.stderr


def test_compare_on_the_process_pool_needs_no_extra(tmp_path):
    """compare (the main job's tables) with every extra's modules unimportable: the table is
    written, one row per law, as with them (the values are test_orchestrator's business)."""
    out = tmp_path / "o"
    r = _cli(["compare", "single_cell", "--seeds", "2", "--laws", "single_cell", "--workers", "2",
              "--set", "run.stop_time=5.0", "--out", str(out)], [m for ms in EXTRAS.values() for m in ms])
    assert r.returncode == 0, r.stderr
    rows = (out / "compare.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[1].startswith("single_cell,"), rows
