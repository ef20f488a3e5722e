"""What is equal across machines and thread counts (docs/reliability.md): the quick study rerun on
one core, one thread, beside a process that keeps that core busy, gives the same baseline and
label records as a normal run, and GNN rows within the stated tolerance."""

import json
import os
import subprocess
import sys

import numpy as np
import torch
from conftest import ROOT
from test_experiment import comparable, run_cmd

BASELINES = ("full", "random", "ilp-map", "ilp-query")
# docs/reliability.md: a GNN row's recall may move by this much where torch's kernels sum in
# another order (another thread count or CPU); on the kernels measured here they were bit-equal
GNN_RECALL_TOLERANCE = 0.05
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def labels(run):
    folder = run / "graphs" / "slice0"
    with np.load(folder / "labels_train.npz") as z:
        label = z["label"]
    info = json.loads((folder / "labels_train.json").read_text())
    return label, {k: v for k, v in info.items() if not k.endswith("seconds")}


def test_the_quick_study_on_one_loaded_core_gives_the_same_records(tmp_path):
    args = ("--quick", "--methods", "random,ilp-map,ilp-query,gat-sum", "--budgets", "5,20,100")
    core = str(min(os.sched_getaffinity(0)))
    hog = subprocess.Popen(["taskset", "-c", core, sys.executable, "-c", "while True: pass"])
    try:  # both at once: the normal run as a user starts it, the other on the hog's core, one thread
        cmd = [
            sys.executable,
            str(ROOT / "experiments" / "run_experiment.py"),
            "--out",
            str(tmp_path / "loaded"),
            *args,
        ]
        loaded = subprocess.Popen(["taskset", "-c", core, *cmd], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, env={**os.environ, **ONE_THREAD})  # fmt: skip
        normal = run_cmd(tmp_path / "normal", *args)
        loaded_err = loaded.communicate(timeout=2400)[1]
    finally:
        hog.kill()
        hog.wait()
    assert normal.returncode == 0, normal.stderr[-3000:]
    assert loaded.returncode == 0, loaded_err[-3000:]
    runs = [json.loads((tmp_path / name / "results.json").read_text()) for name in ("normal", "loaded")]
    base = [comparable([r for r in records if r["method"] in BASELINES]) for records in runs]
    assert base[0] == base[1] and len(base[0]) == 1 + 3 * 3  # bit-equal: every field but times and folders
    (label_a, info_a), (label_b, info_b) = labels(tmp_path / "normal"), labels(tmp_path / "loaded")
    assert np.array_equal(label_a, label_b) and info_a == info_b
    gnn = [{(r["slice"], r["budget"]): r for r in records if r["method"] == "gat-sum"} for records in runs]
    assert gnn[0].keys() == gnn[1].keys() and len(gnn[0]) == 3
    for key, r in gnn[0].items():
        for threshold, value in r["recall"].items():
            assert abs(value - gnn[1][key]["recall"][threshold]) <= GNN_RECALL_TOLERANCE, (key, threshold)
    # on this machine's kernels the trainings are bit-equal too (reported, not required elsewhere)
    weights = [torch.load(tmp_path / name / "train" / "gat-sum-s0" / "best.pt", weights_only=False)["model"]
               for name in ("normal", "loaded")]  # fmt: skip
    equal = all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    print(f"gat-sum seed 0 weights on one loaded core {'equal' if equal else 'differ from'} a normal run's")
