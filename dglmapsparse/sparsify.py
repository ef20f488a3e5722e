"""Write a sparsified kapture map: only the selected 3D points, and only the keypoints that see them.

The output is a complete, self-contained kapture (paper Sec. 4.1): the map's sensors, rigs, poses
and image records; ``points3d`` holding the selected points (row i is the map's point
``source_point_ids.txt[i]``); their observations; and for every image only the keypoints and
descriptors that observe a selected point, renumbered in their original order. Images left with
no keypoint keep their record and pose but have no feature files. #kpts, the paper's map size, is
the number of keypoint descriptors left, which equals the selected points' observation count.

A *selection* is a JSON file (``format: dglmapsparse-selection``) holding the kept point ids and
the method, budget and seed that produced it; ``select`` writes them, ``write_selection`` too.

``--sensors cam1`` (``camera_map``) writes instead the part of the map that those cameras' images
make: their records, poses and every feature file unchanged (keypoints, descriptors, global
features), the points they observe with only their observations, renumbered as above. That is
the paper's spatial split (its Table 2): each camera's map images make a map of their own, camera
0's for training, camera 1's for the test, and the test queries retrieve among camera 1's map
images only. A point both cameras see keeps the chosen cameras' observations.

May import: io_utils, kapture_io.
"""

import argparse
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import kapture
import kapture.io.csv as kcsv
import numpy as np
from kapture.io.features import (
    get_descriptors_fullpath,
    get_keypoints_fullpath,
    image_descriptors_to_file,
    image_keypoints_to_file,
)

from .io_utils import InputError, atomic_dir, atomic_file, map_fingerprint, to_json
from .kapture_io import (
    check_observed_keypoints,
    feature_subset,
    read_image_features,
    read_map_kapture,
    read_map_observations,
    write_image_subset,
)

logger = logging.getLogger(__name__)

SELECTION_FORMAT = "dglmapsparse-selection"
PROVENANCE = "sparsify.json"
CAMERA_MAP = "camera_map.json"  # a camera map is a whole map (evaluate records it as "full"), not a selection


@dataclass
class Selection:
    points: np.ndarray  # sorted, unique map point ids (rows of the map's points3d)
    method: str
    budget: int  # the n_desired asked for
    seed: Optional[int] = None
    n_map_points: Optional[int] = None  # size of the map it was made for, checked by sparsify
    info: dict = field(default_factory=dict)  # e.g. solver status, objective, gap
    map_fingerprint: Optional[str] = None  # io_utils.map_fingerprint of that map, checked by sparsify


def write_selection(path, sel: Selection):
    doc = {
        "format": SELECTION_FORMAT,
        "version": 1,
        "method": sel.method,
        "budget": int(sel.budget),
        "seed": None if sel.seed is None else int(sel.seed),
        "n_map_points": None if sel.n_map_points is None else int(sel.n_map_points),
        "n_points": int(len(sel.points)),
        "map_fingerprint": sel.map_fingerprint,
        "info": sel.info,
        "points": [int(p) for p in np.sort(np.asarray(sel.points))],
    }
    with atomic_file(path) as tmp:
        tmp.write_text(to_json(doc) + "\n")
    return Path(path)


def read_selection(path) -> Selection:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such selection file")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(path, f"not a selection file (not JSON: {e})") from e
    if not isinstance(doc, dict) or doc.get("format") != SELECTION_FORMAT:
        raise InputError(path, f'not a selection file (no "format": "{SELECTION_FORMAT}")')
    raw = doc.get("points")
    if not isinstance(raw, list) or not all(isinstance(p, int) and not isinstance(p, bool) for p in raw):
        raise InputError(path, '"points" must be a list of integer point ids')
    points = np.asarray(raw, dtype=np.int64)
    if len(np.unique(points)) != len(points):
        raise InputError(path, "a point id appears twice")
    return Selection(
        points=np.sort(points),
        method=str(doc.get("method", "unknown")),
        budget=int(doc.get("budget", len(points))),
        seed=doc.get("seed"),
        n_map_points=doc.get("n_map_points"),
        info=doc.get("info") or {},
        map_fingerprint=doc.get("map_fingerprint"),
    )


def _check(sel: Selection, selection_path, map_path, n_points, fingerprint=None):
    if len(sel.points) == 0:
        raise InputError(selection_path, "selects no points: a map without points cannot localize anything")
    bad = sel.points[(sel.points < 0) | (sel.points >= n_points)]
    if len(bad):
        raise InputError(
            selection_path, f"names point {int(bad[0])}, which {map_path} lacks (it has {n_points} points)"
        )
    if sel.n_map_points is not None and sel.n_map_points != n_points:
        raise InputError(
            selection_path, f"was made for a map of {sel.n_map_points} points, but {map_path} has {n_points}"
        )
    if sel.map_fingerprint and fingerprint and sel.map_fingerprint != fingerprint:
        raise InputError(selection_path, f"was made for another map than {map_path} (its point positions differ)")


def _renumber(image, keypoint):
    """New keypoint index of each kept observation: its rank among its image's kept keypoints."""
    base = int(keypoint.max()) + 1
    kept, inverse = np.unique(image * base + keypoint, return_inverse=True)
    kept_image, kept_keypoint = kept // base, kept % base
    first_of_image = np.searchsorted(kept_image, kept_image)
    return (np.arange(len(kept)) - first_of_image)[inverse], kept_image, kept_keypoint


def main(map_path, selection_path, out):
    map_path, out = Path(map_path), Path(out)
    sel = read_selection(selection_path)
    kd, images, _ = read_map_kapture(map_path)  # the checks every command makes of a map
    n_points = len(kd.points3d)
    _check(sel, selection_path, map_path, n_points, map_fingerprint(kd.points3d))
    (keypoints_type, descriptors_type), (point, image, keypoint) = read_map_observations(kd, map_path, images, n_points)
    names = images.names

    keep = np.zeros(n_points, dtype=bool)
    keep[sel.points] = True
    kept_obs = keep[point]
    point, image, keypoint = point[kept_obs], image[kept_obs], keypoint[kept_obs]
    if len(point) == 0:  # a map with points but no keypoint cannot localize anything
        raise InputError(selection_path, f"none of its {len(sel.points)} points is observed in {map_path}")
    new_point = np.searchsorted(sel.points, point)
    new_keypoint, kept_image, kept_keypoint = _renumber(image, keypoint)
    bounds = np.searchsorted(kept_image, np.arange(len(names) + 1))

    kconf, dconf = kd.keypoints[keypoints_type], kd.descriptors[descriptors_type]
    with_features = set()
    with atomic_dir(out) as tmp:
        for i in np.flatnonzero(np.diff(bounds)):
            name = names[i]
            rows = kept_keypoint[bounds[i] : bounds[i + 1]]
            src_kp = get_keypoints_fullpath(keypoints_type, str(map_path), name)
            src_desc = get_descriptors_fullpath(descriptors_type, str(map_path), name)
            kps, descs = read_image_features(src_kp, src_desc, kconf, dconf, name)
            check_observed_keypoints(map_path, name, rows, len(kps), src_kp)
            dst_kp = Path(get_keypoints_fullpath(keypoints_type, str(tmp), name))
            dst_desc = Path(get_descriptors_fullpath(descriptors_type, str(tmp), name))
            dst_kp.parent.mkdir(parents=True, exist_ok=True)
            dst_desc.parent.mkdir(parents=True, exist_ok=True)
            image_keypoints_to_file(str(dst_kp), kps[rows])
            image_descriptors_to_file(str(dst_desc), descs[rows])
            with_features.add(name)

        observations = kapture.Observations()
        for p, i, k in zip(new_point.tolist(), image.tolist(), new_keypoint.tolist()):
            observations.add(p, keypoints_type, names[i], k)
        sparse = kapture.Kapture(
            sensors=kd.sensors,
            rigs=kd.rigs,
            trajectories=kd.trajectories,
            records_camera=kd.records_camera,
            keypoints={keypoints_type: feature_subset(kconf, with_features)},
            descriptors={descriptors_type: feature_subset(dconf, with_features)},
            points3d=kapture.Points3d(np.asarray(kd.points3d)[sel.points]),
            observations=observations,
        )
        kcsv.kapture_to_dir(str(tmp), sparse)
        np.savetxt(tmp / "source_point_ids.txt", sel.points, fmt="%d")
        provenance = {
            "source_map": str(map_path.absolute()),
            "selection": str(Path(selection_path).absolute()),
            "method": sel.method,
            "budget": sel.budget,
            "seed": sel.seed,
            "info": sel.info,
            "n_points": int(len(sel.points)),
            "n_kpts": int(len(new_point)),
            "n_images": len(names),
            "n_images_with_keypoints": len(with_features),
        }
        (tmp / PROVENANCE).write_text(to_json(provenance, indent=1) + "\n")
    print(
        f"{out}: {len(sel.points)} of {n_points} points, {len(new_point)} kpts, "
        f"{len(with_features)}/{len(names)} images with keypoints"
    )
    return provenance


def camera_map(map_path, sensors, out):
    """The map of the images of ``sensors`` (see above); returns its provenance."""
    map_path, out = Path(map_path), Path(out)
    kd, images, _ = read_map_kapture(map_path)
    unknown = sorted(set(sensors) - set(images.sensor_ids))
    if unknown:
        raise InputError(map_path / "sensors" / "records_camera.txt", f"no image of camera {unknown[0]}")
    (keypoints_type, _), (point, image, keypoint) = read_map_observations(kd, map_path, images, len(kd.points3d))
    kept_image = np.isin(images.sensor, [images.sensor_ids.index(s) for s in sensors])
    kept = kept_image[image]
    points = np.unique(point[kept])
    if not len(points):
        raise InputError(map_path / "reconstruction" / "observations.txt", f"camera {sensors} observes no point")
    new_point = np.searchsorted(points, point[kept])
    names = [n for n, k in zip(images.names, kept_image) if k]
    with atomic_dir(out) as tmp:
        write_image_subset(tmp, [map_path], names)
        observations = kapture.Observations()
        for p, i, k in zip(new_point.tolist(), image[kept].tolist(), keypoint[kept].tolist()):
            observations.add(p, keypoints_type, images.names[i], k)
        kcsv.points3d_to_file(kcsv.get_csv_fullpath(kapture.Points3d, str(tmp)), kapture.Points3d(kd.points3d[points]))
        kcsv.observations_to_file(kcsv.get_csv_fullpath(kapture.Observations, str(tmp)), observations)
        np.savetxt(tmp / "source_point_ids.txt", points, fmt="%d")
        provenance = {
            "source_map": str(map_path.absolute()), "sensors": list(sensors),
            "n_points": int(len(points)), "n_kpts": int(kept.sum()), "n_images": len(names), "images": names,
        }  # fmt: skip
        (tmp / CAMERA_MAP).write_text(to_json(provenance, indent=1) + "\n")
    print(f"{out}: the map of {', '.join(sensors)}: {len(names)} of {len(images.names)} images, "
          f"{len(points)} of {len(kd.points3d)} points, {int(kept.sum())} kpts")  # fmt: skip
    return provenance


def read_provenance(map_path):
    """The selection that produced a sparsified map, or None for a map we did not sparsify."""
    path = Path(map_path) / PROVENANCE
    return json.loads(path.read_text()) if path.is_file() else None


def add_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--map", required=True, help="kapture map (points3d, observations, features)")
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--select", help="selection file (JSON, written by `dglmapsparse select`)")
    what.add_argument("--sensors", help="comma-separated cameras: write the map of their images instead")
    parser.add_argument("--out", required=True, help="output folder for the sparsified kapture map")


def run(args):
    if args.sensors:
        camera_map(args.map, args.sensors.split(","), args.out)
    else:
        main(args.map, args.select, args.out)
