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

Every command that reads a map (graph, sparsify, localize, evaluate) checks it here, the same
way: ``read_map_kapture`` (readable by kapture, points3d present and finite, poses whole and
finite), ``read_map_observations`` (observations naming existing images, keypoints and points,
one point per keypoint, observing images posed and with feature files) and, for each feature
file, ``read_image_features`` (a whole number of rows of its config's dtype and dsize, as many
keypoints as descriptors, finite values). Bad input is an InputError naming the file (cases:
tests/test_bad_input.py; random damage: tests/test_fuzz.py). The checks over observations and
features are numpy passes, a small part of reading the files.
"""

import argparse
import contextlib
import logging
import os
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


# The parts kapture_from_dir loads after sensors.txt, in its order (each may depend on the earlier ones).
LOAD_ORDER = [
    kapture.Rigs, kapture.Trajectories, kapture.RecordsCamera, kapture.RecordsDepth, kapture.RecordsLidar,
    kapture.RecordsWifi, kapture.RecordsBluetooth, kapture.RecordsGnss, kapture.RecordsAccelerometer,
    kapture.RecordsGyroscope, kapture.RecordsMagnetic, kapture.Keypoints, kapture.Descriptors,
    kapture.GlobalFeatures, kapture.Matches, kapture.Points3d, kapture.Observations,
]  # fmt: skip
RECONSTRUCTION = (kapture.Keypoints, kapture.Descriptors, kapture.Points3d)
FEATURE_CONFIG_READERS = {
    kapture.Keypoints: kcsv.keypoints_config_from_file,
    kapture.Descriptors: kcsv.descriptors_config_from_file,
    kapture.GlobalFeatures: kcsv.global_features_config_from_file,
}
# No local feature has more values per keypoint; a larger dsize is a damaged config file.
MAX_DSIZE = 1 << 24


def read_kapture(path, skip=(kapture.Observations, kapture.Matches, kapture.GlobalFeatures)):
    path = Path(path)
    if not path.is_dir():
        raise InputError(path, "not a folder")
    sensors_file = path / "sensors" / "sensors.txt"
    if not sensors_file.is_file():
        raise InputError(path, "not a kapture folder (no sensors/sensors.txt)")
    skip = list(skip)
    version, current = kcsv.get_version_from_csv_file(str(sensors_file)), kcsv.current_format_version()
    if version is None:
        raise InputError(sensors_file, f"no kapture format header (its first line is '# kapture format: {current}')")
    # kapture skips the reconstruction of another format with a log line, and we would then say
    # the map has no points: the version is the problem
    if version != current and any(t not in skip for t in RECONSTRUCTION):
        raise InputError(sensors_file, f"kapture format {version}: the reconstruction is read in format {current} only")
    try:
        # Observations are read separately, unfiltered: kapture_from_dir silently drops those
        # that name an image without keypoints, and we want to report them instead.
        return _kapture_from_dir(path, skip)
    except Exception as e:  # kapture raises asserts/ValueErrors with no file name
        what = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        raise InputError(_unreadable_part(path, skip), f"kapture could not read it: {what}") from e


def _kapture_from_dir(path, skip):
    with warnings.catch_warnings():
        # an empty points3d.txt makes numpy warn; we report it ourselves, in one line
        warnings.filterwarnings("ignore", message="loadtxt: input contained no data")
        return kcsv.kapture_from_dir(str(path), skip_list=list(skip))


def _unreadable_part(path, skip):
    """The file kapture_from_dir fails on (its errors name none): the first part, in its loading
    order, that fails to load with the parts before it; the kapture folder if none does. Only
    called after a failure, so that reading a kapture costs no more than kapture's reader."""
    parts = [t for t in LOAD_ORDER if t not in skip]
    for k, part in enumerate([kapture.Sensors] + parts):
        try:
            _kapture_from_dir(path, [t for t in LOAD_ORDER if t not in parts[:k]])
        except Exception:
            return _part_file(path, part)
    return path


def _part_file(path, part):
    if part in FEATURE_CONFIG_READERS:  # one config file per feature type: the first kapture cannot read
        for ftype in sorted(kcsv.list_features(part, str(path))):
            config = path / kcsv.FEATURES_CSV_FILENAMES[part](ftype)
            try:
                FEATURE_CONFIG_READERS[part](str(config))
            except Exception:
                return config
        return path / kapture.io.features.FEATURES_DATA_DIRNAMES[part]
    return path / kcsv.CSV_FILENAMES[part] if part in kcsv.CSV_FILENAMES else path


def feature_config(kind, config_file, conf=None):
    """A keypoints or descriptors config (``conf``, or read from ``config_file`` by kapture's
    reader), checked: a numeric dtype, a dsize (keypoints: at least x and y) the files can be
    read with."""
    what = FEATURE_KINDS[kind]
    if conf is None:
        try:
            conf = FEATURE_CONFIG_READERS[kind](str(config_file))
        except Exception as e:  # kapture eval()s the dtype: a NameError for an unknown one
            raise InputError(config_file, f"kapture could not read it: {type(e).__name__}: {e}") from e
    try:
        dtype = np.dtype(conf.dtype)
    except TypeError:
        dtype = None
    if dtype is None or not (np.issubdtype(dtype, np.integer) or np.issubdtype(dtype, np.floating)):
        raise InputError(config_file, f"dtype {getattr(conf.dtype, '__name__', conf.dtype)} is not a number type")
    least = 2 if kind is kapture.Keypoints else 1  # x, y
    if not isinstance(conf.dsize, int) or not least <= conf.dsize <= MAX_DSIZE:
        raise InputError(config_file, f"dsize {conf.dsize} is not a size of {what} ({least} to {MAX_DSIZE} values)")
    return conf


def image_set(kd, path):
    records_file = Path(path) / "sensors" / "records_camera.txt"
    if kd.records_camera is None or len(kd.records_camera) == 0:
        raise InputError(records_file, "missing or empty")
    records = sorted(kapture.flatten(kd.records_camera), key=lambda r: r[2])
    names = [r[2] for r in records]
    if len(set(names)) != len(names):
        raise InputError(records_file, "an image name appears twice")
    try:
        timestamp = np.array([r[0] for r in records], dtype=np.int64)
    except OverflowError:  # kapture reads timestamps of any size
        raise InputError(records_file, "a timestamp does not fit in 64 bits") from None
    sensor_ids = sorted({r[1] for r in records})
    session_names = sorted({_session_name(n) for n in names})
    sensor_index = {s: i for i, s in enumerate(sensor_ids)}
    session_index = {s: i for i, s in enumerate(session_names)}
    return ImageSet(
        names=names,
        sensor=np.array([sensor_index[r[1]] for r in records], dtype=np.int64),
        sensor_ids=sensor_ids,
        timestamp=timestamp,
        session=np.array([session_index[_session_name(n)] for n in names], dtype=np.int64),
        session_names=session_names,
        center=pose_centers(kd, path, records),
        n_keypoints=np.zeros(len(records), dtype=np.int64),
    )


def pose_centers(kd, path, records):
    """(N, 3) camera centres of the ``records`` (timestamp, sensor, name), NaN for an image without
    a pose; a pose that is incomplete (kapture reads empty fields as no rotation or translation)
    or not finite (NaN, infinite, a zero quaternion) is an InputError naming trajectories.txt."""
    trajectories = kd.trajectories
    center = np.full((len(records), 3), np.nan)
    if trajectories is None or len(records) == 0:
        return center
    trajectories_file = Path(path) / "sensors" / "trajectories.txt"
    try:
        if kd.rigs is not None and len(kd.rigs) > 0:
            trajectories = kapture.rigs_remove(trajectories, kd.rigs)
    except Exception as e:  # composing a rig pose with an incomplete one
        raise InputError(trajectories_file, f"rig poses could not be composed: {type(e).__name__}: {e}") from e
    posed = [i for i, (ts, sensor, _) in enumerate(records) if (ts, sensor) in trajectories]
    poses = [trajectories[records[i][0], records[i][1]] for i in posed]
    incomplete = [i for i, p in zip(posed, poses) if p.r is None or p.t is None]
    if incomplete:
        raise InputError(trajectories_file, f"the pose of image {records[incomplete[0]][2]!r} is incomplete")
    if posed:
        with np.errstate(invalid="ignore", over="ignore"):
            center[posed] = camera_centers(poses)
        bad = np.flatnonzero(~np.isfinite(center[posed]).all(axis=1))
        if len(bad):
            name = records[posed[bad[0]]][2]
            raise InputError(
                trajectories_file, f"the pose of image {name!r} is not finite (NaN, infinite or zero rotation)"
            )
    return center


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
    for kind, ftype, features in ((kapture.Keypoints, keypoints_type, kd.keypoints),
                                  (kapture.Descriptors, desc_types[0], kd.descriptors)):  # fmt: skip
        feature_config(kind, Path(path) / kcsv.FEATURES_CSV_FILENAMES[kind](ftype), features[ftype])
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
    if keypoint.min() < 0:  # a negative index would silently read a keypoint from the file's end
        bad = np.flatnonzero(keypoint < 0)[0]
        raise InputError(obs_file, f"keypoint {keypoint[bad]} of image {image_names[image[bad]]!r} does not exist")
    # Sorting by (image, keypoint) lets us read each feature file once, in order.
    order = _sort_by(image, keypoint)
    return point[order], image[order], keypoint[order]


def check_one_point_per_keypoint(path, image_names, point, image, keypoint):
    """An InputError naming observations.txt if a keypoint observes two points, or one point
    twice (observations sorted by (image, keypoint), as read_observations returns them): a
    keypoint is one 2D point of one track. kapture's reader accepts both, and so does
    read_observations, which repeats it."""
    same = np.flatnonzero((image[1:] == image[:-1]) & (keypoint[1:] == keypoint[:-1]))
    if len(same):
        obs_file = Path(path) / "reconstruction" / "observations.txt"
        i = same[0]
        where = f"keypoint {keypoint[i]} of image {image_names[image[i]]!r}"
        if point[i] == point[i + 1]:
            raise InputError(obs_file, f"the observation of point {point[i]} by {where} is listed twice")
        low, high = sorted((int(point[i]), int(point[i + 1])))
        raise InputError(obs_file, f"{where} observes two points, {low} and {high}")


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
    size (a kapture feature set or config, checked by ``feature_config``). A missing or unreadable
    file, one whose size is not a whole number of rows (dsize values of dtype), a
    keypoint/descriptor count mismatch or a non-finite value is an InputError naming the file."""
    arrays = []
    for f, conf, what, reader in ((kp_file, kconf, "keypoints", image_keypoints_from_file),
                                  (desc_file, dconf, "descriptors", image_descriptors_from_file)):  # fmt: skip
        if not Path(f).is_file():
            raise InputError(f, f"missing: the {what} of image {name!r}")
        # numpy reads the whole rows of a truncated file, and says so only in a warning
        dtype = np.dtype(conf.dtype)
        row, size = conf.dsize * dtype.itemsize, os.path.getsize(f)
        if size % row:
            raise InputError(
                f, f"{size} bytes: not a whole number of {what} of {conf.dsize} {dtype.name} ({row} bytes)"
            )
        try:
            arrays.append(reader(str(f), conf.dtype, conf.dsize))
        except (OSError, ValueError) as e:
            raise InputError(f, f"unreadable: {e}") from e
    kps, descs = arrays
    if len(kps) != len(descs):
        raise InputError(desc_file, f"{len(descs)} descriptors but {len(kps)} keypoints in {kp_file}")
    for f, a, what in ((kp_file, kps, "keypoints"), (desc_file, descs, "descriptors")):
        if np.issubdtype(a.dtype, np.floating) and not _all_finite(a):
            raise InputError(f, f"{what} contain NaN or infinite values")
    return kps, descs


def check_observed_keypoints(path, name, rows, n_keypoints, kp_file):
    """An InputError naming the observations.txt of the kapture ``path`` if some of ``rows``, the
    keypoints (sorted, >= 0: read_observations) its observations name in image ``name``, is not
    among the ``n_keypoints`` of its file ``kp_file``."""
    if len(rows) and rows[-1] >= n_keypoints:
        bad = int(rows[np.searchsorted(rows, n_keypoints)])  # the first missing
        raise InputError(
            Path(path) / "reconstruction" / "observations.txt",
            f"keypoint {bad} of image {name!r} does not exist ({n_keypoints} keypoints in {kp_file})",
        )


def check_range(descs, dtype, desc_file):
    """An InputError if some of ``descs`` would be infinite in ``dtype`` (float32 descriptors are
    kept as float16 by default, whose largest value is 65504)."""
    limit = np.finfo(dtype).max
    source = np.finfo(descs.dtype) if np.issubdtype(descs.dtype, np.floating) else np.iinfo(descs.dtype)
    # max and min: two passes and no temporary; skipped when every value of the source type fits
    if len(descs) and (source.max > limit or source.min < -limit) and (descs.max() > limit or descs.min() < -limit):
        raise InputError(desc_file, f"descriptor values beyond {np.dtype(dtype).name}'s range (largest {limit:g})")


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
    desc = None  # allocated once a file has shown that dsize fits the data (a damaged dsize may not)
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
        check_observed_keypoints(path, name, rows, len(kps), kp_file)
        xy[lo:hi] = kps[rows, :2]
        chunk = descs[rows]
        check_range(chunk, dtype, desc_file)
        if desc is None:
            desc = np.empty((len(image), dconf.dsize), dtype=dtype)
        desc[lo:hi] = chunk
    return xy, np.empty((0, dconf.dsize), dtype=dtype) if desc is None else desc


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
