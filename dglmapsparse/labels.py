"""Ground-truth labels L_gt for training (paper Sec. 3.3): the K-Cover ILP on the visibility of
the *training* queries localized on the full map (the graph's query set ``--queries``, default
``train``), with n_desired = 500 as in the paper. Written into the graph folder as
``labels_NAME.npz`` (``label``: uint8 per point, 1 = selected) and ``labels_NAME.json`` (the
ILP's parameters, status, objective and gap); the graph's own files are not touched.

May import: graph, io_utils, kcover, select_points.
"""

import argparse
from pathlib import Path

import numpy as np

from .graph import load_graph, load_meta
from .io_utils import InputError, atomic_file, to_json
from .kcover import KCoverConfig
from .select_points import add_kcover_arguments, kcover_config, query_visibility, solve_kcover


def main(graph_dir, queries="train", n_desired=500, conf=None):
    conf = conf or KCoverConfig()
    g, meta = load_graph(graph_dir)
    if queries not in meta["queries"]:
        raise InputError(graph_dir, f"no localized query set {queries!r} (has {sorted(meta['queries'])})")
    n_p = g.num_nodes("point")
    if not 0 < n_desired <= n_p:
        raise InputError("--n-desired", f"{n_desired} is not in 1..{n_p} (the map's points)")
    points, info = solve_kcover(query_visibility(graph_dir, queries, n_p), n_desired, conf, f"queries {queries}")
    label = np.zeros(n_p, dtype=np.uint8)
    label[points] = 1
    base = f"labels_{queries}"
    with atomic_file(f"{graph_dir}/{base}.npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, label=label, map_fingerprint=np.array(meta.get("map_fingerprint", "")))
    with atomic_file(f"{graph_dir}/{base}.json") as tmp:
        doc = dict(queries=queries, n_desired=n_desired, n_map_points=n_p, map_fingerprint=meta.get("map_fingerprint"))
        tmp.write_text(to_json(dict(doc, **info), indent=1) + "\n")
    print(f"{graph_dir}/{base}.npz: {int(label.sum())} of {n_p} points labelled 1, gap {info['gap']:.2%}")
    return label, info


def load_labels(graph_dir, queries="train"):
    path = Path(graph_dir) / f"labels_{queries}.npz"
    if not path.is_file():
        raise InputError(path, "no labels: run `dglmapsparse label`")
    try:
        with np.load(path) as z:
            label, fingerprint = z["label"], str(z["map_fingerprint"]) if "map_fingerprint" in z.files else ""
    except Exception as e:  # truncated, not an npz, no "label"
        raise InputError(path, f"not a labels file ({type(e).__name__}): run `dglmapsparse label` again") from e
    meta = load_meta(graph_dir)
    if label.ndim != 1 or (meta.get("n_points") is not None and len(label) != meta["n_points"]):
        raise InputError(path, f"labels {label.shape} points, but the graph has {meta.get('n_points')}")
    if fingerprint and meta.get("map_fingerprint") and fingerprint != meta["map_fingerprint"]:
        raise InputError(path, "labels another map's points (its map fingerprint differs): run `dglmapsparse label`")
    if not np.isin(label, (0, 1)).all():
        raise InputError(path, "labels must be 0 or 1")
    return label


def add_arguments(parser: argparse.ArgumentParser):
    add_kcover_arguments(parser, n_desired=500)  # the paper's label budget
    parser.add_argument("--queries", default="train", help="the graph's localized query set (training queries)")


def run(args):
    main(args.graph, args.queries, args.n_desired, kcover_config(args))
