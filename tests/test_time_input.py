"""The map's own time as an input (beyond the paper): each keypoint's map image's day of the year,
what reads it (gat-sum-time) and what does not, and maps whose timestamps are not dates."""

import datetime
import json
import shutil

import numpy as np
import pytest
import torch
from conftest import QUICK_TRAINING, run_cli

from dglmapsparse import graph as G
from dglmapsparse import model, schema, score, select_points, sparsify, train
from dglmapsparse.io_utils import InputError


def us(*date):
    return int(datetime.datetime(*date, tzinfo=datetime.timezone.utc).timestamp()) * 1_000_000


def test_season_features_are_the_day_of_the_year_on_a_circle():
    f = schema.season_features(
        [us(2011, 1, 1), us(2010, 12, 31, 23), us(2011, 7, 2, 12), us(2013, 4, 2), us(2012, 4, 1)]
    )
    assert np.allclose(np.linalg.norm(f, axis=1), 1, atol=1e-6)
    assert np.linalg.norm(f[0] - f[1]) < 0.02  # the new year is no jump
    assert f[0] @ f[2] < -0.99  # midsummer opposite the new year
    assert np.linalg.norm(f[3] - f[4]) < 0.02  # the same day of another year (a leap year) is the same season
    assert schema.capture_dates_problem([us(2010, 6, 19), us(2024, 1, 1)]) is None
    problem = schema.capture_dates_problem([us(2010, 6, 19), 223, 224])
    assert "timestamp 223 (and 1 more) is not a capture date" in problem


def test_the_graph_holds_each_keypoints_map_image_season(tiny_graph):
    g, meta = G.load_graph(tiny_graph)
    assert meta["season_problem"] is None
    stamps = g.nodes["image"].data["timestamp"].numpy()
    image = g.nodes["keypoint"].data["image"].numpy()
    season = g.nodes["keypoint"].data["season"].numpy()
    assert np.array_equal(season, schema.season_features(stamps)[image])
    # the map is summer (days 170-265): sin of the angle from the new year is near 0, cos below -0.4
    assert (season[:, 1] < -0.4).all()
    saved = G.load_scoring_inputs(tiny_graph)["season_sum"].numpy()
    _, point = g.edges(etype=G.VISIBILITY)
    expected = np.zeros((g.num_nodes("point"), 2))
    np.add.at(expected, point.numpy(), season)
    assert np.allclose(saved, expected, atol=1e-4)


def perturbed(g, ntype, key):
    h = g.clone()
    value = h.nodes[ntype].data[key]
    h.nodes[ntype].data[key] = value.flip(0) if value.dtype.is_floating_point else (value + 1) % (value.max() + 2)
    return h


def test_the_time_model_reads_the_season_and_nothing_else_new(tiny_graph):
    g, _ = G.load_graph(tiny_graph)
    time_conf = train.method_config("gat-sum-time").model
    assert model.INPUTS == (("keypoint", "desc"), ("keypoint", "season")) and time_conf.inputs == ("desc", "season")
    assert model.ModelConfig().inputs == ("desc",)  # off by default: the paper's model
    paper, timed = model.build(128, seed=0), model.build(130, time_conf, seed=0)
    base = {net: model.score_map(net, g) for net in (paper, timed)}
    assert np.allclose(model.score_map_dgl(timed, g), base[timed], atol=1e-5)  # the two scoring paths agree
    season = perturbed(g, "keypoint", "season")
    assert not np.allclose(model.score_map(timed, season), base[timed], atol=1e-4)
    assert np.array_equal(model.score_map(paper, season), base[paper])
    for ntype, key in [(nt, k) for nt in g.ntypes for k in g.nodes[nt].data if (nt, k) not in model.INPUTS]:
        h = perturbed(g, ntype, key)
        for net in (paper, timed):
            assert np.array_equal(model.score_map_dgl(net, h), model.score_map_dgl(net, g)), (ntype, key)


def _redate(kapture_dir, shift=None, frames=False):
    """Rewrite a kapture's records and trajectories timestamps: shifted, or as frame numbers."""
    files = [kapture_dir / "sensors" / name for name in ("records_camera.txt", "trajectories.txt")]
    stamps = sorted({int(line.split(",")[0]) for line in files[0].read_text().splitlines() if not line.startswith("#")})
    new = {t: (i if frames else t + shift) for i, t in enumerate(stamps)}
    for f in files:
        if f.is_file():
            rows = [line.split(", ") for line in f.read_text().splitlines()]
            lines = [", ".join(r) if r[0].startswith("#") else ", ".join([str(new[int(r[0])]), *r[1:]]) for r in rows]
            f.write_text("\n".join(lines) + "\n")


def test_the_query_sessions_dates_never_enter(tiny_graph, synth_tiny, tmp_path):
    root, slice0 = tiny_graph.parent, synth_tiny / "slice0"
    for name in ("train", "test"):  # the localized query kaptures, 180 days later
        shutil.copytree(root / name, tmp_path / name)
        _redate(tmp_path / name, shift=180 * 86_400 * 10**6)
    G.main(slice0 / "map", tmp_path / "graph", {n: tmp_path / n for n in ("train", "test")},
           splits=["cam0=train", "cam1=test"])  # fmt: skip
    g, _ = G.load_graph(tiny_graph)
    g2, _ = G.load_graph(tmp_path / "graph")
    for nt in g.ntypes:
        assert set(g.nodes[nt].data) == set(g2.nodes[nt].data)
        for key, value in g.nodes[nt].data.items():
            assert torch.equal(value, g2.nodes[nt].data[key]), (nt, key)
    timed = model.build(130, train.method_config("gat-sum-time").model, seed=0)
    assert np.array_equal(model.score_map(timed, g), model.score_map(timed, g2))
    saved, saved2 = G.load_scoring_inputs(tiny_graph), G.load_scoring_inputs(tmp_path / "graph")
    assert torch.equal(saved["season_sum"], saved2["season_sum"])
    assert not np.array_equal(G.load_query_arrays(tiny_graph, "train")["timestamp"],
                              G.load_query_arrays(tmp_path / "graph", "train")["timestamp"])  # fmt: skip


def test_gat_sum_time_trains_scores_and_selects_through_the_commands(trainable, synth_tiny, tmp_path):
    s = synth_tiny / "slice0"
    cfg = tmp_path / "conf.json"
    cfg.write_text(json.dumps({k: v for k, v in QUICK_TRAINING.items() if k != "epochs"}))
    args = ["--graph", trainable, "--val-graph", trainable, "--val-query", s / "query", "--val-pairs",
            s / "pairs_query_map.txt", "--val-sensors", "cam0", "--config", cfg, "--epochs", 1]  # fmt: skip
    result = run_cli("train", *args, "--method", "gat-sum-time", "--out", tmp_path / "run")
    assert result.returncode == 0, result.stderr[-2000:]
    doc = torch.load(tmp_path / "run" / "best.pt", map_location="cpu")
    assert doc["in_width"] == 130 and doc["config"]["model"]["inputs"] == ("desc", "season")
    out = tmp_path / "scores.npz"
    result = run_cli("score", "--graph", trainable, "--checkpoint", tmp_path / "run" / "best.pt", "--out", out)
    assert result.returncode == 0, result.stderr
    values, _ = score.read_scores(out)
    sel_path = tmp_path / "sel.json"
    result = run_cli("select", "--method", "gnn", "--scores", out, "--graph", trainable, "--n-desired", 100,
                     "--seed", 1, "--out", sel_path)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert set(sparsify.read_selection(sel_path).points) == set(select_points.gnn_points(values, 100, 1))

    # a map whose timestamps are frame numbers (as the kapture samples' are) has no season: refused
    frames = tmp_path / "frames_map"
    shutil.copytree(s / "map", frames)
    _redate(frames, frames=True)
    G.main(frames, tmp_path / "frames_graph")
    meta = G.load_meta(tmp_path / "frames_graph")
    assert "records_camera.txt: timestamp 0" in meta["season_problem"]
    assert G.load_scoring_inputs(tmp_path / "frames_graph")["season_sum"] is None
    result = run_cli("score", "--graph", tmp_path / "frames_graph", "--checkpoint", tmp_path / "run" / "best.pt",
                     "--out", tmp_path / "x.npz")  # fmt: skip
    assert result.returncode == 2 and "frames_graph" in result.stderr and "not a capture date" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.npz").exists()
    with pytest.raises(InputError, match="no season input"):
        train.main([tmp_path / "frames_graph"], tmp_path / "bad", train.Validation(str(trainable), "", "", ""),
                   train.method_config("gat-sum-time"), progress=False)  # fmt: skip
    assert not (tmp_path / "bad").exists()
    with pytest.raises(InputError, match="model.inputs"):
        model.build(130, model.ModelConfig(inputs=("season",)))
