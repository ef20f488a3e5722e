"""Score every point of a map with a trained GNN (paper Sec. 3.4), in one pass (``--device``: the
CPU, or a GPU where torch sees one).

``dglmapsparse score --graph G --checkpoint C --out SCORES.npz`` runs the model over the whole
map at once (``model.score_points``: g1 on each point's descriptor sum, g2 as one sparse product over
the kNN table, both saved with the graph), which gives each point the score the per-image subgraph
path and ``forward`` give it (tested to 1e-5). Writes ``SCORES.npz``
(``score``: float32 per point, plus the map's point count and the checkpoint it came from) and
``SCORES.png``, the score histogram (the paper finds it close to binary).

May import: checkpoint, devices, graph, io_utils, model.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from .checkpoint import model_from_checkpoint
from .devices import DEVICES, resolve_device
from .graph import load_meta, load_scoring_inputs, require_inputs
from .io_utils import InputError, atomic_file, to_json

SCORES_FORMAT = "dglmapsparse-scores/1"


def score_inputs(model, inputs, checkpoint="--checkpoint", device="cpu", graph="--graph"):
    """Every point's score from a map's ``scoring_inputs`` (see ``graph.load_scoring_inputs``), on
    ``device``; ``checkpoint`` and ``graph`` name the model's file and the map's folder in errors."""
    from .model import point_inputs, score_points

    x = point_inputs(inputs, model.conf.inputs, graph)
    n_points, width = x.shape
    if n_points == 0:
        raise InputError(graph, "the map has no points to score")
    if width != model.in_width:
        names = "+".join(model.conf.inputs)
        raise InputError(checkpoint, f"a model of {model.in_width}-D inputs ({names}); this map's are {width}-D")
    if inputs["knn"] is None:
        raise InputError(graph, "its kNN relation has not k+1 in-edges per point: rebuild it with `graph`")
    return score_points(model, x, inputs["knn"], device=device)


def write_scores(out, scores, info):
    out = Path(out)
    with atomic_file(out) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, score=scores.astype(np.float32), info=to_json(dict(format=SCORES_FORMAT, **info)))
    histogram(scores, out.with_suffix(".png"), info.get("checkpoint", ""))


def read_scores(path, n_points=None):
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such scores file")
    try:
        with np.load(path) as z:
            scores, info = z["score"], json.loads(str(z["info"]))
    except Exception as e:  # not an npz, or not ours
        raise InputError(path, f"not a scores file ({type(e).__name__})") from e
    if info.get("format") != SCORES_FORMAT or scores.ndim != 1:
        raise InputError(path, "not a dglmapsparse scores file")
    if n_points is not None and len(scores) != n_points:
        raise InputError(path, f"scores {len(scores)} points, but the map has {n_points}")
    if not np.isfinite(scores).all():
        raise InputError(path, "holds a NaN or infinite score")
    return scores, info


def histogram(scores, png, title=""):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.hist(scores, bins=50, range=(0, 1), color="C0")
    ax.set_yscale("log")
    ax.set_xlabel("score s")
    ax.set_ylabel("points")
    ax.set_title(f"{len(scores)} points, {(scores > 0.1).mean():.1%} above 0.1", fontsize=9)
    fig.suptitle(Path(title).parent.name if title else "", fontsize=8)
    fig.tight_layout()
    with atomic_file(png) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def main(graph_dir, checkpoint, out, device="auto"):
    device = resolve_device(device)
    model, doc = model_from_checkpoint(checkpoint)
    meta = load_meta(graph_dir)
    require_inputs(graph_dir, model.conf.inputs, meta)
    inputs = load_scoring_inputs(graph_dir)  # not the heterograph: scoring reads no keypoint
    t = time.perf_counter()
    scores = score_inputs(model, inputs, checkpoint, device, graph_dir)
    seconds = time.perf_counter() - t
    info = dict(graph=str(Path(graph_dir).absolute()), map=meta["map"], map_fingerprint=meta.get("map_fingerprint"),
                checkpoint=str(Path(checkpoint).absolute()), epoch=doc["epoch"], n_map_points=len(scores),
                seconds=round(seconds, 3), device=device)  # fmt: skip
    write_scores(out, scores, info)
    print(f"{out}: {len(scores)} points scored in {seconds:.2f} s, {int((scores > 0.1).sum())} above 0.1")
    return scores


def add_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--graph", required=True, help="graph folder of the map to score")
    parser.add_argument("--checkpoint", required=True, help="a checkpoint of `dglmapsparse train` (best.pt)")
    parser.add_argument("--out", required=True, help="output scores file (.npz; its histogram goes beside it)")
    parser.add_argument("--device", default="auto", help=f"one of {DEVICES} or cuda:N (auto: cuda if torch sees one)")


def run(args):
    main(args.graph, args.checkpoint, args.out, args.device)
