"""K-Cover ILP: optimum against brute force, solvers against each other, inputs, the select/label CLI."""

import itertools
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import run_cli

from dglmapsparse import graph as G
from dglmapsparse import kcover, sparsify
from dglmapsparse.io_utils import InputError


def brute_force(a, n, conf):
    """Best objective over every n-subset of points, computed without the solvers."""
    a = np.asarray(a.todense())
    a = a[a.sum(axis=1) > 0]
    c = a.sum(axis=0)
    q = c.max() - c
    best = np.inf
    for subset in itertools.combinations(range(a.shape[1]), n):
        s = list(subset)
        cost = q[s].sum() + conf.slack_weight * np.maximum(0, conf.b - a[:, s].sum(axis=1)).sum()
        best = min(best, cost)
    return best


@pytest.mark.parametrize("seed", range(4))
def test_solvers_reach_the_brute_force_optimum(seed):
    rng = np.random.default_rng(seed)
    a = sp.csr_matrix((rng.random((7, 11)) < 0.4).astype(float))
    n = int(rng.integers(2, 6))
    # λ small enough that trading coverage against counts matters, so the optimum is not trivial
    conf = kcover.KCoverConfig(b=2, slack_weight=float(rng.choice([0.5, 1.5, 4.0])))
    expected = brute_force(a, n, conf)
    for solver in ("cbc", "highs"):
        conf.solver = solver
        res = kcover.solve(a, n, conf)
        assert len(res.points) == n and res.status == "optimal"
        assert res.objective == pytest.approx(expected), solver
        assert res.objective == pytest.approx(kcover.objective(a, res.points, conf))
    conf.solver = "lp-round"
    res = kcover.solve(a, n, conf)
    assert res.bound <= expected + 1e-9 <= res.objective + 2e-9  # a certified bound and a feasible selection


def test_cbc_and_highs_agree_on_a_larger_instance():
    rng = np.random.default_rng(7)
    a = sp.csr_matrix((rng.random((120, 1500)) < 0.03).astype(float))
    objectives = {}
    for solver in kcover.SOLVERS:
        res = kcover.solve(a, 150, kcover.KCoverConfig(b=4, slack_weight=50.0, solver=solver, time_limit=60))
        objectives[solver] = res.objective
        assert len(np.unique(res.points)) == 150 and res.gap < 1e-3, (solver, res.gap)
    assert objectives["cbc"] == pytest.approx(objectives["highs"])
    assert objectives["lp-round"] >= objectives["highs"] - 1e-6


def test_images_without_points_are_dropped_and_counted():
    a = sp.csr_matrix(np.array([[1, 1, 0], [0, 0, 0], [0, 1, 1]], dtype=float))
    res = kcover.solve(a, 2, kcover.KCoverConfig(b=1, slack_weight=10.0))
    assert res.info["n_images_without_points"] == 1 and res.info["n_images"] == 2
    # counts over the two images that see points: c = (1, 2, 1), q = (1, 0, 1); point 1 and either other
    assert 1 in res.points and res.objective == pytest.approx(1.0)


@pytest.mark.parametrize(
    "a, n, kw, problem",
    [
        (np.zeros((3, 0)), 1, {}, "no visible points"),
        (np.zeros((3, 4)), 1, {}, "no visible points"),
        (np.eye(3), 4, {}, "4 is not in 1..3"),
        (np.eye(3), 0, {}, "0 is not in 1..3"),
        (np.eye(3), 2, {"b": 0}, "must be positive"),
        (np.eye(3), 2, {"slack_weight": -1.0}, "must be positive"),
    ],
)
def test_bad_kcover_inputs(a, n, kw, problem):
    with pytest.raises(InputError, match=problem):
        kcover.solve(sp.csr_matrix(a), n, kcover.KCoverConfig(**kw))


def big_instance():
    rng = np.random.default_rng(3)
    return sp.csr_matrix((rng.random((400, 20000)) < 0.01).astype(float))


@pytest.mark.parametrize("solver", ["cbc", "highs"])
def test_the_clock_is_only_a_safety_stop_that_fails(solver, tmp_path, monkeypatch):
    """The wall clock never cuts a solve off to keep its incumbent: past it the solve fails loudly
    (CBC killed, its files gone). The node limit decides (test below)."""
    import psutil

    a = big_instance()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where CBC's files would be left
    with pytest.raises(kcover.SolverTimeout, match="still solving after 0.05 s, the safety stop") as e:
        kcover.solve(a, 1000, kcover.KCoverConfig(solver=solver, max_nodes=10**6, time_limit=0.05))
    assert not isinstance(e.value, InputError)  # the CLI says "failed", exit 1
    assert list(tmp_path.iterdir()) == []
    assert not [p for p in psutil.Process().children(recursive=True) if p.name() == "cbc"]
    with pytest.raises(InputError, match="--max-nodes: must be 0 or more"):
        kcover.solve(a, 10, kcover.KCoverConfig(solver=solver, max_nodes=-1))


def select_line(graph_dir, out, *extra):
    return [sys.executable, "-m", "dglmapsparse", "select", "--method", "ilp-map", "--graph", str(graph_dir),
            "--n-desired", "400", "--out", str(out), *map(str, extra)]  # fmt: skip


def test_a_limited_solve_gives_the_same_selection_on_a_loaded_single_core(small_graph, tmp_path):
    """ILP(map) on a small slice stops at its node limit (CBC and HiGHS); rerun on one core with
    one thread, beside a process that keeps that core busy, it keeps the same selection. (The runs
    go at once: the loaded ones on the first core, the references on the last.)"""
    env = {**os.environ, "DGLBACKEND": "pytorch"}
    one_thread = {**env, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    cores = sorted(os.sched_getaffinity(0))
    solvers = (("cbc", 20), ("highs", 2))
    hog = subprocess.Popen(["taskset", "-c", str(cores[0]), sys.executable, "-c", "while True: pass"])

    def start(solver, nodes, where, core, run_env):
        out = tmp_path / f"{solver}-{where}.json"
        cmd = ["taskset", "-c", str(core), *select_line(small_graph, out, "--solver", solver, "--max-nodes", nodes)]
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=run_env), out

    try:  # the references together on the last core; the loaded runs one at a time beside the hog
        procs = {(solver, "alone"): start(solver, nodes, "alone", cores[-1], env) for solver, nodes in solvers}
        done = {}
        for solver, nodes in solvers:
            p, out = start(solver, nodes, "loaded", cores[0], one_thread)
            done[solver, "loaded"] = (p.communicate(timeout=600)[1], p.returncode, out)
        done.update({key: (p.communicate(timeout=600)[1], p.returncode, out) for key, (p, out) in procs.items()})
    finally:
        hog.kill()
        hog.wait()
    runs = {}
    for (solver, where), (err, code, out) in done.items():
        nodes = dict(solvers)[solver]
        assert code == 0 and f"{solver} stopped at its {nodes}-node limit" in err, err
        doc = json.loads(out.read_text())
        timed = ("seconds", "build_seconds", "solve_seconds")
        runs[solver, where] = (doc["points"], {k: v for k, v in doc["info"].items() if k not in timed})
    for solver, _ in solvers:
        assert runs[solver, "alone"] == runs[solver, "loaded"], solver
        assert runs[solver, "alone"][1]["status"] == "node limit" and runs[solver, "alone"][1]["gap"] > 0


def test_sigterm_during_an_ilp_leaves_no_solver_and_no_files(small_graph, tmp_path):
    import psutil

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out = tmp_path / "sel.json"
    cmd = select_line(small_graph, out, "--solver", "cbc", "--max-nodes", 10**7)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "DGLBACKEND": "pytorch", "TMPDIR": str(tmp)})  # fmt: skip
    deadline, cbc = time.time() + 300, []
    while not cbc and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
        cbc = [p for p in psutil.Process(proc.pid).children(recursive=True) if p.name() == "cbc"]
    assert cbc, "CBC never started"
    time.sleep(1.0)  # inside the solve
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert err.strip().splitlines() == ["dglmapsparse select: interrupted by SIGTERM; no partial output was kept"]
    assert not cbc[0].is_running() or cbc[0].status() == psutil.STATUS_ZOMBIE
    assert list(tmp.iterdir()) == [] and not out.exists()


def test_select_cli_feeds_sparsify(tiny_graph, synth_tiny, tmp_path):
    map_dir = synth_tiny / "slice0" / "map"
    counts = {}
    for method in ("random", "ilp-map", "ilp-query"):
        out = tmp_path / f"{method}.json"
        result = run_cli("select", "--method", method, "--graph", tiny_graph, "--n-desired", 150, "--out", out)
        assert result.returncode == 0, result.stderr
        sel = sparsify.read_selection(out)
        assert sel.method == method and sel.budget == 150 and len(sel.points) == 150
        if method != "random":
            assert sel.info["status"] == "optimal" and sel.info["gap"] < 1e-6
        sparsify.main(map_dir, out, tmp_path / f"map_{method}")
        counts[method] = json.loads((tmp_path / f"map_{method}" / "sparsify.json").read_text())["n_kpts"]
    # ILP(map) keeps the most observed points, so its map is the largest at a fixed point budget
    assert counts["ilp-map"] > counts["random"]


def test_ilp_map_prefers_observed_points_and_covers_images(tiny_graph):
    from dglmapsparse import graph, select_points

    g, _ = graph.load_graph(tiny_graph)
    conf = kcover.KCoverConfig(b=5, slack_weight=1000.0)
    sel = select_points.select("ilp-map", tiny_graph, 200, conf)
    a = select_points.map_visibility(g)
    covered = np.asarray(a[:, sel.points].sum(axis=1)).ravel()
    assert covered.min() >= 5  # 200 points can give every image its 5
    n_obs = g.nodes["point"].data["n_obs"].numpy()
    assert n_obs[sel.points].mean() > n_obs.mean()


def test_label_writes_labels_into_the_graph_folder(tiny_graph):
    result = run_cli("label", "--graph", tiny_graph, "--n-desired", 100, "--solver", "cbc")
    assert result.returncode == 0, result.stderr
    from dglmapsparse import labels

    label = labels.load_labels(tiny_graph, "train")
    info = json.loads((tiny_graph / "labels_train.json").read_text())
    assert label.sum() == 100 and info["status"] == "optimal" and info["visibility"] == "queries train"
    q = np.load(tiny_graph / "queries_train.npz")
    assert set(np.flatnonzero(label)) <= set(q["point"].tolist())  # only points the queries matched


def test_bad_select_inputs(tiny_graph, tmp_path):
    args = ["select", "--graph", tiny_graph, "--out", tmp_path / "s.json"]
    n_points = G.load_graph(tiny_graph)[0].num_nodes("point")
    for extra, problem in [
        (["--method", "ilp-map", "--n-desired", 10**6], f"is not in 1..{n_points} (the map's points)"),
        (["--method", "ilp-map", "--n-desired", 10, "--b", -3], "--b: must be positive"),
        (["--method", "ilp-query", "--n-desired", 10, "--queries", "val"], "no localized query set 'val'"),
    ]:
        result = run_cli(*args, *extra)
        assert result.returncode == 2 and problem in result.stderr, result.stderr
    result = run_cli("select", "--graph", tmp_path, "--method", "random", "--n-desired", 3, "--out", tmp_path / "x")
    assert result.returncode == 2 and "not a graph folder" in result.stderr
    assert not (tmp_path / "s.json").exists()


def test_a_count_matrix_is_binarized():
    """c counts the images that see a point: a matrix of observation counts (a point seen twice
    in one image) gives the selection and objective of its 0/1 pattern; negative entries are refused."""
    rng = np.random.default_rng(5)
    binary = sp.csr_matrix((rng.random((30, 400)) < 0.1).astype(float))
    counts = binary.multiply(rng.integers(1, 6, size=binary.shape)).tocsr()
    assert counts.max() > 1
    conf = kcover.KCoverConfig(b=4, slack_weight=100.0, solver="highs", time_limit=60)
    ref = kcover.solve(binary, 60, conf)
    res = kcover.solve(counts, 60, conf)
    assert np.array_equal(res.points, ref.points) and res.objective == ref.objective
    assert kcover.objective(counts, ref.points, conf) == ref.objective
    # duplicate (image, point) entries of a COO matrix are summed by scipy: still one image
    coo = sp.coo_matrix((np.ones(2), ([0, 0], [3, 3])), shape=(2, 5))
    assert kcover.binarized(coo).toarray()[0, 3] == 1.0
    with pytest.raises(InputError, match="negative, NaN or infinite"):
        kcover.solve(sp.csr_matrix(-binary.toarray()), 60, conf)


def test_select_without_incumbent_fails_with_exit_code_1(tiny_graph, tmp_path, monkeypatch):
    """A node limit without a feasible selection is a failure (exit 1), not an input error (2)."""
    from dglmapsparse import cli

    def no_solution(a, q, n_desired, conf):
        raise kcover.NoSolution(f"CBC found no feasible selection in {conf.max_nodes} nodes", 0.0, 0.0)

    monkeypatch.setattr(kcover, "_solve_cbc", no_solution)
    out = tmp_path / "s.json"
    code = cli.main(
        ["select", "--method", "ilp-map", "--graph", str(tiny_graph), "--n-desired", "50", "--out", str(out)]
    )
    assert code == 1 and not out.exists()


def test_cbc_failing_is_one_line_and_exit_1(tiny_graph, tmp_path, monkeypatch, capsys):
    """CBC exiting without a solution (PuLP's own call raised PulpSolverError, a traceback past the
    CLI's handler) is one `failed:` line naming its last output, exit 1, no selection written."""
    from dglmapsparse import cli

    def crash(args, log, seconds):
        Path(log).write_text("Coin0001I something\nsegmentation fault\n")
        return 139

    monkeypatch.setattr(kcover, "run_cbc", crash)
    out = tmp_path / "s.json"
    code = cli.main(
        ["select", "--method", "ilp-map", "--graph", str(tiny_graph), "--n-desired", "50", "--out", str(out)]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and not out.exists()
    assert err == ["dglmapsparse select: failed: CBC exited 139 without a solution (segmentation fault)"]
