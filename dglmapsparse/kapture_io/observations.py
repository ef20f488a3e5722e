"""Reading ``reconstruction/observations.txt`` as flat (point, image, keypoint) arrays: the vectorized
reader (``observations_text``) with kapture's reader as fallback and reference, and the check
that a keypoint observes one point once.

May import: io_utils, kapture_io.observations_text.
"""

import contextlib
from pathlib import Path

import kapture.io.csv as kcsv
import numpy as np

from ..io_utils import InputError
from . import observations_text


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
