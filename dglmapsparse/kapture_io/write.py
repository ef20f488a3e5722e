"""Writing kaptures with kapture's own writers: a self-contained kapture of some images with their
feature files (``write_kapture``), feature sets of a subset of images, and a kapture gathering
images from several (``write_image_subset``, the CMU path's map and query kaptures).

May import: io_utils, kapture_io.read.
"""

import shutil
from pathlib import Path

import kapture
import kapture.io.csv as kcsv
from kapture.io.features import get_features_fullpath

from ..io_utils import InputError
from .read import FEATURE_KINDS, feature_files, feature_type, read_kapture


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
