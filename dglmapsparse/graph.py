"""The map graph of the paper's Sec. 3.1 as a DGL heterograph, and its save/load.

Nodes: ``point`` (3D points), ``keypoint`` (one per observation of a point, carrying its
descriptor: #V_k = #E_v = #E_c as in the paper's appendix), ``image`` (map images).
Edges: ``visibility`` keypoint->point, ``knn`` point->point (each point's k nearest other
points, plus one self-loop per point for the GAT layer: the edges with src == dst),
``containing`` image->keypoint, and the reverse types ``rev_visibility`` and
``rev_containing`` that the per-image sampler walks.

Query-side data (localized queries' 2D-3D matches) never enters the heterograph: it is kept in
``queries_<name>.npz`` beside it (``load_query_arrays``), because DGL's
samplers copy every node field of the graph into the blocks the GNN reads.

Each map image has a ``split`` (0 train, 1 val, 2 test) from ``--split`` rules; images no rule
names are ``UNASSIGNED`` (-1), and training refuses a graph without training images.

May import: io_utils, kapture_io, schema.
"""

import argparse
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional

import numpy as np

from .io_utils import InputError, atomic_dir, map_fingerprint, save_npy, to_json
from .schema import (
    CONTAINING,
    DESC_FILE,
    GRAPH_FILE,
    GRAPH_FORMAT,
    KNN,
    META_FILE,
    REV_CONTAINING,
    REV_VISIBILITY,
    SCORING_FILES,
    SPLITS,
    UNASSIGNED,
    VISIBILITY,
    capture_dates_problem,
    scoring_inputs,
    season_features,
)

logger = logging.getLogger(__name__)


@dataclass
class GraphConfig:
    k: int = 9  # kNN neighbours per point (paper: 9)
    descriptor_dtype: str = "float16"


def knn_edges(xyz: np.ndarray, k: int):
    """(src, dst) of each point's min(k, N-1) nearest *other* points, by a scipy KD-tree."""
    from scipy.spatial import cKDTree

    n = len(xyz)
    k_eff = min(k, n - 1)
    if k_eff <= 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    _, idx = cKDTree(xyz).query(xyz, k=k_eff + 1, workers=-1)  # every core; the same result
    idx = idx.reshape(n, k_eff + 1)
    # Usually column 0 is the point itself; with duplicated positions it can be elsewhere,
    # or absent (then the farthest of the k+1 is dropped instead).
    is_self = idx == np.arange(n)[:, None]
    is_self[~is_self.any(axis=1), -1] = True
    neighbours = idx[~is_self].reshape(n, k_eff)
    return neighbours.ravel().astype(np.int64), np.repeat(np.arange(n, dtype=np.int64), k_eff)


def parse_splits(specs, sensor_ids, session_names):
    """``SENSOR_OR_SESSION=SPLIT`` strings -> a function of the image set giving split ids."""
    rules = []
    for spec in specs or []:
        key, _, split = spec.partition("=")
        if split not in SPLITS:
            raise InputError(spec, f"split must be one of {SPLITS}")
        if key in sensor_ids:
            rules.append(("sensor", sensor_ids.index(key), SPLITS.index(split)))
        elif key in session_names:
            rules.append(("session", session_names.index(key), SPLITS.index(split)))
        else:
            raise InputError(spec, f"{key!r} is neither a camera ({sensor_ids}) nor a session ({session_names})")
    return rules


def build_graph(kmap, queries: Optional[Dict[str, object]] = None, conf: Optional[GraphConfig] = None, splits=None):
    """DGL heterograph and metadata from a ``kapture_io.KaptureMap`` (+ localized queries)."""
    import dgl
    import torch

    conf = conf or GraphConfig()
    obs, images = kmap.obs, kmap.images
    n_p, n_k, n_m = len(kmap.points_xyz), len(obs.point), len(images.names)
    kp = np.arange(n_k, dtype=np.int64)
    knn_src, knn_dst = knn_edges(kmap.points_xyz, conf.k)
    loops = np.arange(n_p, dtype=np.int64)
    knn_src, knn_dst = np.r_[knn_src, loops], np.r_[knn_dst, loops]
    t = torch.from_numpy
    g = dgl.heterograph(
        {
            VISIBILITY: (t(kp), t(obs.point)),
            REV_VISIBILITY: (t(obs.point), t(kp)),
            KNN: (t(knn_src), t(knn_dst)),
            CONTAINING: (t(obs.image), t(kp)),
            REV_CONTAINING: (t(kp), t(obs.image)),
        },
        num_nodes_dict={"point": n_p, "keypoint": n_k, "image": n_m},
        idtype=torch.int64,
    )

    g.nodes["keypoint"].data["desc"] = t(np.ascontiguousarray(obs.desc))
    g.nodes["keypoint"].data["xy"] = t(obs.xy)
    g.nodes["keypoint"].data["image"] = t(obs.image)
    g.nodes["keypoint"].data["kp_index"] = t(obs.keypoint)

    season_problem = capture_dates_problem(images.timestamp)
    if season_problem is None:  # the map images' own dates only: the queries' never enter the graph
        g.nodes["keypoint"].data["season"] = t(season_features(images.timestamp)[obs.image])

    g.nodes["point"].data["xyz"] = t(kmap.points_xyz)
    g.nodes["point"].data["n_obs"] = t(np.bincount(obs.point, minlength=n_p).astype(np.int64))

    split = np.full(n_m, UNASSIGNED, dtype=np.int64)
    for field, value, split_id in parse_splits(splits, images.sensor_ids, images.session_names):
        split[getattr(images, field) == value] = split_id
    g.nodes["image"].data["sensor"] = t(images.sensor)
    g.nodes["image"].data["timestamp"] = t(images.timestamp)
    g.nodes["image"].data["session"] = t(images.session)
    g.nodes["image"].data["split"] = t(split)
    g.nodes["image"].data["center"] = t(images.center)
    g.nodes["image"].data["n_kpts_file"] = t(images.n_keypoints)

    meta = {
        "format": GRAPH_FORMAT,
        "map": kmap.path,
        # selections, labels and scores record it: one made for another map is refused
        "map_fingerprint": map_fingerprint(kmap.points_xyz),
        "n_points": n_p,
        "n_keypoints": n_k,
        "n_images": n_m,
        "k": conf.k,
        "keypoints_type": kmap.keypoints_type,
        "descriptors_type": kmap.descriptors_type,
        "descriptor_source_dtype": kmap.descriptor_source_dtype,
        "descriptor_dtype": conf.descriptor_dtype,
        "image_names": images.names,
        "sensor_ids": images.sensor_ids,
        "session_names": images.session_names,
        "splits": list(SPLITS),
        "split_rules": list(splits or []),
        # why the keypoints have no ``season`` input (schema.INPUTS), or None when they have one
        "season_problem": season_problem and f"{kmap.path}/sensors/records_camera.txt: {season_problem}",
        "queries": {},
    }
    query_arrays = {}
    for name, q in (queries or {}).items():
        meta["queries"][name] = {"path": q.path, "n_images": len(q.images.names), "n_matches": int(len(q.obs.point))}
        query_arrays[name] = dict(
            image_names=np.array(q.images.names),
            point=q.obs.point,
            image=q.obs.image,
            keypoint=q.obs.keypoint,
            xy=q.obs.xy,
            sensor=q.images.sensor,
            timestamp=q.images.timestamp,
            center=q.images.center,
        )
    return g, meta, query_arrays


def save_graph(out, g, meta, query_arrays=None):
    import dgl

    inputs = scoring_inputs(g)
    with atomic_dir(out) as tmp:
        desc = g.nodes["keypoint"].data.pop("desc")
        try:
            dgl.save_graphs(str(tmp / GRAPH_FILE), [g])
        finally:
            g.nodes["keypoint"].data["desc"] = desc
        save_npy(tmp / DESC_FILE, desc.numpy())
        for key, value in inputs.items():
            if value is not None:
                save_npy(tmp / SCORING_FILES[key], value.numpy())
        for name, arrays in (query_arrays or {}).items():
            np.savez(tmp / f"queries_{name}.npz", **arrays)
        (tmp / META_FILE).write_text(to_json(meta, indent=1))


def load_meta(graph_dir):
    """A graph folder's metadata, after checking the folder is one of this format."""
    graph_dir = Path(graph_dir)
    if not all((graph_dir / f).is_file() for f in (GRAPH_FILE, META_FILE, DESC_FILE)):
        raise InputError(graph_dir, f"not a graph folder (needs {GRAPH_FILE}, {DESC_FILE} and {META_FILE})")
    try:
        meta = json.loads((graph_dir / META_FILE).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(graph_dir / META_FILE, f"not JSON ({e})") from e
    if not isinstance(meta, dict) or meta.get("format") != GRAPH_FORMAT:
        meta = meta if isinstance(meta, dict) else {}
        raise InputError(graph_dir, f"a graph of format {meta.get('format')!r}, not {GRAPH_FORMAT!r}: rebuild it")
    return meta


def load_graph(graph_dir):
    """(heterograph, metadata) saved by ``save_graph``."""
    import dgl
    import torch

    graph_dir = Path(graph_dir)
    meta = load_meta(graph_dir)
    try:
        graphs, _ = dgl.load_graphs(str(graph_dir / GRAPH_FILE))
        g = graphs[0]
    except Exception as e:  # DGL raises its own DGLError (or worse) on a damaged file
        raise InputError(graph_dir / GRAPH_FILE, f"unreadable ({type(e).__name__}): rebuild the graph") from e
    sizes = {nt: meta.get(f"n_{nt}s") for nt in ("point", "keypoint", "image")}
    for nt, n in sizes.items():
        if n is not None and g.num_nodes(nt) != n:
            raise InputError(graph_dir / GRAPH_FILE, f"{g.num_nodes(nt)} {nt} nodes, but {META_FILE} says {n}")
    desc = load_array(graph_dir / DESC_FILE, rows=g.num_nodes("keypoint"), what="descriptors", ndim=2)
    g.nodes["keypoint"].data["desc"] = torch.from_numpy(desc)
    return g, meta


def load_array(path, rows=None, what="rows", ndim=None):
    """np.load of a graph folder's array, checked: readable, ``rows`` long, finite."""
    try:
        a = np.load(path)
    except Exception as e:  # truncated, not .npy, a pickle
        raise InputError(path, f"unreadable ({type(e).__name__}: {e}): rebuild the graph") from e
    if not isinstance(a, np.ndarray) or (ndim is not None and a.ndim != ndim):
        raise InputError(path, f"expected a {ndim}-D array")
    if rows is not None and a.shape[0] != rows:
        raise InputError(path, f"{a.shape[0]} {what}, expected {rows}: rebuild the graph")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise InputError(path, "holds NaN or infinite values")
    return a


def load_scoring_inputs(graph_dir):
    """The map's ``schema.scoring_inputs`` as saved with its graph: all whole-map scoring reads."""
    import torch

    meta = load_meta(graph_dir)
    path = Path(graph_dir) / SCORING_FILES["desc_sum"]
    if not path.is_file():
        raise InputError(graph_dir, f"not a graph folder (needs {path.name})")
    knn = Path(graph_dir) / SCORING_FILES["knn"]
    desc_sum = load_array(path, rows=meta.get("n_points"), what="points", ndim=2)
    table = None
    if knn.is_file():
        table = load_array(knn, rows=len(desc_sum), what="points", ndim=2)
        if table.shape[1] != meta["k"] + 1 or table.dtype.kind not in "iu" or (table.size and (
                table.min() < 0 or table.max() >= len(desc_sum))):  # fmt: skip
            raise InputError(knn, f"not a kNN table of {len(desc_sum)} points and k+1 = {meta['k'] + 1} columns")
    season = Path(graph_dir) / SCORING_FILES["season_sum"]
    season_sum = load_array(season, rows=len(desc_sum), what="points", ndim=2) if season.is_file() else None
    return {
        "desc_sum": torch.from_numpy(desc_sum),
        "season_sum": None if season_sum is None else torch.from_numpy(season_sum),
        "knn": None if table is None else torch.from_numpy(table),
    }


def require_inputs(graph_dir, names, meta=None):
    """Refuse, naming why, a graph folder whose keypoints lack a model input in ``names``."""
    meta = meta if meta is not None else load_meta(graph_dir)
    if "season" in names and not (Path(graph_dir) / SCORING_FILES["season_sum"]).is_file():
        why = meta.get("season_problem") or "the graph predates the season input: rebuild it"
        raise InputError(graph_dir, f"no season input for a model of inputs {'+'.join(names)} ({why})")


def load_query_arrays(graph_dir, name):
    path = Path(graph_dir) / f"queries_{name}.npz"
    if not path.is_file():
        raise InputError(path, "no such localized query set in this graph")
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # truncated, not an npz
        raise InputError(path, f"unreadable ({type(e).__name__}): rebuild the graph") from e
    missing = {"image_names", "point", "image"} - set(arrays)
    if missing:
        raise InputError(path, f"not a localized query set (no {sorted(missing)})")
    meta = load_meta(graph_dir)
    n_points, point = meta.get("n_points"), arrays["point"]
    if n_points is not None and len(point) and (point.min() < 0 or point.max() >= n_points):
        raise InputError(path, f"names point {int(point.max())}, but the map has {n_points} points")
    return arrays


def describe(g):
    lines = [f"  {nt:9s} nodes: {g.num_nodes(nt)}" for nt in g.ntypes]
    lines += [f"  {et[1]:15s} edges ({et[0]}->{et[2]}): {g.num_edges(et)}" for et in g.canonical_etypes]
    return "\n".join(lines)


def main(map_path, out, queries=None, conf: Optional[GraphConfig] = None, splits=None, keypoints_type=None):
    """Read the kapture map (+ named localized query kaptures), build and save the graph."""
    from . import kapture_io

    conf = conf or GraphConfig()
    kmap = kapture_io.load_map(map_path, keypoints_type, conf.descriptor_dtype)
    loaded = {
        name: kapture_io.load_localized_queries(path, len(kmap.points_xyz), kmap.keypoints_type, conf.descriptor_dtype)
        for name, path in (queries or {}).items()
    }
    g, meta, query_arrays = build_graph(kmap, loaded, conf, splits)
    save_graph(out, g, meta, query_arrays)
    print(f"{out}: graph of {map_path}\n{describe(g)}")
    assigned = np.bincount(g.nodes["image"].data["split"].numpy() + 1, minlength=len(SPLITS) + 1)
    print("  images per split: " + ", ".join(f"{s} {n}" for s, n in zip(("unassigned",) + SPLITS, assigned)))
    if assigned[0]:
        print(f"  note: {assigned[0]} images are in no split (give --split CAMERA_OR_SESSION=SPLIT); train needs some")
    for name, info in meta["queries"].items():
        print(
            f"  queries {name!r}: {info['n_images']} images, {info['n_matches']} 2D-3D matches (kept outside the graph)"
        )
    return g, meta


def parse_queries(specs):
    """``[NAME=]PATH`` strings -> {name: path}; the default name is ``queries``."""
    out = {}
    for spec in specs or []:
        name, sep, path = spec.partition("=")
        name, path = (name, path) if sep else ("queries", spec)
        if name in out:
            raise InputError(spec, f"query set name {name!r} given twice")
        out[name] = path
    return out


def add_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--map", required=True, help="kapture map folder")
    parser.add_argument(
        "--queries",
        action="append",
        metavar="[NAME=]PATH",
        help="localized query kapture (repeatable, e.g. train=..., test=...)",
    )
    parser.add_argument("--out", required=True, help="output graph folder")
    parser.add_argument("--k", type=int, default=GraphConfig.k, help="kNN neighbours per point")
    parser.add_argument("--descriptor-dtype", choices=["float16", "float32"], default=GraphConfig.descriptor_dtype)
    parser.add_argument(
        "--split",
        action="append",
        metavar="CAMERA_OR_SESSION=SPLIT",
        help="assign images of a camera or session to train/val/test (repeatable; others stay unassigned)",
    )
    parser.add_argument("--keypoints-type", help="keypoint type to use when the kapture holds several")


def run(args):
    if args.k < 1:
        raise InputError("--k", "must be at least 1")
    main(
        args.map,
        args.out,
        parse_queries(args.queries),
        GraphConfig(args.k, args.descriptor_dtype),
        args.split,
        args.keypoints_type,
    )
