"""virtual_gallery through kapture-localization's real pipelines (COLMAP), then into a graph."""

import re

import kapture
import kapture.io.csv as kcsv
import kapture_text as kt
import numpy as np
from conftest import run_cli

from dglmapsparse import graph as G


def test_triangulated_map_is_a_consistent_kapture(vg_map, virtual_gallery):
    kd = kcsv.kapture_from_dir(str(vg_map))  # kapture's own loader reads it
    assert len(kd.points3d) == kt.n_points3d(vg_map) > 300
    assert kt.images(vg_map) == kt.images(virtual_gallery / "mapping")
    # Observations name the right keypoint rows: each observed point reprojects onto its
    # keypoint with the map's ground-truth poses.
    poses = kapture.rigs_remove(kd.trajectories, kd.rigs)
    xyz = kt.points3d(vg_map)
    image_pose = {name: poses[ts, s] for ts, s, name in kapture.flatten(kd.records_camera)}
    image_cam = {name: kd.sensors[s] for ts, s, name in kapture.flatten(kd.records_camera)}
    kdir = vg_map / "reconstruction" / "keypoints" / "r2d2_500"
    errors = []
    for p, _, name, kp in kt.observations(vg_map):
        fx, fy, cx, cy = (float(v) for v in image_cam[name].camera_params[2:6])
        c = image_pose[name].transform_points(xyz[p : p + 1])[0]
        uv = np.array([fx * c[0] / c[2] + cx, fy * c[1] / c[2] + cy])
        errors.append(np.linalg.norm(uv - kt.feature_array(kdir, "keypoints", name)[kp, :2]))
    assert np.median(errors) < 2.0 and np.percentile(errors, 95) < 6.0


def test_reference_localization_of_the_tutorial_queries(vg_queries, virtual_gallery):
    # the tutorial's pipeline localizes all 4 queries within (0.25 m, 2 deg) here
    stats = (vg_queries / "eval" / "stats.txt").read_text()
    assert re.search(r"\(0\.25m, 2\.0 deg\): 100\.00%", stats), stats
    assert len({img for _, _, img, _ in kt.observations(vg_queries)}) == 4
    assert set(kt.images(vg_queries)) == set(kt.images(virtual_gallery / "query"))


def test_graph_cli_on_the_triangulated_map(vg_map, vg_queries, tmp_path):
    result = run_cli("graph", "--map", vg_map, "--queries", f"test={vg_queries}", "--out", tmp_path / "g")
    assert result.returncode == 0, result.stderr
    n_obs = len(kt.observations(vg_map))
    assert f"keypoint  nodes: {n_obs}" in result.stdout
    assert f"point     nodes: {kt.n_points3d(vg_map)}" in result.stdout
    assert f"knn             edges (point->point): {kt.n_points3d(vg_map) * 10}" in result.stdout
    g, meta = G.load_graph(tmp_path / "g")
    assert g.num_nodes("keypoint") == n_obs and "test" in meta["queries"]
    sample = run_cli("sample", "--graph", tmp_path / "g", "--image", meta["image_names"][0])
    assert sample.returncode == 0 and "observed points" in sample.stdout, sample.stderr
