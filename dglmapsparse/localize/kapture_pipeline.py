"""The ``kapture`` localizer: kapture-localization's own scripts, each a subprocess (merge, matches,
pycolmap localization with its detailed report), and the inlier 2D-3D matches recovered from that
report through kapture-localization's ``get_correspondences``.

May import: io_utils, kapture_io, pairs, localize.inputs.
"""

import json
import sys
import time
from pathlib import Path

import kapture
import kapture.io.csv as kcsv
import numpy as np

from ..io_utils import run_tool, script_path
from ..kapture_io import write_kapture
from ..pairs import write_pairs
from .inputs import Localization, LocalizeConfig, MapIndex, Queries


def write_query_kapture(out, q: Queries):
    """The queries as kapture-localization's scripts get them: a kapture of their sensors, rigs,
    records and features (copied inside it, under the map's type names, as the merge needs), and
    no poses: kapture_merge.py carries every pose of its inputs into the merged map, where the
    ground truth of the queries being localized has no place (even a query kapture holding its
    own features is not passed as it is)."""
    base = kapture.Kapture(sensors=q.kd.sensors, rigs=q.kd.rigs, records_camera=q.kd.records_camera)
    write_kapture(out, base, q.names, q.keypoints_dir, q.descriptors_dir, feature_types=q.feature_types)
    return Path(out)


class _Ids:
    """Stands in for a keypoint or a point array whose row ``i`` reads (i, i, i): given it,
    kapture-localization's get_correspondences returns, as 2D and 3D coordinates, the query
    keypoint and map point ids of the correspondences it keeps, in its order."""

    def __getitem__(self, i):
        return (i, i, i)


def kapture_inliers(merged, pairs_file, pairs, m: MapIndex, q: Queries, reports):
    """The kapture localizer's inlier 2D-3D matches and every correspondence it posed, each laid out
    as the fast localizer's: {"query", "keypoint", "point"} arrays, by query in ``q.names`` order.

    kapture_pycolmap_localize.py's detailed report (``reports``: {query index: its json}) gives
    RANSAC's inliers as indices into the correspondences it posed (``num_inliers``; ``inliers``,
    the mask, is written as numpy's text, elided beyond 1000 entries), and not the correspondences.
    They come from kapture-localization's own get_correspondences, called as the script calls it
    (same matches, pairs in file order, the map's observations, its default strategies, which
    localize_kapture keeps), with _Ids for the query keypoints and the points3d; for every query
    with pairs, localized or not.
    """
    from types import SimpleNamespace

    from kapture_localization.localization.correspondences import get_correspondences
    from kapture_localization.localization.DuplicateCorrespondencesStrategy import DuplicateCorrespondencesStrategy
    from kapture_localization.localization.RerankCorrespondencesStrategy import RerankCorrespondencesStrategy

    ktype = q.keypoints_type
    # the script's point_id_from_obs ({(map image, keypoint): point}), from the map's observations
    # (the merged kapture's: the queries bring none), for the paired map images only
    index = {name: i for i, name in enumerate(m.names)}
    paired = [index[name] for name in {other for ms in pairs.values() for other in ms}]
    rows = np.flatnonzero(np.isin(m.obs_image, paired))
    image_of = np.asarray(m.names, dtype=object)[m.obs_image[rows]].tolist()
    point_id_from_obs = dict(zip(zip(image_of, m.obs_keypoint[rows].tolist()), m.obs_point[rows].tolist()))
    keys = ("query", "keypoint", "point")
    found = {key: [np.zeros(0, dtype=np.int64)] for key in keys}
    posed = {key: [np.zeros(0, dtype=np.int64)] for key in keys}
    skip = [t for t in kcsv.KAPTURE_LOADABLE_TYPES if t not in (kapture.RecordsCamera, kapture.Matches)]
    with kcsv.get_all_tar_handlers(str(merged)) as tar_handlers:
        kd = kcsv.kapture_from_dir(str(merged), str(pairs_file), skip, tar_handlers)
        kd.matches[ktype].normalize()
        ids = _Ids()
        view = SimpleNamespace(matches=kd.matches, points3d=ids)  # all get_correspondences reads of it
        for qi, name in enumerate(q.names):
            if name not in pairs:
                continue
            kps, _, pts, _ = get_correspondences(view, ktype, str(merged), tar_handlers, name, pairs[name],
                                                 point_id_from_obs, ids, None, DuplicateCorrespondencesStrategy.ignore,
                                                 RerankCorrespondencesStrategy.none)  # fmt: skip
            kps = np.asarray(kps, dtype=np.int64).reshape(-1, 2)[:, 0]
            pts = np.asarray(pts, dtype=np.int64).reshape(-1, 3)[:, 0]
            for key, v in zip(keys, (np.full(len(pts), qi, dtype=np.int64), kps, pts)):
                posed[key].append(v)
            if qi not in reports:
                continue
            path, detail = reports[qi]
            if len(pts) != detail["num_correspondences"]:
                raise RuntimeError(
                    f"{path}: {detail['num_correspondences']} correspondences posed, "
                    f"but get_correspondences gives {len(pts)}: did the pipeline's options change?"
                )
            inl = np.asarray(detail["num_inliers"], dtype=np.int64)
            for key, v in zip(keys, (np.full(len(inl), qi, dtype=np.int64), kps[inl], pts[inl])):
                found[key].append(v)
    return tuple({key: np.concatenate(parts) for key, parts in d.items()} for d in (found, posed))


def localize_kapture(m: MapIndex, q: Queries, pairs, work, conf: LocalizeConfig) -> Localization:
    """kapture-localization's pycolmap pipeline, each step a subprocess; ``work`` is scratch space."""
    t0 = time.time()
    work.mkdir(parents=True, exist_ok=True)
    log = work / "pipeline.log"
    query_dir = write_query_kapture(work / "query", q)
    # kapture_pycolmap_localize.py stops on a pair whose map image has no features (a sparsified
    # map leaves some images without keypoints): such pairs cannot give a match, so drop them
    with_features = m.with_features
    kept = {name: [other for other in ms if other in with_features] for name, ms in pairs.items()}
    kept = {name: ms for name, ms in kept.items() if ms}
    pairs_file = write_pairs(work / "pairs.txt", kept)
    merged, localized = work / "merged", work / "localized"
    py = sys.executable
    run_tool([py, script_path("kapture_merge.py"), "-v", "info", "-i", m.path.absolute(), query_dir,
              "-o", merged, "--image_transfer", "skip"], log)  # fmt: skip
    run_tool([py, script_path("kapture_compute_matches.py"), "-v", "info", "-i", merged,
              "--pairsfile-path", pairs_file], log)  # fmt: skip
    run_tool([py, script_path("kapture_pycolmap_localize.py"), "-v", "info", "-i", merged, "--query", query_dir,
              "-o", localized, "--pairsfile-path", pairs_file, "--keypoints-type", q.keypoints_type,
              "--max-error", conf.max_error, "--min-num-iterations", conf.min_num_trials,
              "--max-num-iterations", conf.max_num_trials, "--write-detailed-report"], log)  # fmt: skip
    estimated = kcsv.trajectories_from_file(str(localized / "sensors" / "trajectories.txt"))
    records = {r[2]: (r[0], r[1]) for r in kapture.flatten(q.kd.records_camera)}
    poses, n_matches, n_inliers, reports = {}, {}, {}, {}
    for qi, name in enumerate(q.names):
        n_matches[name] = n_inliers[name] = 0
        report = localized / "pycolmap_cache" / f"{name}.json"
        if records[name] in estimated:
            poses[name] = estimated[records[name]]
            if not report.is_file():  # the script writes one for every pose, with --write-detailed-report
                raise RuntimeError(f"{report}: missing, but {name} was localized; see {log}")
            reports[qi] = (report, json.loads(report.read_text()))
            n_matches[name] = int(reports[qi][1]["num_correspondences"])
            n_inliers[name] = len(reports[qi][1]["num_inliers"])  # the inliers' indices, despite its name
    inliers, posed = kapture_inliers(merged, pairs_file, kept, m, q, reports)
    return Localization(
        list(q.names), poses, n_matches, n_inliers, inliers, time.time() - t0, {"log": str(log)}, correspondences=posed
    )
