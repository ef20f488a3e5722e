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

May import: checkpoint, config, evaluate, graph, io_utils, kapture_io, labels, localize, losses, model, sampler, score,
select_points, sparsify.
"""

import argparse
import contextlib
import io
import json
import logging
import tempfile
import time
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np
import torch

from . import config as config_mod
from .checkpoint import checkpoint_doc, load_checkpoint, model_from_checkpoint, save_checkpoint
from .graph import load_graph, load_meta, load_scoring_inputs, require_inputs
from .io_utils import InputError, atomic_file, run_lock, to_json
from .labels import load_labels
from .losses import LossConfig, to_torch_sparse, total_loss, training_area
from .model import (
    ModelConfig,
    blocks_input,
    build,
    check_input_names,
    input_features,
    knn_rows,
    point_inputs,
    scored_points,
)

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


def step_loss(model, data: SliceData, images, conf: TrainConfig, sample_seed=0):
    """(L, L_BCE, L_KC) of the subgraphs of ``images`` (map image ids of ``data``)."""
    from .sampler import sample_blocks

    seeds = {"image": torch.as_tensor(images, dtype=data.g.idtype)}
    if conf.point_sums and data.scoring["knn"] is not None:
        # the kNN block as rows of the graph's kNN table: no sampling, no DGL kernels (forward_table)
        points = np.unique(data.images_points[np.asarray(images)].indices)
        sources, nbr, dst = knn_rows(data.scoring["knn"], points)
        s = model.forward_table(data.point_input(conf.model.inputs)[sources], nbr, dst)
    elif conf.point_sums:
        import dgl

        knn_block = sample_blocks(data.point_sampler, data.g, seeds, sample_seed)[0]
        s = model.forward_sums(
            knn_block, data.point_input(conf.model.inputs)[knn_block.srcnodes["point"].data[dgl.NID]]
        )
        points = knn_block.dstnodes["point"].data[dgl.NID].numpy()
    else:
        blocks = sample_blocks(data.sampler, data.g, seeds, sample_seed)
        blocks = blocks[:2]  # g1 and g2; the last two hops only reach the seed images
        s = model(blocks, blocks_input(data.g, blocks, conf.model.inputs))
        points = scored_points(blocks).numpy()
    phi = to_torch_sparse(data.images_points[np.asarray(images)][:, points])
    return total_loss(s, data.label[points], data.area[points], phi, conf.loss)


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


@dataclass
class Validation:
    graph: str
    map: str
    query: str
    pairs: str
    sensors: Optional[List[str]] = None


def validate(model, inputs, val: Validation, conf: TrainConfig, seed, n_obs=None):
    """Recall of the validation queries on the validation map sparsified by the model's scores
    (``n_obs``: observations per point, for ``val_kpts_fraction``)."""
    from . import evaluate, sparsify
    from .localize import LocalizeConfig
    from .score import score_inputs
    from .select_points import gnn_selection, points_for_kpts

    scores = score_inputs(model, inputs)
    n = min(conf.val_budget, len(scores))
    if conf.val_kpts_fraction > 0:
        n = points_for_kpts(scores, n_obs, conf.val_kpts_fraction * n_obs.sum(), seed)
    sel = gnn_selection(scores, n, seed)
    # the stages' own one-line reports would break the progress output
    with tempfile.TemporaryDirectory(prefix="dglmapsparse-val-") as tmp, contextlib.redirect_stdout(io.StringIO()):
        tmp = Path(tmp)
        sparsify.write_selection(tmp / "selection.json", sel)
        sparsify.main(val.map, tmp / "selection.json", tmp / "map")
        rec = evaluate.main(
            tmp / "map", val.query, val.pairs, tmp / "eval", conf=LocalizeConfig(ransac=conf.val_ransac),
            sensors=val.sensors,
        )  # fmt: skip
    recall = dict(rec["recall"])
    recall["mean"] = float(np.mean(list(recall.values())))
    return dict(recall=recall, n_kpts=rec["n_kpts"], n_points=n, n_above=int((scores > 0.1).sum()))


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
    _check_validation_map(val)
    n_obs = None
    if conf.val_kpts_fraction > 0:
        from .select_points import map_visibility

        n_obs = np.asarray(map_visibility(load_graph(val.graph)[0]).sum(axis=0)).ravel()
    model = build(in_width, conf.model, seed)
    opt = torch.optim.AdamW(model.parameters(), lr=conf.lr, betas=tuple(conf.betas), weight_decay=conf.weight_decay)
    with run_lock(out, "training folder"):  # two trainings into one folder would mix checkpoints
        metrics, best, start = [], None, 0
        last = _last_checkpoint(out) if resume else None
        if last is not None:
            doc = load_checkpoint(last)
            if _resumable(doc["config"]) != _resumable(asdict(conf)) or doc["seed"] != seed:
                raise InputError(last, "was written with another config or seed: not resuming it")
            model.load_state_dict(doc["model"])
            opt.load_state_dict(doc["optimizer"])
            metrics, best, start = doc["metrics"], doc["best"], doc["epoch"] + 1
            print(f"{out}: resuming after epoch {doc['epoch']}")
        elif not resume and any(p.name != ".lock" for p in out.iterdir()):
            raise InputError(out, "holds an earlier run: pass --resume to continue it, or choose another --out")
        (out / "config.json").write_text(json.dumps(dict(config=asdict(conf), seed=seed, graphs=list(map(str, graphs)),
                                                         val=asdict(val)), indent=1) + "\n")  # fmt: skip
        for epoch in range(start, conf.epochs):
            t0 = time.perf_counter()
            model.train()
            batches = epoch_batches(slices, epoch, seed, conf.images_per_step, conf.step_images)
            sums = np.zeros(3)
            bar = tqdm(batches, desc=f"epoch {epoch + 1}/{conf.epochs}", disable=not progress, leave=False)
            for k, images, sample_seed in bar:
                loss, l_bce, l_kc = step_loss(model, slices[k], images, conf, sample_seed)
                opt.zero_grad()
                loss.backward()
                opt.step()
                sums += [float(loss), float(l_bce), float(l_kc)]
                bar.set_postfix(L=f"{float(loss):.3f}", bce=f"{float(l_bce):.3f}", kc=f"{float(l_kc):.2f}")
            train_s = time.perf_counter() - t0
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
                f"{v['n_above']} points > 0.1, {train_s:.1f} s + {val_s:.1f} s"
            )
        return metrics, best


def _check_validation_map(val: Validation):
    """The validation map must be the one its graph was built from: the scores of one map's
    points would select another map's points by id, and validate nothing."""
    from .io_utils import map_fingerprint
    from .kapture_io import read_map_kapture

    expected = load_meta(val.graph).get("map_fingerprint")
    if expected and map_fingerprint(read_map_kapture(val.map)[2]) != expected:
        raise InputError(val.map, f"is not the map of the validation graph {val.graph} (its points differ)")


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
