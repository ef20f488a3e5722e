"""What a synthetic world's map tells about its points: linear probes, and retrieval's success.

    python experiments/probe_world.py --world data/synthetic/small-0 [--slices slice0,slice1]

An analysis script: it reads each slice's ``truth/world.npz`` (the hidden class of every map
point), which no method may read. For each slice it fits a linear probe (scikit-learn's
logistic regression, balanced class weights, standardised inputs, 5-fold stratified
cross-validation) that tells *stable* map points (facade, pole) from the rest, on

- ``descriptor``: the point's mean map descriptor (its appearance in the map sessions),
- ``count``: log of its number of map observations (its history),
- ``descriptor+count``: both,

and reports the cross-validated balanced accuracy (0.5 = chance). It also reports how often
retrieval works: the share of test queries (camera 1) whose image pairs in
``pairs_query_map.txt`` hold a map image whose centre is within 5 m of the query's true centre.

May import: dglmapsparse; the world's truth files, as an analysis (never a method's input).
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dglmapsparse import kapture_io, synth
from dglmapsparse.io_utils import InputError
from dglmapsparse.pairs import has_near_pair

STABLE = (synth.FACADE, synth.POLE)
FEATURES = ("descriptor", "count", "descriptor+count")


def point_features(map_dir):
    """(mean map descriptor, log #observations) of every map point, from the map kapture."""
    kmap = kapture_io.load_map(map_dir, descriptor_dtype="float32")
    n = len(kmap.points_xyz)
    count = np.bincount(kmap.obs.point, minlength=n).astype(np.float64)
    mean = np.zeros((n, kmap.obs.desc.shape[1]))
    np.add.at(mean, kmap.obs.point, kmap.obs.desc)
    return mean / np.maximum(count, 1)[:, None], np.log(count)[:, None]


def balanced_accuracy(x, y, seed=0):
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import balanced_accuracy_score
    from sklearn.model_selection import StratifiedKFold, cross_val_predict
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    probe = make_pipeline(StandardScaler(), LogisticRegression(class_weight="balanced", max_iter=2000))
    folds = StratifiedKFold(5, shuffle=True, random_state=seed)
    predicted = cross_val_predict(probe, x, y, cv=folds)
    return float(balanced_accuracy_score(y, predicted))


def retrieval_success(slice_dir, radius=5.0, sensor="cam1"):
    """Share of ``sensor`` queries whose paired map images include one within ``radius`` m."""
    queries = kapture_io.image_set(kapture_io.read_structure(slice_dir / "query"), slice_dir / "query")
    maps = kapture_io.image_set(kapture_io.read_structure(slice_dir / "map"), slice_dir / "map")
    near = has_near_pair(
        slice_dir / "pairs_query_map.txt",
        dict(zip(queries.names, queries.center)),
        dict(zip(maps.names, maps.center)),
        radius,
    )
    cam = queries.sensor_ids.index(sensor)
    hits = [near[name] for name, s in zip(queries.names, queries.sensor) if s == cam]
    return float(np.mean(hits)), len(hits)


def probe_slice(slice_dir):
    truth = slice_dir / "truth" / "world.npz"
    if not truth.is_file():
        raise InputError(slice_dir, "not a synthetic slice (no truth/world.npz)")
    desc, log_count = point_features(slice_dir / "map")
    with np.load(truth) as z:
        cls = z["cls"][z["map_point_world_id"]]
    stable = np.isin(cls, STABLE)
    inputs = {"descriptor": desc, "count": log_count, "descriptor+count": np.c_[desc, log_count]}
    result = {name: balanced_accuracy(inputs[name], stable) for name in FEATURES}
    result["stable_share"] = float(stable.mean())
    result["retrieval_success"], result["n_test_queries"] = retrieval_success(slice_dir)
    return result


def main(world, slices=None, echo=True):
    world = Path(world)
    info = world / "world.json"
    if not info.is_file():
        raise InputError(world, "not a synthetic world (no world.json)")
    names = slices or sorted(json.loads(info.read_text())["slices"])
    results = {name: probe_slice(world / name) for name in names}
    keys = list(FEATURES) + ["retrieval_success"]
    mean = {k: float(np.mean([r[k] for r in results.values()])) for k in keys}
    if echo:
        print("| slice | " + " | ".join(keys) + " |")
        print("|---" * (len(keys) + 1) + "|")
        for name, r in list(results.items()) + [("mean", mean)]:
            print(f"| {name} | " + " | ".join(f"{r[k]:.3f}" for k in keys) + " |")
    return dict(slices=results, mean=mean)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", required=True, help="a folder written by `dglmapsparse synth`")
    parser.add_argument("--slices", help="comma-separated slice names (default: all)")
    parser.add_argument("--json", help="also write the numbers to this JSON file")
    args = parser.parse_args()
    try:
        out = main(args.world, args.slices.split(",") if args.slices else None)
    except InputError as e:
        sys.exit(f"probe_world: error: {e}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
