"""Seconds per trained image: g1 from sampled keypoints or from point sums (kNN block or table), co-visible steps.

    python experiments/bench_training.py --graph RUN/graphs/slice1 [--images 100] [--images-per-step 1]
                                         [--covisible 8] [--method gat-sum]

Four ways through the same images of one labelled graph folder (``run_experiment.py`` writes
them under ``graphs/``), each doing what a training step does (sample, forward, L_BCE + L_KC,
backward, AdamW): ``images-per-step`` images of the epoch's random order with g1 from the
sampled keypoints (``point_sums`` False), the same steps from the points' sums (True) through
DGL's sampled kNN block (what a graph without a kNN table gets) and through the graph's kNN table
(``model.forward_table``, what training uses), and from the sums in steps of ``--covisible``
co-visible images (``step_images`` "covisible"). The arms alternate in rounds of about ten steps'
images, so that whatever else the machine is doing weighs on all alike; the ratios are the numbers
to keep.

May import: dglmapsparse.
"""

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from dglmapsparse import model, train


def time_images(data, conf, batches, seed=0):
    """Seconds per image over ``batches`` (arrays of image ids), a fresh model and optimizer."""
    net = model.build(int(data.g.nodes["keypoint"].data["desc"].shape[1]), conf.model, seed)
    opt = torch.optim.AdamW(net.parameters(), lr=conf.lr)
    t0 = time.perf_counter()
    for images in batches:
        loss, _, _ = train.step_loss(net, data, images, conf)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return (time.perf_counter() - t0) / sum(map(len, batches))


def main(graph, images=100, images_per_step=1, covisible=8, method="gat-sum", seed=0):
    data = train.SliceData.load(graph)
    no_table = data.without_knn_table()
    base = train.method_config(method)
    arms = {
        f"g1 from keypoints, {images_per_step} image(s) per step": ({"point_sums": False}, images_per_step, data),
        f"g1 from point sums, DGL's kNN block, {images_per_step} image(s) per step": (
            {"point_sums": True}, images_per_step, no_table),
        f"g1 from point sums, kNN table, {images_per_step} image(s) per step": (
            {"point_sums": True}, images_per_step, data),
        f"g1 from point sums, kNN table, {covisible} co-visible images per step": (
            {"point_sums": True, "step_images": "covisible"}, covisible, data),
    }  # fmt: skip
    plans = {}  # arm -> (its config, its steps' image ids, about ``images`` images in all, its data)
    for name, (changes, per_step, d) in arms.items():
        conf = train.config_mod.override(base, {**changes, "images_per_step": per_step}, "bench")
        batches = [b[1] for b in train.epoch_batches([data], 0, seed, per_step, conf.step_images)]
        take = np.cumsum([len(b) for b in batches]) <= images
        plans[name] = conf, batches[: max(1, int(take.sum()))], d
    times = {name: [] for name in plans}
    for r in range(10):  # ten rounds, each a tenth of every arm's steps
        for name, (conf, batches, d) in plans.items():
            part = np.array_split(np.arange(len(batches)), 10)[r]
            if len(part):
                times[name].append(time_images(d, conf, [batches[i] for i in part]))
    per_image = {k: float(np.mean(v)) for k, v in times.items()}
    print(
        f"{graph}: {data.g.num_nodes('image')} images, {data.g.num_nodes('keypoint')} keypoints, "
        f"{data.g.num_nodes('point')} points; about {images} images per arm, {method}, "
        f"{torch.get_num_threads()} threads"
    )
    first = next(iter(per_image.values()))
    for name, t in per_image.items():
        print(f"  {name}: {t * 1e3:.0f} ms per image ({first / t:.2f}x)")
    return per_image


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--graph", type=Path, required=True, help="a graph folder with training labels")
    parser.add_argument("--images", type=int, default=100, help="images per arm")
    parser.add_argument("--images-per-step", type=int, default=1)
    parser.add_argument("--covisible", type=int, default=8, help="images per co-visible step")
    parser.add_argument("--method", default="gat-sum", choices=sorted(train.METHODS))
    a = parser.parse_args()
    main(a.graph, a.images, a.images_per_step, a.covisible, a.method)
