"""Where the study's stages run: in this process one after the other (the default), or as tasks
on Dask (``dask.distributed``): ``--jobs N`` starts a local cluster of N single-threaded worker
processes, ``--scheduler ADDRESS`` uses a running one (``dask scheduler`` and ``dask worker``
started by hand, on one machine or many).

Files stay the interface between stages: a task reads its inputs from the run folder and writes
its outputs there (atomically, as every stage does), and returns only its stage times. So every
worker must see the run folder at the same path: a shared filesystem is the assumption. A worker
must also import the study's scripts: start it with ``PYTHONPATH=experiments`` from the repo root,
in the repo's ``.venv`` (the local cluster's workers start with this process's ``sys.path``). A task whose
worker dies is rerun by Dask on another worker; it starts its stage over, since a stage's
outputs appear only when complete, and a training resumes from its last checkpoint.

``Sequential`` and ``DaskJobs`` take the same calls: ``submit(fn, *args)`` returns a future whose
arguments may be other futures (a task starts when they are done), ``gather(futures)`` their
results. The sequential one runs each task as it is submitted, so a run without ``--jobs`` runs
its stages in the order it always did. A Dask task's key is its stage's name and a token of this
run: two studies on one scheduler (another ``--out``, or the same one rerun) never share a task.
When the run fails or is interrupted, its tasks are cancelled and the worker processes still
running one are ended (their nannies start fresh ones), so nothing keeps writing into its run
folder.

May import: nothing of the study's scripts (the tasks' functions are passed in).
"""

import os
import sys
import uuid
from contextlib import contextmanager
from pathlib import Path

from dglmapsparse.io_utils import InputError

# Dask's settings for the study's workers (see the file: the nanny's memory trimming is unset)
WORKER_CONFIG = Path(__file__).with_name("dask.yaml")
TRIM = "MALLOC_TRIM_THRESHOLD_"


class Done:
    """A finished task's result, as a future."""

    def __init__(self, value):
        self.value = value

    def result(self):
        return self.value


def _resolve(x):
    if isinstance(x, Done):
        return x.value
    if isinstance(x, (list, tuple)):
        return type(x)(_resolve(v) for v in x)
    return x


class Sequential:
    """Each task runs when submitted, in this process."""

    workers = 1

    def submit(self, fn, *args, key=None):
        return Done(fn(*_resolve(args)))

    def gather(self, futures):
        return [f.result() for f in futures]


class DaskJobs:
    """Tasks on a Dask cluster (``client``: a ``distributed.Client``), keyed by this run's token."""

    def __init__(self, client):
        self.client = client
        self.workers = len(client.scheduler_info(n_workers=-1)["workers"])
        self.token = uuid.uuid4().hex[:12]
        self.futures = []

    def submit(self, fn, *args, key=None):
        # a key of our own: Dask would merge two tasks of equal arguments, and names show in its
        # logs; the run's token keeps another study's task of the same stage from being handed over
        key = f"{key or fn.__name__}-{self.token}"
        future = self.client.submit(fn, *args, key=key, pure=False)
        self.futures.append(future)
        return future

    def gather(self, futures):
        return self.client.gather(list(futures))

    def stop(self):
        """Cancel this run's unfinished tasks and end the worker processes still running one: a
        task cannot be stopped inside its worker's thread (a cancelled one runs to its end, and
        would go on writing into the run folder), and a graceful restart waits for it. Their
        nannies start fresh workers; a worker started without a nanny stays down."""
        pending = [f for f in self.futures if not f.done()]
        if not pending:
            return []
        keys = {f.key for f in pending}
        busy = sorted(w for w, ks in self.client.processing().items() if keys & set(ks))
        self.client.cancel(pending, force=True)
        if busy:
            self.client.run(_exit_now, workers=busy, wait=False)
            print(f"[jobs] ended {len(busy)} worker(s) still running this run's tasks: {', '.join(busy)}",
                  file=sys.stderr, flush=True)  # fmt: skip
        return busy


def _importable(names):
    import importlib

    for name in names:
        importlib.import_module(name)
    return True


@contextmanager
def executor(jobs=None, scheduler=None, modules=("baselines", "gnn_study")):
    """Sequential without ``jobs`` or ``scheduler``; else a Dask client on a local cluster of ``jobs``
    workers or on the scheduler at ``scheduler``, closed (and the local cluster stopped) at the end."""
    if not jobs and not scheduler:
        yield Sequential()
        return
    saved = dict(os.environ)
    quiet = {**saved, "DASK_LOGGING__DISTRIBUTED": "warning"}  # Dask's INFO lines would drown the stages'
    try:
        _set_environ(quiet)  # before distributed reads its config; the local workers inherit it
        client, cluster = _connect(jobs, scheduler)
        # A nanny sets its workers' OMP_NUM_THREADS=1 (and more) in this process's environment as it
        # spawns them. Libraries already loaded here keep their threads, but the subprocesses this
        # process starts later (COLMAP, kapture-localization's scripts) would run with one thread.
        _set_environ(quiet)
        try:
            jobs_ = DaskJobs(client)
            if not jobs_.workers:
                raise InputError(f"--scheduler {scheduler}", "the scheduler has no workers: start some (dask worker)")
            try:
                client.run(_importable, list(modules))
            except ImportError as e:
                raise InputError(
                    f"--scheduler {scheduler}", f"a worker cannot import the study ({e}): start the workers from"
                    " the repo root with PYTHONPATH=experiments, in its .venv",
                )  # fmt: skip
            print(f"[jobs] {jobs_.workers} Dask worker(s) at {client.scheduler.address}", file=sys.stderr, flush=True)
            trimming = sorted(w for w, v in client.run(_environ, TRIM).items() if v is not None)
            if trimming:
                print(
                    f"[jobs] warning: {len(trimming)} worker(s) run with {TRIM} set (Dask's default), which slows"
                    f" training about 1.5x here: start them with DASK_CONFIG={WORKER_CONFIG}",
                    file=sys.stderr, flush=True,
                )  # fmt: skip
            try:
                yield jobs_
            except BaseException:
                jobs_.stop()
                raise
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    finally:
        _set_environ(saved)


def _connect(jobs, scheduler):
    """(client, local cluster or None): the scheduler at ``scheduler``, or a new local cluster of
    ``jobs`` single-threaded worker processes (they import the study as this process does: a spawned
    process starts with its parent's ``sys.path``)."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, TimeoutError) as e:
            raise InputError(f"--scheduler {scheduler}", f"no Dask scheduler answers there ({type(e).__name__})")
    import dask.config
    import yaml

    with dask.config.set(_dotted(yaml.safe_load(WORKER_CONFIG.read_text()))):  # read as the nannies start
        cluster = LocalCluster(
            n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None, worker_dashboard_address=None
        )
    return Client(cluster), cluster


def _dotted(tree, prefix=""):
    """{"a": {"b": 1}} as {"a.b": 1}: dask.config.set replaces a whole subtree given as a dict."""
    flat = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            flat.update(_dotted(v, f"{prefix}{k}."))
        else:
            flat[f"{prefix}{k}"] = v
    return flat


async def _exit_now():
    """Run by ``DaskJobs.stop`` in a worker's event loop (beside the task's thread): end it now
    (a coroutine: Dask runs one without waiting for its answer, which never comes)."""
    os._exit(1)


def _environ(name):
    return os.environ.get(name)


def _set_environ(env):
    os.environ.clear()
    os.environ.update(env)


def merge_timings(timings, results):
    """Each task's stage times into ``timings``, in the order the tasks were submitted."""
    for t in results:
        timings.update(t or {})
    return timings
