"""Localize query images against a kapture map (full or sparsified), two ways that must agree.

``kapture``: kapture-localization's pipeline, each step a subprocess with its own command line:
``kapture_merge.py`` (map + queries) → ``kapture_compute_matches.py`` (mutual nearest neighbours
on the image pairs) → ``kapture_pycolmap_localize.py`` (2D-3D correspondences through the map's
observations, RANSAC PnP with pycolmap). It is what a user of the paper runs, and the reference.

``fast`` (default): the same steps in one process, for sweeps that localize thousands of queries
dozens of times: the map images' keypoints are matched to each query's keypoints by exact mutual
nearest neighbours at about the cost of the similarity products (``mnn``: float32, or bfloat16 /
float16 where certified and quicker; ``--device cuda`` on a GPU), correspondences are deduplicated as
kapture-localization's default (``ignore``: each query keypoint and each 3D point used once, in
pair order), and the pose comes from a RANSAC PnP with the same options (``--ransac``):
``pycolmap`` (default: the very call kapture-localization makes, so ``fast`` reproduces the
reference's poses) or ``poselib`` (PoseLib's LO-RANSAC: P3P, MSAC scoring and local optimisation,
then a Cauchy-loss refinement on the inliers as COLMAP's). RANSAC is most of the fast localizer's
time; PoseLib's takes a quarter to a third of pycolmap's on the same correspondences, and its poses
differ from pycolmap's nearly as much as pycolmap's own differ between two random draws. But on
sparse maps it finds more poses: recall +0.007 on a paper-size slice sparsified to 5 %, up to
+0.018 at 2 % and +0.035 on tests/test_localize.py's sparse slice, beyond the 0.01 (and that test's
0.03) by which ``fast`` should follow ``kapture``; so it is an option, not the default (see
experiments/bench_localize.py and tests/test_poselib.py).

``dglmapsparse localize`` writes a *localized query kapture*: the queries, their estimated poses,
``reconstruction/observations.txt`` with each query's inlier 2D-3D matches (map point ids) and the
query features — what ``graph --queries`` reads for labels and ILP(query). ``--correspondences-out``
and ``--verified-out`` write the same localization a second time with other observations: every
correspondence posed to RANSAC, or those whose match survived the pair's two-view geometric
verification (``verify``: the step kapture's COLMAP pipeline runs before registration).

The parts: ``inputs`` (options, the map and the queries as the localizers read them, the
``Localization`` they return), ``rounding`` (error bounds, precisions, exact arithmetic), ``mnn``
(exact mutual nearest neighbours), ``matching`` (the fast localizer's correspondences), ``ransac``
(its PnP RANSACs), ``verify`` (two-view verification of its pairs), ``kapture_pipeline`` (the
kapture localizer); here, ``localize`` and the command line. Every name is importable from ``dglmapsparse.localize``.

May import: devices, io_utils, kapture_io, pairs; within localize: inputs, rounding, mnn, matching, ransac,
verify, kapture_pipeline.
"""

import argparse
import shutil
import time
from pathlib import Path

import kapture
import kapture.io.csv as kcsv
import numpy as np

from ..devices import DEVICES, resolve_device, worker_count
from ..io_utils import InputError, atomic_dir
from ..kapture_io import feature_config, write_kapture
from ..pairs import MAX_UNKNOWN_SHARE, read_pairs
from .inputs import (
    LOCALIZERS,
    OBSERVATIONS,
    RANSACS,
    Localization,
    LocalizeConfig,
    MapIndex,
    Queries,
    read_map,
    read_queries,
)
from .kapture_pipeline import kapture_inliers, localize_kapture, write_query_kapture
from .matching import (
    Correspondences,
    MatchingInputs,
    correspondences,
    deduplicate,
    first_unique,
    matching_inputs,
    mutual_matches,
    pair_matches,
    reference_mutual_matches,
)
from .mnn import MatchStats, product_floor
from .ransac import (
    MIN_INLIERS,
    POSELIB_MODELS,
    SOLVERS,
    estimate_poses,
    poselib_solver,
    poses_agree,
    pycolmap_solver,
    solver,
)
from .rounding import PRECISIONS
from .verify import TwoViewConfig, verified_matches

__all__ = [
    "LOCALIZERS", "OBSERVATIONS", "RANSACS", "Localization", "LocalizeConfig", "MapIndex", "Queries", "read_map",
    "read_queries",
    "kapture_inliers", "localize_kapture", "write_query_kapture", "Correspondences", "MatchingInputs",
    "matching_inputs", "correspondences", "deduplicate", "first_unique", "pair_matches", "TwoViewConfig",
    "verified_matches",
    "mutual_matches", "reference_mutual_matches", "PRECISIONS", "MatchStats", "product_floor", "MIN_INLIERS",
    "POSELIB_MODELS", "SOLVERS", "estimate_poses", "poselib_solver", "poses_agree", "pycolmap_solver", "solver",
    "localize_fast", "localize", "write_localized", "write_localized_folders", "main", "add_localizer_arguments",
    "add_arguments", "config", "run",
]  # fmt: skip


def localize_fast(m: MapIndex, q: Queries, pairs, conf: LocalizeConfig, verify=None) -> Localization:
    """The fast localizer: every query's correspondences (``matching``: exact mutual nearest
    neighbours, on torch's threads), then their RANSAC PnPs (``ransac``) on the worker threads. The
    two phases do not overlap: RANSAC threads beside torch's slowed the products by half here.
    With ``verify`` (a TwoViewConfig), also the correspondences of the verified matches
    (``Localization.verified``); the poses are those of every correspondence either way."""
    import quaternion

    t0 = time.time()
    solve = solver(conf, q)  # before matching: a camera PoseLib lacks is an error, found at once
    x = matching_inputs(m, q, pairs)
    pair, kp, row, stats = pair_matches(x, conf)
    c = deduplicate(x, m, q, pair, kp, row, stats)
    verified = None
    if verify is not None:
        ok = verified_matches(x, m, q, pair, kp, row, verify, conf.workers)
        v = deduplicate(x, m, q, pair[ok], kp[ok], row[ok])
        verified = {"query": v.query, "keypoint": v.keypoint, "point": v.point}
    del x  # the descriptors, before RANSAC's threads
    t1 = time.time()
    results = estimate_poses(c, m, q, conf, solve)
    stats = c.stats
    poses, n_matches, n_inliers = {}, {}, {}
    inlier_mask = np.zeros(len(c.query), dtype=bool)
    for i, (name, ret) in enumerate(zip(q.names, results)):
        lo, hi = c.bounds[i], c.bounds[i + 1]
        n_matches[name], n_inliers[name] = int(hi - lo), 0
        if ret is None:
            continue
        mat, mask = ret
        poses[name] = kapture.PoseTransform(quaternion.from_rotation_matrix(mat[:3, :3]), mat[:3, 3])
        n_inliers[name] = int(mask.sum())
        inlier_mask[lo:hi] = mask
    inliers = {"query": c.query[inlier_mask], "keypoint": c.keypoint[inlier_mask], "point": c.point[inlier_mask]}
    info = {
        "ransac": conf.ransac, "matching_seconds": stats.seconds, "product_seconds": stats.product_seconds,
        "precision": stats.precision, "rechecked": stats.rechecked, "calibration": stats.calibration,
        "correspondence_seconds": t1 - t0, "ransac_seconds": time.time() - t1,
        "workers": worker_count(conf.workers), "device": resolve_device(conf.device),
    }  # fmt: skip
    posed = {"query": c.query, "keypoint": c.keypoint, "point": c.point}
    return Localization(list(q.names), poses, n_matches, n_inliers, inliers, time.time() - t0, info, posed, verified)


def localize(
    map_dir,
    query_dir,
    pairs_file,
    localizer="fast",
    keypoints=None,
    descriptors=None,
    conf=None,
    work=None,
    sensors=None,
    allow_unknown_pairs=False,
    verify=None,
):
    """Localize the queries of ``query_dir`` on the kapture map ``map_dir``; returns a Localization.
    A pairs file naming more than a few images that neither kapture holds is refused unless
    ``allow_unknown_pairs`` (see pairs.read_pairs). ``verify``: see localize_fast (fast only)."""
    if localizer not in LOCALIZERS:
        raise InputError(localizer, f"unknown localizer; choose from {LOCALIZERS}")
    if verify is not None and localizer != "fast":  # kapture's pycolmap script verifies nothing
        raise InputError("--verified-out", "the fast localizer's output only (--localizer fast)")
    conf = conf or LocalizeConfig()
    m = read_map(map_dir)
    q = read_queries(query_dir, m.feature_types, keypoints, descriptors, sensors)
    q_desc = q.descriptors_dir / "descriptors.txt"
    q_size, m_size = feature_config(kapture.Descriptors, q_desc).dsize, m.kd.descriptors[m.feature_types[1]].dsize
    if q_size != m_size:  # they could not be matched
        raise InputError(q_desc, f"{q_size}-D descriptors, but the map's are {m_size}-D")
    # every query image is known, not only those of ``sensors``: pairs of the other cameras'
    # queries are rightly in the file; the map's names are all its records, sparsified or not
    every_query = [name for _, _, name in kapture.flatten(q.kd.records_camera)]
    pairs = read_pairs(pairs_file, q.names, m.names, every_query + list(m.names), allow_unknown_pairs)
    if localizer == "fast":
        return localize_fast(m, q, pairs, conf, verify), m, q
    if work is None:
        raise ValueError("the kapture localizer needs a work folder")
    return localize_kapture(m, q, pairs, Path(work), conf), m, q


def write_localized(out, loc: Localization, q: Queries, with_observations=True, kind="inliers"):
    """A localized query kapture: the queries, estimated poses and, as its observations, the inlier
    2D-3D matches (``kind="inliers"``), every correspondence posed to RANSAC (``"correspondences"``,
    localized queries or not) or those of geometrically verified matches (``"verified"``)."""
    if kind not in OBSERVATIONS:
        raise InputError(kind, f"unknown observations; choose from {OBSERVATIONS}")
    base = kapture.Kapture(sensors=q.kd.sensors, rigs=q.kd.rigs, records_camera=q.kd.records_camera)
    records = {r[2]: (r[0], r[1]) for r in kapture.flatten(q.kd.records_camera)}
    base.trajectories = kapture.Trajectories()
    for name, pose in loc.poses.items():
        base.trajectories[records[name]] = pose
    observations = None
    matches = getattr(loc, kind)
    if with_observations and matches is not None:
        observations = kapture.Observations()
        for qi, k, p in zip(*(matches[key].tolist() for key in ("query", "keypoint", "point"))):
            observations.add(p, q.keypoints_type, loc.names[qi], k)
        write_kapture(out, base, loc.names, q.keypoints_dir, q.descriptors_dir, observations=observations,
                      feature_types=q.feature_types)  # fmt: skip
    else:
        kcsv.kapture_to_dir(str(out), base)


def write_localized_folders(loc, q, inliers_out=None, correspondences_out=None, verified_out=None):
    """``write_localized`` into each folder given (atomically), with that folder's observations."""
    folders = {"inliers": inliers_out, "correspondences": correspondences_out, "verified": verified_out}
    for kind, folder in folders.items():
        if folder is not None:
            with atomic_dir(folder) as tmp:
                write_localized(tmp, loc, q, kind=kind)


def main(
    map_dir, query_dir, pairs_file, out, localizer="fast", keypoints=None, descriptors=None, conf=None, sensors=None,
    allow_unknown_pairs=False, correspondences_out=None, verified_out=None,
):  # fmt: skip
    """Localize and write ``out`` (inliers as observations); with ``correspondences_out`` /
    ``verified_out``, also the same localization with every posed correspondence / those of verified
    matches (TwoViewConfig's COLMAP defaults) as observations (one localization, several kaptures)."""
    verify = TwoViewConfig() if verified_out is not None else None
    with atomic_dir(out) as tmp:
        loc, _, q = localize(
            map_dir, query_dir, pairs_file, localizer, keypoints, descriptors, conf, tmp / "work", sensors,
            allow_unknown_pairs, verify,
        )  # fmt: skip
        shutil.rmtree(tmp / "work", ignore_errors=True)
        write_localized(tmp, loc, q)
        write_localized_folders(loc, q, None, correspondences_out, verified_out)
    how = localizer if localizer == "kapture" else f"{localizer}, {loc.info['ransac']} RANSAC"
    print(f"{out}: {len(loc.poses)}/{len(loc.names)} queries localized ({how}, {loc.seconds:.1f} s)")
    return loc


def add_localizer_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("--map", required=True, help="kapture map (full or sparsified)")
    parser.add_argument("--query", required=True, help="query kapture (ground truth poses, if any, are not used)")
    parser.add_argument("--pairs", required=True, help="query-map image pairs file (see `dglmapsparse pairs`)")
    parser.add_argument("--localizer", choices=LOCALIZERS, default="fast")
    parser.add_argument("--keypoints", help="query keypoints folder, when the query kapture has no features")
    parser.add_argument("--descriptors", help="query descriptors folder, when the query kapture has no features")
    parser.add_argument("--query-sensors", help="comma-separated cameras: localize only their query images")
    parser.add_argument(
        "--allow-unknown-pairs",
        action="store_true",
        help="drop pairs naming an image in neither kapture even when they are more than "
        f"{MAX_UNKNOWN_SHARE:.0%}% of the file (default: refuse the file)",  # %%: argparse formats help
    )
    parser.add_argument("--max-error", type=float, default=LocalizeConfig.max_error, help="RANSAC threshold, px")
    parser.add_argument(
        "--max-trials",
        type=int,
        default=LocalizeConfig.max_num_trials,
        help="RANSAC trials at most (kapture's default)",
    )
    parser.add_argument(
        "--ransac",
        choices=RANSACS,
        help=f"the fast localizer's RANSAC PnP (default {LocalizeConfig.ransac}); kapture's runs pycolmap's",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=0,
        help="fast localizer: threads for matching and RANSAC (default 0: one per core)",
    )
    parser.add_argument(
        "--device",
        default="auto",
        help=f"fast localizer's matching: one of {DEVICES} or cuda:N (auto: cuda if present)",
    )
    parser.add_argument(
        "--matching-precision",
        choices=PRECISIONS,
        default="auto",
        help="fast localizer: the similarity products' type; the matches are the exact ones whatever it is "
        "(auto: float32, or a reduced type where this machine has units for it and it is quicker)",
    )


def add_arguments(parser: argparse.ArgumentParser):
    add_localizer_arguments(parser)
    parser.add_argument("--out", required=True, help="output localized query kapture (inliers as observations)")
    parser.add_argument(
        "--correspondences-out",
        help="also write the same localization with every 2D-3D correspondence posed to RANSAC as its "
        "observations (one reading of the paper's ILP(query) input; docs/synthetic-world.md)",
    )
    parser.add_argument(
        "--verified-out",
        help="also write it with the correspondences of matches that pass each pair's two-view geometric "
        "verification (COLMAP's defaults: 15 inliers at 4 px) as its observations; fast localizer only",
    )


def config(args):
    if args.max_error <= 0 or args.max_trials < LocalizeConfig.min_num_trials:
        raise InputError("--max-error/--max-trials", f"need > 0 px and >= {LocalizeConfig.min_num_trials} trials")
    # kapture_pycolmap_localize.py has no other RANSAC: say so rather than quietly run pycolmap's
    if args.localizer == "kapture" and args.ransac not in (None, "pycolmap"):
        raise InputError(f"--ransac {args.ransac}", "the kapture localizer runs pycolmap's RANSAC only")
    worker_count(args.workers), resolve_device(args.device)  # refused here, before any reading
    return LocalizeConfig(
        max_error=args.max_error, max_num_trials=args.max_trials, ransac=args.ransac or LocalizeConfig.ransac,
        workers=args.workers, device=args.device, precision=args.matching_precision,
    )  # fmt: skip


def run(args):
    conf = config(args)
    sensors = args.query_sensors.split(",") if args.query_sensors else None
    main(
        args.map, args.query, args.pairs, args.out, args.localizer, args.keypoints, args.descriptors, conf, sensors,
        args.allow_unknown_pairs, args.correspondences_out, args.verified_out,
    )  # fmt: skip
