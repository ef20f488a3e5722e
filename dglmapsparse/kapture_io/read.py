"""Reading a kapture's structure with kapture's own readers: the folder (with the file kapture
fails on named), feature configs (checked), the image set with sessions and camera centres (poses
checked whole and finite), feature types and feature file paths.

May import: io_utils.
"""

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import List

import kapture
import kapture.io.csv as kcsv
import numpy as np
import quaternion
from kapture.io.features import FEATURE_FILE_EXTENSION

from ..io_utils import InputError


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


def feature_files(kind, folder, image_name):
    """Path of one image's feature file in a features folder (the one holding keypoints.txt)."""
    return Path(folder) / (image_name + FEATURE_FILE_EXTENSION[kind])


def feature_type(folder):
    """kapture 1.1 names a feature *type* by its folder: ``reconstruction/keypoints/TYPE`` inside
    a kapture, ``TYPE/keypoints`` for kapture-localization's orphan features."""
    folder = Path(folder).absolute()
    return folder.parent.name if folder.name in ("keypoints", "descriptors") else folder.name


FEATURE_KINDS = {
    kapture.Keypoints: "keypoints",
    kapture.Descriptors: "descriptors",
    kapture.GlobalFeatures: "global_features",
}
