"""A kapture map, or a kapture of localized queries, as numpy arrays, with the checks every command
that reads a map makes (``read_map_kapture``, ``read_map_observations``): ``load_map`` and
``load_localized_queries`` are what the graph builder reads.

May import: io_utils, kapture_io.read, kapture_io.observations, kapture_io.features.
"""

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import kapture
import numpy as np
from kapture.io.features import get_features_fullpath

from ..io_utils import InputError
from .features import _all_finite, _read_features
from .observations import check_one_point_per_keypoint, read_observations
from .read import FEATURE_KINDS, ImageSet, feature_types, image_set, read_kapture

logger = logging.getLogger(__name__)

DESCRIPTOR_DTYPES = {"float16": np.float16, "float32": np.float32}


@dataclass
class Observations:
    """Observations of map points as flat arrays; row i is one keypoint node."""

    point: np.ndarray  # (N_o,) int64 map point id
    image: np.ndarray  # (N_o,) int64 index into the image list
    keypoint: np.ndarray  # (N_o,) int64 row in the image's kapture keypoint file
    xy: np.ndarray  # (N_o, 2) float32 keypoint position in pixels
    desc: np.ndarray  # (N_o, D) float16/float32


@dataclass
class KaptureMap:
    path: str
    images: ImageSet
    points_xyz: np.ndarray  # (N_p, 3) float64
    obs: Observations
    keypoints_type: str
    descriptors_type: str
    descriptor_source_dtype: str
    extra: dict = field(default_factory=dict)


@dataclass
class LocalizedQueries:
    path: str
    images: ImageSet
    obs: Observations  # obs.point refers to the map's points


def read_map_kapture(path):
    """(kapture, ImageSet, (N_p, 3) point positions) of the SfM map at ``path``, checked: it is
    a kapture kapture can read, with images, points3d, finite point positions and finite poses.
    Every command that reads a map (graph, sparsify, localize, evaluate) starts here."""
    kd = read_kapture(path)
    points_file = Path(path) / "reconstruction" / "points3d.txt"
    if kd.points3d is None or len(kd.points3d) == 0:
        raise InputError(points_file, "the map has no points3d")
    xyz = np.asarray(kd.points3d[:, :3], dtype=np.float64)
    if not _all_finite(xyz):
        raise InputError(points_file, "points3d contain NaN or infinite coordinates")
    return kd, image_set(kd, path), xyz


def read_map_observations(kd, path, images, n_points, keypoints_type=None, posed=True):
    """((keypoints type, descriptors type), (point, image, keypoint)) of a map read by
    read_map_kapture: read_observations' checks, one point per keypoint, and every observing
    image with feature files (kapture lists those it finds) and, if ``posed`` (a map's images
    are; localized queries need not be), a pose."""
    types = feature_types(kd, path, keypoints_type)
    point, image, keypoint = read_observations(path, types[0], images.names, n_points)
    check_one_point_per_keypoint(path, images.names, point, image, keypoint)
    check_observing_images(kd, path, images, image, types, posed)
    return types, (point, image, keypoint)


def check_observing_images(kd, path, images, image, types, posed):
    """The images of the observations ``image`` (indices into ``images``, sorted) have feature
    files of ``types`` and, if ``posed``, a pose: else an InputError naming the first."""
    observing = image[np.flatnonzero(np.diff(image, prepend=-1))]  # unique, as image is sorted
    if posed:
        unposed = observing[np.isnan(images.center[observing, 0])]
        if len(unposed):
            raise InputError(
                Path(path) / "sensors" / "trajectories.txt",
                f"image {images.names[unposed[0]]!r} observes points but has no pose (an SfM map's images have one)",
            )
    for kind, ftype, features in ((kapture.Keypoints, types[0], kd.keypoints),
                                  (kapture.Descriptors, types[1], kd.descriptors)):  # fmt: skip
        have = features[ftype]
        missing = [i for i in observing.tolist() if images.names[i] not in have]
        if missing:
            name = images.names[missing[0]]
            what = FEATURE_KINDS[kind]
            raise InputError(get_features_fullpath(kind, ftype, str(path), name),
                             f"missing, but observations name {what} of image {name!r}")  # fmt: skip


def _observed_features(kd, path, images, n_points, keypoints_type, descriptor_dtype, posed):
    """The observations of ``path`` with their keypoints' positions and descriptors."""
    types, (point, image, keypoint) = read_map_observations(kd, path, images, n_points, keypoints_type, posed)
    keypoints_type, descriptors_type = types
    xy, desc = _read_features(
        kd, path, images, image, keypoint, keypoints_type, descriptors_type, DESCRIPTOR_DTYPES[descriptor_dtype]
    )
    return Observations(point, image, keypoint, xy, desc), keypoints_type, descriptors_type


def load_map(path, keypoints_type: Optional[str] = None, descriptor_dtype: str = "float16") -> KaptureMap:
    """Load a kapture SfM map: images, poses, points3d, and the keypoints observing them."""
    kd, images, xyz = read_map_kapture(path)
    obs, keypoints_type, descriptors_type = _observed_features(
        kd, path, images, len(xyz), keypoints_type, descriptor_dtype, posed=True
    )
    logger.info("map %s: %d images, %d points, %d observations", path, len(images.names), len(xyz), len(obs.point))
    return KaptureMap(
        path=str(Path(path).absolute()),
        images=images,
        points_xyz=xyz,
        obs=obs,
        keypoints_type=keypoints_type,
        descriptors_type=descriptors_type,
        descriptor_source_dtype=np.dtype(kd.descriptors[descriptors_type].dtype).name,
    )


def load_localized_queries(
    path, n_map_points: int, keypoints_type: Optional[str] = None, descriptor_dtype: str = "float16"
) -> LocalizedQueries:
    """Load query images and their inlier 2D-3D matches to the map (map point ids)."""
    kd = read_kapture(path)
    images = image_set(kd, path)
    obs, _, _ = _observed_features(kd, path, images, n_map_points, keypoints_type, descriptor_dtype, posed=False)
    logger.info("queries %s: %d images, %d 2D-3D matches", path, len(images.names), len(obs.point))
    return LocalizedQueries(str(Path(path).absolute()), images, obs)
