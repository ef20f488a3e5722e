"""Independent readers of kapture's text and binary files, for checking ours in tests.

Deliberately not using the kapture package: if our loader and kapture agreed on a mistake,
reading the files by hand is what would notice.
"""

from pathlib import Path

import numpy as np


def rows(path):
    out = []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            out.append([f.strip() for f in line.split(",")])
    return out


def observations(kapture_dir):
    """[(point_id, keypoints_type, image_name, keypoint_id)] from observations.txt."""
    out = []
    for r in rows(Path(kapture_dir) / "reconstruction" / "observations.txt"):
        point, ktype, pairs = int(r[0]), r[1], r[2:]
        out += [(point, ktype, pairs[i], int(pairs[i + 1])) for i in range(0, len(pairs), 2)]
    return out


def n_points3d(kapture_dir):
    return len(rows(Path(kapture_dir) / "reconstruction" / "points3d.txt"))


def points3d(kapture_dir):
    return np.array([[float(v) for v in r[:3]] for r in rows(Path(kapture_dir) / "reconstruction" / "points3d.txt")])


def feature_config(folder, kind):
    name, dtype, dsize = rows(Path(folder) / f"{kind}.txt")[0][:3]
    return np.dtype(dtype), int(dsize)


def feature_array(folder, kind, image_name):
    dtype, dsize = feature_config(folder, kind)
    ext = {"keypoints": ".kpt", "descriptors": ".desc"}[kind]
    return np.fromfile(Path(folder) / (image_name + ext), dtype=dtype).reshape(-1, dsize)


def images(kapture_dir):
    return sorted(r[2] for r in rows(Path(kapture_dir) / "sensors" / "records_camera.txt"))


def pairs(path):
    """[(image, image, score)] of a kapture pairs file, in file order."""
    return [(r[0], r[1], float(r[2])) for r in rows(path)]
