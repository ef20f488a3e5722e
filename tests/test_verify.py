"""Two-view geometric verification of the fast localizer's pairs (``localize.verify``) and
``localize --verified-out``: true matches of a pair kept, wrong ones and thin pairs dropped, as
COLMAP's own two-view geometry decides."""

from pathlib import Path
from types import SimpleNamespace

import kapture
import numpy as np
import pycolmap
import quaternion
from conftest import run_cli

from dglmapsparse import kapture_io
from dglmapsparse.localize import TwoViewConfig, verified_matches

PARAMS = [600.0, 600.0, 320.0, 240.0]  # PINHOLE, 640 x 480


def two_views(rng, n_true, n_wrong):
    """Pixels of ``n_true`` points seen by two cameras 1.5 m apart (COLMAP's projection) and
    ``n_wrong`` matches of unrelated pixels, shuffled; returns (xy1, xy2, is_true)."""
    cam = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=PARAMS)
    in_first = np.stack([rng.uniform(-0.45, 0.45, n_true), rng.uniform(-0.35, 0.35, n_true), np.ones(n_true)], 1)
    in_first *= rng.uniform(5, 30, n_true)[:, None]
    R = quaternion.as_rotation_matrix(quaternion.from_rotation_vector([0.02, -0.1, 0.01]))
    in_second = (R @ in_first.T).T + np.array([-1.5, 0.1, 0.2])
    xy1 = cam.img_from_cam(in_first[:, :2] / in_first[:, 2:]) + rng.normal(scale=0.5, size=(n_true, 2))
    xy2 = cam.img_from_cam(in_second[:, :2] / in_second[:, 2:]) + rng.normal(scale=0.5, size=(n_true, 2))
    wrong = rng.uniform([0, 0], [640, 480], size=(2, n_wrong, 2))
    order = rng.permutation(n_true + n_wrong)
    is_true = np.r_[np.ones(n_true, bool), np.zeros(n_wrong, bool)][order]
    return np.r_[xy1, wrong[0]][order], np.r_[xy2, wrong[1]][order], is_true


def problem(sizes, seed=0):
    """MatchingInputs-like views of one query paired with len(sizes) map images, pair p holding
    sizes[p] = (true, wrong) matches; every match is its own keypoint on both sides."""
    rng = np.random.default_rng(seed)
    views = [two_views(rng, *s) for s in sizes]
    n = [len(v[0]) for v in views]
    pair = np.repeat(np.arange(len(sizes)), n)
    sensor = kapture.Camera(kapture.CameraType.PINHOLE, [640, 480] + PARAMS)
    names = [f"map/{p}.jpg" for p in range(len(sizes))]
    records = kapture.RecordsCamera()
    for p, name in enumerate(names):
        records[p, "cam"] = name
    m = SimpleNamespace(names=names, kd=SimpleNamespace(records_camera=records, sensors={"cam": sensor}))
    q = SimpleNamespace(sensors=["qcam"], kd=SimpleNamespace(sensors={"qcam": sensor}))
    query_xy, map_xy = (np.concatenate([v[k] for v in views]) for k in (0, 1))
    x = SimpleNamespace(pair_q=np.zeros(len(sizes), np.int64), pair_m=np.arange(len(sizes)), q_xy=[query_xy],
                        m_xy=map_xy)  # fmt: skip
    kp = row = np.arange(len(pair))
    return x, m, q, pair, kp, row, np.concatenate([v[2] for v in views]), views


def test_verification_keeps_true_matches_and_drops_thin_pairs():
    # pair 0: a verifiable pair, half its matches wrong; pair 1: 12 true matches, fewer than the 15
    # COLMAP asks of a pair; pair 2: wrong matches only
    x, m, q, pair, kp, row, is_true, views = problem([(80, 80), (12, 30), (0, 60)])
    ok = verified_matches(x, m, q, pair, kp, row, workers=2)
    first = pair == 0
    assert ok[first & is_true].mean() >= 0.95 and ok[first & ~is_true].mean() <= 0.1
    assert not ok[pair > 0].any()
    # deterministic, whatever the threads; a stricter pair minimum drops the first pair too
    assert np.array_equal(ok, verified_matches(x, m, q, pair, kp, row, workers=1))
    assert not verified_matches(x, m, q, pair, kp, row, TwoViewConfig(min_inliers=200)).any()
    # COLMAP's two-view geometry (E, F and H; its default options): where it verifies a pair on E
    # (calibrated), the same pair and inliers; it may also accept a thin pair on F, which fits 15
    # mostly wrong matches of pair 1 here: the essential matrix alone does not (docs/evaluation.md)
    cam = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=PARAMS)
    options = pycolmap.TwoViewGeometryOptions()
    configs = []
    for p, (xy1, xy2, _) in enumerate(views):
        index = np.stack([np.arange(len(xy1))] * 2, axis=1).astype(np.uint32)
        g = pycolmap.estimate_calibrated_two_view_geometry(cam, xy1, cam, xy2, index, options)
        configs.append(g.config)
        theirs = np.zeros(len(xy1), bool)
        if len(g.inlier_matches) >= options.min_num_inliers:
            theirs[np.asarray(g.inlier_matches)[:, 0]] = True
        ours = ok[pair == p]
        if g.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED:
            assert ours.any() and (ours & theirs).sum() >= 0.9 * (ours | theirs).sum(), p
        else:
            assert not ours.any(), p
    assert configs[0] == pycolmap.TwoViewGeometryConfiguration.CALIBRATED


def test_verified_out_writes_the_correspondences_of_verified_matches(synth_tiny, tmp_path):
    slice0 = synth_tiny / "slice0"
    common = ["--map", slice0 / "map", "--query", slice0 / "query", "--pairs", slice0 / "pairs_query_map.txt",
              "--query-sensors", "cam1"]  # fmt: skip
    result = run_cli("localize", *common, "--out", tmp_path / "loc", "--correspondences-out", tmp_path / "all",
                     "--verified-out", tmp_path / "verified")  # fmt: skip
    assert result.returncode == 0, result.stderr
    n_points = len(kapture_io.load_map(slice0 / "map").points_xyz)
    every = kapture_io.load_localized_queries(tmp_path / "all", n_points)
    verified = kapture_io.load_localized_queries(tmp_path / "verified", n_points)
    assert (tmp_path / "verified" / "sensors" / "trajectories.txt").read_text() == (
        tmp_path / "loc" / "sensors" / "trajectories.txt").read_text()  # fmt: skip
    # under the ground-truth poses, verified correspondences reproject where their keypoints are
    # far more often than every posed one does (0.78 against 0.32 here)
    truth = kapture_io.read_structure(slice0 / "query")
    pose = {name: truth.trajectories[ts, s] for ts, s, name in kapture.flatten(truth.records_camera)}
    fx, fy, cx, cy = (float(v) for v in truth.sensors["cam1"].camera_params[2:6])
    kmap = kapture_io.load_map(slice0 / "map")

    def share_true(loc):
        p = [pose[loc.images.names[i]] for i in loc.obs.image]
        R = np.stack([quaternion.as_rotation_matrix(a.r) for a in p])
        c = np.einsum("nij,nj->ni", R, kmap.points_xyz[loc.obs.point]) + np.stack([a.t.ravel() for a in p])
        uv = np.stack([fx * c[:, 0] / c[:, 2] + cx, fy * c[:, 1] / c[:, 2] + cy], axis=1)
        return np.mean((np.linalg.norm(uv - loc.obs.xy, axis=1) < 4) & (c[:, 2] > 0))

    assert 0 < len(verified.obs.point) < len(every.obs.point)
    assert share_true(verified) >= 0.7 and share_true(verified) > share_true(every) + 0.3
    # the kapture localizer's script verifies nothing: refused, and nothing written
    refused = run_cli("localize", *common, "--localizer", "kapture", "--out", tmp_path / "k",
                      "--verified-out", tmp_path / "kv")  # fmt: skip
    assert refused.returncode != 0 and len(refused.stderr.strip().splitlines()) == 1
    assert "--verified-out" in refused.stderr and not (tmp_path / "k").exists() and not (tmp_path / "kv").exists()


def test_evaluate_writes_the_localization_it_evaluates(synth_tiny, tmp_path):
    """``evaluate.main(localized_out=..., verified_out=...)``: one localization gives the record
    ``evaluate`` alone gives and the localized kaptures ``localize`` alone writes, file for file
    (calibrate.py's full map costs one localization, not two)."""
    from dglmapsparse import evaluate, localize

    slice0 = synth_tiny / "slice0"
    args = (slice0 / "map", slice0 / "query", slice0 / "pairs_query_map.txt")
    both = evaluate.main(*args, tmp_path / "both", sensors=["cam1"], localized_out=tmp_path / "loc",
                         verified_out=tmp_path / "verified")  # fmt: skip
    alone = evaluate.main(*args, tmp_path / "alone", sensors=["cam1"])
    assert {k: v for k, v in both.items() if k != "seconds"} == {k: v for k, v in alone.items() if k != "seconds"}
    assert both["n_localized"] > 0 and any(q["n_inliers"] for q in both["queries"])
    localize.main(*args, tmp_path / "ref", sensors=["cam1"], verified_out=tmp_path / "ref-verified")
    for ours, ref in (("loc", "ref"), ("verified", "ref-verified")):
        files = sorted(p.relative_to(tmp_path / ref) for p in (tmp_path / ref).rglob("*") if p.is_file())
        assert Path("reconstruction/observations.txt") in files and Path("sensors/trajectories.txt") in files
        for f in files:
            assert (tmp_path / ours / f).read_bytes() == (tmp_path / ref / f).read_bytes(), f
