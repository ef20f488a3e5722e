"""The study's stages on Dask (experiments/jobs.py, run_experiment.py --jobs / --scheduler): the
same results as one process, a killed worker's stage rerun whole, a scheduler started by hand."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT

sys.path.insert(0, str(ROOT / "experiments"))
import jobs  # noqa: E402
from test_experiment import comparable, run_cmd  # noqa: E402


def square_after(x, *done):
    return x * x


def test_sequential_jobs_run_as_submitted_and_pass_results_on():
    ex, ran = jobs.Sequential(), []
    first = ex.submit(lambda: ran.append("first") or 3)
    second = ex.submit(lambda a, b: ran.append("second") or a + sum(b), first, [first, first])
    assert ran == ["first", "second"] and ex.gather([first, second]) == [3, 9]
    assert jobs.merge_timings({"a": 1.0}, [{"b": 2.0}, None, {"a": 3.0}]) == {"a": 3.0, "b": 2.0}


def write_or_die(out, marker):
    """A stage that writes half its output and is killed on its first try (its worker with it)."""
    from baselines import stage

    from dglmapsparse.io_utils import atomic_file

    def write():
        with atomic_file(out) as tmp:
            tmp.write_text("half")
            if not marker.exists():
                marker.write_text(str(os.getpid()))
                os.kill(os.getpid(), signal.SIGKILL)
            tmp.write_text("complete")

    timings = {}
    stage("write", out, write, timings)
    return os.getpid(), timings


def test_local_cluster_reruns_a_killed_workers_stage_from_scratch(tmp_path):
    before = dict(os.environ)
    with jobs.executor(jobs=2) as ex:  # the workers import this module's tasks: they start with our sys.path
        # the nanny's OMP_NUM_THREADS=1 ... stay the workers': this process's subprocesses compute as without --jobs
        assert {k: v for k, v in os.environ.items() if k != "DASK_LOGGING__DISTRIBUTED"} == before
        assert ex.workers == 2
        # the workers keep Dask's OMP_NUM_THREADS=1 but not its memory trimming (experiments/dask.yaml)
        on_workers = ex.client.run(jobs._environ, "MALLOC_TRIM_THRESHOLD_"), ex.client.run(
            jobs._environ, "OMP_NUM_THREADS"
        )
        assert set(on_workers[0].values()) == {None} and set(on_workers[1].values()) == {"1"}, on_workers
        # dependencies: a task starts with the results of those it is given
        squares = [ex.submit(square_after, x, key=f"square-{x}") for x in range(4)]
        assert ex.gather([ex.submit(square_after, 5, squares, key="after")] + squares) == [25, 0, 1, 4, 9]
        pid, timings = ex.gather([ex.submit(write_or_die, tmp_path / "out.txt", tmp_path / "killed")])[0]
    assert dict(os.environ) == before
    killed = int((tmp_path / "killed").read_text())
    assert pid != killed and "write" in timings
    assert (tmp_path / "out.txt").read_text() == "complete"  # the rerun's, never the killed try's half
    # the killed try leaves only its temporary file, which the next run of the study clears (locked_run)
    assert [p.name.split("-")[0] for p in tmp_path.glob(".out.txt.tmp-*")] == [".out.txt.tmp"]


def test_a_scheduler_that_is_not_there_is_one_line(tmp_path):
    r = run_cmd(tmp_path / "run", "--quick", "--methods", "random", "--scheduler", "tcp://127.0.0.1:9")
    assert r.returncode != 0 and "--scheduler tcp://127.0.0.1:9: no Dask scheduler answers there" in r.stderr
    r = run_cmd(tmp_path / "run", "--quick", "--jobs", "2", "--scheduler", "tcp://127.0.0.1:9")
    assert r.returncode == 2 and "give one" in r.stderr


def test_study_on_a_scheduler_started_by_hand_gives_the_sequential_results(tmp_path):
    """The README's steps: dask scheduler, dask worker (PYTHONPATH=experiments), --scheduler ADDRESS."""
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "PYTHONPATH": str(ROOT / "experiments"), "DGLBACKEND": "pytorch"}
    scheduler_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([bin_dir / "dask", "scheduler", "--scheduler-file", scheduler_file, "--port", "0",
                               "--no-dashboard"], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)]  # fmt: skip
    try:
        for _ in range(120):
            if scheduler_file.is_file() and scheduler_file.stat().st_size:
                break
            time.sleep(0.5)
        address = json.loads(scheduler_file.read_text())["address"]
        worker_env = {**env, "DASK_CONFIG": str(ROOT / "experiments" / "dask.yaml")}
        procs.append(subprocess.Popen([bin_dir / "dask", "worker", address, "--nworkers", "2", "--nthreads", "1",
                                       "--no-dashboard"], cwd=ROOT, env=worker_env, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, start_new_session=True))  # fmt: skip
        args = ("--quick", "--methods", "random,ilp-map,gat-sum", "--budgets", "5,100")
        on_cluster = run_cmd(tmp_path / "cluster", *args, "--scheduler", address)
        assert on_cluster.returncode == 0, on_cluster.stderr[-3000:]
        assert "[jobs] 2 Dask worker(s) at " + address in on_cluster.stderr
        assert "warning" not in on_cluster.stderr  # DASK_CONFIG unset the nannies' memory trimming
    finally:
        for p in procs:
            os.killpg(p.pid, signal.SIGTERM)
    alone = run_cmd(tmp_path / "alone", *args)
    assert alone.returncode == 0, alone.stderr[-3000:]
    records = [json.loads((tmp_path / name / "results.json").read_text()) for name in ("cluster", "alone")]
    assert comparable(records[0]) == comparable(records[1]) and len(records[0]) == 7
    for name in ("table1.json", "table1.md"):
        assert (tmp_path / "cluster" / name).read_text() == (tmp_path / "alone" / name).read_text(), name


def test_workers_that_trim_memory_are_named_with_the_config_that_stops_it(tmp_path, monkeypatch, capsys):
    (tmp_path / "dask.yaml").write_text("{}\n")  # Dask's own defaults: the nanny sets MALLOC_TRIM_THRESHOLD_
    monkeypatch.setattr(jobs, "WORKER_CONFIG", tmp_path / "dask.yaml")
    with jobs.executor(jobs=1) as ex:
        assert set(ex.client.run(jobs._environ, "MALLOC_TRIM_THRESHOLD_").values()) == {"65536"}
    err = capsys.readouterr().err
    assert "1 worker(s) run with MALLOC_TRIM_THRESHOLD_ set" in err and f"DASK_CONFIG={tmp_path / 'dask.yaml'}" in err


@pytest.mark.parametrize("bad", ["0", "-1"])
def test_jobs_needs_a_worker(tmp_path, bad):
    r = run_cmd(tmp_path / "run", "--quick", "--jobs", bad)
    assert r.returncode == 2 and f"--jobs {bad}: give 1 or more workers" in r.stderr
