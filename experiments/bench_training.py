"""Seconds per training step: g1 from the sampled keypoints against g1 from the points' sums.

    python experiments/bench_training.py --graph RUN/graphs/slice1 [--steps 100] [--images-per-step 1]
                                         [--method gat-sum]

Both paths (``TrainConfig.point_sums`` False / True) take the same images of one labelled graph
folder (``run_experiment.py`` writes them under ``graphs/``) and do what a training step does:
sample, forward, L_BCE + L_KC, backward, AdamW. The two alternate in rounds of ten steps, so
that whatever else the machine is doing weighs on both alike; the ratio is the number to keep.

May import: dglmapsparse.
"""

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from dglmapsparse import model, train


def time_steps(data, conf, batches, seed=0):
    """Seconds per step over ``batches`` (lists of image ids), a fresh model and optimizer."""
    net = model.build(int(data.g.nodes["keypoint"].data["desc"].shape[1]), conf.model, seed)
    opt = torch.optim.AdamW(net.parameters(), lr=conf.lr)
    t0 = time.perf_counter()
    for images in batches:
        loss, _, _ = train.step_loss(net, data, images, conf)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return (time.perf_counter() - t0) / len(batches)


def main(graph, steps=100, images_per_step=1, method="gat-sum", seed=0):
    data = train.SliceData.load(graph)
    rng = np.random.default_rng(seed)
    n = data.g.num_nodes("image")
    batches = [rng.choice(n, images_per_step, replace=False) for _ in range(steps)]
    confs = {
        k: train.config_mod.override(train.method_config(method), {"point_sums": k}, "bench") for k in (False, True)
    }
    times = {False: [], True: []}
    for r in range(0, steps, 10):
        for k in (False, True):
            times[k].append(time_steps(data, confs[k], batches[r : r + 10]))
    per_step = {k: float(np.mean(v)) for k, v in times.items()}
    print(
        f"{graph}: {data.g.num_nodes('image')} images, {data.g.num_nodes('keypoint')} keypoints, "
        f"{data.g.num_nodes('point')} points; {steps} steps of {images_per_step} image(s), {method}, "
        f"{torch.get_num_threads()} threads"
    )
    print(f"  g1 from keypoints:   {per_step[False] * 1e3:.0f} ms per step")
    print(f"  g1 from point sums:  {per_step[True] * 1e3:.0f} ms per step")
    print(f"  ratio {per_step[False] / per_step[True]:.2f}x")
    return per_step


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--graph", type=Path, required=True, help="a graph folder with training labels")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--images-per-step", type=int, default=1)
    parser.add_argument("--method", default="gat-sum", choices=sorted(train.METHODS))
    a = parser.parse_args()
    main(a.graph, a.steps, a.images_per_step, a.method)
