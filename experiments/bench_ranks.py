"""Training on 1 and on N ranks (``torchrun``): seconds per epoch's steps, and the weights' difference.

    python experiments/bench_ranks.py --run RUN [--ranks 2] [--epochs 1] [--method gat-sum] [--out DIR]

Trains ``--method`` with the study's settings (``gnn_study.study_config``: on ``small``, 128
images per step) on the run folder's training graphs (``RUN/graphs``, as ``run_experiment.py``
leaves them), validating on its validation slice, once as one process (``dglmapsparse train``)
and once under ``torchrun --standalone --nproc-per-node N``; both are given one torch thread per
process, so that N ranks use N cores where one process uses one. Prints the markdown rows:
seconds of training steps per epoch (``metrics.json``'s ``train_seconds``, validation apart),
the whole command's wall time, and the largest weight difference after the last epoch.

May import: dglmapsparse, gnn_study.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import torch
from gnn_study import study_config, validation

from dglmapsparse import train


def train_command(run, folder, val, config, epochs, seed):
    graphs = sorted(p for p in (run / "graphs").iterdir() if (p / "labels_train.npz").is_file())
    args = [a for g in graphs for a in ("--graph", str(g))]
    args += ["--val-graph", val.graph, "--val-map", val.map, "--val-query", val.query, "--val-pairs", val.pairs]
    args += ["--val-sensors", ",".join(val.sensors), "--config", str(config), "--epochs", str(epochs)]
    return [*args, "--seed", str(seed), "--out", str(folder)]


def main(run, ranks=2, epochs=1, method="gat-sum", seed=0, out=None):
    run = Path(run)
    world = run / "world"
    slices = sorted(json.loads((world / "world.json").read_text())["slices"])
    val = validation(run, world, slices, slices[0] if len(slices) > 1 else None)
    out = Path(out or tempfile.mkdtemp(prefix="bench-ranks-"))
    out.mkdir(parents=True, exist_ok=True)
    config = out / "config.json"
    config.write_text(json.dumps(asdict(study_config(method))))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "DGLBACKEND": "pytorch"}
    rows = {}
    for n in (1, ranks):
        folder = out / f"ranks-{n}"
        launcher = [sys.executable, "-m", "dglmapsparse"] if n == 1 else [
            sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(n), "-m",
            "dglmapsparse",
        ]  # fmt: skip
        t0 = time.perf_counter()
        subprocess.run([*launcher, "train", *train_command(run, folder, val, config, epochs, seed)], check=True,
                       env=env, stdout=subprocess.DEVNULL)  # fmt: skip
        wall = time.perf_counter() - t0
        metrics = json.loads((folder / "metrics.json").read_text())["epochs"]
        rows[n] = dict(wall=wall, train=[m["train_seconds"] for m in metrics], val=[m["val_seconds"] for m in metrics])
    last = f"epoch_{epochs - 1:03d}.pt"
    one, many = (train.load_checkpoint(out / f"ranks-{n}" / "checkpoints" / last)["model"] for n in (1, ranks))
    diff = max(float((one[k] - many[k]).abs().max()) for k in one)
    print(f"| ranks | steps s per epoch | validation s per epoch | wall s ({epochs} epoch(s)) |")
    print("|---|---|---|---|")
    for n, r in rows.items():
        steps = " / ".join(f"{x:.1f}" for x in r["train"])
        print(f"| {n} | {steps} | {' / '.join(f'{x:.1f}' for x in r['val'])} | {r['wall']:.0f} |")
    speedup = sum(rows[1]["train"]) / sum(rows[ranks]["train"])
    print(f"\n{ranks} ranks' steps: {speedup:.2f}x quicker; largest weight difference after epoch {epochs}: {diff:.1e}")
    return rows, diff


if __name__ == "__main__":
    torch.set_num_threads(1)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="a run folder of run_experiment.py (graphs with labels)")
    parser.add_argument("--ranks", type=int, default=2)
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--method", default="gat-sum")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="folder for the two trainings (default: a new temporary one)")
    a = parser.parse_args()
    main(a.run, a.ranks, a.epochs, a.method, a.seed, a.out)
