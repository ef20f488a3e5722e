"""Localization and evaluation: the fast localizer agrees with kapture-localization's pipeline."""

import json
import shutil

import numpy as np
import pytest
import quaternion
from conftest import run_cli

from dglmapsparse import evaluate, kapture_io, localize, pairs, sparsify
from dglmapsparse.evaluate import THRESHOLDS


def within(q, key):
    t, r = THRESHOLDS[key]
    e_t, e_r = q["position_error_m"], q["rotation_error_deg"]
    return e_t is not None and e_t <= t and e_r <= r


def compare(fast, ref):
    """Recalls within 0.03 at every threshold; the message names the queries that differ."""
    assert fast["n_queries"] == ref["n_queries"]
    by_name = {q["name"]: q for q in ref["queries"]}
    for key in THRESHOLDS:
        differ = [q["name"] for q in fast["queries"] if within(q, key) != within(by_name[q["name"]], key)]
        assert abs(fast["recall"][key] - ref["recall"][key]) <= 0.03, (
            f"{key}: fast {fast['recall'][key]:.3f}, kapture {ref['recall'][key]:.3f}; "
            f"queries on one side of the threshold only: {differ}"
        )
        # our evaluation of the kapture run agrees with kapture_evaluate.py's own report
        assert abs(ref["recall"][key] - ref["kapture_evaluate"][key]) < 1e-3


@pytest.mark.parametrize("fraction", [None, 0.3])
def test_fast_and_kapture_localizers_agree_on_a_synthetic_slice(synth_street, tmp_path, fraction):
    slice0 = synth_street / "slice0"
    map_dir = slice0 / "map"
    if fraction:
        n = len(kapture_io.read_kapture(map_dir).points3d)
        points = np.random.default_rng(0).choice(n, int(fraction * n), replace=False)
        sparsify.write_selection(tmp_path / "sel.json", sparsify.Selection(points, "random", len(points), 0, n))
        sparsify.main(map_dir, tmp_path / "sel.json", tmp_path / "sparse")
        map_dir = tmp_path / "sparse"
    records = {}
    for localizer in localize.LOCALIZERS:
        out = tmp_path / localizer
        evaluate.main(map_dir, slice0 / "query", slice0 / "pairs_query_map.txt", out, localizer)
        records[localizer] = json.loads((out / "results.json").read_text())
    fast, ref = records["fast"], records["kapture"]
    assert fast["n_queries"] >= 100
    compare(fast, ref)
    if fraction is None:
        assert fast["recall"]["5m_10deg"] >= 0.8  # the full map localizes most queries
        assert fast["method"] == "full" and fast["n_kpts"] > 0
    else:
        assert fast["method"] == "random" and fast["n_points"] == int(0.3 * n)
    assert sum(q["n_matches"] for q in fast["queries"]) > 0
    assert (tmp_path / "kapture" / "kapture_evaluate" / "stats.txt").is_file()


def test_both_localizers_on_virtual_gallery(vg_map, virtual_gallery, vg_features, tmp_path):
    query = virtual_gallery / "query"
    pairs.main(vg_map, query, vg_features["global_features"], tmp_path / "pairs.txt", topk=5)
    for localizer in localize.LOCALIZERS:
        rec = evaluate.main(
            vg_map, query, tmp_path / "pairs.txt", tmp_path / localizer, localizer,
            keypoints=vg_features["keypoints"], descriptors=vg_features["descriptors"],
        )  # fmt: skip
        # the tutorial's pipeline localizes all 4 queries within (0.25 m, 2 deg) here
        assert rec["n_queries"] == 4 and rec["recall"]["0.25m_2deg"] == 1.0, (localizer, rec["queries"])


def test_evaluation_without_ground_truth_still_writes_poses(synth_tiny, tmp_path):
    slice0 = synth_tiny / "slice0"
    query = tmp_path / "query"
    shutil.copytree(slice0 / "query", query)
    (query / "sensors" / "trajectories.txt").unlink()
    result = run_cli(
        "evaluate", "--map", slice0 / "map", "--query", query, "--pairs", slice0 / "pairs_query_map.txt",
        "--out", tmp_path / "eval",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "no ground truth" in result.stderr and str(query / "sensors" / "trajectories.txt") in result.stderr
    rec = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert rec["recall"] is None and not rec["ground_truth"] and rec["n_localized"] > 60
    poses = [ln for ln in (tmp_path / "eval" / "poses" / "sensors" / "trajectories.txt").read_text().splitlines()]
    assert len([ln for ln in poses if not ln.startswith("#")]) == rec["n_localized"]


def test_localized_query_kapture_holds_the_inliers(synth_tiny, tmp_path):
    slice0 = synth_tiny / "slice0"
    result = run_cli(
        "localize", "--map", slice0 / "map", "--query", slice0 / "query", "--pairs", slice0 / "pairs_query_map.txt",
        "--out", tmp_path / "loc", "--query-sensors", "cam1", "--correspondences-out", tmp_path / "all",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    kmap = kapture_io.load_map(slice0 / "map")
    q = kapture_io.load_localized_queries(tmp_path / "loc", len(kmap.points_xyz))
    # --correspondences-out: the same localization, every posed 2D-3D match as an observation
    every = kapture_io.load_localized_queries(tmp_path / "all", len(kmap.points_xyz))
    assert every.images.names == q.images.names and len(every.obs.point) > 2 * len(q.obs.point)
    as_set = {(every.images.names[i], p) for i, p in zip(every.obs.image.tolist(), every.obs.point.tolist())}
    assert {(q.images.names[i], p) for i, p in zip(q.obs.image.tolist(), q.obs.point.tolist())} <= as_set
    assert (tmp_path / "all" / "sensors" / "trajectories.txt").read_text() == (
        tmp_path / "loc" / "sensors" / "trajectories.txt").read_text()  # fmt: skip
    assert all(n.split("/")[1] == "cam1" for n in q.images.names) and len(q.obs.point) > 500
    # the inliers reproject near the RANSAC threshold under the estimated pose; pycolmap refines
    # the pose on RANSAC's inliers after choosing them, so a few end up slightly beyond it
    kd = kapture_io.read_structure(tmp_path / "loc")
    import kapture

    pose = {name: kd.trajectories[ts, s] for ts, s, name in kapture.flatten(kd.records_camera)}
    cam = kd.sensors["cam1"].camera_params
    fx, fy, cx, cy = (float(v) for v in cam[2:6])
    for i in np.unique(q.obs.image):
        rows = q.obs.image == i
        p = pose[q.images.names[i]]
        c = (quaternion.as_rotation_matrix(p.r) @ kmap.points_xyz[q.obs.point[rows]].T).T + p.t.ravel()
        uv = np.stack([fx * c[:, 0] / c[:, 2] + cx, fy * c[:, 1] / c[:, 2] + cy], axis=1)
        err = np.linalg.norm(uv - q.obs.xy[rows], axis=1)
        assert np.mean(err < localize.LocalizeConfig.max_error) >= 0.8, (q.images.names[i], err)
        assert err.max() < 2 * localize.LocalizeConfig.max_error, (q.images.names[i], err)


def test_mutual_matches_equal_kapture_matcher_in_batches():
    from kapture_localization.matching.matching import MatchPairNnTorch

    rng = np.random.default_rng(0)
    q = [rng.normal(size=(n, 16)).astype(np.float32) for n in (5, 40, 17)]
    m = [rng.normal(size=(n, 16)).astype(np.float32) for n in (30, 3, 25, 1)]
    pair_q, pair_m = np.array([0, 0, 1, 1, 2, 2, 2]), np.array([0, 1, 2, 3, 0, 1, 2])
    q_start = np.cumsum([0] + [len(d) for d in q])
    m_start = np.cumsum([0] + [len(d) for d in m])
    qd, md = np.concatenate(q), np.concatenate(m)
    for got in (
        localize.reference_mutual_matches(qd, q_start, md, m_start, pair_q, pair_m, 1500),
        localize.mutual_matches(qd, q_start, md, m_start, pair_q, pair_m, block=200),
    ):
        for p, (i, j) in enumerate(zip(pair_q, pair_m)):
            ref = MatchPairNnTorch(use_cuda=False).match_descriptors(q[i], m[j])[:, :2].astype(int)
            ours = got[got[:, 0] == p][:, 1:] - [0, m_start[j]]
            assert sorted(map(tuple, ours)) == sorted(map(tuple, ref)), p


def test_first_unique_is_the_sequential_greedy():
    rng = np.random.default_rng(1)
    for _ in range(20):
        a, b = rng.integers(0, 8, 60), rng.integers(0, 8, 60)
        used_a, used_b, expected = set(), set(), []
        for x, y in zip(a, b):
            ok = x not in used_a and y not in used_b
            expected.append(ok)
            if ok:
                used_a.add(x), used_b.add(y)
        assert localize.first_unique(a, b).tolist() == expected


def test_interpolated_recall_is_weighted_by_queries():
    def rec(slice_name, kpts, r, n):
        return {"method": "m", "slice": slice_name, "seed": 0, "n_kpts": kpts, "n_queries": n, "recall": {"k": r}}

    records = [rec("a", 100, 0.2, 100), rec("a", 300, 0.6, 100), rec("b", 100, 0.5, 300), rec("b", 200, 0.7, 300)]
    got = evaluate.interpolate_recall(records, [150, 250], threshold="k")["m"]
    assert got[0] == pytest.approx((100 * 0.3 + 300 * 0.6) / 400)
    assert np.isnan(got[1])  # outside slice b's measured range


def test_bad_localization_inputs(synth_tiny, tmp_path):
    slice0 = synth_tiny / "slice0"
    (tmp_path / "pairs.txt").write_text("a.png, b.png, 1.0\n")
    args = ["evaluate", "--map", slice0 / "map", "--query", slice0 / "query"]
    result = run_cli(*args, "--pairs", tmp_path / "pairs.txt", "--out", tmp_path / "o")
    assert result.returncode == 2 and "no pair joins a query image to a map image" in result.stderr
    result = run_cli(*args, "--pairs", slice0 / "pairs_query_map.txt", "--out", tmp_path / "o", "--query-sensors", "x")
    assert result.returncode == 2 and "no images of sensor(s) ['x']" in result.stderr
    assert not (tmp_path / "o").exists()
