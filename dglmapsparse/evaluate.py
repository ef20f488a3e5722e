"""Localization recall of a (sparsified) map: the paper's yardstick (Sec. 4.1).

``dglmapsparse evaluate`` localizes the query kapture on the map (``--localizer fast`` or
``kapture``, see ``localize``), compares the estimated poses with the query ground truth using
kapture-localization's own evaluation code (position error in metres, rotation error in degrees,
an unlocalized query counts as a failure), and writes ``OUT/results.json``: one record for the
map's (method, budget, seed) with #points, #kpts, recall at (0.25 m, 2°), (0.5 m, 5°), (5 m, 10°),
and per query the errors, 2D-3D matches and inliers (the paper's Fig. 6 histogram). The
estimated poses go to ``OUT/poses`` (a kapture), also when there is no ground truth to compare.

``interpolate_recall`` gives the paper's Table 1 numbers: each recall-versus-#kpts curve
linearly interpolated at given #kpts, averaged over slices weighted by their number of queries.

May import: io_utils, localize, sparsify.
"""

import argparse
import logging
import re
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace

import kapture
import numpy as np

from .io_utils import atomic_dir, run_tool, script_path, to_json
from .localize import (
    LocalizeConfig,
    TwoViewConfig,
    add_localizer_arguments,
    config,
    localize,
    write_localized,
    write_localized_folders,
)
from .sparsify import read_provenance

logger = logging.getLogger(__name__)

THRESHOLDS = {"0.25m_2deg": (0.25, 2.0), "0.5m_5deg": (0.5, 5.0), "5m_10deg": (5.0, 10.0)}


def ground_truth_names(q):
    kd = q.kd
    if not kd.trajectories:
        return []
    trajectories = kapture.rigs_remove(kd.trajectories, kd.rigs) if kd.rigs else kd.trajectories
    wanted = set(q.names)
    return sorted(
        name
        for ts, sensor, name in kapture.flatten(kd.records_camera)
        if (ts, sensor) in trajectories and name in wanted
    )


def pose_errors(loc, q, names):
    """{name: (position error m, rotation error deg)}, NaN for unlocalized, by kapture-localization."""
    from kapture_localization.evaluation import evaluate

    estimated = kapture.Kapture(records_camera=q.kd.records_camera, trajectories=kapture.Trajectories())
    records = {r[2]: (r[0], r[1]) for r in kapture.flatten(q.kd.records_camera)}
    for name, pose in loc.poses.items():
        estimated.trajectories[records[name]] = pose
    return {name: (pos, rot) for name, pos, rot in evaluate(estimated, q.kd, names)}


def recall(errors):
    """Share of queries within each threshold (NaN errors, i.e. unlocalized, fail)."""
    err = np.array(list(errors.values()), dtype=np.float64).reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        return {
            key: float(np.mean((err[:, 0] <= t) & (err[:, 1] <= r))) if len(err) else None
            for key, (t, r) in THRESHOLDS.items()
        }


def registered_recall(queries, min_inliers):
    """Recall at each threshold of an evaluation's per-query records (``results.json``'s
    ``queries``) had a query registered only with at least ``min_inliers`` RANSAC inliers, as
    COLMAP's ``image_registrator`` requires (``Mapper.abs_pose_min_num_inliers``: 30 by default,
    4 in kapture-localization's config 2), with no second localization."""

    def error(q):
        ok = q["localized"] and q["n_inliers"] >= min_inliers and q["position_error_m"] is not None
        return (q["position_error_m"], q["rotation_error_deg"]) if ok else (np.nan, np.nan)

    return {key: value or 0.0 for key, value in recall({i: error(q) for i, q in enumerate(queries)}).items()}


def localized_recall(localized_dir, query_dir, sensors=None):
    """Recall of the poses a ``localize`` run wrote (its kapture at ``localized_dir``) against the
    ground truth of ``query_dir``'s queries of ``sensors`` (all by default), with no second
    localization; an unlocalized query fails. None without ground truth."""
    import kapture.io.csv as kcsv

    def read(folder):
        sensors_dir = Path(folder) / "sensors"
        records = kcsv.records_camera_from_file(str(sensors_dir / "records_camera.txt"))
        poses = sensors_dir / "trajectories.txt"
        return records, kcsv.trajectories_from_file(str(poses)) if poses.is_file() else kapture.Trajectories()

    records, truth = read(query_dir)
    names = [n for _, s, n in kapture.flatten(records) if sensors is None or s in sensors]
    q = SimpleNamespace(kd=kapture.Kapture(records_camera=records, trajectories=truth), names=names)
    gt_names = ground_truth_names(q)
    if not gt_names:
        return None
    done_records, done = read(localized_dir)
    poses = {n: done[ts, s] for ts, s, n in kapture.flatten(done_records) if (ts, s) in done}
    return recall(pose_errors(SimpleNamespace(poses=poses), q, gt_names))


def _kapture_evaluate(localized, query, names, out, log):
    """kapture_evaluate.py on the kapture localizer's output; its recall, parsed from stats.txt."""
    out.mkdir()
    (out / "images.txt").write_text("".join(f"{n}\n" for n in names))
    run_tool([sys.executable, script_path("kapture_evaluate.py"), "-i", localized, "--labels", "kapture",
              "-gt", Path(query).absolute(), "-o", out, "-l", out / "images.txt", "-f"], log)  # fmt: skip
    found = {}
    for t, r, pct in re.findall(r"\(([\d.]+)m, ([\d.]+) deg\): ([\d.]+)%", (out / "stats.txt").read_text()):
        for key, (tt, rr) in THRESHOLDS.items():
            if abs(float(t) - tt) < 1e-9 and abs(float(r) - rr) < 1e-9:
                found[key] = float(pct) / 100
    return found


def main(
    map_dir, query_dir, pairs_file, out, localizer="fast", keypoints=None, descriptors=None, conf=None, labels=None,
    sensors=None, allow_unknown_pairs=False, localized_out=None, correspondences_out=None, verified_out=None,
):  # fmt: skip
    """Localize, evaluate, write OUT/results.json and OUT/poses; returns the results record. With
    ``localized_out`` (and ``correspondences_out``, ``verified_out``), the same localization is also
    written as ``localize.main`` writes it, so that a map's labels and its evaluation cost one."""
    conf = conf or LocalizeConfig()
    provenance = read_provenance(map_dir) or {}
    verify = TwoViewConfig() if verified_out is not None else None
    with atomic_dir(out) as tmp:
        work = tmp / "work"
        loc, m, q = localize(
            map_dir, query_dir, pairs_file, localizer, keypoints, descriptors, conf, work, sensors, allow_unknown_pairs,
            verify,
        )  # fmt: skip
        gt_names = ground_truth_names(q)
        errors = pose_errors(loc, q, gt_names) if gt_names else {}
        record = {
            "method": provenance.get("method", "full"),
            "budget": provenance.get("budget", len(m.points_xyz)),
            "seed": provenance.get("seed"),
            **(labels or {}),
            "localizer": localizer,
            "map": str(Path(map_dir).absolute()),
            "query": str(Path(query_dir).absolute()),
            "n_points": int(len(m.points_xyz)),
            "n_kpts": m.n_kpts,
            "n_map_images": len(m.names),
            "n_queries": len(gt_names) if gt_names else len(loc.names),
            "n_localized": len(loc.poses),
            "ground_truth": bool(gt_names),
            "recall": recall(errors) if gt_names else None,
            "seconds": round(loc.seconds, 3),
            "queries": [
                {
                    "name": name,
                    "localized": name in loc.poses,
                    "position_error_m": _num(errors.get(name, (None, None))[0]),
                    "rotation_error_deg": _num(errors.get(name, (None, None))[1]),
                    "n_matches": loc.n_matches[name],
                    "n_inliers": loc.n_inliers[name],
                }
                for name in loc.names
            ],
        }
        if localizer == "kapture" and gt_names:
            record["kapture_evaluate"] = _kapture_evaluate(
                work / "localized", query_dir, gt_names, tmp / "kapture_evaluate", tmp / "kapture_evaluate.log"
            )
        if localizer == "kapture":
            shutil.copy(work / "pipeline.log", tmp / "pipeline.log")
        shutil.rmtree(work, ignore_errors=True)
        write_localized(tmp / "poses", loc, q, with_observations=False)
        write_localized_folders(loc, q, localized_out, correspondences_out, verified_out)
        (tmp / "results.json").write_text(to_json(record, indent=1) + "\n")
    if not gt_names:
        print(
            f"dglmapsparse evaluate: {Path(query_dir) / 'sensors' / 'trajectories.txt'}: no ground truth poses; "
            f"recall not computed, estimated poses written to {Path(out) / 'poses'}",
            file=sys.stderr,
        )
    rec = record["recall"] or {}
    print(
        f"{out}: {record['method']} budget {record['budget']}: {record['n_points']} points, {record['n_kpts']} kpts, "
        f"{record['n_localized']}/{len(loc.names)} localized, recall "
        + (", ".join(f"{k} {v:.3f}" for k, v in rec.items()) or "n/a")
        + f" ({localizer}, {loc.seconds:.1f} s)"
    )
    return record


def _num(x):
    return None if x is None or not np.isfinite(x) else float(x)


def interpolate_recall(records, at_kpts, threshold="0.25m_2deg"):
    """{method: recall at each of ``at_kpts``}: each (method, slice, seed) curve recall(#kpts) is
    interpolated linearly (NaN outside its measured range), then averaged over slices and seeds
    weighted by their number of queries, as the paper's Table 1."""
    curves = {}
    for r in records:
        if r.get("recall") is None:
            continue
        curves.setdefault((r["method"], r.get("slice"), r.get("seed")), []).append(r)
    sums, weights = {}, {}
    for (method, _, _), rs in curves.items():
        rs = sorted(rs, key=lambda r: r["n_kpts"])
        x = np.array([r["n_kpts"] for r in rs], dtype=np.float64)
        y = np.array([r["recall"][threshold] for r in rs], dtype=np.float64)
        at = np.asarray(at_kpts, dtype=np.float64)
        val = np.interp(at, x, y, left=np.nan, right=np.nan)
        w = rs[0]["n_queries"]
        sums[method] = sums.get(method, 0) + w * val
        weights[method] = weights.get(method, 0) + w
    return {method: sums[method] / weights[method] for method in sums}


def add_arguments(parser: argparse.ArgumentParser):
    add_localizer_arguments(parser)
    parser.add_argument("--out", required=True, help="output folder: results.json and poses/")
    parser.add_argument("--slice", help="label the record with this slice name")


def run(args):
    conf = config(args)
    labels = {"slice": args.slice} if args.slice else None
    sensors = args.query_sensors.split(",") if args.query_sensors else None
    main(
        args.map, args.query, args.pairs, args.out, args.localizer, args.keypoints, args.descriptors, conf, labels,
        sensors, args.allow_unknown_pairs,
    )  # fmt: skip
