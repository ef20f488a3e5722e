"""Train the GNN (paper Sec. 3.3-3.4 and 4): sampled image subgraphs, L_BCE + L_KC, AdamW.

Each step takes ``images_per_step`` map images of one slice (the paper: one; ``step_images``
"covisible": an image and the images sharing most points with it), samples their four-hop subgraphs
(``sampler.image_sampler``; with ``point_sums`` none: g1 takes each point's descriptor sum and g2
the kNN table, both saved with the graph, ``model.forward_table``), scores the points they observe
and minimises L_BCE on those of the training area (the slice's K-Cover labels,
``labels_train.npz``) plus L_KC on the images (every map image, training and test areas). An epoch
visits every map image of every training graph once, in a seeded order. After each epoch the
validation slice is scored whole, sparsified at ``val_budget`` points by the paper's selection rule
and its validation queries localized with the fast localizer; the epoch of best validation recall
is kept as ``best.pt``.

Outputs (``--out``): ``checkpoints/epoch_NNN.pt`` after every epoch (weights, optimizer state,
metrics so far), ``best.pt``, ``metrics.json`` and ``training.png``. ``--resume`` continues from
the last checkpoint to the same weights an uninterrupted run reaches: nothing random is drawn
outside the per-epoch seeded image order and the initial weights.

Under ``torchrun --nproc-per-node N`` (``distributed``) the N ranks share each step's images:
``images_per_step`` stays the step's size, so N ranks reach the weights of one process to float
tolerance; rank 0 alone validates and writes.

May import: checkpoint, config, distributed, evaluate, graph, io_utils, labels, localize, losses, model, sampler,
select_points, validation.
"""

import argparse
import contextlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np
import torch

from . import config as config_mod
from .checkpoint import checkpoint_doc, load_checkpoint, model_from_checkpoint, save_checkpoint
from .distributed import all_reduce_sum, barrier, data_parallel, process_group, world
from .graph import load_graph, load_meta, load_scoring_inputs, require_inputs
from .io_utils import InputError, atomic_file, run_lock, to_json
from .labels import load_labels
from .losses import LossConfig, to_torch_sparse, total_loss, training_area
from .model import (
    MapSparsifier,
    ModelConfig,
    blocks_input,
    build,
    check_input_names,
    input_features,
    knn_rows,
    point_inputs,
    scored_points,
)
from .validation import Validation, check_validation_map, validate

logger = logging.getLogger(__name__)

# The study's method names (Table 1 rows) -> the fields they change.
METHODS = {
    "gat-sum": {},
    "gat-mean": {"model": {"g2": "gat-mean"}},
    "graphconv": {"model": {"g2": "graphconv"}},
    "sage": {"model": {"g2": "sage"}},
    "gat-sum-bce-only": {"loss": {"terms": "bce-only"}},
    "gat-sum-kc-only": {"loss": {"terms": "kc-only"}},
    # beyond the paper: each keypoint's map image's day of the year beside its descriptor
    "gat-sum-time": {"model": {"inputs": ["desc", "season"]}},
}


@dataclass
class TrainConfig:
    epochs: int = 20  # paper: 20
    lr: float = 1e-3  # AdamW, the paper's
    betas: Tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.01  # torch's AdamW default (the paper gives none)
    images_per_step: int = 1  # paper: one image per step
    # "random": a step's images are drawn from the slice's shuffled order (the paper's rule at one
    # image). "covisible": a step takes the next image of that order and the images_per_step - 1
    # map images sharing most points with it not yet visited this epoch: their subgraphs overlap,
    # so a step costs less per image (map-side visibility only, as every input)
    step_images: str = "random"
    val_budget: int = 500  # points kept on the validation map
    # > 0: keep instead as many points as fit this fraction of the validation map's kpts (its
    # observations): epochs compared at equal map size, as Table 1 compares methods
    val_kpts_fraction: float = 0.0
    val_threshold: str = "mean"  # a recall key of evaluate.THRESHOLDS, or "mean" of the three
    # the validation localizer's PnP RANSAC (localize.RANSACS); the test evaluations keep pycolmap's
    val_ransac: str = "pycolmap"
    # True: g1 from each point's sum of keypoint descriptors, taken once per map, not from the sampled
    # keypoints at every step, and g2 on the graph's kNN table (model.forward_table): the same
    # equations, 2.7x quicker one-image steps on `dense` (experiments/bench_training.py, docs/gnn.md)
    point_sums: bool = False
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)


def method_config(method, base: Optional[TrainConfig] = None):
    if method not in METHODS:
        raise InputError("--method", f"{method!r}: choose from {', '.join(METHODS)}")
    return config_mod.override(base or TrainConfig(), METHODS[method], f"method {method}")


@dataclass
class SliceData:
    """What a step needs of one training graph."""

    name: str
    g: object
    images_points: object  # scipy CSR (images × points), φ_l of every image
    label: torch.Tensor
    area: torch.Tensor
    sampler: object
    point_sampler: object  # the three hops after g1's, for ``point_sums``
    _point_inputs: dict = field(default_factory=dict, repr=False)

    @classmethod
    def from_graph(cls, name, g, label):
        from .sampler import POINT_HOPS, image_sampler
        from .select_points import map_visibility

        visibility = map_visibility(g)
        area = training_area(visibility, g.nodes["image"].data["split"].numpy())
        return cls(name, g, visibility, label, area, image_sampler(g), image_sampler(g, hops=POINT_HOPS))

    @cached_property
    def scoring(self):
        """The points' descriptor sums and kNN table saved with the graph (``name``'s folder), read
        on the first ``point_sums`` step only."""
        return load_scoring_inputs(self.name)

    @property
    def desc_sum(self):
        return self.scoring["desc_sum"]

    def point_input(self, names):
        """``point_sums``' input: each point's sum of its keypoints' named features (``names``)."""
        names = tuple(names)
        if names not in self._point_inputs:
            self._point_inputs[names] = point_inputs(self.scoring, names, self.name)
        return self._point_inputs[names]

    def without_knn_table(self):
        """The same slice as a graph without a kNN table sees it: ``point_sums`` steps then sample
        DGL's kNN block (the reference ``forward_table`` is tested and timed against)."""
        import dataclasses

        other = dataclasses.replace(self)
        other.scoring, other._point_inputs = {**self.scoring, "knn": None}, self._point_inputs
        return other

    @cached_property
    def covisibility(self):
        """(images × images) sparse counts of the points two map images share."""
        return (self.images_points @ self.images_points.T).tocsr()

    @classmethod
    def load(cls, graph_dir):
        g, _ = load_graph(graph_dir)
        if not (g.nodes["image"].data["split"] == 0).any():
            raise InputError(graph_dir, "no map image is in the training split: build it with --split CAMERA=train")
        return cls.from_graph(str(graph_dir), g, torch.from_numpy(load_labels(graph_dir).astype(np.float32)))


def step_loss(model, data: SliceData, images, conf: TrainConfig, sample_seed=0, part=None):
    """(L, L_BCE, L_KC) of the subgraphs of ``images`` (map image ids of ``data``). ``part``:
    (rank, ranks) of a distributed step, whose loss is then this rank's part of that step's loss
    on its share of ``images`` (``model``: the ``distributed.data_parallel`` one)."""
    from .sampler import sample_blocks

    weight = n_images = None
    if part is not None:
        images, weight, n_images = _rank_part(data, images, *part)
        if len(images) == 0:
            zero = model(None)
            return zero, zero.detach(), zero.detach()
    seeds = {"image": torch.as_tensor(images, dtype=data.g.idtype)}
    if conf.point_sums and data.scoring["knn"] is not None:
        # the kNN block as rows of the graph's kNN table: no sampling, no DGL kernels (forward_table)
        points = np.unique(data.images_points[np.asarray(images)].indices)
        sources, nbr, dst = knn_rows(data.scoring["knn"], points)
        s = _forward(model, "forward_table", data.point_input(conf.model.inputs)[sources], nbr, dst)
    elif conf.point_sums:
        import dgl

        knn_block = sample_blocks(data.point_sampler, data.g, seeds, sample_seed)[0]
        s = _forward(
            model, "forward_sums", knn_block,
            data.point_input(conf.model.inputs)[knn_block.srcnodes["point"].data[dgl.NID]],
        )  # fmt: skip
        points = knn_block.dstnodes["point"].data[dgl.NID].numpy()
    else:
        blocks = sample_blocks(data.sampler, data.g, seeds, sample_seed)
        blocks = blocks[:2]  # g1 and g2; the last two hops only reach the seed images
        s = _forward(model, "forward", blocks, blocks_input(data.g, blocks, conf.model.inputs))
        points = scored_points(blocks).numpy()
    phi = to_torch_sparse(data.images_points[np.asarray(images)][:, points])
    if weight is not None:
        weight = torch.from_numpy(weight[points].astype(np.float32))
    return total_loss(s, data.label[points], data.area[points], phi, conf.loss, weight, n_images)


def _forward(model, method, *args):
    """A plain model's ``method``, or the same through DistributedDataParallel's one ``forward``."""
    return getattr(model, method)(*args) if isinstance(model, MapSparsifier) else model(method, *args)


def _rank_part(data: SliceData, images, rank, ranks):
    """This rank's share of a step's ``images``, each point's BCE weight (1 / (the ranks whose
    share observes it × the step's training-area points)), and the step's image count: the ranks'
    losses then sum to the one-process loss of the whole step, points shared by two ranks once."""
    from .distributed import multiplicity, share

    parts = [share(images, r, ranks) for r in range(ranks)]
    points = [np.unique(data.images_points[p].indices) for p in parts]
    count = multiplicity(points, data.images_points.shape[1])
    in_area = int(data.area.numpy()[np.unique(np.concatenate(points))].sum())
    weight = np.zeros(len(count))
    seen = count > 0
    weight[seen] = 1.0 / (count[seen] * max(in_area, 1))
    return parts[rank], weight, len(images)


STEP_IMAGES = ("random", "covisible")  # TrainConfig.step_images


def covisible_groups(covisibility, order, size):
    """``order`` cut into groups of up to ``size`` images: each group is the next unvisited image
    of ``order`` and the ``size - 1`` unvisited images that share most points with it (ties: the
    lower id), fewer where fewer share any."""
    visited = np.zeros(covisibility.shape[0], bool)
    groups = []
    for i in order:
        if visited[i]:
            continue
        row = covisibility.getrow(i)
        free = ~visited[row.indices] & (row.indices != i)
        cand, shared = row.indices[free], row.data[free]
        group = [i, *cand[np.lexsort((cand, -shared))[: size - 1]]]
        visited[group] = True
        groups.append(np.asarray(group))
    return groups


def epoch_batches(slices: List[SliceData], epoch, seed, per_step, step_images="random"):
    """Seeded (slice index, image ids, sampler seed) batches covering every map image of every slice once."""
    rng = np.random.default_rng([seed, epoch])
    batches = []
    for k, d in enumerate(slices):
        order = rng.permutation(d.g.num_nodes("image"))
        if step_images == "covisible":
            batches += [(k, group) for group in covisible_groups(d.covisibility, order, per_step)]
        else:
            batches += [(k, order[i : i + per_step]) for i in range(0, len(order), per_step)]
    sample_seeds = rng.integers(0, 2**31, len(batches))
    return [(*batches[i], int(s)) for i, s in zip(rng.permutation(len(batches)), sample_seeds)]


def _resumable(conf_dict):
    """The config fields a resumed run must share with the interrupted one (all but epochs; a field
    newer than the checkpoint counts at its default)."""
    return {k: v for k, v in {**asdict(TrainConfig()), **conf_dict}.items() if k != "epochs"}


def _last_checkpoint(out):
    found = sorted((Path(out) / "checkpoints").glob("epoch_*.pt"))
    return found[-1] if found else None


def main(graphs, out, val: Validation, conf: Optional[TrainConfig] = None, seed=0, resume=False, progress=True):
    """Train on ``graphs`` (graph folders with labels), validate on ``val``; returns the metrics."""
    from tqdm import tqdm

    conf = conf or TrainConfig()
    out = Path(out)
    if conf.epochs < 1 or conf.images_per_step < 1 or conf.val_budget < 1:
        raise InputError("--config", "epochs, images_per_step and val_budget must be at least 1")
    if conf.step_images not in STEP_IMAGES:
        raise InputError("--config", f"step_images {conf.step_images!r}: one of {', '.join(STEP_IMAGES)}")
    if not 0 <= conf.val_kpts_fraction <= 1:
        raise InputError("--config", f"val_kpts_fraction {conf.val_kpts_fraction}: give a fraction in [0, 1]")
    from .evaluate import THRESHOLDS

    if conf.val_threshold not in (*THRESHOLDS, "mean"):
        raise InputError("--config", f"val_threshold {conf.val_threshold!r}: one of {', '.join(THRESHOLDS)} or mean")
    from .localize import RANSACS

    if conf.val_ransac not in RANSACS:
        raise InputError("--config", f"val_ransac {conf.val_ransac!r}: one of {', '.join(RANSACS)}")
    names = check_input_names(conf.model.inputs, "--config model.inputs")
    for graph_dir in (*graphs, val.graph):
        require_inputs(graph_dir, names)
    slices = [SliceData.load(p) for p in graphs]
    in_width = int(slices[0].g.nodes["keypoint"].data["desc"].shape[1])
    for d in slices[1:]:
        if d.g.nodes["keypoint"].data["desc"].shape[1] != in_width:
            raise InputError(d.name, f"descriptors of another size than {slices[0].name}'s {in_width}")
    in_width = int(input_features(slices[0].g, slice(0, 1), names).shape[1])  # the descriptors + any season
    val_inputs = load_scoring_inputs(val.graph)
    check_validation_map(val)
    n_obs = None
    if conf.val_kpts_fraction > 0:
        from .select_points import map_visibility

        n_obs = np.asarray(map_visibility(load_graph(val.graph)[0]).sum(axis=0)).ravel()
    model = build(in_width, conf.model, seed)
    opt = torch.optim.AdamW(model.parameters(), lr=conf.lr, betas=tuple(conf.betas), weight_decay=conf.weight_decay)
    rank, ranks = world()
    if ranks > 1 and conf.images_per_step < ranks:
        raise InputError("--config", f"images_per_step {conf.images_per_step}: {ranks} ranks share each step's "
                                     f"images, so give at least {ranks}")  # fmt: skip
    lead = rank == 0  # rank 0 alone writes, validates and prints
    # two trainings into one folder would mix checkpoints
    with process_group(), run_lock(out, "training folder") if lead else contextlib.nullcontext():
        metrics, best, start = [], None, 0
        last = _last_checkpoint(out) if resume else None
        if last is not None:
            doc = load_checkpoint(last)
            if _resumable(doc["config"]) != _resumable(asdict(conf)) or doc["seed"] != seed:
                raise InputError(last, "was written with another config or seed: not resuming it")
            model.load_state_dict(doc["model"])
            opt.load_state_dict(doc["optimizer"])
            metrics, best, start = doc["metrics"], doc["best"], doc["epoch"] + 1
            if lead:
                print(f"{out}: resuming after epoch {doc['epoch']}")
        elif not resume and out.is_dir() and any(p.name != ".lock" for p in out.iterdir()):
            raise InputError(out, "holds an earlier run: pass --resume to continue it, or choose another --out")
        barrier()  # every rank has read the folder before rank 0 writes to it
        if lead:
            run = dict(config=asdict(conf), seed=seed, ranks=ranks, graphs=list(map(str, graphs)), val=asdict(val))
            (out / "config.json").write_text(json.dumps(run, indent=1) + "\n")
        step_model, part = (data_parallel(model), (rank, ranks)) if ranks > 1 else (model, None)
        for epoch in range(start, conf.epochs):
            t0 = time.perf_counter()
            model.train()
            batches = epoch_batches(slices, epoch, seed, conf.images_per_step, conf.step_images)
            sums = np.zeros(3)
            bar = tqdm(batches, desc=f"epoch {epoch + 1}/{conf.epochs}", disable=not (progress and lead), leave=False)
            for k, images, sample_seed in bar:
                loss, l_bce, l_kc = step_loss(step_model, slices[k], images, conf, sample_seed, part)
                opt.zero_grad()
                # DDP averages the ranks' gradients, and the step's gradient is their parts' sum
                (loss if part is None else loss * ranks).backward()
                opt.step()
                sums += [float(loss), float(l_bce), float(l_kc)]
                if part is None:  # a rank's part of the loss would read as the step's
                    bar.set_postfix(L=f"{float(loss):.3f}", bce=f"{float(l_bce):.3f}", kc=f"{float(l_kc):.2f}")
            if part is not None:
                sums = np.array(all_reduce_sum(list(sums)))
            train_s = time.perf_counter() - t0
            if not lead:
                continue
            v = validate(model, val_inputs, val, conf, seed, n_obs)
            mean = sums / len(batches)
            val_s = time.perf_counter() - t0 - train_s
            row = dict(epoch=epoch, loss=mean[0], bce=mean[1], kc=mean[2], train_seconds=round(train_s, 2),
                       val_seconds=round(val_s, 2), **{f"val_{k}": x for k, x in v.items()})  # fmt: skip
            metrics.append(row)
            score = v["recall"][conf.val_threshold]
            if best is None or score > best["score"]:
                best = dict(epoch=epoch, score=score)
                save_checkpoint(checkpoint_doc(model, opt, epoch, metrics, conf, seed, in_width, best), out / "best.pt")
            ckpt = out / "checkpoints" / f"epoch_{epoch:03d}.pt"
            save_checkpoint(checkpoint_doc(model, opt, epoch, metrics, conf, seed, in_width, best), ckpt)
            write_metrics(out, metrics, best)
            print(
                f"epoch {epoch + 1}/{conf.epochs}: L {mean[0]:.4f} (bce {mean[1]:.4f}, kc {mean[2]:.3f}), "
                f"val recall {' / '.join(f'{x:.3f}' for x in v['recall'].values())} at {v['n_kpts']} kpts"
                f" ({v['n_points']} points), "
                f"{v['n_above']} points > 0.1, {train_s:.1f} s + {val_s:.1f} s",
                flush=True,  # a pipe (tee, a driver watching the run) sees each epoch as it ends
            )
        barrier()  # the other ranks wait for rank 0's last validation and checkpoint
        # DDP's reducer holds the process group: freed here, before ``process_group`` tears it down
        del step_model
        return (metrics, best) if lead else (None, None)


def write_metrics(out, metrics, best):
    with atomic_file(out / "metrics.json") as tmp:
        tmp.write_text(to_json(dict(best=best, epochs=metrics), indent=1) + "\n")
    plot(metrics, out / "training.png")


def plot(metrics, png):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [m["epoch"] + 1 for m in metrics]
    fig, ax = plt.subplots(1, 3, figsize=(14, 3.6))
    ax[0].plot(ep, [m["bce"] for m in metrics], "o-")
    ax[0].set_title("L_BCE (training area)")
    ax[1].plot(ep, [m["kc"] for m in metrics], "o-", c="C1")
    ax[1].set_title("L_KC (per image)")
    for key in metrics[0]["val_recall"]:
        ax[2].plot(ep, [m["val_recall"][key] for m in metrics], "o-", label=key)
    ax[2].set_title("validation recall")
    ax[2].legend(fontsize=8)
    for a in ax:
        a.set_xlabel("epoch")
        a.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_file(png) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--graph", action="append", required=True, help="training graph folder with labels (repeat)")
    parser.add_argument("--val-graph", required=True, help="validation slice's graph folder")
    parser.add_argument("--val-map", help="validation map kapture (default: the one the graph was built from)")
    parser.add_argument("--val-query", required=True, help="validation query kapture (with ground truth)")
    parser.add_argument("--val-pairs", required=True, help="validation query-map pairs")
    parser.add_argument("--val-sensors", help="comma-separated query cameras to validate on (e.g. cam1)")
    parser.add_argument("--method", default="gat-sum", help=f"one of {', '.join(METHODS)}")
    parser.add_argument("--config", help="JSON file of TrainConfig fields to change")
    parser.add_argument("--epochs", type=int, help="override the config's epochs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="training folder")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")


def run(args):
    conf = method_config(args.method)
    if args.config:
        conf = config_mod.override(conf, config_mod.read_json(args.config), args.config)
    if args.epochs is not None:
        conf = config_mod.override(conf, {"epochs": args.epochs}, "--epochs")
    meta = load_meta(args.val_graph)
    sensors = args.val_sensors.split(",") if args.val_sensors else None
    val = Validation(args.val_graph, args.val_map or meta["map"], args.val_query, args.val_pairs, sensors)
    main(args.graph, args.out, val, conf, args.seed, args.resume)


__all__ = ["METHODS", "TrainConfig", "main", "method_config", "model_from_checkpoint"]
