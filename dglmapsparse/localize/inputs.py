"""The localizers' inputs and outputs: their options (``LocalizeConfig``), a map read for localizing
(``MapIndex``: images, points, observations, where the features are), the queries (``Queries``:
their own features or orphan folders), the feature files of paired images, and ``Localization``.

May import: io_utils, kapture_io.
"""

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional

import kapture
import numpy as np
from kapture.io.features import (
    get_descriptors_fullpath,
    get_keypoints_fullpath,
)

from ..io_utils import InputError
from ..kapture_io import (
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
)

LOCALIZERS = ("fast", "kapture")
OBSERVATIONS = ("inliers", "correspondences", "verified")  # what a localized query kapture stores as observations
RANSACS = ("pycolmap", "poselib")  # the fast localizer's PnP RANSAC; kapture's pipeline is pycolmap's


@dataclass
class LocalizeConfig:
    # RANSAC options of kapture_pycolmap_localize.py's defaults, so both localizers pose the same problem
    max_error: float = 8.0  # px
    min_inlier_ratio: float = 0.01
    min_num_trials: int = 1000
    max_num_trials: int = 100000
    confidence: float = 0.9999
    # the fast localizer only:
    precision: str = "auto"  # matching products: float32, or a reduced type where certified and quicker
    device: str = "auto"  # matching's torch device: cuda when torch sees one
    workers: int = 0  # threads for matching (torch's) and RANSAC (0: one per core)
    ransac: str = "pycolmap"  # "pycolmap" (the reference's) or "poselib" (quicker)
    matcher: str = "exact"  # "exact" (localize.mnn) or "reference" (the batched float32 matcher it replaced)


@dataclass
class Localization:
    names: list  # query image names, in records order
    poses: Dict[str, kapture.PoseTransform]  # world-to-camera, localized queries only
    n_matches: Dict[str, int]  # 2D-3D correspondences given to RANSAC
    n_inliers: Dict[str, int]
    inliers: Optional[dict] = None  # {"query", "keypoint", "point"} arrays of the inlier 2D-3D matches
    seconds: float = 0.0
    info: dict = field(default_factory=dict)
    correspondences: Optional[dict] = None  # the same arrays of every 2D-3D match posed to RANSAC
    verified: Optional[dict] = None  # those of matches that passed two-view verification (fast, on demand)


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
    them all): descriptors, the point each observes (-1: none), and pixels."""
    kconf = m.kd.keypoints[m.feature_types[0]]
    dconf = m.kd.descriptors[m.feature_types[1]]
    bounds = np.searchsorted(m.obs_image, np.arange(len(m.names) + 1))
    descs, points, pixels = [], [], []
    for i in images:
        name = m.names[i]
        if name not in kconf:  # no keypoints, and no observations (read_map checked)
            descs.append(np.zeros((0, dconf.dsize), np.float32)), points.append(np.zeros(0, np.int64))
            pixels.append(np.zeros((0, 2), np.float64))
            continue
        path = get_descriptors_fullpath(m.feature_types[1], str(m.path), name)
        kp_path = get_keypoints_fullpath(m.feature_types[0], str(m.path), name)
        k, d = read_image_features(kp_path, path, kconf, dconf, name)
        check_range(d, np.float32, path)
        d = np.asarray(d, dtype=np.float32)
        p = np.full(len(d), -1, dtype=np.int64)
        lo, hi = bounds[i], bounds[i + 1]
        check_observed_keypoints(m.path, name, m.obs_keypoint[lo:hi], len(d), kp_path)
        p[m.obs_keypoint[lo:hi]] = m.obs_point[lo:hi]
        descs.append(d), points.append(p), pixels.append(np.asarray(k[:, :2], dtype=np.float64))
    return descs, points, pixels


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
