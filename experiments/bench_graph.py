"""Benchmark: read a kapture map and build, save, load and sample its graph, at a chosen size.

Writes a random map with kapture's own writers (uniform points along a 1 km street, each seen
by a run of consecutive images; R2D2-like float32 x 128 descriptors), then times each stage of
``graph.main`` in one run and reports peak memory. The default size is the paper's appendix
table for one CMU slice: 1,400 images, 420,000 points, 2,800,000 observations.

    python experiments/bench_graph.py --images 1400 --points 420000 --observations 2800000
"""

import argparse
import resource
import tempfile
import time
from pathlib import Path

import kapture
import kapture.io.csv as kcsv
import numpy as np
from kapture.io.features import (
    get_descriptors_fullpath,
    get_keypoints_fullpath,
    image_descriptors_to_file,
    image_keypoints_to_file,
)


def write_random_map(out, n_images, n_points, n_obs, seed=0):
    rng = np.random.default_rng(seed)
    xyz = np.c_[rng.uniform(0, 1000, n_points), rng.uniform(-10, 10, n_points), rng.uniform(0, 15, n_points)]
    # every point is seen by a run of consecutive images near it
    per_point = rng.multinomial(n_obs - 2 * n_points, np.full(n_points, 1 / n_points)) + 2
    first = np.clip((xyz[:, 0] / 1000 * n_images).astype(int) - per_point // 2, 0, None)
    point = np.repeat(np.arange(n_points), per_point)
    image = np.minimum(
        np.repeat(first, per_point) + (np.arange(len(point)) - np.repeat(np.cumsum(per_point) - per_point, per_point)),
        n_images - 1,
    )
    sensors, records, poses = kapture.Sensors(), kapture.RecordsCamera(), kapture.Trajectories()
    sensors["cam0"] = kapture.Camera(kapture.CameraType.SIMPLE_PINHOLE, [640, 480, 500, 320, 240])
    names = [f"session_0/cam0/{i:06d}.png" for i in range(n_images)]
    for i, name in enumerate(names):
        records[i, "cam0"] = name
        poses[i, "cam0"] = kapture.PoseTransform(t=[-1000 * i / n_images, 0, 0])
    observations = kapture.Observations()
    kp_index = np.zeros(len(point), dtype=np.int64)
    counts = np.bincount(image, minlength=n_images)
    order = np.argsort(image, kind="stable")
    kp_index[order] = np.concatenate([np.arange(c) for c in counts])
    for p, i, k in zip(point.tolist(), image.tolist(), kp_index.tolist()):
        observations.add(p, "r2d2", names[i], k)
    kd = kapture.Kapture(
        sensors=sensors,
        records_camera=records,
        trajectories=poses,
        keypoints={"r2d2": kapture.Keypoints("r2d2", np.float32, 3, set(names))},
        descriptors={"r2d2": kapture.Descriptors("r2d2", np.float32, 128, "r2d2", "L2", set(names))},
        points3d=kapture.Points3d(np.c_[xyz, np.zeros((n_points, 3))]),
        observations=observations,
    )
    kcsv.kapture_to_dir(str(out), kd)
    for i, name in enumerate(names):
        kpath = Path(get_keypoints_fullpath("r2d2", str(out), name))
        kpath.parent.mkdir(parents=True, exist_ok=True)
        image_keypoints_to_file(str(kpath), rng.uniform(0, 480, (counts[i], 3)).astype(np.float32))
        dpath = Path(get_descriptors_fullpath("r2d2", str(out), name))
        dpath.parent.mkdir(parents=True, exist_ok=True)
        d = rng.standard_normal((counts[i], 128)).astype(np.float32)
        image_descriptors_to_file(str(dpath), d / np.linalg.norm(d, axis=1, keepdims=True))


def main(n_images, n_points, n_obs, workdir=None):
    from dglmapsparse import graph, kapture_io, sampler

    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        tmp = Path(tmp)
        times = {}
        t = time.perf_counter()
        write_random_map(tmp / "map", n_images, n_points, n_obs)
        times["write random kapture (not ours)"] = time.perf_counter() - t
        t = time.perf_counter()
        kmap = kapture_io.load_map(tmp / "map")
        times["load_map"] = time.perf_counter() - t
        t = time.perf_counter()
        g, meta, _ = graph.build_graph(kmap)
        times["build_graph (incl. kNN)"] = time.perf_counter() - t
        t = time.perf_counter()
        graph.save_graph(tmp / "graph", g, meta)
        times["save_graph"] = time.perf_counter() - t
        del g, kmap
        t = time.perf_counter()
        g, meta = graph.load_graph(tmp / "graph")
        times["load_graph"] = time.perf_counter() - t
        s = sampler.image_sampler(g)
        t = time.perf_counter()
        subs = [sampler.sample_image(g, i, s) for i in range(0, g.num_nodes("image"), max(1, n_images // 50))]
        times["sample_image (mean of %d)" % len(subs)] = (time.perf_counter() - t) / len(subs)
        t = time.perf_counter()
        sampler.full_blocks(g)
        times["full_blocks"] = time.perf_counter() - t
    peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    print(f"map: {n_images} images, {n_points} points, {n_obs} observations")
    for k, v in times.items():
        print(f"  {k:32s} {v:8.2f} s")
    print(
        f"  peak RSS {peak_gb:.1f} GB; mean sampled subgraph: {np.mean([len(x.points) for x in subs]):.0f} points, "
        f"{np.mean([len(x.keypoints) for x in subs]):.0f} keypoints"
    )
    return times


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=int, default=1400)
    parser.add_argument("--points", type=int, default=420_000)
    parser.add_argument("--observations", type=int, default=2_800_000)
    parser.add_argument("--workdir", help="where to write the temporary map (default: system temp)")
    args = parser.parse_args()
    main(args.images, args.points, args.observations, args.workdir)
