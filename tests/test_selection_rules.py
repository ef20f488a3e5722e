"""Selection rules beyond the paper's on a GNN's scores (``select --method gnn --rule cover|top|best``):
exactly n_desired points, every map image with points keeps its floor, deterministic for the same
scores and seed, scores of another map refused, the rules' own definitions checked by hand."""

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import run_cli

from dglmapsparse import kcover, score, select_points, sparsify
from dglmapsparse.graph import load_graph
from dglmapsparse.io_utils import InputError


@pytest.fixture(scope="module")
def scored(tiny_graph, tmp_path_factory):
    """The tiny graph and a scores file of its map (seeded uniform scores: the rules do not care
    where scores come from, and no training is needed to test them)."""
    g, meta = load_graph(tiny_graph)
    values = np.random.default_rng(7).random(g.num_nodes("point")).astype(np.float32)
    path = tmp_path_factory.mktemp("scores") / "scores.npz"
    score.write_scores(path, values, dict(map=meta["map"], map_fingerprint=meta.get("map_fingerprint")))
    return tiny_graph, path, values, select_points.map_visibility(g)


def test_top_keeps_each_images_best_points_then_the_best_others():
    # 3 images × 6 points; image 2 sees only points 4 and 5, which score lowest
    a = sp.csr_matrix(np.array([[1, 1, 1, 0, 0, 0], [0, 1, 1, 1, 0, 0], [0, 0, 0, 0, 1, 1]], float))
    s = np.array([0.9, 0.8, 0.7, 0.6, 0.2, 0.1])
    assert list(select_points.best_rank(a, s)) == [0, 0, 1, 2, 0, 1]
    points, f = select_points.top_points(s, a, 4, floor=2)
    # floor 2: images keep {0,1}, {1,2}, {4,5}: 5 points > 4, so floor 1: {0}, {1}, {4}, then 2 by score
    assert f == 1 and list(points) == [0, 1, 2, 4]
    points, f = select_points.top_points(s, a, 5, floor=2)
    assert f == 2 and list(points) == [0, 1, 2, 4, 5]
    assert list(select_points.top_points(s, a, 3, floor=0)[0]) == [0, 1, 2]  # no floor: plain top-n
    assert select_points.top_points(s, a, 2, floor=5)[1] == 0  # not even one per image fits


def test_cover_weighs_points_by_score_not_by_observations():
    # every image sees points 0 and 1; point 0 is seen by all three images, point 1 scores higher
    a = sp.csr_matrix(np.array([[1, 1, 1, 0], [1, 1, 0, 1], [1, 1, 0, 0]], float))
    conf = kcover.KCoverConfig(b=1, solver="highs", time_limit=30)
    assert list(kcover.solve(a, 1, conf).points) == [0]  # ILP(map): the most observed
    assert list(kcover.solve(a, 1, conf, weights=[0.2, 0.9, 0.5, 0.5]).points) == [1]
    with pytest.raises(InputError, match="weights"):
        kcover.solve(a, 1, conf, weights=[0.2, np.nan, 0.5, 0.5])


@pytest.mark.parametrize("rule", ["cover", "top", "best"])
def test_rules_from_the_cli(scored, tmp_path, rule):
    graph, path, values, visibility = scored
    n = len(values) // 4
    outs = []
    for k in range(2):
        out = tmp_path / f"{rule}{k}.json"
        args = ["--rule", rule, "--scores", path, "--graph", graph, "--n-desired", n, "--seed", 3]
        result = run_cli("select", "--method", "gnn", *args, "--solver", "highs", "--time-limit", 60, "--out", out)
        assert result.returncode == 0, result.stderr[-2000:]
        outs.append(sparsify.read_selection(out))
    sel = outs[0]
    assert len(sel.points) == len(set(sel.points)) == n and sel.info["rule"] == rule
    assert list(sel.points) == list(outs[1].points)  # same scores and seed, same selection
    kept = np.asarray(visibility[:, sel.points].sum(axis=1)).ravel()
    has = np.diff(visibility.tocsr().indptr) > 0
    if rule == "best":  # the n highest scores
        assert sel.info["floor"] == 0 and values[sel.points].min() >= np.delete(values, sel.points).max()
    elif rule == "top":
        f = sel.info["floor"]
        assert f >= 1
        # the floor's definition: each image's f best points, all of them kept
        best = select_points.best_rank(visibility, values)
        assert set(np.flatnonzero((best >= 0) & (best < f))) <= set(sel.points)
        assert (kept[has] >= np.minimum(f, np.diff(visibility.tocsr().indptr)[has])).all()
    else:
        # as in ilp-map, every image keeps b points where the budget allows: no image is left empty
        assert (kept[has] > 0).all()
        ilp_map = select_points.select("ilp-map", graph, n, kcover.KCoverConfig(solver="highs", time_limit=60))
        # weighting by score keeps higher-scoring points than weighting by observations
        assert values[sel.points].mean() > values[ilp_map.points].mean()


def test_rules_refuse_another_maps_scores_and_other_methods(scored, tmp_path):
    graph, path, values, _ = scored
    short = tmp_path / "short.npz"
    score.write_scores(short, values[:-1], {})
    for rule in ("cover", "top", "best"):
        out = tmp_path / f"{rule}.json"
        result = run_cli("select", "--method", "gnn", "--rule", rule, "--scores", short, "--graph", graph,
                         "--n-desired", 10, "--out", out)  # fmt: skip
        assert result.returncode == 2 and "short.npz" in result.stderr and not out.exists()
    other = tmp_path / "other.npz"
    score.write_scores(other, values, dict(map="/elsewhere/map", map_fingerprint="0" * 16))
    result = run_cli("select", "--method", "gnn", "--rule", "top", "--scores", other, "--graph", graph,
                     "--n-desired", 10, "--out", tmp_path / "o.json")  # fmt: skip
    assert result.returncode == 2 and "other.npz" in result.stderr and not (tmp_path / "o.json").exists()
    result = run_cli("select", "--method", "random", "--rule", "top", "--graph", graph, "--n-desired", 10,
                     "--out", tmp_path / "r.json")  # fmt: skip
    assert result.returncode == 2 and "--rule" in result.stderr and not (tmp_path / "r.json").exists()


def test_floor_is_refused_off_rule_top_and_select_help_names_gnn(scored, tmp_path, capsys):
    """--floor acts on rule top alone: given to another rule or method it is refused (one line,
    exit 2, in-process through cli.main), not ignored."""
    from dglmapsparse import cli

    graph, path, _, _ = scored
    for extra in (["--method", "gnn", "--rule", "best", "--scores", path], ["--method", "gnn", "--scores", path],
                  ["--method", "ilp-map"]):  # fmt: skip
        args = ["select", *extra, "--floor", 5, "--graph", graph, "--n-desired", 10, "--out", tmp_path / "f"]
        assert cli.main([str(a) for a in args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--floor: only --method gnn --rule top keeps a per-image floor" in err[0]
        assert not (tmp_path / "f").exists()
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    help_text = " ".join(capsys.readouterr().out.split())  # argparse wraps it to the terminal's width
    assert "ilp-query (K-Cover ILP) or gnn (scores)" in help_text  # select's help names every method
