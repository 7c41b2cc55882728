"""Our FMUs in PyFMI (Modelon's host on FMI Library): the check docs/hosts.md records.

Not a suite test: no package carries FMI Library or a current PyFMI, so both are built from
their public sources outside the repository (scripts/build_pyfmi.sh DIR), and this script runs
the FMUs of two archives in that PyFMI and compares every position at every tick with our
master reading the same archive (what ``morphsurf run x.ssp`` runs):

- scenario A (paper_grid_si, its wave law, which reads the positions), and
- a hidden-style case: a masked S(4,7) with 9 objects and actuator lag (tau), funnel law.

PyFMI couples nothing itself here: a Jacobi master of ours on ``FMUModelCS2`` (outputs read
after initialization, every input set from the outputs of the previous tick, then every FMU
stepped), with each FMU loaded by ``pyfmi.load_fmu`` from the archive's resources and its
parameters from the archive's parameter set. Target: 1e-9 m. Every case runs or the script
fails; there is no skip.

    python scripts/check_pyfmi.py --pyfmi-python DIR/venv/bin/python [--stop 4]

(PYFMI_PYTHON in the environment instead of --pyfmi-python.) Exits 0 when every case is
within tolerance, 1 when one is not, 2 when PyFMI cannot be found or imported (saying how to
build it).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

TOL = 1e-9  # m
MASK_4x7 = "[[1,1,1,1],[1,1,1,1],[1,1,0,1],[1,1,0,1],[1,1,1,1],[0,1,1,1],[0,1,1,1]]"
CASES = {
    # name: (scenario, seed, --set overrides, objects)
    "scenario_A": ("paper_grid_si", 7803, [], 20),
    "masked_4x7_lag": ("paper_grid_si", 4111, ["surface.cols=4", "surface.rows=7", f"surface.mask={MASK_4x7}",
                                               "controller.reference=[2,1]", "objects.count=9",
                                               "actuators.tau=0.1", "controller.law='funnel'"], 9),
}

#: the PyFMI side, run by the PyFMI venv's python (it imports nothing of ours)
RUNNER = r'''
import json, sys, time
import numpy as np
import pyfmi
from pyfmi import load_fmu

plan = json.load(open(sys.argv[1]))
models = {}
for name, c in plan["components"].items():
    m = load_fmu(c["fmu"], kind="CS", log_level=2, log_file_name=c["log"])
    models[name] = m
vr = {}
for name, m in models.items():
    vr[name] = {}
t0, h, n = plan["start"], plan["step"], plan["n"]
for name, m in models.items():
    m.setup_experiment(tolerance_defined=False, start_time=t0, stop_time_defined=True,
                       stop_time=t0 + n * h)
    m.enter_initialization_mode()
    for k, v in plan["components"][name]["parameters"].items():
        m.set(k, v)
    m.exit_initialization_mode()
conns = [(s.split(".", 1), d.split(".", 1)) for s, d in plan["connections"]]
src_vr = [models[sc].get_variable_valueref(sv) for (sc, sv), _ in conns]
dst_vr = [models[dc].get_variable_valueref(dv) for _, (dc, dv) in conns]
rec = [(models[c].get_variable_valueref(v), c) for c, v in (q.split(".", 1) for q in plan["record"])]

def read():
    return [float(models[c].get_real([r])[0]) for r, c in rec]

rows = [read()]
wall = time.perf_counter()
for k in range(n):
    t = t0 + k * h
    vals = [float(models[sc].get_real([r])[0]) for ((sc, _), _), r in zip(conns, src_vr)]
    for ((_, _), (dc, _)), r, v in zip(conns, dst_vr, vals):
        models[dc].set_real([r], [v])
    for name, m in models.items():
        status = m.do_step(t, h, True)
        if status != 0:
            raise SystemExit(f"{name}: do_step at t = {t} returned {status}")
    rows.append(read())
wall = time.perf_counter() - wall
for m in models.values():
    m.terminate()
np.save(sys.argv[2], np.array(rows))
print(json.dumps({"pyfmi": pyfmi.__version__, "python": sys.version.split()[0], "wall_s": wall,
                  "needsExecutionTool": {k: bool(m.get_capability_flags().get("needsExecutionTool"))
                                         for k, m in models.items()}}))
'''

BUILD_HINT = ("build FMI Library and PyFMI from their public sources outside the repository with "
              "`bash scripts/build_pyfmi.sh DIR` (docs/hosts.md, PyFMI), then pass "
              "--pyfmi-python DIR/venv/bin/python")


def _fail(msg: str, rc: int) -> None:
    print(f"check_pyfmi: {msg}", file=sys.stderr)
    sys.exit(rc)


def _pyfmi(python: str | None) -> tuple[str, str]:
    if not python:
        _fail(f"no PyFMI given (--pyfmi-python or PYFMI_PYTHON): {BUILD_HINT}", 2)
    if not os.access(python, os.X_OK):
        _fail(f"--pyfmi-python {python} is not an executable: {BUILD_HINT}", 2)
    r = subprocess.run([python, "-c", "import pyfmi; print(pyfmi.__version__)"], capture_output=True,
                       text=True, stdin=subprocess.DEVNULL)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["?"])[-1]
        _fail(f"PyFMI does not import in {python} ({last}): {BUILD_HINT}", 2)
    return python, r.stdout.strip()


def _case(name: str, stop: float, py: str, work: Path) -> dict:
    from orchestrator.cli.main import main as cli
    from orchestrator.ssp.hosts import run_host
    from orchestrator.ssp.run import open_ssp

    scenario, seed, over, K = CASES[name]
    archive = work / f"{name}.ssp"
    sets = sum((["--set", o] for o in over + [f"run.stop_time={stop}"]), [])
    cmd = ["ssp", scenario, "--seed", str(seed), *sets, "--out", str(archive)]
    if cli(cmd) != 0:
        _fail(f"{name}: morphsurf {' '.join(cmd)} failed", 1)
    names = [f"plant.obj[{k}].{f}" for f in "xy" for k in range(1, K + 1)]
    ours = run_host("morphsurf", archive, names).values
    with open_ssp(archive) as s:
        dec = s.decimation()
        if any(d != 1 for d in dec.values()):
            _fail(f"{name}: the archive is multi-rate ({dec}); this master steps every FMU at one step", 1)
        base = s.base_step or min(s.step_size.values())
        n = round((s.stop_time - s.start_time) / base)
        comps = {}
        for c, p in s.fmus.items():
            fmu = work / f"{name}_{c}.fmu"
            fmu.write_bytes(Path(p).read_bytes())
            comps[c] = {"fmu": str(fmu), "log": str(work / f"{name}_{c}.log"),
                        "parameters": {k: (int(v) if isinstance(v, (bool, int, np.integer)) else float(v))
                                       for k, v in s.parameters.get(c, {}).items()}}
        plan = {"components": comps, "connections": [[cn.src, cn.dst] for cn in s.connections],
                "start": s.start_time, "step": base, "n": n, "record": names, "method": s.method}
    (work / f"{name}.json").write_text(json.dumps(plan))
    (work / "runner.py").write_text(RUNNER)
    out = work / f"{name}.npy"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "LD_PRELOAD",
                                                             "MORPHSURF_FMU_PYTHON")}
    t0 = time.perf_counter()
    r = subprocess.run([py, str(work / "runner.py"), str(work / f"{name}.json"), str(out)], capture_output=True,
                       text=True, env=env, cwd=work, stdin=subprocess.DEVNULL, timeout=3600)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        logs = "".join(Path(c["log"]).read_text()[-1500:] for c in comps.values() if Path(c["log"]).exists())
        _fail(f"{name}: PyFMI failed (rc {r.returncode}): {(r.stderr or r.stdout).strip()[-3000:]}\n{logs}", 1)
    info = json.loads(r.stdout.strip().splitlines()[-1])
    got = np.load(out)
    if got.shape != ours.shape:
        _fail(f"{name}: PyFMI gave {got.shape} values, our master {ours.shape}", 1)
    d = np.abs(got - ours)
    moved = float(np.max(np.abs(ours[-1] - ours[0])))
    return dict(case=name, scenario=scenario, seed=seed, overrides=over, objects=K, coupling=plan["method"],
                step=base, steps=n, max_diff_m=float(d.max()), nan=int(np.isnan(got).sum()),
                moved_m=moved, pyfmi_step_wall_s=info["wall_s"], process_wall_s=wall,
                needsExecutionTool=info["needsExecutionTool"], pyfmi=info["pyfmi"], python=info["python"])


def _refusal(py: str, fmu: Path) -> str:
    """What PyFMI says of ``fmu`` with needsExecutionTool edited back to "true"."""
    import zipfile

    dst = fmu.with_name("needs_tool_" + fmu.name)
    with zipfile.ZipFile(fmu) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = data.replace(b'needsExecutionTool="false"', b'needsExecutionTool="true"')
            zout.writestr(item, data)
    r = subprocess.run([py, "-c", "import sys; from pyfmi import load_fmu; load_fmu(sys.argv[1], kind='CS')",
                        str(dst)], capture_output=True, text=True, cwd=fmu.parent, stdin=subprocess.DEVNULL)
    last = (r.stderr.strip().splitlines() or ["(nothing on stderr)"])[-1]
    return f"rc {r.returncode}: {last}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pyfmi-python", default=os.environ.get("PYFMI_PYTHON"),
                    help="the python of a venv with PyFMI built by scripts/build_pyfmi.sh")
    ap.add_argument("--stop", type=float, default=4.0, help="stop time of each case, s (default 4)")
    a = ap.parse_args(argv)
    if not (np.isfinite(a.stop) and a.stop > 0):
        _fail(f"--stop must be finite and > 0, got {a.stop}", 2)
    py, version = _pyfmi(a.pyfmi_python)
    print(f"check_pyfmi: {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.platform()}, "
          f"load {open('/proc/loadavg').read().split()[:3]}")
    print(f"check_pyfmi: PyFMI {version} at {py}; reference: our master on the same archive; "
          f"tolerance {TOL:g} m")
    ok = True
    with tempfile.TemporaryDirectory(prefix="check_pyfmi_") as d:
        for name in CASES:
            res = _case(name, a.stop, py, Path(d))
            good = res["max_diff_m"] <= TOL and res["nan"] == 0 and res["moved_m"] > 0.01
            ok &= good
            print(f"{'PASS' if good else 'FAIL'} {name}: {res['scenario']} seed {res['seed']} "
                  f"{' '.join(res['overrides']) or '(defaults)'}; {res['objects']} objects, "
                  f"{res['coupling']} at h = {res['step']:.6g} s x {res['steps']} steps; "
                  f"max |PyFMI - ours| = {res['max_diff_m']:.3g} m over every position and tick "
                  f"(objects moved up to {res['moved_m']:.3g} m); PyFMI stepping {res['pyfmi_step_wall_s']:.2f} s "
                  f"wall, whole PyFMI process {res['process_wall_s']:.2f} s; needsExecutionTool as PyFMI "
                  f"read it: {res['needsExecutionTool']}")
        print("check_pyfmi: scenario A's plant FMU with needsExecutionTool edited to \"true\", loaded in PyFMI: "
              f"{_refusal(py, Path(d) / 'scenario_A_plant.fmu')}")
    print(f"check_pyfmi: load {open('/proc/loadavg').read().split()[:3]}; {'all within' if ok else 'NOT within'} "
          f"{TOL:g} m")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
