"""Reading keypoint and descriptor files with kapture's readers: one image's (``read_image_features``,
the one reader every stage uses), a map's observing keypoints in one pass, and their checks
(whole rows, equal counts, finite values, observed keypoints that exist, descriptors that fit
the graph's dtype).

May import: io_utils, kapture_io.observations.
"""

import os
from pathlib import Path

import numpy as np
from kapture.io.features import (
    get_descriptors_fullpath,
    get_keypoints_fullpath,
    image_descriptors_from_file,
    image_keypoints_from_file,
)

from ..io_utils import InputError
from .observations import _small_pages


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
