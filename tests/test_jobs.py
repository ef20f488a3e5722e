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


def readme_line(start):
    """The README's command line that starts with ``start``, as a user types it (its comment and a
    trailing ``&`` left off, HOST this machine)."""
    lines = [line for line in (ROOT / "README.md").read_text().splitlines() if line.startswith(start)]
    assert len(lines) == 1, (start, lines)
    line = lines[0].split("  #")[0].strip()
    return line.removesuffix("&").strip().replace("HOST", "127.0.0.1")


def wait_for_workers(address, n, seconds=120):
    from distributed import Client

    deadline = time.time() + seconds
    while time.time() < deadline:
        try:
            with Client(address, timeout="5s") as client:
                if len(client.scheduler_info(n_workers=-1)["workers"]) >= n:
                    return
        except (OSError, TimeoutError):
            pass
        time.sleep(1)
    raise AssertionError(f"no {n} workers at {address} within {seconds} s")


def test_two_studies_at_once_on_a_scheduler_started_as_the_readme_says(tmp_path):
    """The README's three lines, exactly: a scheduler, two workers, and two studies with other
    --out and world seeds on it at once. Each gives its own sequential run's records (their tasks'
    keys carry a token of their run: the same stage names no longer hand one study's task to the
    other, which exited 0 with an empty results.json)."""
    scheduler = readme_line("PYTHONPATH=experiments .venv/bin/dask scheduler")
    worker = readme_line("PYTHONPATH=experiments DASK_CONFIG=experiments/dask.yaml .venv/bin/dask worker")
    study = readme_line("experiments/run_experiment.sh --scheduler")
    address = study.split("--scheduler ")[1].split()[0]
    procs = [subprocess.Popen(["bash", "-c", f"exec env {line}"], cwd=ROOT, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
             for line in (scheduler, worker)]
    args = "--quick --methods random,ilp-map,gat-sum --budgets 5,100"
    try:
        wait_for_workers(address, 2)
        running = {
            seed: subprocess.Popen(["bash", "-c", f"{study} {args} --world-seed {seed} --out {tmp_path / str(seed)}"],
                                   cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
            for seed in (4242, 4243)
        }
        done = {seed: p.communicate(timeout=2400) for seed, p in running.items()}
        for seed, p in running.items():
            assert p.returncode == 0, done[seed][1][-3000:]
            assert f"[jobs] 2 Dask worker(s) at {address}" in done[seed][1] and "warning" not in done[seed][1]
    finally:
        for p in procs:
            os.killpg(p.pid, signal.SIGTERM)
    cmd = [sys.executable, str(ROOT / "experiments" / "run_experiment.py"), *args.split()]
    alone = {  # each study alone, in one process (the two at once: they share nothing)
        seed: subprocess.Popen([*cmd, "--world-seed", str(seed), "--out", str(tmp_path / f"alone-{seed}")],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
        for seed in (4242, 4243)
    }
    for seed, p in alone.items():
        err = p.communicate(timeout=2400)[1]
        assert p.returncode == 0, err[-3000:]
    for seed in (4242, 4243):
        records = [json.loads((tmp_path / name / "results.json").read_text()) for name in (str(seed), f"alone-{seed}")]
        assert comparable(records[0]) == comparable(records[1]) and len(records[0]) == 7, seed
        for name in ("table1.json", "table1.md"):
            assert (tmp_path / str(seed) / name).read_text() == (tmp_path / f"alone-{seed}" / name).read_text()
    assert comparable(records[0]) != comparable(
        json.loads((tmp_path / "4242" / "results.json").read_text())
    )  # two worlds, two studies


def sleep_then_write(path, seconds, started=None):
    if started:
        Path(started).write_text("running")
    time.sleep(seconds)
    Path(path).write_text("written after the run failed")


def test_a_failed_run_leaves_no_task_writing_on_the_scheduler(tmp_path):
    """--scheduler: when the driver fails, its queued tasks are cancelled and the worker running one
    is ended (its nanny starts a fresh one), so nothing goes on writing into the run folder."""
    from distributed import LocalCluster

    before = dict(os.environ)  # a nanny sets OMP_NUM_THREADS=1 and more here as it spawns its worker
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        jobs._set_environ(before)  # later tests' subprocesses must not inherit them
        with pytest.raises(RuntimeError, match="the driver fails"):
            with jobs.executor(scheduler=cluster.scheduler_address, modules=()) as ex:
                started = tmp_path / "started"
                running = ex.submit(sleep_then_write, tmp_path / "running.txt", 4, started, key="running")
                queued = ex.submit(sleep_then_write, tmp_path / "queued.txt", 0, key="queued")
                assert running.key.startswith("running-") and running.key != "running"  # the run's token
                deadline = time.time() + 120
                while not started.exists() and time.time() < deadline:
                    time.sleep(0.1)
                assert started.exists()  # the task's thread is inside it
                raise RuntimeError("the driver fails")
        time.sleep(8)  # past the running task's end, had it gone on
        assert not (tmp_path / "running.txt").exists() and not (tmp_path / "queued.txt").exists()
        assert queued.cancelled() or queued.status in ("cancelled", "lost")
    jobs._set_environ(before)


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
