"""Localize queries on a triangulated map with kapture-localization's real pipeline.

``kapture_pipeline_localize.py`` (pairs, matches, COLMAP geometric verification, COLMAP
``image_registrator``, import, evaluation) registers the queries into the map's COLMAP model
(``MAP/colmap``, written by ``triangulate``). We write the result as a *localized query kapture*:
the query images and features, the estimated poses, and ``reconstruction/observations.txt``
holding each registered query's inlier 2D-3D matches, with the *map's* kapture point ids.
That is the input ``graph --queries`` reads for labels and query-side visibility.

May import: io_utils, kapture_io.
"""

import argparse
import logging
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import kapture
import kapture.io.csv as kcsv
import numpy as np

from .io_utils import InputError, atomic_dir, run_tool, script_path
from .kapture_io import feature_type, read_structure, write_kapture

logger = logging.getLogger(__name__)


@dataclass
class LocalizeConfig:
    topk: int = 5
    colmap_config: int = 2  # kapture_pipeline_localize.py --config, as in the tutorial


def map_point_rows(point_ids, colmap_ids, ids_file):
    """The map's kapture point ids (rows of ``ids_file``, colmap/point3d_ids.txt: the COLMAP id of
    each map point, ascending as ``triangulate`` writes it) of the COLMAP point ids ``colmap_ids``.
    An id the file lacks (a map whose COLMAP model and kapture disagree) is an InputError: a bare
    searchsorted would give it a neighbouring point's row."""
    point_ids, colmap_ids = np.asarray(point_ids, dtype=np.int64), np.asarray(colmap_ids, dtype=np.int64)
    if np.any(point_ids[1:] <= point_ids[:-1]):
        raise InputError(ids_file, "COLMAP point ids are not strictly ascending")
    rows = np.minimum(np.searchsorted(point_ids, colmap_ids), max(len(point_ids) - 1, 0))
    missing = colmap_ids[point_ids[rows] != colmap_ids] if len(point_ids) else colmap_ids
    if len(missing):
        raise InputError(
            ids_file,
            f"{len(missing)} COLMAP point id(s) of the localized queries are not the map's (first: {missing[0]}): "
            "rebuild the map with `dglmapsparse triangulate`",
        )
    return rows


def main(
    map_dir, query, out, keypoints, descriptors, global_features=None, pairs=None, conf: Optional[LocalizeConfig] = None
):
    import pycolmap

    conf = conf or LocalizeConfig()
    map_dir, query = Path(map_dir), Path(query)
    colmap_map = map_dir / "colmap"
    if not (colmap_map / "reconstruction").is_dir() or not (colmap_map / "point3d_ids.txt").is_file():
        raise InputError(
            map_dir, "no COLMAP model (colmap/reconstruction): build the map with `dglmapsparse triangulate`"
        )
    if not global_features and not pairs:
        raise InputError(query, "need --global-features or --pairs to choose image pairs")
    base = read_structure(query)
    ids_file = colmap_map / "point3d_ids.txt"
    point_ids = np.loadtxt(ids_file, dtype=np.int64, ndmin=1)
    with atomic_dir(out) as tmp:
        work = tmp / "localize"
        work.mkdir()
        # Everything the pipeline writes (matches, proxies, COLMAP db) goes into our work folder:
        # the map's own COLMAP workspace is copied, never written to.
        shutil.copytree(colmap_map, work / "colmap_map", ignore=shutil.ignore_patterns("matches*"))
        cmd = [
            sys.executable,
            script_path("kapture_pipeline_localize.py"),
            "-v",
            "info",
            "-i",
            map_dir.absolute(),
            "--query",
            query.absolute(),
            "-kpt",
            Path(keypoints).absolute(),
            "-desc",
            Path(descriptors).absolute(),
            "-matches",
            work / "matches",
            "-matches-gv",
            work / "matches_gv",
            "--colmap-map",
            work / "colmap_map",
            "-o",
            work,
            "--topk",
            conf.topk,
            "--config",
            conf.colmap_config,
            "--auto-python-binary",
            "--skip",
            "export_LTVL2020",
        ]
        if not base.trajectories:
            cmd += ["evaluate"]  # no ground truth to evaluate against
        cmd += (
            ["-gfeat", Path(global_features).absolute()]
            if global_features
            else ["--pairsfile-path", Path(pairs).absolute()]
        )
        run_tool(cmd, tmp / "localize.log")

        rec = pycolmap.Reconstruction(str(work / "colmap_localized" / "reconstruction"))
        query_names = {name for _, _, name in kapture.flatten(base.records_camera)}
        kp_type = feature_type(keypoints)
        observations = kapture.Observations()
        n_localized = 0
        for image in rec.images.values():
            if image.name not in query_names or not image.registered:
                continue
            n_localized += 1
            seen = [(idx, p2d.point3D_id) for idx, p2d in enumerate(image.points2D) if p2d.has_point3D()]
            idx, colmap_ids = np.array(seen, dtype=np.int64).reshape(-1, 2).T
            for k, row in zip(idx.tolist(), map_point_rows(point_ids, colmap_ids, ids_file).tolist()):
                observations.add(row, kp_type, image.name, k)
        recovered = work / "kapture_localized_recover" / "sensors" / "trajectories.txt"
        estimated = kcsv.trajectories_from_file(str(recovered)) if recovered.is_file() else kapture.Trajectories()
        poses = kapture.Trajectories()
        for ts, sensor, name in kapture.flatten(base.records_camera):
            if (ts, sensor) in estimated:
                poses[ts, sensor] = estimated[ts, sensor]
        base.trajectories = poses
        write_kapture(tmp, base, sorted(query_names), keypoints, descriptors, observations=observations)
        if (work / "eval").is_dir():
            (work / "eval").rename(tmp / "eval")  # kapture_evaluate's report; the rest is scratch
        shutil.rmtree(work)
    print(f"{out}: {n_localized}/{len(query_names)} queries localized")
    return Path(out)


def add_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--map", required=True, help="kapture map built by `dglmapsparse triangulate`")
    parser.add_argument("--query", required=True, help="query kapture (images, and ground truth poses if any)")
    parser.add_argument("--out", required=True, help="output localized query kapture")
    parser.add_argument("--keypoints", required=True, help="keypoints folder covering map and query images")
    parser.add_argument("--descriptors", required=True, help="descriptors folder covering map and query images")
    parser.add_argument("--global-features", help="global features folder, for retrieval pairs")
    parser.add_argument("--pairs", help="query-map image pairs file, instead of global features")
    parser.add_argument("--topk", type=int, default=LocalizeConfig.topk)


def run(args):
    main(
        args.map,
        args.query,
        args.out,
        args.keypoints,
        args.descriptors,
        args.global_features,
        args.pairs,
        LocalizeConfig(topk=args.topk),
    )
