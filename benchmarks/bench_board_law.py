"""The control law on the board: timing, RAM, flash and link figures on the target (issue 20).

    .venv/bin/python benchmarks/bench_board_law.py [--ticks 300] [--b2b] [--layouts 3]

For each structure (prototype T on the Uno, scenario A's S(5,6) with 20 objects on the Mega
2560, since it does not fit the Uno) and each law the board runs (funnel, distributed, wave,
track), in two configurations (the scenario's own, and under the slew limit: the controller's
lag model tau = 0.2 s with the actuators' slew and command shaping, the look-ahead 0.5 s for the
occupancy laws, as ``morphsurf sweep --slew`` sets them), the firmware in simavr runs:

- a whole recorded run of the scenario (the model law driving the plant in-process, its
  controller's inputs replayed through the serial bytes), and
- ``--ticks`` ticks of random states over the whole grid (every object active, most moving,
  outside the target box: the law's longest paths),

and the harness times every evaluation on the marker pin (CPU cycles at 16 MHz, interrupts
included) against the 11 Hz budget of 1 454 545 cycles. RAM high water is the firmware's stack
painting read back in STATUS; flash and static RAM come from avr-size (for scenario A on the
Uno, from the address the linker refuses). Serial bytes per period: one POSITIONS set and its
acknowledgements at 7 Hz against the link at its baud rate. ``--b2b`` adds the back-to-back
record (model vs SIL vs PIL) of ``--layouts`` layouts per law and structure.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hardware.boardlaw import PilLaw, SilLaw, cycles_budget, link_budget  # noqa: E402
from hardware.build import MCUS, DoesNotFit, avr_size, build  # noqa: E402
from hardware.protocol import SPEC  # noqa: E402
from orchestrator.hil.backtoback import compare, random_inputs, record, replay  # noqa: E402

LAWS = ("funnel", "distributed", "wave", "track")
#: AVRs by SRAM (the smallest that holds a high water at <= 75 %)
AVR_SRAM = {"ATmega328P (Uno)": 2048, "ATmega644P": 4096, "ATmega2560 (Mega)": 8192, "ATmega1284P": 16384}
#: structure -> scenario, its overrides under the slew limit, the board
STRUCTURES = {
    "T": ("prototype_t", ["controller.shape=1"], "atmega328p"),
    "A": ("paper_grid_si", ["actuators.tau=0.2", "actuators.v_max=0.23", "controller.shape=1"], "atmega2560"),
}
T_STARTS = {"west": (60.0, 440.0), "east": (690.0, 440.0), "centre": (375.0, 375.0)}


def load() -> str:
    return "%.2f %.2f %.2f" % os.getloadavg()


def recording(struct: str, law: str, variant: str, k: int):
    name, slew, _ = STRUCTURES[struct]
    sets = list(slew) if variant == "slew" else []
    if variant == "slew" and law in ("wave", "distributed"):
        sets.append("controller.predict=0.5")
    if struct == "T":
        x0, y0 = list(T_STARTS.values())[k]
        sets += [f"objects.x0=[{x0}]", f"objects.y0=[{y0}]"]
        return record(name, law, 0, stop_time=8.0, overrides=sets).whole()
    return record(name, law, k, stop_time=150.0, overrides=sets).whole()


def random_ticks(cfg, ticks: int, seed: int):
    return list(random_inputs(cfg, np.random.default_rng(seed), ticks))


def time_config(rec, ticks: int, mcu: str):
    """Cycles of every evaluation on the recorded run and on random states; RAM high water."""
    cfg = rec.config
    with PilLaw(cfg, mcu=mcu) as pil:
        replay(pil, rec, start=False)
        run_max = pil.board.law_timing().max
        pil.board.law_timing_reset()
        pil.start(0.0)
        for inp in random_ticks(cfg, ticks, 1):
            pil.step(*inp)
        block = pil.board_block()
        rand_max = pil.board.law_timing().max
    return run_max, rand_max, block


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=300, help="random-state ticks per law and configuration")
    ap.add_argument("--b2b", action="store_true", help="also the back-to-back record of whole runs")
    ap.add_argument("--layouts", type=int, default=3, help="layouts per law and structure for --b2b")
    ap.add_argument("--only", choices=sorted(STRUCTURES), help="one structure")
    args = ap.parse_args()
    print(f"load average before: {load()}")
    t_start = time.perf_counter()
    structs = [args.only] if args.only else list(STRUCTURES)
    rows, worst = [], {}
    for struct in structs:
        mcu = STRUCTURES[struct][2]
        for law in LAWS:
            for variant in ("scenario", "slew"):
                rec = recording(struct, law, variant, 0)
                run_max, rand_max, block = time_config(rec, args.ticks, mcu)
                budget = cycles_budget(rec.config.params["period"])
                worst_c = max(run_max, rand_max)
                rows.append((struct, law, variant, len(rec), run_max, rand_max, worst_c / budget,
                             block["ram_high_water_bytes"], block["sram_bytes"]))
                w = worst.setdefault(struct, {"cycles": 0, "ram": 0, "block": block, "rec": rec})
                w["cycles"] = max(w["cycles"], worst_c)
                w["ram"] = max(w["ram"], block["ram_high_water_bytes"])
                print(f"  {struct} {law:11s} {variant:8s} done ({time.perf_counter() - t_start:.0f} s, load {load()})",
                      file=sys.stderr)
    print("\n| structure | law | configuration | run ticks | max cycles (run) | max cycles (random) | "
          "worst / budget | RAM high water |")
    print("|---|---|---|---|---|---|---|---|")
    for s, law, var, n, rm, xm, share, ram, sram in rows:
        print(f"| {s} | {law} | {var} | {n} | {rm:,} | {xm:,} | {100 * share:.1f} % | {ram} B ({100 * ram / sram:.1f} %) |")
    print(f"\nbudget: {cycles_budget(1 / 11):,} cycles per 1/11 s at 16 MHz")
    print("\n| structure | board | flash | static RAM | RAM high water (worst) | fits at <= 75 % |")
    print("|---|---|---|---|---|---|")
    for struct in structs:
        w = worst[struct]
        cfg = w["rec"].config
        size = avr_size(build(law=cfg, mcu=STRUCTURES[struct][2]))
        mcu = STRUCTURES[struct][2]
        fits = [n for n, b in sorted(AVR_SRAM.items(), key=lambda kv: kv[1]) if w["ram"] <= 0.75 * b]
        print(f"| {struct} | {MCUS[mcu]['name']} | {size['flash']:,} B ({100 * size['flash'] / size['flash_size']:.1f} %) | "
              f"{size['static_ram']:,} B | {w['ram']:,} B ({100 * w['ram'] / size['sram']:.1f} %) | "
              f"smallest: {fits[0] if fits else 'none listed'} |")
        if mcu != "atmega328p":
            try:
                build(law=cfg, mcu="atmega328p")
            except DoesNotFit as e:
                print(f"| {struct} | Arduino Uno | — | {e.static_ram:,} B: the linker refuses it (2,048 B of SRAM) | — | no |")
    print("\n| structure | objects | POSITIONS frames per set | bytes PC -> board | bytes board -> PC | "
          f"share of the line at 7 Hz ({SPEC['protocol']['baudrate']} baud) |")
    print("|---|---|---|---|---|---|")
    for struct in structs:
        lay = worst[struct]["rec"].config.layout
        b = link_budget(lay, 7.0)
        print(f"| {struct} | {lay.objects} | {b['blocks']} | {b['to_board_bytes']} | {b['to_host_bytes']} | "
              f"{100 * b['to_board_share']:.1f} % / {100 * b['to_host_share']:.1f} % "
              f"(of {b['period_capacity_bytes']:.0f} B per period each way) |")
    if args.b2b:
        print("\n| structure | law | layout | ticks | SIL double vs model (mm) | SIL float: max command diff (mm) | "
              "PIL: max command diff (mm) | PIL == SIL float |")
        print("|---|---|---|---|---|---|---|---|")
        for struct in structs:
            for law in LAWS:
                for k in range(args.layouts):
                    rec = recording(struct, law, "scenario", k)
                    mpu = rec.config.layout.mm_per_unit
                    z64 = replay(SilLaw(rec.config, "double"), rec)
                    z32 = replay(SilLaw(rec.config, "float"), rec)
                    with PilLaw(rec.config, mcu=STRUCTURES[struct][2]) as pil:
                        zp = replay(pil, rec, start=False)
                    c32, cp = compare(rec, z32), compare(rec, zp)
                    print(f"| {struct} | {law} | {k} | {len(rec)} | {np.max(np.abs(z64 - rec.z)) * mpu:.1e} | "
                          f"{c32.max_command_diff_mm:.3f} ({len(c32.over_step)} over 0.1) | "
                          f"{cp.max_command_diff_mm:.3f} ({len(cp.over_step)} over 0.1) | {np.array_equal(zp, z32)} |")
                    print(f"  b2b {struct} {law} {k} ({time.perf_counter() - t_start:.0f} s, load {load()})",
                          file=sys.stderr)
    print(f"\nwall {time.perf_counter() - t_start:.0f} s; load average after: {load()}")


if __name__ == "__main__":
    main()
