"""Time one full evaluation of a sparsified test slice with each localizer and RANSAC, in one run.

    python experiments/bench_localize.py [--world DIR] [--slice slice1] [--fraction 0.3] [--out DIR]
        [--runs fast-poselib,fast-pycolmap,kapture]

Generates the ``small`` world (``--world-seed``, default 0) if DIR does not hold one, sparsifies
the slice's map with a uniformly random selection of ``fraction`` of its points, then runs
``dglmapsparse evaluate`` on the slice's test queries (camera cam1) with each run of ``--runs``:

- ``fast-poselib``: ``--localizer fast --ransac poselib`` (PoseLib's LO-RANSAC);
- ``fast-pycolmap``: ``--localizer fast --ransac pycolmap`` (pycolmap's, as kapture-localization);
- ``kapture``: kapture-localization's scripts (the reference);
- ``fast-10k``: ``fast-pycolmap`` capped at 10,000 RANSAC trials instead of kapture's 100,000.

The slice's map and query files are read once before any run, so that no run pays the cold disk
reads. It prints wall and CPU times (whole command, loading included; CPU time counts kapture's
subprocesses too, and is the steadier measure on a machine shared with other work), each run's
speed-up over ``kapture``, the recalls, and for each pair of runs the share of queries whose poses
agree (camera centres within 0.05 m and rotations within 0.5°, or both unlocalized). Both fast
runs give RANSAC the same correspondences (matching and deduplication are deterministic). To time
RANSAC alone they are computed once more, and each RANSAC runs on them serially, then on every
core on the same correspondences in another order within each query, i.e. other random samples:
how often a RANSAC agrees with itself across orders, and how much its recall moves, is what its
own randomness allows: the yardstick for poselib ~ pycolmap.

May import: dglmapsparse.
"""

import argparse
import itertools
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import kapture
import kapture.io.csv as kcsv
import numpy as np
import quaternion

from dglmapsparse import evaluate, kapture_io, localize, sparsify, synth
from dglmapsparse.localize import LocalizeConfig
from dglmapsparse.pairs import read_pairs

RUNS = {
    "fast-poselib": ("fast", LocalizeConfig(ransac="poselib")),
    "fast-pycolmap": ("fast", LocalizeConfig(ransac="pycolmap")),
    "kapture": ("kapture", LocalizeConfig()),
    "fast-10k": ("fast", LocalizeConfig(ransac="pycolmap", max_num_trials=10000)),
}
SENSORS = ["cam1"]


def read_poses(eval_dir):
    """{query name: world-to-camera pose} of an ``evaluate`` output folder."""
    poses = eval_dir / "poses" / "sensors"
    records = kcsv.records_camera_from_file(str(poses / "records_camera.txt"))
    trajectories = kcsv.trajectories_from_file(str(poses / "trajectories.txt"))
    return {name: trajectories[ts, s] for ts, s, name in kapture.flatten(records) if (ts, s) in trajectories}


def cpu_seconds():
    """CPU time of this process and of its finished subprocesses (kapture's scripts): on a machine
    shared with other work, a steadier yardstick than wall time."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _poses(results, names):
    """estimate_poses' [(cam_from_world 3x4, inliers) or None] as {name: kapture.PoseTransform}."""
    return {
        name: kapture.PoseTransform(quaternion.from_rotation_matrix(r[0][:3, :3]), r[0][:3, 3])
        for name, r in zip(names, results)
        if r is not None
    }


def _shuffled(c, seed=1):
    """The same correspondences, in another order within each query: RANSAC draws other samples,
    as with another seed (neither pycolmap nor PoseLib's Python call takes one)."""
    key = np.random.default_rng(seed).random(len(c.query))
    order = np.lexsort((key, c.query))
    return localize.Correspondences(c.query[order], c.keypoint[order], c.point[order], c.bounds, c.xy)


def time_ransac(map_dir, sl):
    """RANSAC alone on the fast localizer's correspondences, each kind serially, then on every core
    on the same correspondences in another order: times, recalls, and how often poses agree across
    kinds (same order) and within a kind across orders (what RANSAC's own randomness allows)."""
    m = localize.read_map(map_dir)
    q = localize.read_queries(sl / "query", m.feature_types, sensors=SENSORS)
    c = localize.correspondences(m, q, read_pairs(sl / "pairs_query_map.txt", q.names, m.names), LocalizeConfig())
    gt_names = evaluate.ground_truth_names(q)
    rows, poses = {}, {}
    for ransac in localize.RANSACS:
        for workers, corr in ((1, c), (os.cpu_count(), _shuffled(c))):
            t0, c0 = time.time(), cpu_seconds()
            results = localize.estimate_poses(corr, m, q, LocalizeConfig(ransac=ransac, workers=workers))
            name = f"{ransac}/{workers}" + ("" if corr is c else " shuffled")
            seconds, cpu = time.time() - t0, cpu_seconds() - c0
            poses[name] = _poses(results, q.names)
            errors = evaluate.pose_errors(localize.Localization(q.names, poses[name], {}, {}), q, gt_names)
            rows[name] = dict(
                seconds=seconds, cpu_seconds=cpu, n_localized=len(poses[name]), recall=evaluate.recall(errors)
            )
    agreement = {}
    for a, b in [("poselib/1", "pycolmap/1")] + [
        (f"{r}/1", f"{r}/{os.cpu_count()} shuffled") for r in localize.RANSACS
    ]:
        agreement[f"{a} ~ {b}"] = float(np.mean(list(localize.poses_agree(poses[a], poses[b], q.names).values())))
    n = np.diff(c.bounds)
    return rows, agreement, dict(n_queries=len(n), mean_correspondences=float(n.mean()) if len(n) else 0.0)


def warm_page_cache(*folders):
    """Read every file once, so that no timed run pays the first, cold reads of the feature files
    (a paper-size slice's query features alone are 1.3 GB)."""
    for folder in folders:
        for path in Path(folder).rglob("*"):
            if path.is_file():
                with open(path, "rb") as f:
                    while f.read(1 << 24):
                        pass


def main(world, slice_name, fraction, out, seed=0, runs=("fast-poselib", "fast-pycolmap", "kapture"), world_seed=0):
    world = Path(world)
    if not (world / slice_name / "map").is_dir():
        synth.main("small", world_seed, world)
    sl = world / slice_name
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = len(kapture_io.read_kapture(sl / "map").points3d)
    rng = np.random.default_rng(seed)
    budget = int(round(fraction * n))
    sel = sparsify.Selection(np.sort(rng.choice(n, budget, replace=False)), "random", budget, seed, n)
    sparsify.write_selection(out / "selection.json", sel)
    # an earlier run's sparsified map in the same --out is reused when it holds the same points
    # (sparsifying a paper-size map takes minutes)
    ids = out / "map" / "source_point_ids.txt"
    if not (ids.is_file() and np.array_equal(np.loadtxt(ids, dtype=np.int64, ndmin=1), sel.points)):
        shutil.rmtree(out / "map", ignore_errors=True)
        sparsify.main(sl / "map", out / "selection.json", out / "map")
    warm_page_cache(out / "map", sl / "query")
    results, poses = {}, {}
    for name in runs:
        localizer, conf = RUNS[name]
        t0, c0 = time.time(), cpu_seconds()
        rec = evaluate.main(
            out / "map", sl / "query", sl / "pairs_query_map.txt", out / f"eval_{name}", localizer, conf=conf,
            sensors=SENSORS,
        )  # fmt: skip
        results[name] = dict(
            seconds=time.time() - t0, cpu_seconds=cpu_seconds() - c0, recall=rec["recall"], n_queries=rec["n_queries"]
        )
        poses[name] = read_poses(out / f"eval_{name}")
        names = [r["name"] for r in rec["queries"]]
    agreement = {}
    for a, b in itertools.combinations(runs, 2):
        agree = localize.poses_agree(poses[a], poses[b], names)
        agreement[f"{a} ~ {b}"] = float(np.mean(list(agree.values())))
    ransac, ransac_agreement, stats = time_ransac(out / "map", sl)

    first = results[runs[0]]
    print(
        f"map: {budget} of {n} points ({fraction:.0%}, random), {first['n_queries']} test queries "
        f"({','.join(SENSORS)}), {stats['mean_correspondences']:.0f} correspondences per query on average"
    )
    ref = results.get("kapture")
    for name, r in results.items():
        speedup = (
            f"({ref['seconds'] / r['seconds']:.1f}x, CPU {ref['cpu_seconds'] / r['cpu_seconds']:.1f}x)" if ref else ""
        )
        recall = ", ".join(f"{k} {v:.3f}" for k, v in r["recall"].items())
        print(f"  {name:14s} {r['seconds']:7.1f} s, CPU {r['cpu_seconds']:7.1f} s {speedup:22s} recall {recall}")
    for pair, share in agreement.items():
        print(f"  poses agree (0.05 m, 0.5 deg) {pair}: {share:.3f}")
    for name, r in ransac.items():
        print(
            f"  RANSAC alone, {name:19s} {r['seconds']:7.1f} s, CPU {r['cpu_seconds']:7.1f} s"
            f"  ({r['n_localized']} localized), recall " + ", ".join(f"{k} {v:.3f}" for k, v in r["recall"].items())
        )
    for pair, share in ransac_agreement.items():
        print(f"  RANSAC alone, poses agree {pair}: {share:.3f}")
    record = dict(
        runs=results, agreement=agreement, ransac=ransac, ransac_agreement=ransac_agreement, budget=budget,
        n_points=n, fraction=fraction, **stats,
    )  # fmt: skip
    (out / "bench_localize.json").write_text(json.dumps(record, indent=1) + "\n")
    return record


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", default="data/synthetic/small-0")
    parser.add_argument("--slice", default="slice1")
    parser.add_argument("--fraction", type=float, default=0.3)
    parser.add_argument(
        "--runs", default="fast-poselib,fast-pycolmap,kapture", help=f"comma-separated, of {list(RUNS)}"
    )
    parser.add_argument("--out", help="work folder (default: a temporary one, removed afterwards)")
    parser.add_argument("--world-seed", type=int, default=0, help="of the small world generated when --world has none")
    args = parser.parse_args()
    runs = tuple(args.runs.split(","))
    unknown = sorted(set(runs) - set(RUNS))
    if unknown:
        parser.error(f"unknown runs {unknown}; choose from {list(RUNS)}")
    tmp = None if args.out else tempfile.mkdtemp(prefix="bench_localize-")
    try:
        main(args.world, args.slice, args.fraction, args.out or tmp, runs=runs, world_seed=args.world_seed)
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    sys.exit(0)
