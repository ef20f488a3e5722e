"""kapture I/O: read a kapture map, and optionally a kapture of localized queries, into numpy arrays;
write kaptures. ``dglmapsparse inspect`` summarizes a map as the graph builder reads it.

Everything structural goes through the ``kapture`` package's own readers, except
``reconstruction/observations.txt``: kapture's reader takes 10 s on a paper map, so a vectorized
reader parses kapture's grammar (tests/test_kapture_io.py holds it to kapture's arrays and
errors). Keypoints and descriptors stay numpy arrays (one read per image file), and only the
keypoints that observe a 3D point are kept, because those are the graph's keypoint nodes.

A *localized query kapture* is an ordinary kapture folder holding the query images
(``sensors/``), their keypoints and descriptors, the estimated poses, and
``reconstruction/observations.txt`` whose point ids are the *map's* point ids: the inlier
2D-3D matches of each localized query. ``localize_reference`` writes such folders.

Every command that reads a map (graph, sparsify, localize, evaluate) checks it here, the same
way: ``read_map_kapture`` (readable by kapture, points3d present and finite, poses whole and
finite), ``read_map_observations`` (observations naming existing images, keypoints and points,
one point per keypoint, observing images posed and with feature files) and, for each feature
file, ``read_image_features`` (a whole number of rows of its config's dtype and dsize, as many
keypoints as descriptors, finite values). Bad input is an InputError naming the file (cases:
tests/test_bad_input.py; random damage: tests/test_fuzz.py). The checks over observations and
features are numpy passes, a small part of reading the files.

The parts: ``read`` (structure, feature configs, images and poses), ``observations`` and
``observations_text`` (observations.txt), ``features`` (keypoint and descriptor files),
``load`` (a map or localized queries as arrays, with every map check), ``write`` (kaptures and
image subsets). Every name is importable from ``dglmapsparse.kapture_io``.

May import: io_utils; within kapture_io: read, observations, observations_text, features, load, write.
"""

import argparse

from . import observations_text
from .features import check_observed_keypoints, check_range, read_image_features
from .load import (
    DESCRIPTOR_DTYPES,
    KaptureMap,
    LocalizedQueries,
    Observations,
    check_observing_images,
    load_localized_queries,
    load_map,
    read_map_kapture,
    read_map_observations,
)
from .observations import check_one_point_per_keypoint, read_observations
from .read import (
    FEATURE_CONFIG_READERS,
    FEATURE_KINDS,
    LOAD_ORDER,
    MAX_DSIZE,
    RECONSTRUCTION,
    STRUCTURE_ONLY,
    ImageSet,
    camera_centers,
    feature_config,
    feature_files,
    feature_type,
    feature_types,
    image_set,
    pose_centers,
    read_kapture,
    read_structure,
)
from .write import feature_subset, write_image_subset, write_kapture

__all__ = [
    "observations_text", "check_observed_keypoints", "check_range", "read_image_features", "DESCRIPTOR_DTYPES",
    "KaptureMap", "LocalizedQueries", "Observations", "check_observing_images", "load_localized_queries",
    "load_map", "read_map_kapture", "read_map_observations", "check_one_point_per_keypoint", "read_observations",
    "FEATURE_CONFIG_READERS", "FEATURE_KINDS", "LOAD_ORDER", "MAX_DSIZE", "RECONSTRUCTION", "STRUCTURE_ONLY",
    "ImageSet", "camera_centers", "feature_config", "feature_files", "feature_type", "feature_types", "image_set",
    "pose_centers", "read_kapture", "read_structure", "feature_subset", "write_image_subset", "write_kapture",
]  # fmt: skip


def main(map_path, queries_path=None, keypoints_type=None):
    kmap = load_map(map_path, keypoints_type)
    n_images, n_points, n_obs = len(kmap.images.names), len(kmap.points_xyz), len(kmap.obs.point)
    desc = f"{kmap.descriptor_source_dtype} x {kmap.obs.desc.shape[1]}"
    print(
        f"{map_path}: {n_images} images, {n_points} points, {n_obs} observations, "
        f"keypoints {kmap.keypoints_type!r}, descriptors {kmap.descriptors_type!r} ({desc})"
    )
    if queries_path:
        q = load_localized_queries(queries_path, len(kmap.points_xyz), keypoints_type)
        print(f"{queries_path}: {len(q.images.names)} query images, {len(q.obs.point)} 2D-3D matches")
    return kmap


def add_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--map", required=True, help="kapture map folder (points3d, observations, features)")
    parser.add_argument("--queries", help="kapture of localized queries (observations refer to map points)")
    parser.add_argument("--keypoints-type", help="keypoint type to use when the kapture holds several")


def run(args):
    main(args.map, args.queries, args.keypoints_type)
