"""The synthetic benchmark: deterministic, real kapture, and the paper's mechanism built in."""

import hashlib
from pathlib import Path

import kapture
import kapture.io.csv as kcsv
import kapture_text as kt
import numpy as np
import pytest
from conftest import ROOT, run_cli

from dglmapsparse import graph as G
from dglmapsparse import kapture_io, synth


def digest(folder):
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(Path(folder).rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "tiny"
    synth.main("tiny", 0, out)
    return out


def test_same_seed_is_byte_identical_and_other_seeds_differ(tiny, tmp_path):
    synth.main("tiny", 0, tmp_path / "again")
    assert digest(tiny) == digest(tmp_path / "again")
    synth.main("tiny", 1, tmp_path / "other")
    other = digest(tmp_path / "other")
    assert other["slice0/map/reconstruction/points3d.txt"] != digest(tiny)["slice0/map/reconstruction/points3d.txt"]


def test_kapture_reads_every_folder(tiny):
    for part in ("map", "query"):
        kd = kcsv.kapture_from_dir(str(tiny / "slice0" / part))
        assert len(kd.records_camera) > 0 and len(kd.trajectories) == len(kd.records_camera)
        assert set(kd.keypoints) == {"r2d2"} and kd.descriptors["r2d2"].dtype == np.float32
        assert kd.descriptors["r2d2"].dsize == 128
    assert len(kcsv.kapture_from_dir(str(tiny / "slice0" / "map")).points3d) > 100
    sessions = {n.split("/")[0] for n in kt.images(tiny / "slice0" / "map")}
    assert sessions == {f"session_{s:02d}" for s in range(6)}
    assert {n.split("/")[0] for n in kt.images(tiny / "slice0" / "query")} == {f"session_{s:02d}" for s in range(6, 12)}
    kmap = kapture_io.load_map(tiny / "slice0" / "map")
    g, _, _ = G.build_graph(kmap)
    assert g.num_nodes("keypoint") == len(kt.observations(tiny / "slice0" / "map"))


def test_observations_reproject_onto_their_keypoints(tiny):
    slice0 = tiny / "slice0"
    kd = kcsv.kapture_from_dir(str(slice0 / "map"))
    with np.load(slice0 / "truth" / "world.npz") as z:
        true_xyz = z["xyz"][z["map_point_world_id"]]
    name_pose = {name: kd.trajectories[ts, s] for ts, s, name in kapture.flatten(kd.records_camera)}
    kdir = slice0 / "map" / "reconstruction" / "keypoints" / "r2d2"
    errors = []
    for p, _, name, kp in kt.observations(slice0 / "map"):
        c = name_pose[name].transform_points(true_xyz[p : p + 1])[0]
        uv = 500.0 * c[:2] / c[2] + [320, 240]
        errors.append(np.linalg.norm(uv - kt.feature_array(kdir, "keypoints", name)[kp, :2]))
    assert np.median(errors) < 1.5 and np.max(errors) < 6.0  # pixel noise 0.7 px


def test_the_map_history_misleads(tmp_path):
    """What the map saw most is what changes: foliage and ground outnumber facades in
    observations, but foliage is mostly gone or re-textured in the query seasons."""
    summary = synth.main("tiny", 0, tmp_path / "w", overrides=dict(frame_spacing=2.0))["slice0"]
    obs = summary["mean_map_obs_per_class"]
    assert obs["foliage"] > 1.4 * obs["facade"] and obs["ground"] > obs["facade"] > obs["car"]
    with np.load(tmp_path / "w" / "slice0" / "truth" / "world.npz") as z:
        cls, alive = z["cls"], z["alive"]
    leaf, stable = cls == synth.FOLIAGE, np.isin(cls, [synth.FACADE, synth.POLE])
    assert alive[stable].all()
    # repeatability is a property of the point: the map's counts of stable points follow it
    with np.load(tmp_path / "w" / "slice0" / "truth" / "world.npz") as z:
        in_map, counts, saliency = z["map_point_world_id"], z["map_obs_count"], z["saliency"]
    facade = cls[in_map] == synth.FACADE
    assert np.corrcoef(counts[facade], saliency[in_map][facade])[0, 1] > 0.3
    assert alive[leaf][:, :6].mean() > 0.95 and alive[leaf][:, 8:10].mean() < 0.2  # sessions 8, 9: winter
    assert (alive[cls == synth.CAR].sum(1) == 1).all()
    # descriptors: stable points stay close across sessions, leaves change with the season
    world = synth.make_world(synth.WorldConfig(street_length=24.0), np.random.default_rng([0, 0]))
    textures = synth.foliage_textures(world, synth.WorldConfig(), 0)
    rng = np.random.default_rng(0)
    ids = np.flatnonzero(world.cls == synth.FOLIAGE)[:200]
    summer = synth.observed_descriptors(world, ids, 0, textures, synth.WorldConfig(), rng)
    autumn = synth.observed_descriptors(world, ids, 6, textures, synth.WorldConfig(), rng)
    assert (
        (summer * autumn).sum(1).mean()
        < 0.7
        < (summer * synth.observed_descriptors(world, ids, 1, textures, synth.WorldConfig(), rng)).sum(1).mean()
    )


def test_methods_never_read_the_truth():
    # the side file's name appears only in its writer and in the plot
    readers = [p.name for p in (ROOT / "dglmapsparse").glob("*.py") if "world.npz" in p.read_text()]
    assert sorted(readers) == ["plot_world.py", "synth.py"]


def test_plot_world_command(tiny, tmp_path):
    result = run_cli("plot-world", "--slice", tiny / "slice0", "--out", tmp_path / "fig.png")
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_kapture_localization_mapping_runs_on_tiny(tmp_path, colmap):
    summary = synth.main("tiny", 0, tmp_path / "w", triangulate=True)["slice0"]
    tri = tmp_path / "w" / "slice0" / "map_colmap"
    n = kt.n_points3d(tri)
    assert n > 0.3 * summary["n_map_points"], (n, summary["n_map_points"])
    assert kapture_io.load_map(tri).obs.point.size > 2 * n


def test_kapture_localization_localizes_the_queries_on_the_full_map(tiny, tmp_path):
    """The generated data is what kapture-localization's pycolmap pipeline expects."""
    import re

    from dglmapsparse.io_utils import run_tool, script_path

    s, log = tiny / "slice0", tmp_path / "log.txt"
    pairs = s / "pairs_query_map.txt"

    def step(name, *args):
        import sys

        run_tool([sys.executable, script_path(name), *map(str, args)], log)

    step("kapture_merge.py", "-i", s / "map", s / "query", "-o", tmp_path / "merged", "--image_transfer", "skip")
    step("kapture_compute_matches.py", "-i", tmp_path / "merged", "--pairsfile-path", pairs)
    step(
        "kapture_pycolmap_localize.py",
        "-i",
        tmp_path / "merged",
        "--query",
        s / "query",
        "-o",
        tmp_path / "out",
        "--pairsfile-path",
        pairs,
    )
    step(
        "kapture_evaluate.py",
        "-i",
        tmp_path / "out",
        "--labels",
        "pycolmap",
        "-gt",
        s / "query",
        "-o",
        tmp_path / "eval",
    )
    stats = (tmp_path / "eval" / "stats.txt").read_text()
    recall = float(re.search(r"\(5\.0m, 10\.0 deg\): ([\d.]+)%", stats).group(1)) / 100
    assert recall >= 0.8, stats
