"""PoseLib's RANSAC PnP agrees with pycolmap's, the reference, in the fast localizer."""

import argparse

import kapture
import numpy as np
import pycolmap
import pytest
import quaternion

from dglmapsparse import evaluate, localize
from dglmapsparse.io_utils import InputError
from dglmapsparse.localize import LocalizeConfig
from dglmapsparse.pairs import read_pairs

# COLMAP's parameters of each camera model PoseLib and pycolmap share, with some distortion
CAMERAS = {
    "SIMPLE_PINHOLE": [500.0, 320.0, 240.0],
    "PINHOLE": [500.0, 520.0, 318.0, 242.0],
    "SIMPLE_RADIAL": [500.0, 320.0, 240.0, -0.08],
    "RADIAL": [500.0, 320.0, 240.0, -0.08, 0.02],
    "OPENCV": [500.0, 520.0, 318.0, 242.0, -0.08, 0.02, 0.001, -0.002],
    "OPENCV_FISHEYE": [500.0, 520.0, 318.0, 242.0, -0.05, 0.01, 0.002, -0.001],
    "FULL_OPENCV": [500.0, 520.0, 318.0, 242.0, -0.08, 0.02, 0.001, -0.002, 0.003, 0.01, -0.002, 0.001],
}


def pnp_problem(model, n=120, inlier_ratio=0.3, seed=0):
    """A known world-to-camera pose, ``n`` 2D-3D correspondences of which ``inlier_ratio`` are true
    projections (0.5 px noise) and the others at least 5 times the RANSAC threshold off."""
    rng = np.random.default_rng(seed)
    params = CAMERAS[model]
    cam = pycolmap.Camera(model=model, width=640, height=480, params=params)
    rotation = quaternion.from_rotation_vector(rng.normal(scale=0.3, size=3))
    centre = rng.normal(scale=2.0, size=3)
    R = quaternion.as_rotation_matrix(rotation)
    t = -R @ centre
    # points in front of the camera, within the image; COLMAP's projection, not PoseLib's, so the
    # test also checks that PoseLib reads COLMAP's parameters in COLMAP's order
    in_cam = (
        np.stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.4, 0.4, n), np.ones(n)], axis=1)
        * rng.uniform(4, 30, n)[:, None]
    )
    xyz = (R.T @ (in_cam - t).T).T
    xy = cam.img_from_cam(in_cam[:, :2] / in_cam[:, 2:])
    inlier = np.zeros(n, dtype=bool)
    inlier[rng.choice(n, int(inlier_ratio * n), replace=False)] = True
    xy[inlier] += rng.normal(scale=0.5, size=(inlier.sum(), 2))
    offset = rng.uniform(5, 30, size=(n, 1)) * LocalizeConfig.max_error
    angle = rng.uniform(0, 2 * np.pi, n)
    xy[~inlier] += (offset * np.stack([np.cos(angle), np.sin(angle)], axis=1))[~inlier]
    sensor = kapture.Camera(kapture.CameraType[model], [640, 480] + params)
    return xy, xyz, sensor, (R, t, centre), inlier


def pose_error(mat, truth):
    R, _, centre = truth
    e_centre = np.linalg.norm(-mat[:3, :3].T @ mat[:3, 3] - centre)
    e_angle = np.degrees(np.arccos(np.clip((np.trace(mat[:3, :3] @ R.T) - 1) / 2, -1, 1)))
    return e_centre, e_angle


@pytest.mark.parametrize("model", localize.POSELIB_MODELS)
def test_poselib_finds_the_true_pose_and_inliers(model):
    xy, xyz, sensor, truth, inlier = pnp_problem(model)
    for ransac in localize.RANSACS:
        solve = localize.SOLVERS[ransac](LocalizeConfig(ransac=ransac), {"cam": sensor})
        mat, mask = solve(xy, xyz, "cam")
        e_centre, e_angle = pose_error(mat, truth)
        # 36 inliers with 0.5 px noise, 4-30 m away: a few cm and a tenth of a degree
        assert e_centre < 0.05 and e_angle < 0.2, (ransac, e_centre, e_angle)
        assert mask.tolist() == inlier.tolist(), ransac


def test_poselib_accepts_a_pose_as_pycolmap_does():
    xy, xyz, sensor, _, inlier = pnp_problem("PINHOLE", n=40, inlier_ratio=0.5, seed=1)
    true = np.flatnonzero(inlier)
    for ransac in localize.RANSACS:
        solve = localize.SOLVERS[ransac](LocalizeConfig(), {"cam": sensor})
        assert solve(xy[true[:2]], xyz[true[:2]], "cam") is None, ransac  # fewer than P3P needs: no pose
        ret = solve(xy[true[:3]], xyz[true[:3]], "cam")  # P3P's minimum: a pose, with its 3 inliers
        assert ret is not None and ret[1].sum() == localize.MIN_INLIERS, ransac


def test_poselib_rejects_a_camera_model_it_lacks():
    sensor = kapture.Camera(kapture.CameraType.FOV, [640, 480, 500.0, 500.0, 320.0, 240.0, 0.1])
    with pytest.raises(InputError, match="--ransac pycolmap"):
        localize.poselib_solver(LocalizeConfig(), {"cam": sensor})


def test_ransac_option_and_the_kapture_localizer():
    parser = argparse.ArgumentParser()
    localize.add_localizer_arguments(parser)
    base = ["--map", "m", "--query", "q", "--pairs", "p"]
    assert localize.config(parser.parse_args(base)).ransac == LocalizeConfig.ransac
    assert localize.config(parser.parse_args(base + ["--ransac", "pycolmap"])).ransac == "pycolmap"
    assert localize.config(parser.parse_args(base + ["--localizer", "kapture"])).ransac == LocalizeConfig.ransac
    with pytest.raises(InputError, match="pycolmap's RANSAC only"):
        localize.config(parser.parse_args(base + ["--localizer", "kapture", "--ransac", "poselib"]))


def test_poselib_and_pycolmap_localizers_agree_on_a_synthetic_slice(synth_tiny):
    slice0 = synth_tiny / "slice0"
    m = localize.read_map(slice0 / "map")
    q = localize.read_queries(slice0 / "query", m.feature_types)
    pairs = read_pairs(slice0 / "pairs_query_map.txt", q.names, m.names)
    names = evaluate.ground_truth_names(q)
    locs, recalls = {}, {}
    for ransac in localize.RANSACS:
        locs[ransac] = localize.localize_fast(m, q, pairs, LocalizeConfig(ransac=ransac))
        recalls[ransac] = evaluate.recall(evaluate.pose_errors(locs[ransac], q, names))
        loc = locs[ransac]
        assert loc.info["ransac"] == ransac
        assert sum(loc.n_inliers.values()) == len(loc.inliers["point"])
    assert len(names) >= 60 and recalls["pycolmap"]["5m_10deg"] >= 0.8
    # the same correspondences go to both RANSACs
    assert locs["poselib"].n_matches == locs["pycolmap"].n_matches
    # 0.01 is less than one of these 72 queries: the recalls may differ by one query at most
    for key in evaluate.THRESHOLDS:
        assert abs(recalls["poselib"][key] - recalls["pycolmap"][key]) <= max(0.01, 1 / len(names)) + 1e-9, (
            key,
            recalls,
        )
    # two RANSACs with pixel noise agree to within their accuracy (about 0.08 m, 0.3 deg from the
    # truth here) on most queries; where a few inliers leave the pose ill-determined, or both are
    # wrong, they differ more: most agree within (0.05 m, 0.5 deg), nearly all within the finest
    # recall threshold
    for (metres, degrees), share in (((0.05, 0.5), 0.9), ((0.25, 2.0), 0.95)):
        agree = localize.poses_agree(locs["poselib"].poses, locs["pycolmap"].poses, q.names, metres, degrees)
        differ = [n for n, ok in agree.items() if not ok]
        assert len(differ) <= (1 - share) * len(q.names), (metres, degrees, differ)


def test_threads_give_the_serial_poses(synth_tiny):
    slice0 = synth_tiny / "slice0"
    m = localize.read_map(slice0 / "map")
    q = localize.read_queries(slice0 / "query", m.feature_types, sensors=["cam1"])
    pairs = read_pairs(slice0 / "pairs_query_map.txt", q.names, m.names)
    c = localize.correspondences(m, q, pairs, LocalizeConfig())
    serial = localize.estimate_poses(c, m, q, LocalizeConfig(ransac="poselib", workers=1))
    threaded = localize.estimate_poses(c, m, q, LocalizeConfig(ransac="poselib", workers=2))
    for a, b in zip(serial, threaded):
        assert (a is None) == (b is None)
        if a is not None:
            assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
