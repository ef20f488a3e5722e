"""The synthetic benchmark: deterministic, real kapture, and the paper's mechanism built in."""

import hashlib
import json
import re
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
    assert obs["foliage"] > 1.25 * obs["facade"] and obs["ground"] > obs["facade"] > obs["car"]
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


@pytest.fixture(scope="module")
def one_lane_street(tmp_path_factory):
    """A 120 m slice whose six map sessions all drove in the -y lane (slice seed 17), with the
    world's resolution falloff and without it (counts then grow with distance, as in version 1)."""
    out = {}
    for name, rd in (("v2", synth.WorldConfig.resolution_depth), ("no falloff", 1e9)):
        conf = synth.world_config("small", {"street_length": 120.0, "resolution_depth": rd})
        folder = tmp_path_factory.mktemp("lane") / "slice"
        synth.generate_slice(folder, conf, 17)
        with np.load(folder / "truth" / "world.npz") as z:
            ids = z["map_point_world_id"]
            out[name] = (z["xyz"][ids], z["cls"][ids], z["map_obs_count"])
        images = kapture_io.image_set(kapture_io.read_structure(folder / "map"), folder / "map")
        assert (images.center[:, 1] < 0).all()  # every map session in the -y lane
    return out


def test_observation_counts_do_not_grow_with_distance(one_lane_street):
    """Version 1's failing seed: the map sessions drove mostly in one lane, so that side's points
    were nearer, seen in fewer frames, observed less, and ILP(map) (which keeps the most observed
    points) spent its budget on the other side. With the detector's resolution falloff, a point's
    observation count no longer depends on how far it is or which lane the map drove in."""
    ratios = {}
    for name, (xyz, cls, count) in one_lane_street.items():
        facade = cls == synth.FACADE
        far, near = facade & (np.abs(xyz[:, 1]) > 16), facade & (np.abs(xyz[:, 1]) < 16)
        near_lane = {c: count[(cls == c) & (xyz[:, 1] < 0)].mean() / count[(cls == c) & (xyz[:, 1] > 0)].mean()
                     for c in (synth.FACADE, synth.POLE, synth.FOLIAGE)}  # fmt: skip
        ratios[name] = count[far].mean() / count[near].mean(), near_lane
    far_near, near_lane = ratios["v2"]
    assert abs(far_near - 1) < 0.08 and min(near_lane.values()) > 0.9, ratios
    far_near, near_lane = ratios["no falloff"]  # the test would catch the old physics
    assert far_near > 1.08 and min(near_lane.values()) < 0.8, ratios


def test_dense_preset_has_the_papers_density_and_split(tmp_path):
    """``dense``: a CMU slice's keypoints per map image (the paper's appendix: 1,645-2,325) and
    track lengths (6.3-7.1), on enough slices, map images and camera-1 queries for the paper's
    split. A 30 m piece of its street (one slice) stands in for the whole, to keep the test short."""
    preset = synth.PRESETS["dense"]
    conf = preset.world
    frames = len(synth.session_cameras(conf, np.random.default_rng(0))) // 2
    map_images = 2 * frames * len(conf.map_seasons)
    test_queries = (preset.n_slices - 1) * frames * len(conf.query_seasons)  # camera 1 of the test slices
    assert preset.n_slices >= 4 and map_images >= 200 and test_queries >= 600, (map_images, test_queries)
    summary = synth.generate_slice(tmp_path / "slice", synth.world_config("dense", {"street_length": 30.0}), 3)
    per_image = summary["n_map_observations"] / summary["n_map_images"]
    per_point = summary["n_map_observations"] / summary["n_map_points"]
    assert 1600 <= per_image <= 2400 and 5 <= per_point <= 8, (per_image, per_point)
    # every class's tracks shortened alike: foliage stays the most observed (what changes), the
    # ground no longer far ahead (the paper slice's rates: ground 10.9, foliage 5.6 per point)
    obs = summary["mean_map_obs_per_class"]
    assert obs["foliage"] >= max(obs["facade"], obs["ground"]) and obs["ground"] < 1.1 * obs["foliage"], obs
    # query images in the same range (fewer than a map image: winter has lost its leaves)
    folder = tmp_path / "slice" / "query" / "reconstruction" / "keypoints" / "r2d2"
    per_query = np.mean([p.stat().st_size / (3 * 4) for p in folder.glob("**/*.kpt")])  # float32 x, y, scale
    assert 1600 <= per_query <= 2400, per_query


def test_methods_never_read_the_truth():
    # the side file (truth/world.npz) is named only by its writer, the plot and the analysis
    # scripts of experiments/; the study reports what they find but feeds nothing to a method
    def readers(folder, pattern):
        return sorted(
            p.relative_to(ROOT / folder).as_posix()
            for p in (ROOT / folder).glob(pattern)
            if re.search(r"world\.npz|[\"'/]truth[\"'/]", p.read_text())
        )

    # synth/ is the writer: its package docstring describes the file, slices.py writes it
    assert readers("dglmapsparse", "**/*.py") == ["plot_world.py", "synth/__init__.py", "synth/slices.py"]
    # the analysis scripts (screen_map.py through analysis.py's readers)
    assert readers("experiments", "*") == ["analysis.py", "probe_world.py", "screen_map.py"]
    # and no pipeline stage imports them
    for p in (ROOT / "dglmapsparse").rglob("*.py"):
        if p.parent.name != "synth" and p.name not in ("plot_world.py", "cli.py"):
            assert not re.search(r"import .*(plot_world|analysis|probe_world|screen_map)", p.read_text()), p.name


def test_selections_do_not_depend_on_the_truth_file(tiny, tmp_path):
    """The whole method side, run on a copy of the slice without truth/, selects the same points."""
    import shutil

    from dglmapsparse import select_points

    blind = tmp_path / "blind"
    shutil.copytree(tiny / "slice0", blind, ignore=shutil.ignore_patterns("truth"))
    picks = []
    for slice_dir in (tiny / "slice0", blind):
        G.main(slice_dir / "map", tmp_path / slice_dir.name / "graph", splits=["cam0=train", "cam1=test"])
        for method in ("random", "ilp-map"):
            out = tmp_path / slice_dir.name / f"{method}.json"
            select_points.main(method, tmp_path / slice_dir.name / "graph", 150, out, seed=3)
            picks.append(json.loads(out.read_text())["points"])
    assert picks[:2] == picks[2:] and picks[0] != picks[1]


@pytest.mark.parametrize("preset", ["tiny", "small"])
def test_sessions_are_dated_in_their_seasons(preset, tiny):
    """Every image's timestamp is a date (µs since 1970) within SEASON_WINDOW days of its session's
    season's day of the year; sessions run in order, the map's before the queries'."""
    import datetime

    conf = synth.world_config(preset)
    seasons = tuple(conf.map_seasons) + tuple(conf.query_seasons)
    starts = synth.session_starts(conf)
    assert starts == sorted(starts) and len(set(d.date() for d in starts)) == len(starts)
    assert {d.year for d in starts[: len(conf.map_seasons)]} != {d.year for d in starts[len(conf.map_seasons) :]}
    for name, start in zip(seasons, starts):
        day, centre = start.timetuple().tm_yday, conf.seasons[name].day
        assert min(abs(day - centre), 365 - abs(day - centre)) <= synth.presets.SEASON_WINDOW, (name, start)
    assert [d.month for d, s in zip(starts, seasons) if s == "winter"] == [1, 1, 1]  # winter in January, not July
    if preset != "tiny":
        return
    info = json.loads((tiny / "world.json").read_text())
    assert [s["season"] for s in info["sessions"]] == list(seasons)
    for part in ("map", "query"):
        kd = kcsv.kapture_from_dir(str(tiny / "slice0" / part))
        for ts, _, name in kapture.flatten(kd.records_camera):
            session = int(name.split("/")[0].removeprefix("session_"))
            taken = datetime.datetime.fromtimestamp(ts / 1e6, datetime.timezone.utc)
            assert starts[session] <= taken < starts[session] + datetime.timedelta(hours=1), (part, name)
            assert (part == "map") == (session < len(conf.map_seasons))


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


def write_config(path, values):
    path.write_text(json.dumps(values))
    return path


def test_config_overrides_fields_nested_ones_included(tmp_path):
    conf = synth.world_config(
        "tiny", config=write_config(tmp_path / "c.json", {"street_length": 30, "pole_spacing": 9.5})
    )
    assert conf.street_length == 30.0 and isinstance(conf.street_length, float) and conf.pole_spacing == 9.5
    assert conf.frame_spacing == synth.PRESETS["tiny"].world.frame_spacing  # the preset's, not the class default
    nested = {"detect": {"foliage": 0.8}, "appearance": {"strength": 0.3}, "seasons": {"winter": {"leaves": 0.0}}}
    conf = synth.world_config("small", config=write_config(tmp_path / "n.json", nested))
    default = synth.PRESETS["small"].world
    assert conf.detect == {**default.detect, "foliage": 0.8}
    assert conf.appearance.strength == 0.3 and conf.appearance.preferred == default.appearance.preferred
    assert conf.seasons["winter"].leaves == 0.0 and conf.seasons["winter"].texture == default.seasons["winter"].texture
    assert conf.seasons["summer"] == default.seasons["summer"]
    # a new season must be given in full, then it can be used
    snow = {"seasons": {"blizzard": {"leaves": 0.0, "texture": 2, "crown_opacity": 0.0, "ground": 0.1, "day": 20}}}
    conf = synth.world_config("tiny", {**snow, "query_seasons": ["blizzard"] * 6})
    assert conf.seasons["blizzard"].ground == 0.1


@pytest.mark.parametrize(
    "values, message",
    [
        ({"street_lenght": 30}, "street_lenght: unknown key; known: street_length,"),
        ({"appearance": {"strenght": 0.3}}, "appearance.strenght: unknown key; known: words, strength,"),
        ({"detect": {"tree": 0.3}}, "detect.tree: unknown key; known: facade, pole, foliage, ground, car"),
        ({"street_length": "long"}, 'street_length: expected a number, got "long"'),
        ({"appearance": {"words": 16.5}}, "appearance.words: expected an integer, got 16.5"),
        ({"facade_setback": [12]}, "facade_setback: expected a list of 2 values, got [12]"),
        ({"map_seasons": ["summer", 3]}, "map_seasons[1]: expected a string, got 3"),
        ({"retrieval": {"pairs": "oracle"}}, "retrieval.pairs: 'oracle', expected 'retrieval' or 'poses'"),
        ({"query_seasons": ["monsoon"]}, "season 'monsoon' is not defined"),
        ({"seasons": {"monsoon": {"leaves": 1.0}}}, "seasons.monsoon: a new entry needs every field"),
        (
            {"seasons": {"m": {"leaves": 1, "texture": 1, "crown_opacity": 0, "ground": 1, "day": 9, "wind": 2}}},
            "seasons.m.wind",
        ),
        ("not an object", "holds one JSON object"),
    ],
)
def test_bad_config_is_one_line_naming_file_and_key(tmp_path, values, message):
    config = write_config(tmp_path / "bad.json", values)
    result = run_cli("synth", "--preset", "tiny", "--config", config, "--out", tmp_path / "w")
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and str(config) in result.stderr and message in result.stderr, result.stderr
    assert not (tmp_path / "w").exists()


def test_same_config_same_seed_byte_identical_and_world_json_is_the_full_config(tmp_path):
    config = write_config(tmp_path / "c.json", {"appearance": {"strength": 0.4}, "detect": {"car": 0.5}})
    for name in ("a", "b"):
        result = run_cli("synth", "--preset", "tiny", "--seed", "3", "--config", config, "--out", tmp_path / name)
        assert result.returncode == 0, result.stderr
    assert digest(tmp_path / "a") == digest(tmp_path / "b")
    info = json.loads((tmp_path / "a" / "world.json").read_text())
    assert info["version"] == synth.WORLD_VERSION and info["seed"] == 3
    assert info["config"]["appearance"]["strength"] == 0.4 and info["config"]["detect"]["car"] == 0.5
    # the recorded config alone regenerates the world: it is complete
    synth.main("tiny", 3, tmp_path / "again", config=write_config(tmp_path / "full.json", info["config"]))
    assert digest(tmp_path / "again") == digest(tmp_path / "a")
    synth.main("tiny", 3, tmp_path / "default")
    assert digest(tmp_path / "default") != digest(tmp_path / "a")


# The default worlds are frozen: the GNN is trained and compared on them. Changing a preset's
# parameters needs a WORLD_VERSION bump (and the numbers in docs/ measured again).
FROZEN = {
    # 3 (2026-12-20): the sessions dated in their seasons (Season.day); every file but the records and
    # trajectories is as version 2 wrote it (FROZEN_TINY_FILES kept its digests). 2026-12-23: the
    # configs gained issue 36's knobs (weather, view_change, facade_repeat, depth_noise) at their
    # neutral values, which change no byte of any world (FROZEN_TINY_FILES unchanged, and
    # tests/test_weather.py); hence new digests of the same worlds, at the same version. 2026-12-24:
    # again for weather.image_share and weather.point_spread at 0, which draw nothing (tests/test_weather.py),
    # and for street_margin, weather.keypoints and weather.distractor_look at 0, which build and draw as before.
    # 2026-12-25: again for camera_yaw_deg at 0, which turns no camera (the same draws, tests/test_weather.py),
    # and for saliency_patch at 0, which draws nothing (tests/test_weather.py); and for skyline_density at 0
    # (and its skyline_change), which builds no far row and looks no farther than before (tests/test_weather.py)
    "version": 3,
    "small": "86a561fd802434a80b55215d4f5f8e3442204b45b2c6e5c783a901f76f75098a",
    "tiny": "524f00159e0f8fd58dfc6e6aef85d7971bef60e84bcc0197661b2bac003dedf1",
    "paper": "7081490f26b3297306131c3397dd7ac1e68f7f133528488d5adbc32f911ed36a",
    "dense": "04c76696eef5f1c4a128d380821a3d1a1aa504f79ae9653a85844fd20ec46754",  # world fixed 2026-12-18
}
FROZEN_SLICES = {"small": 3, "tiny": 1, "paper": 1, "dense": 4}


def test_default_worlds_are_frozen_at_this_version():
    from dataclasses import asdict

    assert synth.WORLD_VERSION == FROZEN["version"], "update FROZEN with the new version's digests"
    for preset, n_slices in FROZEN_SLICES.items():
        conf = json.dumps(asdict(synth.PRESETS[preset].world), sort_keys=True)
        assert hashlib.sha256(conf.encode()).hexdigest() == FROZEN[preset], preset
        assert synth.PRESETS[preset].n_slices == n_slices, preset


def test_pairs_are_kapture_localization_retrieval_on_the_global_features(tiny, tmp_path):
    slice0 = tiny / "slice0"
    gf = slice0 / "map" / "reconstruction" / "global_features" / synth.GLOBAL_TYPE
    assert kcsv.global_features_config_from_file(str(gf / "global_features.txt")).dsize == 256
    for pairs_file, query, topk in (("pairs_query_map.txt", "query", 10), ("pairs_map.txt", "map", 5)):
        out = tmp_path / pairs_file
        result = run_cli("pairs", "--map", slice0 / "map", "--query", slice0 / query, "--topk", topk, "--out", out)
        assert result.returncode == 0, result.stderr
        assert out.read_text() == (slice0 / pairs_file).read_text()
        assert all(q != m for q, m, _ in kt.pairs(out))  # an image is never its own pair


def test_retrieval_can_fail_and_pose_pairs_remain_an_option(tmp_path):
    """Retrieval is not an oracle: with strong aliasing and noise some queries get no map image
    within 5 m; the pose-based pairs (the old behaviour) always do. The world's summary reports
    the same success rate as the analysis script computes from the files."""
    import sys

    sys.path.insert(0, str(ROOT / "experiments"))
    from probe_world import retrieval_success

    hard = {"street_length": 100.0, "retrieval": {"aliasing": 0.95, "noise": 1.0}}
    summary = synth.main("tiny", 0, tmp_path / "hard", overrides=hard)["slice0"]
    success, n = retrieval_success(tmp_path / "hard" / "slice0")
    assert n == 150 and success == summary["retrieval_success"]["cam1"] and success < 0.9
    poses = {"street_length": 100.0, "retrieval": {"pairs": "poses"}}
    summary = synth.main("tiny", 0, tmp_path / "poses", overrides=poses)["slice0"]
    assert summary["retrieval_success"] == {"cam0": 1.0, "cam1": 1.0}


def test_seed_sweep_world_row_reads_the_world(tiny):
    """seed_sweep's world table: keypoints per image from the files (kapture's layout), the
    density from world.json, the probe and retrieval of probe_world."""
    import sys

    sys.path.insert(0, str(ROOT / "experiments"))
    from seed_sweep import keypoints_per_image, world_row

    query = tiny / "slice0" / "query"
    kd = kapture_io.read_kapture(query)
    sizes = []
    for name in kd.keypoints["r2d2"]:
        path = kapture.io.features.get_keypoints_fullpath("r2d2", str(query), name)
        sizes.append(len(kapture.io.features.image_keypoints_from_file(path, np.float32, 3)))
    assert keypoints_per_image(query) == pytest.approx(np.mean(sizes))
    info = json.loads((tiny / "world.json").read_text())
    row = world_row(0, tiny, info)
    s = info["slices"]["slice0"]
    assert row["map_kpts_per_image"] == pytest.approx(s["n_map_observations"] / s["n_map_images"])
    assert row["query_kpts_per_image"] == pytest.approx(np.mean(sizes)) and 0.5 < row["probe"] <= 1


# ... and so is what the generator makes of them (a few files of tiny, seed 0). The pairs file's
# scores are products of global features (kapture-localization's get_similarity, through BLAS),
# whose last digits differ between OpenBLAS's CPU kernels (here: Zen/Haswell, Sandybridge,
# Prescott, Nehalem; the AVX-512 machines' digest of the raw file was d3ba07a0...); the pairs and
# their scores to 4 decimals are the same on all of them, and that is what is frozen.
FROZEN_TINY_FILES = {
    "map/reconstruction/points3d.txt": "a705915d4f3ee54c811b5973915e798c41031e36b067f7b4c31036848bcd5597",
    "pairs_query_map.txt": "6460082b916fa3a9171f47d6d527f7e03df2bcba8a5291dab980fb2885a43c9d",
    "map/sensors/records_camera.txt": "527412bdff8dd35232a043ec99ec9992399284c7ed03a01f1ac6a0d2ee8c145a",
    "query/sensors/records_camera.txt": "7ee900c91eb47cdbbec396042c2b29d71a00e127a04fcaccc96c8f848b93983b",
    "map/reconstruction/descriptors/r2d2/session_00/cam1/000003.png.desc": (
        "377e614d0c95d2571396617111b2b47ee1acfafd9ce101a024bffdbb1070806f"
    ),
    "query/reconstruction/global_features/place_season/session_07/cam0/000002.png.gfeat": (
        "53b5b4168a6f0781716751311bc60d1b51fc99a79a2347920949b1c589e7b2d2"
    ),
}


def test_default_world_output_is_frozen_at_this_version(tiny):
    assert synth.WORLD_VERSION == FROZEN["version"], "update FROZEN_TINY_FILES with the new version's digests"
    found = {name: digest(tiny)[f"slice0/{name}"] for name in FROZEN_TINY_FILES}
    found["pairs_query_map.txt"] = pairs_digest(tiny / "slice0" / "pairs_query_map.txt")
    assert found == FROZEN_TINY_FILES


def pairs_digest(path):
    """A hash of a pairs file's (query, map image, score to 4 decimals) rows, in sorted order."""
    rows = sorted((q, m, f"{float(s):.4f}") for q, m, s in kt.pairs(path))
    return hashlib.sha256("\n".join(", ".join(r) for r in rows).encode()).hexdigest()
