"""Sparsified kapture export: exactly the selected points, their keypoints, nothing half-written."""

import json
from collections import Counter

import kapture.io.csv as kcsv
import kapture_text as kt
import numpy as np
import pytest
from conftest import run_cli, snapshot

from dglmapsparse import sparsify


def select(path, map_dir, fraction=0.3, seed=0, n=None):
    n_points = kt.n_points3d(map_dir)
    rng = np.random.default_rng(seed)
    points = rng.choice(n_points, n or max(1, int(fraction * n_points)), replace=False)
    return sparsify.write_selection(path, sparsify.Selection(points, "random", len(points), seed, n_points))


def check_round_trip(map_dir, out, selection_file):
    selected = np.sort(json.loads(selection_file.read_text())["points"])
    kd = kcsv.kapture_from_dir(str(out))  # kapture's own loader reads it
    assert len(kd.points3d) == len(selected)
    # exactly the selected points: same coordinates, in id order, and the id map written beside
    assert np.array_equal(np.loadtxt(out / "source_point_ids.txt", dtype=np.int64, ndmin=1), selected)
    assert np.allclose(kt.points3d(out), kt.points3d(map_dir)[selected])
    src_obs, out_obs = kt.observations(map_dir), kt.observations(out)
    ktype = src_obs[0][1]
    src_kdir = map_dir / "reconstruction" / "keypoints" / ktype
    out_kdir = out / "reconstruction" / "keypoints" / ktype
    out_ddir = out / "reconstruction" / "descriptors" / ktype
    src_ddir = map_dir / "reconstruction" / "descriptors" / ktype
    # #kpts = the selected points' observation count = keypoints left in the feature files
    counts = Counter(p for p, _, _, _ in src_obs)
    assert len(out_obs) == sum(counts[p] for p in selected)
    names = {name for _, _, name, _ in out_obs}
    assert sum(len(kt.feature_array(out_kdir, "keypoints", n)) for n in names) == len(out_obs)
    # every observation points at an existing keypoint, whose position and descriptor are the source's
    source = {}
    for p, _, name, k in src_obs:
        source.setdefault((p, name), []).append(k)
    for p, _, name, k in out_obs:
        kps, descs = kt.feature_array(out_kdir, "keypoints", name), kt.feature_array(out_ddir, "descriptors", name)
        assert k < len(kps) == len(descs)
        candidates = source[int(selected[p]), name]  # real tracks may hold 2 keypoints of one image
        src_kps = kt.feature_array(src_kdir, "keypoints", name)[candidates]
        src_descs = kt.feature_array(src_ddir, "descriptors", name)[candidates]
        match = np.flatnonzero((src_kps == kps[k]).all(1) & (src_descs == descs[k]).all(1))
        assert len(match) > 0, (p, name, k)
    assert kt.images(out) == kt.images(map_dir)  # records and poses are all kept
    provenance = json.loads((out / "sparsify.json").read_text())
    assert (provenance["method"], provenance["n_points"], provenance["n_kpts"]) == (
        "random",
        len(selected),
        len(out_obs),
    )


def test_round_trip_on_a_synthetic_map(synth_tiny, tmp_path):
    map_dir = synth_tiny / "slice0" / "map"
    before = snapshot(map_dir)
    sel = select(tmp_path / "sel.json", map_dir)
    result = run_cli("sparsify", "--map", map_dir, "--select", sel, "--out", tmp_path / "sparse")
    assert result.returncode == 0, result.stderr
    check_round_trip(map_dir, tmp_path / "sparse", sel)
    assert snapshot(map_dir) == before, "the input map was modified"


def test_round_trip_on_the_triangulated_real_map(vg_map, tmp_path):
    # real COLMAP tracks: some images keep no keypoint, some tracks hold two keypoints of one image
    sel = select(tmp_path / "sel.json", vg_map, fraction=0.2, seed=3)
    sparsify.main(vg_map, sel, tmp_path / "sparse")
    check_round_trip(vg_map, tmp_path / "sparse", sel)


def test_interrupted_export_leaves_no_output(synth_tiny, tmp_path, monkeypatch):
    map_dir = synth_tiny / "slice0" / "map"
    sel = select(tmp_path / "sel.json", map_dir)

    def crash(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(sparsify.kcsv, "kapture_to_dir", crash)
    with pytest.raises(KeyboardInterrupt):
        sparsify.main(map_dir, sel, tmp_path / "sparse")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sel.json"]


@pytest.mark.parametrize(
    "points, n_map_points, problem",
    [
        ([0, 1, 10**6], None, "names point 1000000, which"),
        ([], None, "selects no points"),
        ([0, 1], 5, "was made for a map of 5 points"),
        ([1, 1], None, "a point id appears twice"),
    ],
)
def test_bad_selections(synth_tiny, tmp_path, points, n_map_points, problem):
    map_dir = synth_tiny / "slice0" / "map"
    doc = {"format": "dglmapsparse-selection", "method": "random", "budget": 3, "points": points}
    if n_map_points:
        doc["n_map_points"] = n_map_points
    (tmp_path / "sel.json").write_text(json.dumps(doc))
    result = run_cli("sparsify", "--map", map_dir, "--select", tmp_path / "sel.json", "--out", tmp_path / "out")
    assert result.returncode == 2
    line = result.stderr.strip()
    assert "\n" not in line and str(tmp_path / "sel.json") in line and problem in line, line
    assert not (tmp_path / "out").exists()


def test_not_a_selection_file(synth_tiny, tmp_path):
    (tmp_path / "sel.json").write_text("0\n1\n2\n")
    map_dir = synth_tiny / "slice0" / "map"
    result = run_cli("sparsify", "--map", map_dir, "--select", tmp_path / "sel.json", "--out", tmp_path / "o")
    assert result.returncode == 2 and "not a selection file" in result.stderr


def test_camera_map_is_that_cameras_images_and_points(synth_tiny, tmp_path):
    """--sensors cam1: camera 1's records, poses and feature files unchanged, exactly the points
    its images observe with only their observations; a graph builds on it."""
    map_dir = synth_tiny / "slice0" / "map"
    before = snapshot(map_dir)
    result = run_cli("sparsify", "--map", map_dir, "--sensors", "cam1", "--out", tmp_path / "cam1")
    assert result.returncode == 0, result.stderr
    out = tmp_path / "cam1"
    assert snapshot(map_dir) == before, "the input map was modified"
    src_obs = kt.observations(map_dir)
    cam1 = [o for o in src_obs if "/cam1/" in o[2]]
    assert cam1 and len(cam1) < len(src_obs)  # the world has both cameras
    assert kt.images(out) == sorted(n for n in kt.images(map_dir) if "/cam1/" in n)
    ids = np.loadtxt(out / "source_point_ids.txt", dtype=np.int64, ndmin=1)
    assert np.array_equal(ids, np.unique([p for p, _, _, _ in cam1]))
    assert np.allclose(kt.points3d(out), kt.points3d(map_dir)[ids])
    # the same observations, points renumbered: same image, same keypoint index
    renumbered = sorted((int(ids[p]), n, k) for p, _, n, k in kt.observations(out))
    assert renumbered == sorted((p, n, k) for p, _, n, k in cam1)
    for kind in ("keypoints", "descriptors", "global_features"):
        for f in (out / "reconstruction" / kind).rglob("*"):
            if f.is_file() and not f.name.endswith(".txt"):
                assert "/cam1/" in str(f) and f.read_bytes() == (map_dir / f.relative_to(out)).read_bytes()
    assert (out / "reconstruction" / "global_features").is_dir()  # the test queries retrieve among them
    built = run_cli("graph", "--map", out, "--out", tmp_path / "graph")
    assert built.returncode == 0, built.stderr
    assert json.loads((tmp_path / "graph" / "meta.json").read_text())["n_points"] == len(ids)


def test_camera_map_refuses_an_unknown_camera(synth_tiny, tmp_path):
    map_dir = synth_tiny / "slice0" / "map"
    result = run_cli("sparsify", "--map", map_dir, "--sensors", "cam7", "--out", tmp_path / "o")
    line = result.stderr.strip()
    assert result.returncode == 2 and "\n" not in line and "records_camera.txt" in line and "cam7" in line, line
    assert not (tmp_path / "o").exists()
    both = run_cli("sparsify", "--map", map_dir, "--sensors", "cam1", "--select", "x.json", "--out", tmp_path / "o")
    assert both.returncode == 2 and not (tmp_path / "o").exists()
