"""Read a kapture map, and optionally a kapture of localized queries, into numpy arrays.

Everything structural goes through the ``kapture`` package's own readers, except
``reconstruction/observations.txt``: kapture's reader takes 10 s on a paper map, so a vectorized
reader parses kapture's grammar (tests/test_fast_reader.py holds it to kapture's arrays and
errors). Keypoints and descriptors stay numpy arrays (one read per image file), and only the
keypoints that observe a 3D point are kept, because those are the graph's keypoint nodes.

A *localized query kapture* is an ordinary kapture folder holding the query images
(``sensors/``), their keypoints and descriptors, the estimated poses, and
``reconstruction/observations.txt`` whose point ids are the *map's* point ids: the inlier
2D-3D matches of each localized query. ``localize_reference`` writes such folders.
"""

import argparse
import contextlib
import logging
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

import kapture
import kapture.io.csv as kcsv
import numpy as np
import quaternion
from kapture.io.features import (
    FEATURE_FILE_EXTENSION,
    get_descriptors_fullpath,
    get_features_fullpath,
    get_keypoints_fullpath,
    image_descriptors_from_file,
    image_keypoints_from_file,
)

from . import observations_text
from .io_utils import InputError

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
class ImageSet:
    names: List[str]
    sensor: np.ndarray  # (N_m,) int64 index into sensor_ids
    sensor_ids: List[str]
    timestamp: np.ndarray  # (N_m,) int64
    session: np.ndarray  # (N_m,) int64 index into session_names
    session_names: List[str]
    center: np.ndarray  # (N_m, 3) float64 camera centre in world frame, NaN when no pose
    n_keypoints: np.ndarray  # (N_m,) int64 keypoints in the kapture file (observing or not)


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


def _session_name(image_name):
    # Multi-session kaptures keep one top-level folder per session (CMU slices, our synthetic
    # world); a flat kapture is one session.
    return image_name.split("/", 1)[0] if "/" in image_name else ""


STRUCTURE_ONLY = [
    kapture.Keypoints,
    kapture.Descriptors,
    kapture.GlobalFeatures,
    kapture.Matches,
    kapture.Points3d,
    kapture.Observations,
]


def read_structure(path):
    """A kapture's sensors, rigs, poses and records: none of its features or reconstruction."""
    return read_kapture(path, STRUCTURE_ONLY)


def read_kapture(path, skip=(kapture.Observations, kapture.Matches, kapture.GlobalFeatures)):
    path = Path(path)
    if not path.is_dir():
        raise InputError(path, "not a folder")
    if not (path / "sensors" / "sensors.txt").is_file():
        raise InputError(path, "not a kapture folder (no sensors/sensors.txt)")
    try:
        # Observations are read separately, unfiltered: kapture_from_dir silently drops those
        # that name an image without keypoints, and we want to report them instead.
        with warnings.catch_warnings():
            # an empty points3d.txt makes numpy warn; we report it ourselves, in one line
            warnings.filterwarnings("ignore", message="loadtxt: input contained no data")
            return kcsv.kapture_from_dir(str(path), skip_list=list(skip))
    except Exception as e:  # kapture raises asserts/ValueErrors with no file name
        raise InputError(path, f"kapture could not read it: {type(e).__name__}: {e}") from e


def image_set(kd, path):
    if kd.records_camera is None or len(kd.records_camera) == 0:
        raise InputError(Path(path) / "sensors" / "records_camera.txt", "missing or empty")
    records = sorted(kapture.flatten(kd.records_camera), key=lambda r: r[2])
    names = [r[2] for r in records]
    if len(set(names)) != len(names):
        raise InputError(Path(path) / "sensors" / "records_camera.txt", "an image name appears twice")
    sensor_ids = sorted({r[1] for r in records})
    session_names = sorted({_session_name(n) for n in names})
    trajectories = kd.trajectories
    if trajectories is not None and kd.rigs is not None and len(kd.rigs) > 0:
        trajectories = kapture.rigs_remove(trajectories, kd.rigs)
    center = np.full((len(records), 3), np.nan)
    posed = [
        i for i, (ts, sensor, _) in enumerate(records) if trajectories is not None and (ts, sensor) in trajectories
    ]
    if posed:
        center[posed] = camera_centers([trajectories[records[i][0], records[i][1]] for i in posed])
    sensor_index = {s: i for i, s in enumerate(sensor_ids)}
    session_index = {s: i for i, s in enumerate(session_names)}
    return ImageSet(
        names=names,
        sensor=np.array([sensor_index[r[1]] for r in records], dtype=np.int64),
        sensor_ids=sensor_ids,
        timestamp=np.array([r[0] for r in records], dtype=np.int64),
        session=np.array([session_index[_session_name(n)] for n in names], dtype=np.int64),
        session_names=session_names,
        center=center,
        n_keypoints=np.zeros(len(records), dtype=np.int64),
    )


def camera_centers(poses):
    """(N, 3) ``pose.inverse().t`` of kapture world-to-camera poses, bit for bit: kapture's
    inverse() calls a numba function whose compilation costs 1-2 s in every process, so its
    arithmetic is repeated here on all poses at once, in the same order of operations."""
    q = quaternion.as_float_array(np.array([p.r for p in poses]))
    t = np.stack([p.t for p in poses]).reshape(-1, 3, 1)
    with np.errstate(divide="ignore", invalid="ignore"):  # a zero quaternion gives NaN, as in kapture
        norm = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2] + q[:, 3] * q[:, 3]
        w, x, y, z = q[:, 0] / norm, -q[:, 1] / norm, -q[:, 2] / norm, -q[:, 3] / norm  # r.inverse()
        # kapture.core.PoseTransform._as_rotation_matrix_njit of the inverse
        n = w * w + x * x + y * y + z * z
        unit = np.abs(n - 1.0) < 1e-14
        rot = np.empty((len(q), 3, 3))
        entries = (y**2 + z**2, x * y - z * w, x * z + y * w,
                   x * y + z * w, x**2 + z**2, y * z - x * w,
                   x * z - y * w, y * z + x * w, x**2 + y**2)  # fmt: skip
        for k, v in enumerate(entries):
            i, j = divmod(k, 3)
            scaled = np.where(unit, 2 * v, 2 * v / n)
            rot[:, i, j] = 1 - scaled if i == j else scaled
    return np.matmul(rot, t * -1.0)[:, :, 0]  # a stack of the 3x3 @ 3x1 products inverse() makes


def feature_types(kd, path, keypoints_type):
    kp_types = sorted((kd.keypoints or {}).keys())
    if not kp_types:
        raise InputError(Path(path) / "reconstruction" / "keypoints", "no keypoints")
    if keypoints_type is None:
        if len(kp_types) > 1:
            raise InputError(path, f"several keypoint types {kp_types}: choose one with --keypoints-type")
        keypoints_type = kp_types[0]
    if keypoints_type not in kp_types:
        raise InputError(path, f"no keypoints of type {keypoints_type!r} (has {kp_types})")
    desc_types = sorted(t for t, d in (kd.descriptors or {}).items() if d.keypoints_type == keypoints_type)
    if not desc_types:
        raise InputError(
            Path(path) / "reconstruction" / "descriptors", f"no descriptors for keypoints {keypoints_type!r}"
        )
    return keypoints_type, desc_types[0]


@contextlib.contextmanager
def _small_pages():
    """Without numpy's madvise(MADV_HUGEPAGE) of its arrays of 4 MB or more, while reading a map:
    where the kernel compacts memory to find huge pages (transparent_hugepage/defrag = madvise,
    as on the paper's machine), the 720 MB descriptor array of a paper map took 1-2 s of system
    time to fault in, against 0.2 s in 4 kB pages."""
    set_hugepage = getattr(np.core.multiarray, "_set_madvise_hugepage", None)  # numpy >= 1.20
    if set_hugepage is None:
        yield
        return
    previous = set_hugepage(False)
    try:
        yield
    finally:
        set_hugepage(previous)


@_small_pages()
def read_observations(path, keypoints_type, image_names, n_points, reader="fast"):
    """Flat (point, image, keypoint) arrays of the observations of ``keypoints_type``, sorted by
    (image, keypoint). ``reader="kapture"`` reads them with kapture's own reader, the reference
    the default vectorized reader is tested against: both give the same arrays and errors."""
    if reader not in ("fast", "kapture"):
        raise ValueError(f"reader must be 'fast' or 'kapture', not {reader!r}")
    obs_file = Path(path) / "reconstruction" / "observations.txt"
    if not obs_file.is_file():
        raise InputError(obs_file, "missing: the kapture has no observations")
    parsed = observations_text.read(obs_file, keypoints_type, image_names) if reader == "fast" else None
    if parsed is None:  # asked for, or a file the fast reader leaves to kapture (e.g. a bad line)
        parsed = _observations_kapture(obs_file, keypoints_type, image_names)
    point, image, keypoint = parsed
    if len(point) == 0:
        raise InputError(obs_file, f"no observations of keypoint type {keypoints_type!r}")
    if n_points is not None and (point.max() >= n_points or point.min() < 0):
        bad = int(point[(point >= n_points) | (point < 0)][0])
        raise InputError(obs_file, f"point id {bad} does not exist (the map has {n_points} points)")
    # Sorting by (image, keypoint) lets us read each feature file once, in order.
    order = _sort_by(image, keypoint)
    return point[order], image[order], keypoint[order]


def _sort_by(major, minor):
    """np.lexsort((minor, major)); as two stable radix sorts when both fit in 16 bits (8x faster)."""
    if len(major) == 0 or max(major.max(), minor.max()) > 0xFFFF or min(major.min(), minor.min()) < 0:
        return np.lexsort((minor, major))
    order = np.argsort(minor.astype(np.uint16), kind="stable")
    return order[np.argsort(major[order].astype(np.uint16), kind="stable")]


def _observations_kapture(obs_file, keypoints_type, image_names):
    """(point, image, keypoint) of ``keypoints_type`` from kapture's reader, in its dict's order."""
    try:
        observations = kcsv.observations_from_file(str(obs_file))
    except Exception as e:
        raise InputError(obs_file, f"kapture could not read it: {type(e).__name__}: {e}") from e
    image_index = {n: i for i, n in enumerate(image_names)}
    points, images, kps = [], [], []
    for point_id in observations.keys():
        for image_name, kp in observations[point_id].get(keypoints_type, []):
            if image_name not in image_index:
                raise observations_text.unknown_image(obs_file, point_id, image_name)
            points.append(point_id)
            images.append(image_index[image_name])
            kps.append(kp)
    try:
        return tuple(np.asarray(a, dtype=np.int64) for a in (points, images, kps))
    except OverflowError as e:  # kapture reads ids of any size
        raise InputError(obs_file, f"a point or keypoint id does not fit in 64 bits: {e}") from e


# The ASCII characters str.strip() removes (chr(b).isspace()): kapture strips every field with it.
def read_image_features(kp_file, desc_file, kconf, dconf, name):
    """One image's keypoints and descriptors, read with kapture's readers: the one place every
    stage (graph, localize, sparsify) reads feature files. ``kconf`` / ``dconf`` give dtype and
    size (a kapture feature set or config). A missing or unreadable file, a keypoint/descriptor
    count mismatch or a non-finite descriptor is an InputError naming the file."""
    for f, what in ((kp_file, "keypoints"), (desc_file, "descriptors")):
        if not Path(f).is_file():
            raise InputError(f, f"missing: the {what} of image {name!r}")
    try:
        kps = image_keypoints_from_file(str(kp_file), kconf.dtype, kconf.dsize)
        descs = image_descriptors_from_file(str(desc_file), dconf.dtype, dconf.dsize)
    except ValueError as e:
        raise InputError(kp_file, f"unreadable feature file pair: {e}") from e
    if len(kps) != len(descs):
        raise InputError(desc_file, f"{len(descs)} descriptors but {len(kps)} keypoints in {kp_file}")
    if np.issubdtype(descs.dtype, np.floating) and not _all_finite(descs):
        raise InputError(desc_file, "descriptors contain NaN or infinite values")
    return kps, descs


def _all_finite(a):
    # A finite sum has no NaN or infinite term (they make it NaN or infinite), and summing takes
    # a third of isfinite().all()'s time; only an overflowing sum needs the element-wise test.
    with np.errstate(over="ignore", invalid="ignore"):
        return bool(np.isfinite(a.sum())) or bool(np.isfinite(a).all())


@_small_pages()
def _read_features(kd, path, images, image, keypoint, keypoints_type, descriptors_type, dtype):
    kconf = kd.keypoints[keypoints_type]
    dconf = kd.descriptors[descriptors_type]
    xy = np.empty((len(image), 2), dtype=np.float32)
    desc = np.empty((len(image), dconf.dsize), dtype=dtype)
    bounds = np.searchsorted(image, np.arange(len(images.names) + 1))
    for i, name in enumerate(images.names):
        lo, hi = bounds[i], bounds[i + 1]
        kp_file = get_keypoints_fullpath(keypoints_type, str(path), name)
        desc_file = get_descriptors_fullpath(descriptors_type, str(path), name)
        if not Path(kp_file).is_file():
            if hi == lo:
                continue  # an image without keypoints that no observation names
            raise InputError(kp_file, f"missing, but observations name keypoints of image {name!r}")
        kps, descs = read_image_features(kp_file, desc_file, kconf, dconf, name)
        images.n_keypoints[i] = len(kps)
        rows = keypoint[lo:hi]
        if hi > lo and (rows.max() >= len(kps) or rows.min() < 0):
            bad = int(rows[(rows >= len(kps)) | (rows < 0)][0])
            raise InputError(
                Path(path) / "reconstruction" / "observations.txt",
                f"keypoint {bad} of image {name!r} does not exist ({len(kps)} keypoints in {kp_file})",
            )
        xy[lo:hi] = kps[rows, :2]
        desc[lo:hi] = descs[rows]
    return xy, desc


def _observed_features(kd, path, images, n_points, keypoints_type, descriptor_dtype):
    """The observations of ``path`` with their keypoints' positions and descriptors."""
    keypoints_type, descriptors_type = feature_types(kd, path, keypoints_type)
    point, image, keypoint = read_observations(path, keypoints_type, images.names, n_points)
    xy, desc = _read_features(
        kd, path, images, image, keypoint, keypoints_type, descriptors_type, DESCRIPTOR_DTYPES[descriptor_dtype]
    )
    return Observations(point, image, keypoint, xy, desc), keypoints_type, descriptors_type


def load_map(path, keypoints_type: Optional[str] = None, descriptor_dtype: str = "float16") -> KaptureMap:
    """Load a kapture SfM map: images, poses, points3d, and the keypoints observing them."""
    kd = read_kapture(path)
    points_file = Path(path) / "reconstruction" / "points3d.txt"
    if kd.points3d is None or len(kd.points3d) == 0:
        raise InputError(points_file, "the map has no points3d")
    xyz = np.asarray(kd.points3d[:, :3], dtype=np.float64)
    if not np.isfinite(xyz).all():
        raise InputError(points_file, "points3d contain NaN or infinite coordinates")
    images = image_set(kd, path)
    obs, keypoints_type, descriptors_type = _observed_features(
        kd, path, images, len(xyz), keypoints_type, descriptor_dtype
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
    obs, _, _ = _observed_features(kd, path, images, n_map_points, keypoints_type, descriptor_dtype)
    logger.info("queries %s: %d images, %d 2D-3D matches", path, len(images.names), len(obs.point))
    return LocalizedQueries(str(Path(path).absolute()), images, obs)


def feature_files(kind, folder, image_name):
    """Path of one image's feature file in a features folder (the one holding keypoints.txt)."""
    return Path(folder) / (image_name + FEATURE_FILE_EXTENSION[kind])


def feature_type(folder):
    """kapture 1.1 names a feature *type* by its folder: ``reconstruction/keypoints/TYPE`` inside
    a kapture, ``TYPE/keypoints`` for kapture-localization's orphan features."""
    folder = Path(folder).absolute()
    return folder.parent.name if folder.name in ("keypoints", "descriptors") else folder.name


def write_kapture(
    out, base, image_names, keypoints_dir, descriptors_dir, points3d=None, observations=None, feature_types=None
):
    """Write a self-contained kapture: ``base``'s sensors/rigs/poses for ``image_names``, their
    feature files copied from the given feature folders, and an optional reconstruction.

    ``base`` is a kapture.Kapture (as read by kapture_from_dir); the output is written with
    kapture's own writers into ``out``, which must be a fresh folder (callers use atomic_dir).
    ``feature_types`` = (keypoints type, descriptors type) names the features in the output
    (default: the names of their folders), e.g. to match a map's when they are merged with it.
    """
    keep = set(image_names)
    records = kapture.RecordsCamera()
    for ts, sensor, name in kapture.flatten(base.records_camera):
        if name in keep:
            records[ts, sensor] = name
    ktype, dtype = feature_types or (feature_type(keypoints_dir), feature_type(descriptors_dir))
    kconf = kcsv.keypoints_config_from_file(str(Path(keypoints_dir) / "keypoints.txt"))
    dconf = kcsv.descriptors_config_from_file(str(Path(descriptors_dir) / "descriptors.txt"))
    with_features = {n for n in keep if feature_files(kapture.Keypoints, keypoints_dir, n).is_file()}
    keypoints = kapture.Keypoints(kconf.name, kconf.dtype, kconf.dsize, with_features)
    descriptors = kapture.Descriptors(
        dconf.name,
        dconf.dtype,
        dconf.dsize,
        ktype if feature_types else dconf.keypoints_type,
        dconf.metric_type,
        with_features,
    )
    kd = kapture.Kapture(
        sensors=base.sensors,
        rigs=base.rigs,
        trajectories=base.trajectories,
        records_camera=records,
        keypoints={ktype: keypoints},
        descriptors={dtype: descriptors},
        points3d=points3d,
        observations=observations,
    )
    kcsv.kapture_to_dir(str(out), kd)
    for kind, src, ftype in ((kapture.Keypoints, keypoints_dir, ktype), (kapture.Descriptors, descriptors_dir, dtype)):
        for name in with_features:
            dst = Path(get_features_fullpath(kind, ftype, str(out), name))
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(feature_files(kind, src, name), dst)
    return ktype, dtype


FEATURE_KINDS = {
    kapture.Keypoints: "keypoints",
    kapture.Descriptors: "descriptors",
    kapture.GlobalFeatures: "global_features",
}


def feature_subset(features, names, keypoints_type=None):
    """A kapture feature set of ``features``' kind and configuration holding ``names`` (descriptors
    may be given another keypoints type, when their keypoints are renamed)."""
    if isinstance(features, kapture.Descriptors):
        return kapture.Descriptors(features.type_name, features.dtype, features.dsize,
                                   keypoints_type or features.keypoints_type, features.metric_type, names)  # fmt: skip
    if isinstance(features, kapture.GlobalFeatures):
        return kapture.GlobalFeatures(features.type_name, features.dtype, features.dsize, features.metric_type, names)
    return kapture.Keypoints(features.type_name, features.dtype, features.dsize, names)


def write_image_subset(out, sources, image_names, link=False):
    """A kapture at ``out`` (a fresh folder) holding the images ``image_names`` gathered from the
    kaptures ``sources``: their sensors (which must agree), records, poses, and every keypoint,
    descriptor and global-feature type they carry for those images, the feature files copied or,
    with ``link``, symlinked (maps of a real dataset hold gigabytes of them)."""
    keep = set(image_names)
    sensors, records, poses = kapture.Sensors(), kapture.RecordsCamera(), kapture.Trajectories()
    features = {kind: {} for kind in FEATURE_KINDS}
    files = []
    for root in map(Path, sources):
        kd = read_kapture(root, skip=(kapture.Observations, kapture.Matches, kapture.Points3d))
        for sid, sensor in kd.sensors.items():
            if sid in sensors and str(sensors[sid]) != str(sensor):
                raise InputError(root / "sensors" / "sensors.txt", f"sensor {sid} differs from the other kapture's")
            sensors[sid] = sensor
        for ts, sid, name in kapture.flatten(kd.records_camera or {}):
            if name in keep:
                records[ts, sid] = name
                if kd.trajectories is not None and (ts, sid) in kd.trajectories:
                    poses[ts, sid] = kd.trajectories[ts, sid]
        for kind, attr in FEATURE_KINDS.items():
            for ftype, feats in (getattr(kd, attr) or {}).items():
                names = keep & set(feats)
                previous = features[kind].get(ftype)
                if previous is not None and (previous.dtype, previous.dsize) != (feats.dtype, feats.dsize):
                    raise InputError(root, f"{attr} {ftype} differ in type or size from the other kapture's")
                features[kind][ftype] = feature_subset(feats, names | set(previous or ()))
                files += [(kind, ftype, get_features_fullpath(kind, ftype, str(root), name), name) for name in names]
    kd = kapture.Kapture(
        sensors=sensors, records_camera=records, trajectories=poses if len(poses) else None,
        **{attr: features[kind] or None for kind, attr in FEATURE_KINDS.items()},
    )  # fmt: skip
    kcsv.kapture_to_dir(str(out), kd)
    for kind, ftype, src, name in files:
        dst = Path(get_features_fullpath(kind, ftype, str(out), name))
        dst.parent.mkdir(parents=True, exist_ok=True)
        if link:
            dst.symlink_to(Path(src).absolute())
        else:
            shutil.copyfile(src, dst)
    (Path(out) / "sensors" / "records_data").mkdir(parents=True, exist_ok=True)  # COLMAP checks it exists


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
