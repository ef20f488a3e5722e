"""Localize query images against a kapture map (full or sparsified), two ways that must agree.

``kapture``: kapture-localization's pipeline, each step a subprocess with its own command line:
``kapture_merge.py`` (map + queries) → ``kapture_compute_matches.py`` (mutual nearest neighbours
on the image pairs) → ``kapture_pycolmap_localize.py`` (2D-3D correspondences through the map's
observations, RANSAC PnP with pycolmap). It is what a user of the paper runs, and the reference.

``fast`` (default): the same steps in one process, for sweeps that localize thousands of queries
dozens of times: the map's kept keypoints (those observing a point) are matched to each query's
keypoints by a batched torch matmul with the mutual check, correspondences are deduplicated as
kapture-localization's default (``ignore``: each query keypoint and each 3D point used once, in
pair order), and the pose comes from a RANSAC PnP with the same options (``--ransac``):
``pycolmap`` (default: the very call kapture-localization makes, so ``fast`` reproduces the
reference's poses) or ``poselib`` (PoseLib's LO-RANSAC: P3P, MSAC scoring and local optimisation,
then a Cauchy-loss refinement on the inliers as COLMAP's). RANSAC is most of the fast localizer's
time; PoseLib's takes a quarter to a third of pycolmap's on the same correspondences, and its poses
differ from pycolmap's nearly as much as pycolmap's own differ between two random draws. But on
sparse maps it finds more poses: recall +0.007 on a paper-size slice sparsified to 5 %, up to
+0.018 at 2 % and +0.035 on tests/test_localize.py's sparse slice, beyond the 0.01 (and that test's
0.03) by which ``fast`` should follow ``kapture``; so it is an option, not the default (see
experiments/bench_localize.py and tests/test_poselib.py).

``dglmapsparse localize`` writes a *localized query kapture*: the queries, their estimated poses,
``reconstruction/observations.txt`` with each query's inlier 2D-3D matches (map point ids) and the
query features — what ``graph --queries`` reads for labels and ILP(query).
"""

import argparse
import json
import logging
import os
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional

import kapture
import kapture.io.csv as kcsv
import numpy as np
from kapture.io.features import (
    get_descriptors_fullpath,
    get_keypoints_fullpath,
)

from .io_utils import InputError, atomic_dir, run_tool, script_path
from .kapture_io import (
    check_observed_keypoints,
    check_range,
    feature_config,
    feature_files,
    feature_types,
    pose_centers,
    read_image_features,
    read_kapture,
    read_map_kapture,
    read_map_observations,
    write_kapture,
)
from .pairs import MAX_UNKNOWN_SHARE, read_pairs, write_pairs

logger = logging.getLogger(__name__)

LOCALIZERS = ("fast", "kapture")
RANSACS = ("pycolmap", "poselib")  # the fast localizer's PnP RANSAC; kapture's pipeline is pycolmap's
# camera models PoseLib 2.0.5 implements (it silently treats any other name as an identity camera)
POSELIB_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE", "FULL_OPENCV")
# COLMAP's RANSAC succeeds with at least P3P's 3 inliers, and pycolmap returns no pose otherwise:
# a PoseLib pose is accepted by the same rule
MIN_INLIERS = 3


@dataclass
class LocalizeConfig:
    # RANSAC options of kapture_pycolmap_localize.py's defaults, so both localizers pose the same problem
    max_error: float = 8.0  # px
    min_inlier_ratio: float = 0.01
    min_num_trials: int = 1000
    max_num_trials: int = 100000
    confidence: float = 0.9999
    max_scores: int = 2**25  # similarities, and gathered descriptor entries, per matching batch (128 MB)
    workers: int = 0  # threads for RANSAC (0: one per core); fast localizer only
    ransac: str = "pycolmap"  # fast localizer only: "pycolmap" (the reference's) or "poselib" (quicker)


@dataclass
class Localization:
    names: list  # query image names, in records order
    poses: Dict[str, kapture.PoseTransform]  # world-to-camera, localized queries only
    n_matches: Dict[str, int]  # 2D-3D correspondences given to RANSAC
    n_inliers: Dict[str, int]
    inliers: Optional[dict] = None  # {"query", "keypoint", "point"} arrays of the inlier 2D-3D matches
    seconds: float = 0.0
    info: dict = field(default_factory=dict)


@dataclass
class MapIndex:
    """What a localizer needs of a kapture map: images, points, observations, where features are."""

    path: Path
    kd: kapture.Kapture
    names: list
    points_xyz: np.ndarray
    obs_point: np.ndarray  # observations, sorted by (image, keypoint)
    obs_image: np.ndarray
    obs_keypoint: np.ndarray
    feature_types: tuple

    @property
    def with_features(self):
        return {self.names[i] for i in np.unique(self.obs_image)} | set(self.kd.keypoints[self.feature_types[0]])

    @property
    def n_kpts(self):
        return int(len(self.obs_point))


def read_map(map_dir) -> MapIndex:
    """The map, with the checks every command makes of one (kapture_io.read_map_kapture,
    read_map_observations); feature files are read later, for the paired images only."""
    map_dir = Path(map_dir)
    kd, images, xyz = read_map_kapture(map_dir)
    types, (point, image, keypoint) = read_map_observations(kd, map_dir, images, len(xyz))
    return MapIndex(map_dir, kd, images.names, xyz, point, image, keypoint, types)


def _read_map_features(m: MapIndex, images):
    """Every keypoint the map holds for ``images`` (not only observing ones, as kapture matches
    them all), with the point each observes (-1: none)."""
    kconf = m.kd.keypoints[m.feature_types[0]]
    dconf = m.kd.descriptors[m.feature_types[1]]
    bounds = np.searchsorted(m.obs_image, np.arange(len(m.names) + 1))
    descs, points = [], []
    for i in images:
        name = m.names[i]
        if name not in kconf:  # no keypoints, and no observations (read_map checked)
            descs.append(np.zeros((0, dconf.dsize), np.float32)), points.append(np.zeros(0, np.int64))
            continue
        path = get_descriptors_fullpath(m.feature_types[1], str(m.path), name)
        kp_path = get_keypoints_fullpath(m.feature_types[0], str(m.path), name)
        d = read_image_features(kp_path, path, kconf, dconf, name)[1]
        check_range(d, np.float32, path)
        d = np.asarray(d, dtype=np.float32)
        p = np.full(len(d), -1, dtype=np.int64)
        lo, hi = bounds[i], bounds[i + 1]
        check_observed_keypoints(m.path, name, m.obs_keypoint[lo:hi], len(d), kp_path)
        p[m.obs_keypoint[lo:hi]] = m.obs_point[lo:hi]
        descs.append(d), points.append(p)
    return descs, points


@dataclass
class Queries:
    kd: kapture.Kapture  # structure of the query kapture (sensors, records, ground truth if any)
    path: Path
    names: list
    sensors: list  # sensor id per query
    keypoints_dir: Path  # folder holding TYPE's keypoint files (kapture's or an orphan one)
    descriptors_dir: Path
    feature_types: tuple  # the map's (keypoints type, descriptors type)
    has_own_features: bool

    @property
    def keypoints_type(self):
        return self.feature_types[0]


def read_queries(query_dir, map_feature_types, keypoints=None, descriptors=None, sensors=None) -> Queries:
    """The query kapture, and where its features are: its own, or orphan folders given by the user.
    ``sensors`` keeps only the queries of those cameras (e.g. the test camera)."""
    query_dir = Path(query_dir)
    keypoints_type = map_feature_types[0]
    kd = read_kapture(query_dir)
    if kd.records_camera is None or len(kd.records_camera) == 0:
        raise InputError(query_dir / "sensors" / "records_camera.txt", "missing or empty")
    records = sorted(kapture.flatten(kd.records_camera), key=lambda r: r[2])
    if sensors:
        unknown = sorted(set(sensors) - {r[1] for r in records})
        if unknown:
            raise InputError(query_dir / "sensors" / "records_camera.txt", f"no images of sensor(s) {unknown}")
        records = [r for r in records if r[1] in set(sensors)]
    pose_centers(kd, query_dir, records)  # evaluate's ground truth, if any, must be whole and finite
    if keypoints or descriptors:
        if not (keypoints and descriptors):
            raise InputError(query_dir, "give both --keypoints and --descriptors for the queries")
        kp_dir, desc_dir, own = Path(keypoints), Path(descriptors), False
    else:
        if not kd.keypoints or keypoints_type not in kd.keypoints:
            raise InputError(
                query_dir, f"no keypoints of the map's type {keypoints_type!r}: give --keypoints and --descriptors"
            )
        _, desc_type = feature_types(kd, query_dir, keypoints_type)
        if desc_type != map_feature_types[1]:
            raise InputError(query_dir, f"descriptors {desc_type!r} differ from the map's {map_feature_types[1]!r}")
        kp_dir = Path(get_keypoints_fullpath(keypoints_type, str(query_dir)))
        desc_dir = Path(get_descriptors_fullpath(desc_type, str(query_dir)))
        own = True
    for folder, kind in ((kp_dir, "keypoints"), (desc_dir, "descriptors")):
        if not (folder / f"{kind}.txt").is_file():
            raise InputError(folder, f"not a {kind} folder (no {kind}.txt)")
    return Queries(
        kd, query_dir, [r[2] for r in records], [r[1] for r in records], kp_dir, desc_dir, map_feature_types, own
    )


def _read_query_features(q: Queries):
    kconf = feature_config(kapture.Keypoints, q.keypoints_dir / "keypoints.txt")
    dconf = feature_config(kapture.Descriptors, q.descriptors_dir / "descriptors.txt")
    xy, desc = [], []
    for name in q.names:
        kp_file = feature_files(kapture.Keypoints, q.keypoints_dir, name)
        desc_file = feature_files(kapture.Descriptors, q.descriptors_dir, name)
        k, d = read_image_features(kp_file, desc_file, kconf, dconf, f"query {name}")
        check_range(d, np.float32, desc_file)
        xy.append(np.asarray(k[:, :2], dtype=np.float64))
        desc.append(np.asarray(d, dtype=np.float32))
    return xy, desc


def _colmap_camera(sensor):
    import pycolmap
    from kapture.converter.colmap.cameras import CAMERA_MODEL_NAME_ID, get_colmap_camera

    model_id, width, height, params, _ = get_colmap_camera(sensor)
    return pycolmap.Camera(
        model=CAMERA_MODEL_NAME_ID[model_id][0], width=int(width), height=int(height), params=list(params)
    )


def _poselib_camera(sensor):
    """The query camera as PoseLib's camera dict: COLMAP's model name and parameters, as kapture
    gives them to pycolmap (PoseLib's models are COLMAP's, with the same parameter order)."""
    from kapture.converter.colmap.cameras import CAMERA_MODEL_NAME_ID, get_colmap_camera

    model_id, width, height, params, _ = get_colmap_camera(sensor)
    model = CAMERA_MODEL_NAME_ID[model_id][0]
    if model not in POSELIB_MODELS:
        raise InputError(sensor, f"PoseLib has no {model} camera model: localize with --ransac pycolmap")
    return {"model": model, "width": int(width), "height": int(height), "params": [float(v) for v in params]}


def pycolmap_solver(conf: LocalizeConfig, sensors):
    """solve(xy, xyz, sensor id) → (cam_from_world 3×4, inlier mask) or None: pycolmap's RANSAC PnP
    and pose refinement, kapture_pycolmap_localize.py's call and options."""
    import pycolmap

    options = pycolmap.AbsolutePoseEstimationOptions()
    for key in ("max_error", "min_inlier_ratio", "min_num_trials", "max_num_trials", "confidence"):
        setattr(options.ransac, key, getattr(conf, key))
    cameras = {s: _colmap_camera(sensors[s]) for s in sensors}

    def solve(xy, xyz, sensor):
        ret = pycolmap.absolute_pose_estimation(xy, xyz, cameras[sensor], options)
        if ret is None or ret["num_inliers"] == 0:
            return None
        return ret["cam_from_world"].matrix(), np.asarray(ret["inliers"], dtype=bool)

    return solve


def poselib_solver(conf: LocalizeConfig, sensors):
    """solve(xy, xyz, sensor id) → (cam_from_world 3×4, inlier mask) or None: PoseLib's LO-RANSAC on
    the same problem as pycolmap's: the threshold in pixels (both divide it by the mean focal length
    on undistorted points), min/max trials, confidence and COLMAP's dynamic-trials multiplier;
    the pose is then refined on the inliers with COLMAP's Cauchy loss of scale 1 px (PoseLib's own
    default is half the threshold). The inlier mask is RANSAC's, before refinement, as pycolmap's.
    COLMAP's ``min_inlier_ratio`` has no PoseLib counterpart, and COLMAP's LO-RANSAC only checks
    its range."""
    import poselib

    ransac_opt = {
        "max_reproj_error": float(conf.max_error),
        "min_iterations": int(conf.min_num_trials),
        "max_iterations": int(conf.max_num_trials),
        "success_prob": float(conf.confidence),
        "dyn_num_trials_mult": 3.0,  # COLMAP's dyn_num_trials_multiplier
    }
    bundle_opt = {"loss_type": "CAUCHY", "loss_scale": 1.0}
    cameras = {s: _poselib_camera(sensors[s]) for s in sensors}

    def solve(xy, xyz, sensor):
        pose, info = poselib.estimate_absolute_pose(xy, xyz, cameras[sensor], ransac_opt, bundle_opt)
        mask = np.asarray(info["inliers"], dtype=bool)
        mat = pose.Rt
        if mask.sum() < MIN_INLIERS or not np.isfinite(mat).all():
            return None
        return mat, mask

    return solve


SOLVERS = {"poselib": poselib_solver, "pycolmap": pycolmap_solver}


def _stack(counts):
    start = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(counts, out=start[1:])
    return start


def mutual_matches(q_desc, q_start, m_desc, m_start, pair_q, pair_m, max_scores):
    """Mutual nearest neighbours (dot product) for every (query, map image) pair, batched.

    Returns (pair index, query keypoint, map row) of every mutual match. Pairs are sorted by size
    so that each padded batch wastes little; a batch holds at most ``max_scores`` similarities, and
    at most as many gathered descriptor entries: with the few keypoints per image of a sparse map,
    the query descriptors gathered for a batch outgrow its similarities (2.4 GB for a paper-size
    slice sparsified to 2 %, when only similarities were bounded).
    """
    import torch

    dim = q_desc.shape[1]
    q_desc, m_desc = torch.from_numpy(q_desc), torch.from_numpy(m_desc)
    nq, nm = q_start[pair_q + 1] - q_start[pair_q], m_start[pair_m + 1] - m_start[pair_m]
    order = np.lexsort((nq, nm))
    out = []
    lo = 0
    while lo < len(order):
        hi, max_q = lo + 1, nq[order[lo]]
        while hi < len(order):
            lq, lm = max(max_q, nq[order[hi]]), nm[order[hi]]
            if (hi + 1 - lo) * max(lq * lm, (lq + lm) * dim) > max_scores:
                break
            max_q = lq
            hi += 1
        batch = order[lo:hi]
        lq, lm = int(nq[batch].max()), int(nm[batch].max())
        iq, im = torch.arange(lq), torch.arange(lm)
        valid_q = iq[None] < torch.from_numpy(nq[batch])[:, None]
        valid_m = im[None] < torch.from_numpy(nm[batch])[:, None]
        rows_q = torch.from_numpy(q_start[pair_q[batch]])[:, None] + iq[None]
        rows_m = torch.from_numpy(m_start[pair_m[batch]])[:, None] + im[None]
        dq = q_desc[torch.where(valid_q, rows_q, 0)]
        dm = m_desc[torch.where(valid_m, rows_m, 0)]
        sim = torch.bmm(dq, dm.transpose(1, 2))
        sim.masked_fill_(~valid_m[:, None, :], -torch.inf)
        sim.masked_fill_(~valid_q[:, :, None], -torch.inf)
        nn_qm = sim.max(dim=2)[1]
        nn_mq = sim.max(dim=1)[1]
        mutual = valid_q & (torch.gather(nn_mq, 1, nn_qm) == iq[None])
        b, k = torch.nonzero(mutual, as_tuple=True)
        out.append(np.stack([batch[b.numpy()], k.numpy(), rows_m[b, nn_qm[b, k]].numpy()], axis=1))
        lo = hi
    return np.concatenate(out) if out else np.zeros((0, 3), dtype=np.int64)


def first_unique(*keys):
    """Mask of the items kept by a greedy pass that accepts an item unless an accepted earlier item
    shares one of its keys (kapture-localization's ``ignore`` strategy), without a Python loop:
    an item first among the remaining ones for every key is accepted; items sharing a key with it
    are rejected; repeat."""
    n = len(keys[0])
    accepted = np.zeros(n, dtype=bool)
    alive = np.ones(n, dtype=bool)
    while alive.any():
        idx = np.flatnonzero(alive)
        first = np.ones(len(idx), dtype=bool)
        for key in keys:
            _, pos = np.unique(key[idx], return_index=True)
            is_first = np.zeros(len(idx), dtype=bool)
            is_first[pos] = True
            first &= is_first
        accepted[idx[first]] = True
        alive[idx[first]] = False
        for key in keys:
            alive &= ~np.isin(key, key[idx[first]])
    return accepted


@dataclass
class Correspondences:
    """The fast localizer's deduplicated 2D-3D correspondences, sorted by query: query ``i``'s are
    rows ``bounds[i]:bounds[i + 1]`` (its keypoint index ``keypoint`` into ``xy[i]``, map point
    ``point``)."""

    query: np.ndarray
    keypoint: np.ndarray
    point: np.ndarray
    bounds: np.ndarray
    xy: list  # per query, its keypoints' pixel coordinates


def correspondences(m: MapIndex, q: Queries, pairs, conf: LocalizeConfig) -> Correspondences:
    map_index = {n: i for i, n in enumerate(m.names)}
    pair_q, pair_m, rank = [], [], []
    for qi, name in enumerate(q.names):
        for r, other in enumerate(pairs.get(name, [])):
            pair_q.append(qi), pair_m.append(map_index[other]), rank.append(r)
    pair_q, pair_m, rank = (np.asarray(a, dtype=np.int64) for a in (pair_q, pair_m, rank))
    # only the map images some query is paired with are read; pair_m becomes an index into them
    paired, pair_m_local = np.unique(pair_m, return_inverse=True)
    m_desc, m_point = _read_map_features(m, paired)
    m_start = _stack([len(d) for d in m_desc])
    q_xy, q_desc = _read_query_features(q)
    q_start = _stack([len(d) for d in q_desc])
    has_data = (m_start[pair_m_local + 1] > m_start[pair_m_local]) & (q_start[pair_q + 1] > q_start[pair_q])
    pair_q, pair_m, pair_m_local, rank = pair_q[has_data], pair_m[has_data], pair_m_local[has_data], rank[has_data]

    # rebinding drops the per-image arrays while matching runs: a paper-size slice's 700 query
    # images hold 1.3 GB of descriptors, which would otherwise be held twice
    q_desc, m_desc = np.concatenate(q_desc), np.concatenate(m_desc)
    matches = mutual_matches(q_desc, q_start, m_desc, m_start, pair_q, pair_m_local, conf.max_scores)
    pair, kp, row = matches[:, 0], matches[:, 1], matches[:, 2]
    point = np.concatenate(m_point)[row]
    seen = point >= 0  # a match to a keypoint observing no point gives no 2D-3D correspondence
    pair, kp, row, point = pair[seen], kp[seen], row[seen], point[seen]
    query = pair_q[pair]
    # kapture lists a pair's matches by keypoint of the image whose name sorts first
    map_first = np.array([m.names[j] < q.names[i] for i, j in zip(pair_q, pair_m)], dtype=bool)
    within = np.where(map_first[pair], row - m_start[pair_m_local[pair]], kp)
    order = np.lexsort((within, rank[pair], query))
    query, kp, point = query[order], kp[order], point[order]
    base = np.int64(max(len(m.points_xyz), int(q_start[-1])) + 1)
    keep = first_unique(query * base + kp, query * base + point)
    query, kp, point = query[keep], kp[keep], point[keep]
    bounds = np.searchsorted(query, np.arange(len(q.names) + 1))
    return Correspondences(query, kp, point, bounds, q_xy)


def solver(conf: LocalizeConfig, q: Queries):
    if conf.ransac not in SOLVERS:
        raise InputError(conf.ransac, f"unknown RANSAC; choose from {RANSACS}")
    return SOLVERS[conf.ransac](conf, {s: q.kd.sensors[s] for s in set(q.sensors)})


def estimate_poses(c: Correspondences, m: MapIndex, q: Queries, conf: LocalizeConfig, solve=None):
    """Each query's RANSAC PnP with ``conf.ransac``, over threads: [(cam_from_world, inlier mask) or None]."""
    solve = solve or solver(conf, q)

    def pnp(i):
        lo, hi = c.bounds[i], c.bounds[i + 1]
        if hi == lo:
            return None
        return solve(c.xy[i][c.keypoint[lo:hi]], m.points_xyz[c.point[lo:hi]], q.sensors[i])

    # RANSAC is most of the time; pycolmap and PoseLib both release the GIL, and each query's result
    # is the same as in a serial loop (both seed their RANSAC per call)
    with ThreadPoolExecutor(conf.workers or os.cpu_count()) as pool:
        return list(pool.map(pnp, range(len(q.names))))


def localize_fast(m: MapIndex, q: Queries, pairs, conf: LocalizeConfig) -> Localization:
    import quaternion

    t0 = time.time()
    solve = solver(conf, q)  # before matching: a camera PoseLib lacks is an error, found at once
    c = correspondences(m, q, pairs, conf)
    t1 = time.time()
    results = estimate_poses(c, m, q, conf, solve)
    poses, n_matches, n_inliers = {}, {}, {}
    inlier_mask = np.zeros(len(c.query), dtype=bool)
    for i, (name, ret) in enumerate(zip(q.names, results)):
        lo, hi = c.bounds[i], c.bounds[i + 1]
        n_matches[name], n_inliers[name] = int(hi - lo), 0
        if ret is None:
            continue
        mat, mask = ret
        poses[name] = kapture.PoseTransform(quaternion.from_rotation_matrix(mat[:3, :3]), mat[:3, 3])
        n_inliers[name] = int(mask.sum())
        inlier_mask[lo:hi] = mask
    inliers = {"query": c.query[inlier_mask], "keypoint": c.keypoint[inlier_mask], "point": c.point[inlier_mask]}
    info = {"ransac": conf.ransac, "ransac_seconds": time.time() - t1}
    return Localization(list(q.names), poses, n_matches, n_inliers, inliers, time.time() - t0, info)


def poses_agree(a, b, names, max_position=0.05, max_rotation_deg=0.5):
    """{name: bool}: both poses (world-to-camera kapture.PoseTransform, from ``a`` and ``b``) have
    camera centres within ``max_position`` metres and rotations within ``max_rotation_deg``, or
    neither dict holds the query (both unlocalized)."""
    import quaternion

    agree = {}
    for name in names:
        pa, pb = a.get(name), b.get(name)
        if pa is None or pb is None:
            agree[name] = pa is None and pb is None
            continue
        centre = np.linalg.norm(pa.inverse().t.ravel() - pb.inverse().t.ravel())
        angle = np.degrees(quaternion.rotation_intrinsic_distance(pa.r, pb.r))
        agree[name] = bool(centre <= max_position and angle <= max_rotation_deg)
    return agree


def write_query_kapture(out, q: Queries):
    """The queries as kapture-localization's scripts get them: a kapture of their sensors, rigs,
    records and features (copied inside it, under the map's type names, as the merge needs), and
    no poses: kapture_merge.py carries every pose of its inputs into the merged map, where the
    ground truth of the queries being localized has no place (even a query kapture holding its
    own features is not passed as it is)."""
    base = kapture.Kapture(sensors=q.kd.sensors, rigs=q.kd.rigs, records_camera=q.kd.records_camera)
    write_kapture(out, base, q.names, q.keypoints_dir, q.descriptors_dir, feature_types=q.feature_types)
    return Path(out)


class _Ids:
    """Stands in for a keypoint or a point array whose row ``i`` reads (i, i, i): given it,
    kapture-localization's get_correspondences returns, as 2D and 3D coordinates, the query
    keypoint and map point ids of the correspondences it keeps, in its order."""

    def __getitem__(self, i):
        return (i, i, i)


def kapture_inliers(merged, pairs_file, pairs, m: MapIndex, q: Queries, reports) -> dict:
    """The kapture localizer's inlier 2D-3D matches, laid out as the fast localizer's: {"query",
    "keypoint", "point"} arrays, by query in ``q.names`` order.

    kapture_pycolmap_localize.py's detailed report (``reports``: {query index: its json}) gives
    RANSAC's inliers as indices into the correspondences it posed (``num_inliers``; ``inliers``,
    the mask, is written as numpy's text, elided beyond 1000 entries), and not the correspondences.
    They come from kapture-localization's own get_correspondences, called as the script calls it
    (same matches, pairs in file order, the map's observations, its default strategies, which
    localize_kapture keeps), with _Ids for the query keypoints and the points3d.
    """
    from types import SimpleNamespace

    from kapture_localization.localization.correspondences import get_correspondences
    from kapture_localization.localization.DuplicateCorrespondencesStrategy import DuplicateCorrespondencesStrategy
    from kapture_localization.localization.RerankCorrespondencesStrategy import RerankCorrespondencesStrategy

    ktype = q.keypoints_type
    # the script's point_id_from_obs ({(map image, keypoint): point}), from the map's observations
    # (the merged kapture's: the queries bring none), for the paired map images only
    index = {name: i for i, name in enumerate(m.names)}
    paired = [index[name] for name in {other for ms in pairs.values() for other in ms}]
    rows = np.flatnonzero(np.isin(m.obs_image, paired))
    image_of = np.asarray(m.names, dtype=object)[m.obs_image[rows]].tolist()
    point_id_from_obs = dict(zip(zip(image_of, m.obs_keypoint[rows].tolist()), m.obs_point[rows].tolist()))
    found = {key: [np.zeros(0, dtype=np.int64)] for key in ("query", "keypoint", "point")}
    skip = [t for t in kcsv.KAPTURE_LOADABLE_TYPES if t not in (kapture.RecordsCamera, kapture.Matches)]
    with kcsv.get_all_tar_handlers(str(merged)) as tar_handlers:
        kd = kcsv.kapture_from_dir(str(merged), str(pairs_file), skip, tar_handlers)
        kd.matches[ktype].normalize()
        ids = _Ids()
        view = SimpleNamespace(matches=kd.matches, points3d=ids)  # all get_correspondences reads of it
        for qi, (path, detail) in sorted(reports.items()):
            name = q.names[qi]
            kps, _, pts, _ = get_correspondences(view, ktype, str(merged), tar_handlers, name, pairs[name],
                                                 point_id_from_obs, ids, None, DuplicateCorrespondencesStrategy.ignore,
                                                 RerankCorrespondencesStrategy.none)  # fmt: skip
            if len(pts) != detail["num_correspondences"]:
                raise RuntimeError(
                    f"{path}: {detail['num_correspondences']} correspondences posed, "
                    f"but get_correspondences gives {len(pts)}: did the pipeline's options change?"
                )
            inl = np.asarray(detail["num_inliers"], dtype=np.int64)
            found["query"].append(np.full(len(inl), qi, dtype=np.int64))
            found["keypoint"].append(np.asarray(kps, dtype=np.int64).reshape(-1, 2)[inl, 0])
            found["point"].append(np.asarray(pts, dtype=np.int64).reshape(-1, 3)[inl, 0])
    return {key: np.concatenate(parts) for key, parts in found.items()}


def localize_kapture(m: MapIndex, q: Queries, pairs, work, conf: LocalizeConfig) -> Localization:
    """kapture-localization's pycolmap pipeline, each step a subprocess; ``work`` is scratch space."""
    t0 = time.time()
    work.mkdir(parents=True, exist_ok=True)
    log = work / "pipeline.log"
    query_dir = write_query_kapture(work / "query", q)
    # kapture_pycolmap_localize.py stops on a pair whose map image has no features (a sparsified
    # map leaves some images without keypoints): such pairs cannot give a match, so drop them
    with_features = m.with_features
    kept = {name: [other for other in ms if other in with_features] for name, ms in pairs.items()}
    kept = {name: ms for name, ms in kept.items() if ms}
    pairs_file = write_pairs(work / "pairs.txt", kept)
    merged, localized = work / "merged", work / "localized"
    py = sys.executable
    run_tool([py, script_path("kapture_merge.py"), "-v", "info", "-i", m.path.absolute(), query_dir,
              "-o", merged, "--image_transfer", "skip"], log)  # fmt: skip
    run_tool([py, script_path("kapture_compute_matches.py"), "-v", "info", "-i", merged,
              "--pairsfile-path", pairs_file], log)  # fmt: skip
    run_tool([py, script_path("kapture_pycolmap_localize.py"), "-v", "info", "-i", merged, "--query", query_dir,
              "-o", localized, "--pairsfile-path", pairs_file, "--keypoints-type", q.keypoints_type,
              "--max-error", conf.max_error, "--min-num-iterations", conf.min_num_trials,
              "--max-num-iterations", conf.max_num_trials, "--write-detailed-report"], log)  # fmt: skip
    estimated = kcsv.trajectories_from_file(str(localized / "sensors" / "trajectories.txt"))
    records = {r[2]: (r[0], r[1]) for r in kapture.flatten(q.kd.records_camera)}
    poses, n_matches, n_inliers, reports = {}, {}, {}, {}
    for qi, name in enumerate(q.names):
        n_matches[name] = n_inliers[name] = 0
        report = localized / "pycolmap_cache" / f"{name}.json"
        if records[name] in estimated:
            poses[name] = estimated[records[name]]
            if not report.is_file():  # the script writes one for every pose, with --write-detailed-report
                raise RuntimeError(f"{report}: missing, but {name} was localized; see {log}")
            reports[qi] = (report, json.loads(report.read_text()))
            n_matches[name] = int(reports[qi][1]["num_correspondences"])
            n_inliers[name] = len(reports[qi][1]["num_inliers"])  # the inliers' indices, despite its name
    inliers = kapture_inliers(merged, pairs_file, kept, m, q, reports)
    return Localization(list(q.names), poses, n_matches, n_inliers, inliers, time.time() - t0, {"log": str(log)})


def localize(
    map_dir,
    query_dir,
    pairs_file,
    localizer="fast",
    keypoints=None,
    descriptors=None,
    conf=None,
    work=None,
    sensors=None,
    allow_unknown_pairs=False,
):
    """Localize the queries of ``query_dir`` on the kapture map ``map_dir``; returns a Localization.
    A pairs file naming more than a few images that neither kapture holds is refused unless
    ``allow_unknown_pairs`` (see pairs.read_pairs)."""
    if localizer not in LOCALIZERS:
        raise InputError(localizer, f"unknown localizer; choose from {LOCALIZERS}")
    conf = conf or LocalizeConfig()
    m = read_map(map_dir)
    q = read_queries(query_dir, m.feature_types, keypoints, descriptors, sensors)
    q_desc = q.descriptors_dir / "descriptors.txt"
    q_size, m_size = feature_config(kapture.Descriptors, q_desc).dsize, m.kd.descriptors[m.feature_types[1]].dsize
    if q_size != m_size:  # they could not be matched
        raise InputError(q_desc, f"{q_size}-D descriptors, but the map's are {m_size}-D")
    # every query image is known, not only those of ``sensors``: pairs of the other cameras'
    # queries are rightly in the file; the map's names are all its records, sparsified or not
    every_query = [name for _, _, name in kapture.flatten(q.kd.records_camera)]
    pairs = read_pairs(pairs_file, q.names, m.names, every_query + list(m.names), allow_unknown_pairs)
    if localizer == "fast":
        return localize_fast(m, q, pairs, conf), m, q
    if work is None:
        raise ValueError("the kapture localizer needs a work folder")
    return localize_kapture(m, q, pairs, Path(work), conf), m, q


def write_localized(out, loc: Localization, q: Queries, with_observations=True):
    """A localized query kapture: the queries, estimated poses and inlier 2D-3D matches."""
    base = kapture.Kapture(sensors=q.kd.sensors, rigs=q.kd.rigs, records_camera=q.kd.records_camera)
    records = {r[2]: (r[0], r[1]) for r in kapture.flatten(q.kd.records_camera)}
    base.trajectories = kapture.Trajectories()
    for name, pose in loc.poses.items():
        base.trajectories[records[name]] = pose
    observations = None
    if with_observations and loc.inliers is not None:
        observations = kapture.Observations()
        for qi, k, p in zip(*(loc.inliers[key].tolist() for key in ("query", "keypoint", "point"))):
            observations.add(p, q.keypoints_type, loc.names[qi], k)
        write_kapture(out, base, loc.names, q.keypoints_dir, q.descriptors_dir, observations=observations,
                      feature_types=q.feature_types)  # fmt: skip
    else:
        kcsv.kapture_to_dir(str(out), base)


def main(
    map_dir, query_dir, pairs_file, out, localizer="fast", keypoints=None, descriptors=None, conf=None, sensors=None,
    allow_unknown_pairs=False,
):  # fmt: skip
    with atomic_dir(out) as tmp:
        loc, _, q = localize(
            map_dir, query_dir, pairs_file, localizer, keypoints, descriptors, conf, tmp / "work", sensors,
            allow_unknown_pairs,
        )  # fmt: skip
        shutil.rmtree(tmp / "work", ignore_errors=True)
        write_localized(tmp, loc, q)
    how = localizer if localizer == "kapture" else f"{localizer}, {loc.info['ransac']} RANSAC"
    print(f"{out}: {len(loc.poses)}/{len(loc.names)} queries localized ({how}, {loc.seconds:.1f} s)")
    return loc


def add_localizer_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--map", required=True, help="kapture map (full or sparsified)")
    parser.add_argument("--query", required=True, help="query kapture (ground truth poses, if any, are not used)")
    parser.add_argument("--pairs", required=True, help="query-map image pairs file (see `dglmapsparse pairs`)")
    parser.add_argument("--localizer", choices=LOCALIZERS, default="fast")
    parser.add_argument("--keypoints", help="query keypoints folder, when the query kapture has no features")
    parser.add_argument("--descriptors", help="query descriptors folder, when the query kapture has no features")
    parser.add_argument("--query-sensors", help="comma-separated cameras: localize only their query images")
    parser.add_argument(
        "--allow-unknown-pairs",
        action="store_true",
        help="drop pairs naming an image in neither kapture even when they are more than "
        f"{MAX_UNKNOWN_SHARE:.0%}% of the file (default: refuse the file)",  # %%: argparse formats help
    )
    parser.add_argument("--max-error", type=float, default=LocalizeConfig.max_error, help="RANSAC threshold, px")
    parser.add_argument(
        "--max-trials",
        type=int,
        default=LocalizeConfig.max_num_trials,
        help="RANSAC trials at most (kapture's default)",
    )
    parser.add_argument(
        "--ransac",
        choices=RANSACS,
        help=f"the fast localizer's RANSAC PnP (default {LocalizeConfig.ransac}); kapture's runs pycolmap's",
    )


def add_arguments(parser: argparse.ArgumentParser):
    add_localizer_arguments(parser)
    parser.add_argument("--out", required=True, help="output localized query kapture")


def config(args):
    if args.max_error <= 0 or args.max_trials < LocalizeConfig.min_num_trials:
        raise InputError("--max-error/--max-trials", f"need > 0 px and >= {LocalizeConfig.min_num_trials} trials")
    # kapture_pycolmap_localize.py has no other RANSAC: say so rather than quietly run pycolmap's
    if args.localizer == "kapture" and args.ransac not in (None, "pycolmap"):
        raise InputError(f"--ransac {args.ransac}", "the kapture localizer runs pycolmap's RANSAC only")
    return LocalizeConfig(
        max_error=args.max_error, max_num_trials=args.max_trials, ransac=args.ransac or LocalizeConfig.ransac
    )


def run(args):
    conf = config(args)
    sensors = args.query_sensors.split(",") if args.query_sensors else None
    main(
        args.map, args.query, args.pairs, args.out, args.localizer, args.keypoints, args.descriptors, conf, sensors,
        args.allow_unknown_pairs,
    )  # fmt: skip
