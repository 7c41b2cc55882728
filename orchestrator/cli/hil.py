"""``morphsurf hil``: a scenario in the loop with the prototype, real (``--port``, ``--camera``)
or simulated (``--simulated [--realtime]``). Writes what ``run`` writes (results.csv,
summary.json, plots) plus camera.avi and hil_events.json."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from orchestrator.cli.support import command_line, fmus_summary
from orchestrator.cosim.errors import ConfigError, MorphsurfError, require

if TYPE_CHECKING:  # imported by _live on first use (it imports numpy); named here for readers and tools
    from orchestrator.cosim.observers import Observer

__all__ = ["add_parser", "cmd_hil"]


DESCRIPTION = """\
Run a scenario in the loop with the prototype: the controller (its FMU, or --inprocess) drives
the actuators over the serial link and sees the objects through a camera and a tracker.

Real prototype: --port DEVICE --camera INDEX|PATH --calibration FILE (morphsurf calibrate).
Simulated rig: --simulated (the firmware in simavr, the plant core, a rendered camera), stepped
in simulated time, or paced to the wall clock with --realtime.

The run ends when every object is delivered or at rest on a still surface for run.hold_time
(--full-time: run to run.stop_time). Any end, error or Ctrl-C levels the surface and stops it.
Writes what 'run' writes (results.csv, summary.json, plots) plus camera.avi and hil_events.json
(docs/hil.md).
"""


def add_parser(sub) -> None:
    """Register the ``hil`` sub-command on an argparse sub-parsers object."""
    import argparse

    from orchestrator.cli.support import OUT_HELP, run_options
    from orchestrator.scenarios import SCENARIO_DIR

    names = ", ".join(sorted(q.stem for q in SCENARIO_DIR.glob("*.toml")))
    q = sub.add_parser("hil", help="run a scenario in the loop with the prototype (real or simulated)",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    q.add_argument("scenario", metavar="SCENARIO",
                   help=f"a scenario name ({names}) or a .toml file whose surface is the "
                        "prototype's (prototype_t)")
    q.add_argument("--simulated", action="store_true",
                   help="the simulated rig: firmware in simavr, plant core, rendered camera")
    q.add_argument("--realtime", action="store_true",
                   help="with --simulated: pace to the wall clock (default: stepped simulated time)")
    q.add_argument("--port", help="serial port of a real prototype (e.g. /dev/ttyACM0)")
    q.add_argument("--camera", help="capture device of a real prototype (index or path)")
    q.add_argument("--calibration", help="camera calibration file (from morphsurf calibrate)")
    run_options(q)
    q.add_argument("--inprocess", action="store_true", help="controller without its FMU")
    q.add_argument("--board-control", action="store_true",
                   help="the paper's architecture: the board runs the scenario's law (START_LAW), the PC "
                        "tracks and sends the objects' states (POSITIONS at every camera frame); the "
                        "board holds and levels the surface on stale positions itself (docs/hil.md)")
    q.add_argument("--no-video", action="store_true", help="do not write camera.avi")
    q.add_argument("--full-time", action="store_true",
                   help="run to run.stop_time even when every object is delivered or at rest")
    q.add_argument("--out", required=True, help=OUT_HELP)


def _live(K: int) -> Observer:
    """The live progress observer of a HIL run (its class made on first use: its base imports numpy)."""
    from orchestrator.cosim.observers import Observer
    from orchestrator.cosim.progress import Progress

    class _Live(Observer):
        """One progress line a second on stderr (a cosim.progress.Progress written as lines): time,
        tracked objects, surface mode, overruns."""

        def __init__(self, K: int, stream=None, interval: float = 1.0):
            self.K, self.stream, self.interval = K, stream, interval

        def on_start(self, cosim) -> None:
            self.cosim = cosim
            names = [f"vision.obj[{k}].{f}" for k in range(1, self.K + 1) for f in ("x", "y", "delivered")]
            self.read = cosim.reader(names + [f"vision.lost[{k}]" for k in range(1, self.K + 1)] +
                                     ["actuators.mode"])
            self.t = cosim.time
            self.line = Progress(self._text, None, self.stream, in_place=False, every=self.interval)

        def on_tick(self, k, t) -> None:
            self.t = t
            self.line.update()

        def _text(self, _) -> str:
            v = self.read()
            objs = []
            for i in range(self.K):
                x, y, d = v[3 * i:3 * i + 3]
                lost = v[3 * self.K + i]
                objs.append(f"#{i + 1} " + ("delivered" if d > 0.5 else f"({x:.0f},{y:.0f})" + (" lost" if lost else "")))
            mode = ("control", "hold", "level", "stopped")[int(v[-1])]
            p = self.cosim.pacer
            late = f"  overruns {p.report.overruns}/{p.report.ticks}" if p is not None else ""
            return f"t = {self.t:6.2f} s  {'  '.join(objs)}  surface {mode}{late}"

    return _Live(K)


#: files of a HIL run, registered in the output folder's manifest before they are written
_FILES = ("results.csv", "summary.json", "hil_events.json", "camera.avi", "positions.png",
          "velocities.png", "surface.png")


def cmd_hil(a) -> int:
    require("hil", "morphsurf hil", "cv2", "serial")  # before the HIL modules, which import both
    from orchestrator.cli.support import flat_sets
    from orchestrator.hil.system import HilOptions, run_hil
    from orchestrator.scenarios import system
    from orchestrator.scenarios.outputs import OutputDir
    from orchestrator.scenarios.plots import plot_run
    from orchestrator.scenarios.schema import load

    if a.simulated and (a.port or a.camera):
        raise ConfigError("--simulated takes no --port or --camera (the rig provides both)")
    if not a.simulated and not (a.port and a.camera):
        raise ConfigError("give --simulated, or both --port and --camera for a real prototype")
    if a.realtime and not a.simulated:
        raise ConfigError("--realtime is for --simulated (a real prototype always runs in real time)")
    if a.calibration and not Path(a.calibration).is_file():
        raise ConfigError(f"--calibration {a.calibration}: no such file")
    sc = load(a.scenario)
    over = flat_sets(a.set)
    if a.controller:
        over.append(f"controller.law='{a.controller}'")
    if over:
        sc = sc.with_overrides(over)
    rs = system.resolve(sc, a.seed)  # once: every part of the run reads this value
    if a.board_control:  # before anything is written: a law the board runs, and the tools
        if a.inprocess:
            raise ConfigError("--board-control runs no controller on the PC: --inprocess does not apply")
        from orchestrator.hil.backtoback import board_law_config, check_board_control
        if a.simulated:   # the firmware in simavr, and an AVR it fits
            check_board_control(rs, "pil")
        else:             # the board's own firmware: the law and its layout (checked at the handshake)
            board_law_config(rs)
    with OutputDir(a.out) as od:
        out = od.path
        for f in _FILES:
            od.file(f)
        paths = None
        seed = rs.seed
        if not a.inprocess and not a.board_control:
            od.file("fmus")
            paths = system.build_fmus(
                rs, out / "fmus", command=command_line(a, seed, "run"),
                runs=("In this command only `MorphsurfController.fmu` ran, against the rig through its camera "
                      "(vision); the plant and actuator FMUs are the co-simulated counterpart of that rig, "
                      "with the same start values (`morphsurf run` with the same arguments runs them)."))
        opts = HilOptions(simulated=a.simulated, realtime=a.realtime, port=a.port,
                          camera=int(a.camera) if a.camera and a.camera.isdigit() else a.camera,
                          calibration=a.calibration, controller="inprocess" if a.inprocess else "fmu",
                          fmu_paths=paths, video=not a.no_video, progress=False,
                          stop_when_done=not a.full_time, board_control=a.board_control)
        opts.observers = [_live(sc["objects.count"])]
        # Ctrl-C and SIGTERM stop the run between ticks; the surface is levelled and stopped,
        # and the files written so far are kept (run_command prints the one line)
        r = run_hil(rs, opts, out_dir=out)
        summary = r.summary()
        if paths is not None:
            summary["fmus"] = fmus_summary(sc, seed)
        od.write_json("summary.json", summary)
        figs = plot_run(r, sc.grid(), sc["controller.reference"], out, sc["run.snapshots"],
                        sc["length_unit"])
    ct = r.metrics.convergence_time_s
    where = "simulated rig" + (" (real time)" if a.realtime else " (stepped)") if a.simulated else a.port
    print(f"{sc.name} on the {where}: law={sc['controller.law']}: "
          + (f"converged in {ct:.2f} s" if ct is not None else "did not converge")
          + f"; {r.metrics.delivered} delivered; status {r.status}"
          + (f"; {r.extra['ended']}" if r.extra.get("ended") else "") + f"; wall {r.wall_time:.1f} s"
          + ("; the law on the board" if a.board_control else ""))
    b = r.extra.get("board")
    if b:
        print(f"board law {b['law']}: {b['ticks_compared']} evaluations compared with the model, commands within "
              f"{b['max_command_diff_mm']:.3f} mm ({b['ticks_over_one_step']} over one {b['resolution_mm']:g} mm step)"
              + (f", then not: {b['stopped_comparing']}" if b["stopped_comparing"] else "")
              + f"; worst {b['max_cycles_per_tick']} cycles a tick ({100 * b['max_share_of_budget']:.1f} % of "
              f"{b['cycles_budget']}), RAM high water {b['ram_high_water_bytes']} of {b['sram_bytes']} B")
    pacing = r.extra.get("pacing")
    if pacing:
        print(f"real time: {pacing['overruns']} overruns in {pacing['ticks']} ticks "
              f"({100 * pacing['overrun_share']:.2f} %), {pacing['skips']} skips; lateness histogram "
              f"(periods of {1e3 * pacing['period_s']:.1f} ms): {pacing['lateness_histogram_periods']}")
    files = [out / "results.csv", out / "summary.json", out / "hil_events.json", *figs]
    if r.extra.get("video"):
        files.append(Path(r.extra["video"]))
    print("wrote " + ", ".join(str(f) for f in files if Path(f).exists()))
    if r.status == "error":  # the board or the link failed: the surface was levelled and stopped
        raise HilRunError(f"{r.extra['error']} (surface levelled and stopped; the events are in "
                          f"{out / 'hil_events.json'})")
    return 0


class HilRunError(MorphsurfError, RuntimeError):
    """A HIL run that ended with an error of the board or the link (rc 2, one line)."""
