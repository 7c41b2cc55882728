"""Co-simulate morphsurf's three FMUs in FMPy itself, with no morphsurf installed: a short
fixed-step master on ``fmpy.fmi2.FMU2Slave`` (docs/import/fmpy.md).

    python fmpy_cosim.py OUT/fmus                 # the FMUs of `morphsurf run` (Gauss-Seidel)
    python fmpy_cosim.py a.ssp --out a.csv        # the FMUs of `morphsurf ssp` (Jacobi, its SSD)

No parameter is set: the FMUs' start values are the experiment (docs/fmi.md, "Start values").
What the master adds is what no FMU can hold: the coupling. Outputs feed the inputs of the same
name (``controller.z_cmd[i,j] -> actuators.z_cmd[i,j]``, ``actuators.z -> plant.z``,
``plant.obj[k].x -> controller.obj[k].x``, ...); every FMU steps at its DefaultExperiment step,
on the grid of the smallest; the outputs after initialisation reach the inputs before the
first step (FMPy's ``simulate_ssp`` feeds 0.0 there instead). Gauss-Seidel steps controller,
actuators, plant in turn, each reading what the others hold now; Jacobi reads every output
first. Writes ``time`` and every plant output per step, as ``repr`` (full precision).
"""
import argparse
import csv
import shutil
import sys
import tempfile
import zipfile
from pathlib import Path

from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

ORDER = ("MorphsurfController", "MorphsurfActuators", "MorphsurfPlant")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("fmus", help="a folder with the three .fmu files, or an .ssp archive")
    ap.add_argument("--method", choices=("gauss-seidel", "jacobi"),
                    help="coupling (default: jacobi for an .ssp, as its SSD says; else gauss-seidel, morphsurf run's)")
    ap.add_argument("--stop", type=float, help="stop time, s (default: the FMUs' DefaultExperiment stopTime)")
    ap.add_argument("--out", default="fmpy_results.csv", help="CSV to write (default fmpy_results.csv)")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="fmpy_cosim_"))
    try:
        folder = Path(a.fmus)
        if folder.suffix == ".ssp":  # the archive's FMUs; the connections are the by-name ones
            zipfile.ZipFile(folder).extractall(tmp / "ssp")
            folder = tmp / "ssp" / "resources"
        method = a.method or ("jacobi" if Path(a.fmus).suffix == ".ssp" else "gauss-seidel")
        run(sorted(folder.glob("*.fmu")), method, Path(a.out), tmp, a.stop)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def fail(message):
    print(f"fmpy_cosim.py: {message}", file=sys.stderr)
    sys.exit(2)


def run(paths, method, out, tmp, stop=None):
    if "MorphsurfPlant" not in {p.stem for p in paths}:
        fail(f"no MorphsurfPlant.fmu among {[p.name for p in paths] or 'no .fmu files'}")
    comps = {}
    for p in paths:
        md = read_model_description(p)
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(p, tmp / p.stem),
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=md.modelName)
        var = {v.name: v for v in md.modelVariables}
        comps[md.modelName] = {"fmu": fmu, "md": md, "var": var, "step": float(md.defaultExperiment.stepSize),
                               "outputs": [n for n, v in var.items() if v.causality == "output"]}
    comps = {n: comps[n] for n in ORDER if n in comps}
    base = min(c["step"] for c in comps.values())
    if stop is None:
        stops = [c["md"].defaultExperiment.stopTime for c in comps.values()]
        if None in stops:  # FMUs of `morphsurf build --cols ...` have none
            fail("the FMUs give no stop time: give --stop")
        stop = min(float(t) for t in stops)
    ticks = round(stop / base)
    # each input from the output of the same name: source -> (its value references, ours)
    for name, c in comps.items():
        c["dec"] = round(c["step"] / base)
        c["links"] = {}
        for n, v in c["var"].items():
            for src, s in comps.items():
                if v.causality == "input" and src != name and n in s["outputs"]:
                    pair = c["links"].setdefault(src, ([], []))
                    pair[0].append(s["var"][n].valueReference)
                    pair[1].append(v.valueReference)
    for c in comps.values():  # no parameter is set: the start values are the experiment
        c["fmu"].instantiate()
        c["fmu"].setupExperiment(startTime=0.0)
        c["fmu"].enterInitializationMode()
        c["fmu"].exitInitializationMode()
    plant = comps["MorphsurfPlant"]
    vrs = [plant["var"][n].valueReference for n in plant["outputs"]]
    rows = [[0.0, *plant["fmu"].getReal(vrs)]]
    for k in range(ticks):
        t = k * base
        due = [c for c in comps.values() if k % c["dec"] == 0 and k + c["dec"] <= ticks]
        if method == "jacobi":  # every input from the outputs as of the start of the step
            held = [{s: comps[s]["fmu"].getReal(src) for s, (src, _) in c["links"].items()} for c in due]
        for i, c in enumerate(due):
            for s, (src, dst) in c["links"].items():
                c["fmu"].setReal(dst, held[i][s] if method == "jacobi" else comps[s]["fmu"].getReal(src))
            c["fmu"].doStep(currentCommunicationPoint=t, communicationStepSize=c["dec"] * base)
        rows.append([(k + 1) * base, *plant["fmu"].getReal(vrs)])
    for c in comps.values():
        c["fmu"].terminate()
        c["fmu"].freeInstance()
    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", *(f"plant.{n}" for n in plant["outputs"])])
        w.writerows([[repr(v) for v in r] for r in rows])
    print(f"{method}, {ticks} steps of {base!r} s: wrote {out}")


if __name__ == "__main__":
    main()
