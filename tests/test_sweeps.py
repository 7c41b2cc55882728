"""Sweeps (issue 12): run keys and code version, the Parquet/DuckDB store, resume after an
interruption, a real `dask scheduler` with two `dask worker` processes losing one worker
mid-sweep, runs that segfault their worker, and `morphsurf report` against the compare table."""
from __future__ import annotations

import dataclasses
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import pytest
import sweep_hooks

from orchestrator.cli.main import main as cli
from orchestrator.scenarios import system
from orchestrator.scenarios.metrics import Metrics
from orchestrator.scenarios.schema import load
from orchestrator.sweeps import experiments as ex
from orchestrator.sweeps.localdask import DASK_SETTINGS, dask_env
from orchestrator.sweeps.runner import Runner
from orchestrator.sweeps.specs import SweepError, make_specs
from orchestrator.sweeps.store import Store, code_version, run_key

TESTS = Path(__file__).resolve().parent
BIN = Path(sys.executable).parent
ROOT = TESTS.parent

#: a 2 x 2 surface, 3 objects, 20 s: a co-simulation of ~0.1 s that converges in ~17 s
TINY = {"surface.cols": 2, "surface.rows": 2, "objects.count": 3, "controller.reference": [1, 1],
        "run.stop_time": 20.0}
#: every field of the run metrics (docs/metrics.md), as stored
METRICS = tuple(f.name for f in dataclasses.fields(Metrics))


@pytest.fixture(scope="module")
def tiny():
    return load("paper_grid_si").with_overrides(TINY)


@pytest.fixture(scope="module")
def tiny_fmus(tiny, tmp_path_factory):
    return system.build_fmus(tiny, tmp_path_factory.mktemp("tiny_fmus"))


def tasks_of(sc, laws, seeds, mode="fmu", paths=None):
    return [(sc.with_overrides({"controller.law": law}), s, mode, paths) for law in laws for s in seeds]


def raw_counts(store: Store) -> dict:
    """key -> number of rows holding it, over every Parquet file of the store."""
    return {r["key"]: r["n"] for r in store.query("SELECT key, count(*) AS n FROM runs GROUP BY key")}


# -- keys, code version, store ----------------------------------------------------------------------
def test_code_version_names_the_commit_or_the_package():
    v = code_version()
    git = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    if git.returncode == 0:
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no",
                                "--", "fmus", "orchestrator"], capture_output=True, text=True).stdout
        assert v.startswith(f"git:{git.stdout.strip()[:12]}")
        assert ("+dirty." in v) == bool(dirty.strip())
    else:
        assert v.startswith("pkg:0.1.0+src.")


def test_run_key_depends_on_scenario_seed_mode_and_code(tiny):
    base = run_key(tiny.data, 1, "fmu", "git:abc")
    assert base == run_key(json.loads(json.dumps(tiny.data)), 1, "fmu", "git:abc")  # content, not identity
    others = {run_key(tiny.data, 2, "fmu", "git:abc"), run_key(tiny.data, 1, "inprocess", "git:abc"),
              run_key(tiny.data, 1, "fmu", "git:abd"),
              run_key(tiny.with_overrides({"actuators.tau": 0.1}).data, 1, "fmu", "git:abc")}
    assert base not in others and len(others) == 4


def test_store_rows_typed_compacted_and_queryable(tmp_path):
    st = Store(tmp_path / "s")
    st.append([{"key": "a", "status": "ok", "seed": 0, "convergence_time_s": None, "controller.law": "wave",
                "finished_at": "1"}])
    st.append([{"key": "b", "status": "ok", "seed": 1, "convergence_time_s": 12.5, "controller.law": "funnel",
                "actuators.tau": 0.3, "finished_at": "2"},
               {"key": "c", "status": "failed", "seed": 2, "error": "boom", "finished_at": "3"}])
    st.append([{"key": "c", "status": "ok", "seed": 2, "convergence_time_s": 3.0, "finished_at": "4"}])
    assert len(st.files()) == 3
    st.compact()
    assert len(st.files()) == 1
    assert raw_counts(st) == {"a": 1, "b": 1, "c": 1}  # the failed row of c was superseded
    rows = st.query('SELECT key, convergence_time_s, "actuators.tau" FROM runs ORDER BY key')
    assert rows == [{"key": "a", "convergence_time_s": None, "actuators.tau": None},
                    {"key": "b", "convergence_time_s": 12.5, "actuators.tau": 0.3},
                    {"key": "c", "convergence_time_s": 3.0, "actuators.tau": None}]
    with st:  # a second sweep on the same store is refused while one holds it
        with pytest.raises(Exception, match="in use by pid"):
            Store(tmp_path / "s").lock()


# -- resume --------------------------------------------------------------------------------------------
def test_interrupted_sweep_resumes_with_exactly_the_missing_runs(tiny, tmp_path):
    tasks = tasks_of(tiny, ("wave", "funnel"), range(5), mode="inprocess")  # 10 runs
    keys = [s.key for s in make_specs(tasks)]
    stored = []

    def interrupt(rows):  # Ctrl-C arrives once 4 runs are stored
        stored.extend(r["key"] for r in rows)
        if len(stored) >= 4:
            raise KeyboardInterrupt

    # flush_seconds=0: each finished run is written (and reported) at once, so the interrupt
    # lands after exactly 4 stored runs however fast the machine (with the default 1 s
    # coalescing a fast machine writes all 10 in one batch before the callback runs)
    first = Runner(tmp_path / "store", workers=2, on_stored=interrupt, flush_seconds=0.0)
    with pytest.raises(SweepError, match=r"interrupted: \d+ of 10 runs stored"):
        first(tasks, "resume test")
    before = set(Store(tmp_path / "store").keys())
    assert before == set(stored) and 4 <= len(before) < 10
    ran = []
    second = Runner(tmp_path / "store", workers=2, on_stored=lambda rows: ran.extend(r["key"] for r in rows))
    res = second(tasks, "resume test")
    assert sorted(ran) == sorted(set(keys) - before)  # exactly the missing runs, once each
    assert second.stats["stored_before"] == len(before) and second.stats["to_run"] == 10 - len(before)
    counts = raw_counts(second.store)
    assert set(counts) == set(keys) and set(counts.values()) == {1}
    assert all(r is not None for r in res)
    third = Runner(tmp_path / "store", workers=2)  # and a complete sweep reruns nothing
    assert third(tasks, "resume test") == res and third.stats["to_run"] == 0


# -- a real scheduler and two workers ------------------------------------------------------------------
def _worker_group_of(pid: int, workers) -> subprocess.Popen:
    pgid = os.getpgid(pid)
    return next(w for w in workers if w.pid == pgid)


def test_dask_workers_one_killed_mid_sweep_every_run_stored_once_as_the_pool_gives(
        tiny, tiny_fmus, dask_processes, tmp_path):
    address, workers = dask_processes
    tasks = tasks_of(tiny, ("wave", "funnel"), range(5), "fmu", tiny_fmus)  # 10 runs
    keys = [s.key for s in make_specs(tasks)]
    log = tmp_path / "attempts.log"
    killed = {}

    def kill_one(rows):
        if killed or sum(1 for _ in open(log)) < 4:
            return
        done = {r["key"] for r in Store(tmp_path / "dask_store").rows().values()} | {r["key"] for r in rows}
        # a worker with a run in flight (started, not stored): its process group goes down
        for line in open(log):
            key, pid = line.split()
            if key not in done:
                group = _worker_group_of(int(pid), workers)
                os.killpg(group.pid, signal.SIGKILL)
                killed.update(pid=int(pid), key=key)
                return

    printed = io.StringIO()
    runner = Runner(tmp_path / "dask_store", cluster=address, retries=None, on_stored=kill_one,
                    hook=partial(sweep_hooks.log_and_sleep, str(log), 0.25), flush_seconds=0,
                    progress_stream=printed)
    runner(tasks, "kill test")
    assert killed, "no worker was killed mid-sweep"
    # the scheduler, the workers and the dashboard's address, then progress and the last count
    text = printed.getvalue()
    assert re.search(rf"dask: scheduler {re.escape(address)}, 2 workers, dashboard http://127\.0\.0\.1:\d+/status,",
                     text), text
    assert "kill test: 10/10 done, 0 failed," in text and "runs/s, ETA" in text
    assert runner.retries == 3  # the scheduler's own allowed-failures (Dask's default) is used
    counts = raw_counts(runner.store)
    assert set(counts) == set(keys) and set(counts.values()) == {1}  # every run stored, once
    rows = runner.store.rows()
    assert {r["status"] for r in rows.values()} == {"ok"}
    # the run in flight on the killed worker was redone by the other one
    assert rows[killed["key"]]["worker_pid"] != killed["pid"]
    # the FMUs reached the workers once each, as the plugin's files (one bundle, no rebuild)
    shipped = sorted(tmp_path.glob("w*/**/morphsurf-fmus/*/MorphsurfPlant.fmu"))
    assert len(shipped) == 2 and len({p.parent.name for p in shipped}) == 1
    assert shipped[0].read_bytes() == Path(tiny_fmus["plant"]).read_bytes()
    # the same keys through the local process pool give the same metrics, bit for bit
    pool = Runner(tmp_path / "pool_store", workers=2)
    pool(tasks, "pool reference")
    ref = pool.store.rows()
    assert set(ref) == set(rows)
    for k in keys:
        for m in METRICS:
            assert rows[k][m] == ref[k][m], (k, m)  # tolerance 0: same FMUs, same parameters


# -- the runner's two backends ------------------------------------------------------------------------
def test_the_same_specs_give_the_same_results_on_the_pool_and_on_a_local_dask_cluster(tiny, tiny_fmus):
    """The backends behind the runner's one interface (orchestrator/sweeps/backends.py): the same
    six jobs through the FMUs on the process pool and on a LocalDask of two workers (the FMUs
    shipped to them as a bundle, runs in run processes) give every metric and both start
    positions bit for bit (tolerance 0: the same FMUs and parameters), each run by its own
    backend's workers; reference for one of them: the same run in this process (system.run)."""
    from orchestrator.sweeps.backends import DaskBackend, PoolBackend

    jobs = [(s, tiny_fmus) for s in make_specs(tasks_of(tiny, ("wave", "funnel"), range(3), "fmu", tiny_fmus))]
    got = {}
    for name, backend in (("pool", PoolBackend(2)), ("dask", DaskBackend("local", 2, stream=io.StringIO()))):
        with backend:
            assert backend.start(jobs) == 2
            got[name] = {i: r for batch in backend.results(jobs) for i, r in batch}
    assert sorted(got["pool"]) == sorted(got["dask"]) == list(range(6))
    assert {r["status"] for b in got.values() for r in b.values()} == {"ok"}
    assert all(r["worker"].startswith("pool:") for r in got["pool"].values())
    assert all(r["worker"].startswith("tcp://127.0.0.1:") for r in got["dask"].values())
    for i in range(6):
        for m in (*METRICS, "initial.x", "initial.y"):
            assert got["dask"][i][m] == got["pool"][i][m], (i, m)
    spec = jobs[4][0]  # funnel, seed 1
    r = system.run(tiny.with_overrides({"controller.law": "funnel"}), seed=spec.seed, mode="fmu",
                   fmu_paths=tiny_fmus, record_z=False)
    assert got["pool"][4]["convergence_time_s"] == r.metrics.convergence_time_s
    assert got["pool"][4]["initial.x"] == json.dumps(r.x0.tolist())


# -- the LocalCluster's settings, the last rows ----------------------------------------------------------
def _intervals_ms(dask_scheduler=None, dask_worker=None):
    """A server's periodic callbacks: name -> interval in ms (run on the scheduler, workers, nannies)."""
    server = dask_scheduler or dask_worker
    return {k: float(pc.callback_time) for k, pc in server.periodic_callbacks.items()}


def test_localcluster_runs_with_our_dask_settings_and_the_last_rows_are_written_before_it_closes(
        tiny, tmp_path):
    from dask.config import collect_env
    from dask.config import get as config_get
    from dask.utils import parse_timedelta
    from distributed import default_client

    # the environment variables docs/sweeps.md recommends for hand-started processes say the same
    env_config = collect_env(dask_env())
    assert {k: config_get(k, config=env_config) for k in DASK_SETTINGS} == DASK_SETTINGS
    ms = {k: 1000 * parse_timedelta(v) for k, v in DASK_SETTINGS.items() if isinstance(v, str)}
    assert ms == {"distributed.admin.tick.interval": 1000.0,  # Dask's defaults: 20, 500, 100 ms
                  "distributed.admin.system-monitor.interval": 5000.0,
                  "distributed.worker.memory.monitor-interval": 1000.0}
    seen = []

    def on_stored(rows):  # inside the sweep: the cluster that ran the rows is still up
        client = default_client()  # ValueError once the sweep's client is closed
        seen.append((len(rows), client.status, client.run_on_scheduler(_intervals_ms),
                     client.run(_intervals_ms), client.run(_intervals_ms, nanny=True)))

    tasks = tasks_of(tiny, ("funnel",), range(4), mode="inprocess")
    # no write by time: only the rule "the buffer holds the last run to do" writes before the end
    runner = Runner(tmp_path / "store", cluster="local", workers=2, flush_seconds=3600.0,
                    on_stored=on_stored, progress_stream=io.StringIO())
    runner(tasks, "settings test")
    assert [(n, status) for n, status, *_ in seen] == [(4, "running")]  # one write, cluster up
    _, _, sched, workers, nannies = seen[0]
    assert len(workers) == len(nannies) == 2
    tick, monitor = ms["distributed.admin.tick.interval"], ms["distributed.admin.system-monitor.interval"]
    for server in [sched, *workers.values(), *nannies.values()]:
        assert server["tick"] == tick and server["monitor"] == monitor  # tolerance 0: set values
    for server in [*workers.values(), *nannies.values()]:
        assert server["memory_monitor"] == ms["distributed.worker.memory.monitor-interval"]
    for w in workers.values():  # no statistical profiler: its callbacks are not there
        assert not {"profile", "profile-cycle"} & set(w)
    assert {r["status"] for r in runner.store.rows().values()} == {"ok"}


# -- runs that crash their worker ------------------------------------------------------------------------
@pytest.mark.parametrize("cluster", [None, "local"], ids=["process-pool", "dask-localcluster"])
def test_run_that_segfaults_its_worker_is_failed_after_retries_and_the_sweep_goes_on(
        tiny, tmp_path, monkeypatch, cluster):
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
    tasks = tasks_of(tiny, ("funnel",), range(5), mode="inprocess")
    log = tmp_path / "attempts.log"
    printed = io.StringIO()
    runner = Runner(tmp_path / "store", cluster=cluster, workers=2, retries=1, progress_stream=printed,
                    hook=partial(sweep_hooks.segfault_seed, str(log), 2))
    res = runner(tasks, "segfault test")
    assert "segfault test: 5/5 done, 1 failed," in printed.getvalue()
    if cluster == "local":  # the LocalCluster's scheduler and dashboard addresses are printed
        assert re.search(r"dask: scheduler tcp://127\.0\.0\.1:\d+, 2 workers, dashboard "
                         r"http://127\.0\.0\.1:\d+/status, a run is retried 1 times", printed.getvalue())
    rows = {r["seed"]: r for r in runner.store.rows().values()}
    assert sorted(rows) == [0, 1, 2, 3, 4]
    assert rows[2]["status"] == "failed" and "2 attempts" in rows[2]["error"]
    if cluster is None:
        assert "worker process died" in rows[2]["error"]
    else:  # the run's own process died, by the signal named; the workers lived on
        assert "run's process died while running it (killed by SIGSEGV)" in rows[2]["error"]
        assert len({r["worker"] for r in rows.values()}) == 2  # a restarted worker has a new address
    attempts = [ln.split() for ln in open(log)]
    assert sum(a[1] == "2" for a in attempts) == 2  # 1 + retries
    assert len({a[2] for a in attempts if a[1] == "2"}) == 2  # each attempt in a fresh process
    assert all(rows[s]["status"] == "ok" for s in (0, 1, 3, 4))
    assert res[2] is None and all(res[i] is not None for i in (0, 1, 3, 4))
    assert set(raw_counts(runner.store).values()) == {1}


# -- report ---------------------------------------------------------------------------------------------
def test_report_reproduces_the_compare_table_of_scenario_a(tmp_path, capsys):
    over = ["--set", "run.stop_time=50.0"]
    assert cli(["compare", "paper_grid", "--seeds", "2", "--mode", "inprocess", *over,
                "--workers", "2", "--out", str(tmp_path / "cmp")]) == 0
    capsys.readouterr()
    assert cli(["report", str(tmp_path / "cmp" / "store"), "--out", str(tmp_path / "rep")]) == 0
    out = capsys.readouterr().out
    # reference: the same table through the store-less process pool
    sc = load("paper_grid").with_overrides({"run.stop_time": 50.0})
    stats = ex.compare(sc, [0, 1], "inprocess", workers=2)
    wave = stats[0].mean()
    ref = ex.format_table([s.row(wave) for s in stats], "paper_grid [paper units], 2 layouts, mode inprocess")
    assert ref in out
    assert "6 runs stored" in out and "0 failed" in out
    assert (tmp_path / "rep" / "compare.png").stat().st_size > 10000
    assert (tmp_path / "rep" / "compare.csv").read_text() == (tmp_path / "cmp" / "compare.csv").read_text()


@pytest.mark.parametrize("args, fragment", [
    # refused by the option parser, before anything starts (issue 18)
    (["--cluster", "udp://x:1"], "argument --cluster: 'udp://x:1' is not 'local' or tcp://HOST:PORT"),
    (["--cluster", "tcp://127.0.0.1:notaport"],
     "argument --cluster: 'tcp://127.0.0.1:notaport': port 'notaport' is not a number in 1..65535"),
    (["--retries", "-1"], "argument --retries: '-1' is not an integer >= 0"),
    (["--cluster", "tcp://127.0.0.1:9"], "--cluster tcp://127.0.0.1:9: no Dask scheduler answered"),
])
def test_bad_sweep_options_are_one_line_errors(tmp_path, capsys, args, fragment):
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "2s"}):  # nothing listens on port 9
        rc = cli(["compare", "paper_grid_si", "--seeds", "1", "--mode", "inprocess", "--out", str(tmp_path),
                  *[f"--set={k}={json.dumps(v)}" for k, v in TINY.items()], *args])
    err = capsys.readouterr().err
    assert rc == 2 and fragment in err and err.count("\n") == 1 + err.count("compare paper_grid_si:")


# -- the CLI: a real Ctrl-C, --retry-failed ---------------------------------------------------------------
def _sweep_cmd(out: Path, seeds: int, *extra) -> list[str]:
    return [sys.executable, "-m", "orchestrator.cli.main", "sweep", "paper_grid_si", "--taus", "0,0.3",
            "--laws", "wave,funnel", "--seeds", str(seeds), "--mode", "inprocess", "--workers", "2",
            "--out", str(out), "--store", str(out / "store"),
            *[f"--set={k}={json.dumps(v)}" for k, v in {**TINY, "run.stop_time": 60.0}.items()], *extra]


def test_sigint_stops_a_cli_sweep_with_130_and_the_rerun_does_exactly_the_missing_runs(tmp_path):
    out = tmp_path / "sw"
    # 2 laws x 2 lags x 8 layouts = 32 runs of ~0.4 s (600 s simulated: since issue 21's fast
    # paths the 60 s runs took ~0.03 s, and the sweep could end before the first part was
    # stored and the signal sent); the signal follows the first stored part, ~1 s in
    cmd = _sweep_cmd(out, 8, "--set=run.stop_time=600.0")
    # its own session and process group: SIGINT is not ignored (as it is for a background job
    # of a non-interactive shell), and it goes to the pool processes too, as Ctrl-C on a terminal
    p = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True, stdin=subprocess.DEVNULL,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not list((out / "store" / "runs").glob("part-*.parquet")):  # some runs are stored
            assert p.poll() is None and time.monotonic() < deadline, "the sweep stored nothing"
            time.sleep(0.05)
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 130, err
    last = err.strip().splitlines()[-1]
    m = re.fullmatch(rf"interrupted: partial results in {re.escape(str(out))} \((\d+) of 32 runs stored in "
                     rf"{re.escape(str(out / 'store'))}; rerun the same command to do the other (\d+)\)", last)
    assert m, last
    n = int(m.group(1))
    assert 0 < n < 32 and int(m.group(2)) == 32 - n
    before = Store(out / "store").rows()
    assert len(before) == n and {r["status"] for r in before.values()} == {"ok"}  # no run failed by the signal
    again = subprocess.run(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert f"32 runs, {n} already in {out / 'store'}, {32 - n} to run" in again.stderr
    after = Store(out / "store").rows()
    assert len(after) == 32 and {r["status"] for r in after.values()} == {"ok"}
    assert set(raw_counts(Store(out / "store")).values()) == {1}  # none stored twice
    for k, r in before.items():  # the runs stored before were not run again
        assert after[k]["finished_at"] == r["finished_at"]


def test_retry_failed_flag_reruns_a_failed_run_and_stores_it_once_as_ok(tmp_path):
    out = tmp_path / "sw"
    cmd = _sweep_cmd(out, 1)  # 4 runs
    assert cli(cmd[3:]) == 0
    st = Store(out / "store")
    rows = st.rows()
    bad = sorted(rows)[0]
    # the store rewritten with one run as failed (as a crashed run is stored)
    for f in st.files():
        f.unlink()
    st.append([{**r, "status": "failed", "error": "the worker process died", "convergence_time_s": None}
               if k == bad else r for k, r in rows.items()])
    assert st.rows()[bad]["status"] == "failed"
    assert cli(cmd[3:]) == 0  # without the flag a failed run counts as done
    assert st.rows()[bad]["status"] == "failed"
    assert cli([*cmd[3:], "--retry-failed"]) == 0
    now = st.rows()
    assert now[bad]["status"] == "ok" and now[bad]["error"] is None
    assert now[bad]["convergence_time_s"] == rows[bad]["convergence_time_s"]  # same run, same result
    assert now[bad]["finished_at"] > rows[bad]["finished_at"]  # it was run again
    assert all(now[k]["finished_at"] == rows[k]["finished_at"] for k in rows if k != bad)  # the others not
    assert set(raw_counts(st).values()) == {1} and len(now) == 4
