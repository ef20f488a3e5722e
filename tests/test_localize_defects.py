"""Localization defects fixed: unknown pairs, the kapture localizer's inliers and merged poses,
COLMAP point ids missing from a map."""

import logging
from types import SimpleNamespace

import kapture
import numpy as np
import pytest
from conftest import run_cli, snapshot

from dglmapsparse import graph, kapture_io, localize, pairs
from dglmapsparse.io_utils import InputError, atomic_dir
from dglmapsparse.localize_reference import map_point_rows


def pairs_with_unknown(src, out, every):
    """A copy of the pairs file ``src`` in which every ``every``-th pair names a map image no
    kapture holds; returns (path, number of such pairs, the first unknown name, number of pairs)."""
    lines = src.read_text().splitlines(keepends=True)
    rows = [i for i, line in enumerate(lines) if line.strip() and not line.startswith("#")]
    changed = rows[::every]
    for k, i in enumerate(changed):
        query, _, score = lines[i].split(",")
        lines[i] = f"{query}, session_99/cam0/{k:06d}.png,{score}"
    out.write_text("".join(lines))
    return out, len(changed), "session_99/cam0/000000.png", len(rows)


def test_pairs_naming_unknown_images_are_refused_or_reported(synth_tiny, tmp_path):
    slice0 = synth_tiny / "slice0"
    bad, n_bad, first, n_rows = pairs_with_unknown(slice0 / "pairs_query_map.txt", tmp_path / "bad.txt", 10)
    assert n_bad / n_rows > pairs.MAX_UNKNOWN_SHARE
    common = ["--map", slice0 / "map", "--query", slice0 / "query", "--pairs", bad]
    for cmd in ("localize", "evaluate"):
        result = run_cli(cmd, *common, "--out", tmp_path / cmd)
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2 and len(lines) == 1, result.stderr
        assert lines[0].startswith(f"dglmapsparse {cmd}: error: {bad}: {n_bad} of {n_rows} pairs (10.0%)"), lines[0]
        assert repr(first) in lines[0] and "--allow-unknown-pairs" in lines[0], lines[0]
        assert not (tmp_path / cmd).exists()
        # asked to, both drop them, say how many on stderr, and localize on the pairs left
        result = run_cli(cmd, *common, "--out", tmp_path / cmd, "--allow-unknown-pairs", "--query-sensors", "cam1")
        assert result.returncode == 0, result.stderr
        assert f"{bad}: {n_bad} of {n_rows} pairs (10.0%) name an image in neither" in result.stderr, result.stderr
        assert (tmp_path / cmd).is_dir()


def test_a_few_unknown_pairs_are_dropped_with_a_warning(synth_tiny, tmp_path, caplog):
    slice0 = synth_tiny / "slice0"
    m = localize.read_map(slice0 / "map")
    q_all = localize.read_queries(slice0 / "query", m.feature_types)
    bad, n_bad, first, n_rows = pairs_with_unknown(slice0 / "pairs_query_map.txt", tmp_path / "bad.txt", 500)
    assert n_bad == 2 and n_bad / n_rows <= pairs.MAX_UNKNOWN_SHARE
    with caplog.at_level(logging.WARNING, logger="dglmapsparse.pairs"):
        found = pairs.read_pairs(bad, q_all.names, m.names, q_all.names + m.names)
    assert [r.getMessage() for r in caplog.records] == [
        f"{bad}: 2 of {n_rows} pairs (0.3%) name an image in neither the query kapture nor the map "
        f"(first: {first!r}); dropped"
    ]
    assert sum(map(len, found.values())) == n_rows - n_bad
    # one camera's queries: the other camera's pairs are not unknown, nothing is reported
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="dglmapsparse.pairs"):
        _, _, q = localize.localize(slice0 / "map", slice0 / "query", slice0 / "pairs_query_map.txt", sensors=["cam1"])
    assert len(q.names) == 36 and not caplog.records, [r.getMessage() for r in caplog.records]
    # has_near_pair reads the pairs with the same check
    kd = kapture_io.read_structure(slice0 / "query")
    qs, ms = kapture_io.image_set(kd, slice0 / "query"), kapture_io.image_set(m.kd, slice0 / "map")
    query_centre, map_centre = dict(zip(qs.names, qs.center)), dict(zip(ms.names, ms.center))
    near = pairs.has_near_pair(slice0 / "pairs_query_map.txt", query_centre, map_centre, 5.0)
    assert len(near) == 72 and all(near.values())  # synth reports retrieval within 5 m: 1.0
    heavy, _, _, _ = pairs_with_unknown(slice0 / "pairs_query_map.txt", tmp_path / "heavy.txt", 10)
    with pytest.raises(InputError, match="name an image in neither"):
        pairs.has_near_pair(heavy, query_centre, map_centre, 5.0)


@pytest.fixture(scope="module")
def kapture_cam0(synth_tiny, tmp_path_factory):
    """One kapture-localizer run on the tiny slice's cam0 queries, its work folder kept, written as
    ``localize`` writes it; and the fast localizer on the same inputs."""
    slice0 = synth_tiny / "slice0"
    root = tmp_path_factory.mktemp("kapture_cam0")
    args = (slice0 / "map", slice0 / "query", slice0 / "pairs_query_map.txt")
    before = snapshot(slice0)
    loc, m, q = localize.localize(*args, "kapture", work=root / "work", sensors=["cam0"])
    with atomic_dir(root / "localized") as tmp:  # as localize.main, which removes the work folder
        localize.write_localized(tmp, loc, q)
    assert snapshot(slice0) == before, "an input was modified"
    fast, _, _ = localize.localize(*args, "fast", sensors=["cam0"])
    return SimpleNamespace(slice0=slice0, root=root, loc=loc, m=m, q=q, fast=fast)


def per_query(loc, what="inliers"):
    """{query: its inliers (or correspondences) as a set of (keypoint, map point)}."""
    inl = getattr(loc, what)
    pairs_of = set(zip(inl["query"].tolist(), inl["keypoint"].tolist(), inl["point"].tolist()))
    return {name: {(k, p) for i, k, p in pairs_of if i == qi} for qi, name in enumerate(loc.names)}


def test_kapture_localizer_output_feeds_the_graph(kapture_cam0, tmp_path):
    k = kapture_cam0
    out = tmp_path / "graph"
    result = run_cli("graph", "--map", k.slice0 / "map", "--queries", f"train={k.root / 'localized'}", "--out", out)
    assert result.returncode == 0, result.stderr
    n_inliers = len(k.loc.inliers["point"])
    assert n_inliers == sum(k.loc.n_inliers.values()) > 1000
    assert len(graph.load_query_arrays(out, "train")["point"]) == n_inliers
    # both localizers pose the same correspondences with the same RANSAC: on these 36 queries
    # they gave the same inliers, so no difference is tolerated
    ours, ref = per_query(k.fast), per_query(k.loc)
    differ = [name for name in k.loc.names if ours[name] != ref[name]]
    assert not differ, f"fast and kapture inliers differ on {differ}"
    assert k.fast.n_matches == k.loc.n_matches
    # and the same correspondences, each query's inliers among them, one row per posed match
    ours, ref = per_query(k.fast, "correspondences"), per_query(k.loc, "correspondences")
    assert ours == ref and all(per_query(k.loc)[name] <= ref[name] for name in k.loc.names)
    assert len(k.loc.correspondences["point"]) == sum(k.loc.n_matches.values()) > 2 * n_inliers


def test_kapture_localizer_merges_no_query_pose(kapture_cam0):
    k = kapture_cam0
    merged = kapture_io.read_structure(k.root / "work" / "merged")
    queries = set(k.q.names)
    posed = [name for ts, s, name in kapture.flatten(merged.records_camera) if (ts, s) in merged.trajectories]
    assert sum(name in queries for _, _, name in kapture.flatten(merged.records_camera)) == 36
    assert not queries & set(posed), f"query ground truth in the merged map: {sorted(queries & set(posed))[:3]}"
    assert len(posed) == len(k.m.names)  # the map keeps its own poses
    assert not (k.root / "work" / "query" / "sensors" / "trajectories.txt").exists()
    # stripping the ground truth changes nothing the pipeline computes: recall as the fast localizer's
    assert abs(len(k.loc.poses) - len(k.fast.poses)) <= 1 and len(k.loc.poses) >= 34, (k.loc.poses, k.fast.poses)


def test_query_kapture_for_the_pipeline_holds_no_pose(synth_tiny, tmp_path):
    """Either kind of query features (the kapture's own, or orphan folders) gives a pose-less
    query kapture with their features, without running the pipeline."""
    slice0 = synth_tiny / "slice0"
    m = localize.read_map(slice0 / "map")
    own = localize.read_queries(slice0 / "query", m.feature_types, sensors=["cam0"])
    orphan = localize.read_queries(
        slice0 / "query", m.feature_types, own.keypoints_dir, own.descriptors_dir, sensors=["cam0"]
    )
    assert own.has_own_features and not orphan.has_own_features and own.kd.trajectories
    for name, q in (("own", own), ("orphan", orphan)):
        out = localize.write_query_kapture(tmp_path / name, q)
        kd = kapture_io.read_kapture(out)
        assert not kd.trajectories, name
        assert sorted(n for _, _, n in kapture.flatten(kd.records_camera)) == sorted(q.names), name
        assert set(kd.keypoints[m.feature_types[0]]) == set(q.names), name


def test_colmap_point_ids_missing_from_the_map_are_refused(tmp_path):
    ids_file = tmp_path / "point3d_ids.txt"
    point_ids = np.array([3, 5, 9, 12])
    assert map_point_rows(point_ids, [9, 3, 12, 5], ids_file).tolist() == [2, 0, 3, 1]
    # searchsorted alone would give id 6 the row of 9, and id 13 the end of the array
    for colmap_ids, first in (([5, 6, 7], 6), ([13], 13), ([0, 3], 0)):
        with pytest.raises(InputError) as e:
            map_point_rows(point_ids, colmap_ids, ids_file)
        assert e.value.path == str(ids_file) and f"(first: {first})" in e.value.problem, e.value
    with pytest.raises(InputError, match="not strictly ascending"):
        map_point_rows(np.array([3, 9, 5]), [5], ids_file)


def test_query_descriptors_of_another_size_are_refused(synth_tiny, tmp_path, capsys):
    """Matching needs the map's descriptor size: another one is a one-line error, not a torch traceback."""
    import shutil

    from dglmapsparse import cli

    s = synth_tiny / "slice0"
    query = tmp_path / "query"
    shutil.copytree(s / "query", query)
    folder = next((query / "reconstruction" / "descriptors").iterdir())
    config = folder / "descriptors.txt"
    lines = config.read_text().splitlines()
    fields = [f.strip() for f in lines[-1].split(",")]
    assert fields[2] == "128", fields
    fields[2] = "64"
    config.write_text("\n".join(lines[:-1] + [", ".join(fields)]) + "\n")
    code = cli.main(["localize", "--map", str(s / "map"), "--query", str(query), "--pairs",
                     str(s / "pairs_query_map.txt"), "--out", str(tmp_path / "out")])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and f"{config}: 64-D descriptors, but the map's are 128-D" in err[0], err
    assert not (tmp_path / "out").exists()
