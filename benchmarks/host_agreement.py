"""The largest difference between every two hosts on the cases of tests/test_host_matrix.py, in
metres: the figures of docs/hosts.md ("The host matrix").

    python benchmarks/host_agreement.py

Hosts: our master on the SSD, FMPy's simulate_ssp, the FMPy master of docs/examples/fmpy_cosim.py,
ecospy, libcosimpy and the Ecos CLI; each case exported as the test exports it. Prints, per case,
the worst pair and every pair over 1e-12 m (with the bound the test allows), and the load average
before and after.
"""
from __future__ import annotations

import itertools
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from test_host_matrix import CASES, HIDDEN_MM, HOSTS, bound, run_example  # noqa: E402

from orchestrator.cli.main import main as cli  # noqa: E402
from orchestrator.ssp.hosts import run_host  # noqa: E402


def main() -> int:
    print(f"load average before: {Path('/proc/loadavg').read_text().split()[:3]}")
    with tempfile.TemporaryDirectory(prefix="msurf_agree_") as d:
        d = Path(d)
        (d / "hidden_mm.toml").write_text(HIDDEN_MM)
        cases = {n: (sc, over + ["controller.law='funnel'", "run.stop_time=8.0"], K, m, "2")
                 for n, (sc, over, K, m) in CASES.items()}
        cases["hidden_mm (wave)"] = (str(d / "hidden_mm.toml"), [], 7, 1e-3, "31")
        for name, (sc, over, K, metres, seed) in cases.items():
            ssp = d / f"{len(list(d.iterdir()))}.ssp"
            assert cli(["ssp", sc, "--seed", seed, *sum((["--set", o] for o in over), []), "--out", str(ssp)]) == 0
            names = [f"plant.obj[{k}].{f}" for f in "xy" for k in range(1, K + 1)]
            runs = {h: run_host(h, ssp, names) for h in HOSTS}
            base = float(runs["morphsurf"].time[1])
            values = {h: r.values for h, r in runs.items()} | {"example": run_example(ssp, names, d / "ex.csv")}
            pairs = {(a, b): float(np.nanmax(np.abs(values[a] - values[b]))) * metres
                     for a, b in itertools.combinations(values, 2)}
            wave = name.startswith("hidden")  # FMPy's runner: another experiment there (first-step zeros)
            worst = max((p for p in pairs if not (wave and "fmpy" in p)), key=pairs.get)
            print(f"{name}: worst {worst[0]} vs {worst[1]} {pairs[worst]:.2g} m")
            for (a, b), v in sorted(pairs.items(), key=lambda kv: -kv[1]):
                if v > 1e-12:
                    allowed = ("the test wants it over 1 cm: FMPy's runner feeds 0.0 in its first step"
                               if wave and "fmpy" in (a, b) else
                               f"the test allows {1e-9 if wave else bound(a, b, metres, base):.2g}")
                    print(f"    {a:>10} vs {b:<10} {v:.2g} m ({allowed})")
    print(f"load average after: {Path('/proc/loadavg').read_text().split()[:3]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
