"""The GNN on the tiny world: model paths agree, losses, training, resume, scoring, selection, inputs."""

import json

import numpy as np
import pytest
import torch
from conftest import QUICK_TRAINING, run_cli

from dglmapsparse import graph as G
from dglmapsparse import kapture_io, localize, losses, model, sampler, score, select_points, sparsify, train
from dglmapsparse.io_utils import InputError

# the map-side fields the graph may hold; anything query-derived would be a leak into the blocks
MAP_FIELDS = {"desc", "season", "xy", "image", "kp_index", "xyz", "n_obs", "sensor", "timestamp", "session", "split",
              "center", "n_kpts_file"}  # fmt: skip


def quick_conf(**changes):
    return train.config_mod.override(train.TrainConfig(), {**QUICK_TRAINING, **changes}, "test")


@pytest.mark.parametrize("kind", model.G2_KINDS)
def test_subgraph_and_whole_map_scores_agree(trainable, kind):
    g, _ = G.load_graph(trainable)
    net = model.build(128, model.ModelConfig(g2=kind), seed=3)
    whole = model.score_map(net, g)  # score_points on the kNN table, one SpMM
    # ... equal to forward over the whole graph, and to the inputs saved with the graph
    np.testing.assert_allclose(whole, model.score_map_dgl(net, g), atol=1e-5, rtol=0)
    saved = G.load_scoring_inputs(trainable)
    np.testing.assert_allclose(score.score_inputs(net, saved), whole, atol=1e-6, rtol=0)
    seen = np.zeros(g.num_nodes("point"), bool)
    with torch.no_grad():
        for image in range(g.num_nodes("image")):
            blocks = sampler.sample_image(g, image).blocks[:2]
            points = model.scored_points(blocks).numpy()
            s = net(blocks, model.blocks_input(g, blocks)).numpy()
            np.testing.assert_allclose(s, whole[points], atol=1e-5, rtol=0)
            seen[points] = True
    assert seen.mean() > 0.9 and 0 <= whole.min() and whole.max() <= 1 and whole.std() > 1e-4
    blocks = sampler.full_blocks(g)
    with torch.no_grad():
        via_blocks = net(blocks, model.blocks_input(g, blocks)).numpy()
    np.testing.assert_allclose(via_blocks, whole[model.scored_points(blocks).numpy()], atol=1e-5, rtol=0)


@pytest.mark.parametrize("kind", model.G2_KINDS)
def test_gradients_reach_every_layer(trainable, kind):
    data = train.SliceData.load(trainable)
    conf = quick_conf(model={"g2": kind})
    net = model.build(128, conf.model, seed=0)
    loss, l_bce, l_kc = train.step_loss(net, data, np.arange(16), conf)
    loss.backward()
    names = [n for n, _ in net.named_parameters()]
    assert any(n.startswith("g1.") for n in names) and any(n.startswith("g2.") for n in names)
    for name, p in net.named_parameters():
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, name


@pytest.mark.parametrize("kind", model.G2_KINDS)
def test_steps_from_point_sums_equal_steps_from_keypoints(trainable, kind):
    # g1 sums then maps linearly: its sum taken once per map gives a step the same losses and
    # gradients as the sampled keypoints do, for every g2, through DGL's kNN block (a graph without
    # a kNN table) and through the table (forward_table, projecting after g2's aggregation)
    data = train.SliceData.load(trainable)
    no_table = data.without_knn_table()
    images = np.arange(0, data.g.num_nodes("image"), 3)
    runs = []
    for point_sums, d in ((False, data), (True, no_table), (True, data)):
        conf = quick_conf(model={"g2": kind}, point_sums=point_sums)
        net = model.build(128, conf.model, seed=1)
        loss, l_bce, l_kc = train.step_loss(net, d, images, conf)
        loss.backward()
        runs.append(([float(loss), float(l_bce), float(l_kc)], [p.grad.clone() for p in net.parameters()]))
    (l_keypoints, g_keypoints), *sums = runs
    for l_sums, g_sums in sums:
        np.testing.assert_allclose(l_sums, l_keypoints, rtol=1e-5)
        assert len(g_sums) == len(g_keypoints) >= 6
        for a, b in zip(g_sums, g_keypoints):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
            assert float(a.abs().sum()) > 0
    with torch.no_grad():  # the table's scores are forward_sums' scores, point by point
        import dgl

        block = sampler.sample_blocks(data.point_sampler, data.g, {"image": torch.tensor([2], dtype=data.g.idtype)})[0]
        points = block.dstnodes["point"].data[dgl.NID]
        reference = net.forward_sums(block, data.desc_sum[block.srcnodes["point"].data[dgl.NID]])
        sources, nbr, dst = model.knn_rows(data.scoring["knn"], points)
        table = net.forward_table(data.desc_sum[sources], nbr, dst)
    assert len(points) > 20 and reference.std() > 1e-4
    torch.testing.assert_close(table, reference, rtol=0, atol=1e-6)


def test_knn_table_in_any_edge_order(trainable):
    import dgl

    g, _ = G.load_graph(trainable)
    table = model.knn_table(g)
    src, dst = g.edges(etype=G.KNN)
    assert table.shape == (g.num_nodes("point"), 10) and torch.equal(table[:, -1], torch.arange(len(table)))
    assert torch.equal(torch.sort(table.reshape(-1)).values, torch.sort(src).values)
    order = torch.randperm(len(src), generator=torch.Generator().manual_seed(0))
    shuffled = dgl.heterograph({G.KNN: (src[order], dst[order])}, {"point": g.num_nodes("point")})
    again = model.knn_table(shuffled)
    assert torch.equal(torch.sort(again, dim=1).values, torch.sort(table, dim=1).values)
    dropped = dgl.heterograph({G.KNN: (src[1:], dst[1:])}, {"point": g.num_nodes("point")})
    assert model.knn_table(dropped) is None  # unequal in-degrees: score_map uses forward


def test_kcover_loss_is_the_hand_computation():
    # 3 images over 4 points: φ_0 = {0, 1}, φ_1 = {1, 2, 3}, φ_2 = {3}
    phi = torch.tensor([[1, 1, 0, 0], [0, 1, 1, 1], [0, 0, 0, 1]], dtype=torch.float32).to_sparse()
    s = torch.tensor([0.5, 0.25, 1.0, 0.75])
    k, lam = 2, 0.1
    per_image = [abs(2 - 0.75) + lam * 0.75, abs(2 - 2.0) + lam * 2.0, abs(2 - 0.75) + lam * 0.75]
    assert float(losses.kcover_loss(s, phi, k, lam)) == pytest.approx(np.mean(per_image))
    # one image: the paper's |K − Σ s_i| + λ‖S‖₁ over the points it scores
    one = torch.tensor([[1, 1, 1, 1]], dtype=torch.float32).to_sparse()
    assert float(losses.kcover_loss(s, one, 30, 0.01)) == pytest.approx(abs(30 - 2.5) + 0.01 * 2.5)


def test_losses_use_the_training_area_and_image_point_sets(trainable):
    g, _ = G.load_graph(trainable)
    visibility = select_points.map_visibility(g)
    area = losses.training_area(visibility, g.nodes["image"].data["split"].numpy()).numpy()
    kp, point = (t.numpy() for t in g.edges(etype=G.VISIBILITY))
    image = g.nodes["keypoint"].data["image"].numpy()[kp]
    train_images = g.nodes["image"].data["split"].numpy() == 0
    assert set(np.flatnonzero(area)) == set(point[train_images[image]]) and 0 < area.mean() < 1
    a = visibility.toarray()
    assert a.max() == 1 and a.sum() == len(set(zip(image.tolist(), point.tolist())))


def test_bce_alone_fits_the_training_labels(trainable, synth_tiny):
    data = train.SliceData.load(trainable)
    conf = quick_conf(loss={"terms": "bce-only"})
    net = model.build(128, conf.model, seed=0)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    everything = np.arange(data.g.num_nodes("image"))
    start = float(train.step_loss(net, data, everything, conf)[1])
    for _ in range(150):
        loss, _, _ = train.step_loss(net, data, everything, conf)
        opt.zero_grad()
        loss.backward()
        opt.step()
    end = float(train.step_loss(net, data, everything, conf)[1])
    assert end < 0.5 * start, (start, end)

    # descriptors stored as float16 (the default) give the fitted model the scores and the
    # selections that float32 ones give
    kmap = kapture_io.load_map(synth_tiny / "slice0" / "map", descriptor_dtype="float32")
    g32, _, _ = G.build_graph(kmap, conf=G.GraphConfig(descriptor_dtype="float32"))
    assert g32.nodes["keypoint"].data["desc"].dtype == torch.float32
    assert data.g.nodes["keypoint"].data["desc"].dtype == torch.float16
    s16, s32 = model.score_map(net, data.g), model.score_map(net, g32)
    assert s32.std() > 0.05 and np.abs(s16 - s32).max() < 5e-3 and np.abs(s16 - s32).mean() < 1e-4
    for budget in (50, 150, 400):
        assert np.array_equal(select_points.gnn_points(s16, budget, 0), select_points.gnn_points(s32, budget, 0))
        top16, top32 = np.argsort(-s16)[:budget], np.argsort(-s32)[:budget]
        assert len(np.intersect1d(top16, top32)) >= 0.98 * budget


def weights(path):
    return train.load_checkpoint(path)["model"]


def same_weights(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_training_is_seeded_and_resumes_to_the_same_weights(trainable, val, tmp_path, monkeypatch):
    conf = quick_conf()
    metrics, best = train.main([trainable], tmp_path / "a", val, conf, seed=1, progress=False)
    train.main([trainable], tmp_path / "b", val, conf, seed=1, progress=False)
    for name in ("epoch_000.pt", "epoch_001.pt"):
        assert same_weights(
            weights(tmp_path / "a" / "checkpoints" / name), weights(tmp_path / "b" / "checkpoints" / name)
        )
    other = train.main([trainable], tmp_path / "c", val, conf, seed=2, progress=False)[0]
    assert not same_weights(weights(tmp_path / "a" / "best.pt"), weights(tmp_path / "c" / "best.pt")) and other
    assert len(metrics) == 2 and {"bce", "kc", "val_recall"} <= set(metrics[0]) and best["epoch"] in (0, 1)
    assert (tmp_path / "a" / "training.png").stat().st_size > 5000
    assert json.loads((tmp_path / "a" / "metrics.json").read_text())["best"] == best

    # interrupted in the middle of the second epoch, then resumed: the same weights
    calls = {"n": 0}
    real_step = train.step_loss

    def interrupted(*args):
        calls["n"] += 1
        if calls["n"] == 13:  # 9 steps per epoch (72 images, 8 per step)
            raise KeyboardInterrupt
        return real_step(*args)

    monkeypatch.setattr(train, "step_loss", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train.main([trainable], tmp_path / "d", val, conf, seed=1, progress=False)
    assert sorted(p.name for p in (tmp_path / "d" / "checkpoints").iterdir()) == ["epoch_000.pt"]
    monkeypatch.setattr(train, "step_loss", real_step)
    with pytest.raises(InputError, match="pass --resume"):
        train.main([trainable], tmp_path / "d", val, conf, seed=1, progress=False)
    train.main([trainable], tmp_path / "d", val, conf, seed=1, resume=True, progress=False)
    assert same_weights(weights(tmp_path / "a" / "checkpoints" / "epoch_001.pt"),
                        weights(tmp_path / "d" / "checkpoints" / "epoch_001.pt"))  # fmt: skip
    # interrupted before its first checkpoint: --resume starts it afresh
    calls["n"] = 8
    monkeypatch.setattr(train, "step_loss", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train.main([trainable], tmp_path / "e", val, conf, seed=1, progress=False)
    monkeypatch.setattr(train, "step_loss", real_step)
    assert not (tmp_path / "e" / "checkpoints").exists()
    train.main([trainable], tmp_path / "e", val, conf, seed=1, resume=True, progress=False)
    assert same_weights(weights(tmp_path / "a" / "best.pt"), weights(tmp_path / "e" / "best.pt"))
    with pytest.raises(InputError, match="another config or seed"):
        train.main([trainable], tmp_path / "d", val, conf, seed=5, resume=True, progress=False)

    # same checkpoint, same scores
    net, _ = train.model_from_checkpoint(tmp_path / "a" / "best.pt")
    net_b, _ = train.model_from_checkpoint(tmp_path / "b" / "best.pt")
    inputs = G.load_scoring_inputs(trainable)
    assert np.array_equal(score.score_inputs(net, inputs), score.score_inputs(net_b, inputs))


def test_no_query_derived_data_reaches_the_model(trainable, tiny_graph, synth_tiny, tmp_path):
    g, meta = G.load_graph(trainable)
    assert set(meta["queries"]) == {"train", "test"}
    assert {k for nt in g.ntypes for k in g.nodes[nt].data} <= MAP_FIELDS
    data = train.SliceData.load(trainable)
    for images in ([0], [5, 40, 71]):
        _, _, blocks = data.sampler.sample(g, {"image": torch.tensor(images)})
        for block in blocks:
            for nt in block.srctypes:
                assert set(block.srcnodes[nt].data) - {"_ID"} <= MAP_FIELDS
            for nt in block.dsttypes:
                assert set(block.dstnodes[nt].data) - {"_ID"} <= MAP_FIELDS
    assert model.INPUTS == (("keypoint", "desc"), ("keypoint", "season"))  # season: tests/test_time_input.py

    # the same map with its two query sets swapped: the graph's arrays and the scores are unchanged
    slice0 = synth_tiny / "slice0"
    root = tiny_graph.parent
    G.main(slice0 / "map", tmp_path / "swapped", {"train": root / "test", "test": root / "train"},
           splits=["cam0=train", "cam1=test"])  # fmt: skip
    g2, _ = G.load_graph(tmp_path / "swapped")
    for nt in g.ntypes:
        for key, value in g.nodes[nt].data.items():
            assert torch.equal(value, g2.nodes[nt].data[key]), (nt, key)
    for net in (model.build(128, seed=0), model.build(130, train.method_config("gat-sum-time").model, seed=0)):
        assert np.array_equal(model.score_map(net, g), model.score_map(net, g2))
    # ... and so are the scoring inputs saved beside each graph (what `score` reads)
    saved, saved2 = G.load_scoring_inputs(trainable), G.load_scoring_inputs(tmp_path / "swapped")
    assert all(torch.equal(saved[k], saved2[k]) for k in ("desc_sum", "season_sum", "knn"))


def test_a_graph_without_splits_is_refused_for_training(synth_tiny, tmp_path):
    G.main(synth_tiny / "slice0" / "map", tmp_path / "g")
    g, _ = G.load_graph(tmp_path / "g")
    assert (g.nodes["image"].data["split"] == G.UNASSIGNED).all()
    with pytest.raises(InputError, match="no map image is in the training split"):
        train.SliceData.load(tmp_path / "g")


def test_gnn_selection_rule():
    scores = np.array([0.9, 0.05, 0.5, 0.2, 0.0, 0.01, 0.11, 0.1])
    high = {0, 2, 3, 6}
    for seed in range(5):
        small = select_points.gnn_points(scores, 3, seed)
        assert len(small) == 3 and set(small) <= high
        big = select_points.gnn_points(scores, 6, seed)
        assert len(set(big)) == 6 and high <= set(big)
    assert len({tuple(select_points.gnn_points(scores, 2, s)) for s in range(20)}) > 1


def test_train_score_select_sparsify_cli(trainable, val, synth_tiny, tmp_path):
    s = synth_tiny / "slice0"
    cfg = tmp_path / "conf.json"
    cfg.write_text(json.dumps({"images_per_step": 24, "val_budget": 150}))
    args = ["--graph", trainable, "--val-graph", trainable, "--val-query", s / "query", "--val-pairs",
            s / "pairs_query_map.txt", "--val-sensors", "cam0", "--config", cfg, "--epochs", 1]  # fmt: skip
    result = run_cli("train", *args, "--method", "sage", "--out", tmp_path / "run")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "epoch 1/1" in result.stdout and (tmp_path / "run" / "best.pt").is_file()
    result = run_cli("train", *args, "--method", "gat-summ", "--out", tmp_path / "bad")
    assert result.returncode == 2 and "gat-summ" in result.stderr and not (tmp_path / "bad").exists()

    out = tmp_path / "scores.npz"
    result = run_cli("score", "--graph", trainable, "--checkpoint", tmp_path / "run" / "best.pt", "--out", out)
    assert result.returncode == 0, result.stderr
    values, info = score.read_scores(out)
    assert info["n_map_points"] == len(values) and out.with_suffix(".png").stat().st_size > 3000
    sel_path = tmp_path / "sel.json"
    result = run_cli("select", "--method", "gnn", "--scores", out, "--graph", trainable, "--n-desired", 100,
                     "--seed", 4, "--out", sel_path)  # fmt: skip
    assert result.returncode == 0, result.stderr
    sel = sparsify.read_selection(sel_path)
    assert sel.method == "gnn" and len(sel.points) == 100 and sel.seed == 4
    assert sel.info["kcover_objective"] > 0 and sel.info["n_above"] == int((values > 0.1).sum())
    assert set(sel.points) == set(select_points.gnn_points(values, 100, 4))
    sparsify.main(s / "map", sel_path, tmp_path / "sparse")
    assert localize.read_map(tmp_path / "sparse").points_xyz.shape == (100, 3)

    # scores of another map are refused, and the checkpoint's descriptor size is checked
    short = tmp_path / "short.npz"
    score.write_scores(short, values[:-1], dict(map=info["map"]))
    result = run_cli("select", "--method", "gnn", "--scores", short, "--graph", trainable, "--n-desired", 10,
                     "--out", tmp_path / "x.json")  # fmt: skip
    assert result.returncode == 2 and "short.npz" in result.stderr and not (tmp_path / "x.json").exists()
    net = model.build(64, seed=0)
    with pytest.raises(InputError, match="64-D inputs"):
        score.score_inputs(net, G.load_scoring_inputs(trainable))


def test_validation_at_a_fraction_of_the_maps_kpts(trainable, val, tmp_path):
    scores = np.random.default_rng(0).random(500)
    n_obs = np.random.default_rng(1).integers(1, 20, 500)
    for target in (30, 700, 3000, 10**6):
        n = select_points.points_for_kpts(scores, n_obs, target, seed=3)
        assert n_obs[select_points.gnn_points(scores, n, 3)].sum() <= target  # it fits
        assert n == 500 or n_obs[select_points.gnn_points(scores, n + 1, 3)].sum() > target  # one more does not
    assert select_points.points_for_kpts(scores, n_obs, 10**6, seed=3) == 500
    with pytest.raises(InputError, match="not even one point fits in 0.5 kpts"):  # checked, not a silent 1
        select_points.points_for_kpts(scores, n_obs, 0.5, seed=3)

    fraction = 0.2
    g, _ = G.load_graph(trainable)
    total = int(select_points.map_visibility(g).sum())
    conf = quick_conf(epochs=1, val_kpts_fraction=fraction)
    metrics, _ = train.main([trainable], tmp_path / "run", val, conf, seed=0, progress=False)
    row = metrics[0]
    # the sparsified validation map holds about the fraction of the map's observations, whatever val_budget says
    assert row["val_n_points"] != conf.val_budget
    assert 0.9 * fraction * total <= row["val_n_kpts"] <= fraction * total
    with pytest.raises(InputError, match="val_kpts_fraction"):
        train.main([trainable], tmp_path / "bad", val, quick_conf(val_kpts_fraction=2.0), seed=0, progress=False)


def test_validation_localizes_with_the_configured_ransac(trainable, val, tmp_path, monkeypatch):
    from dglmapsparse import evaluate

    seen, real = [], evaluate.main
    monkeypatch.setattr(evaluate, "main", lambda *a, **k: seen.append(k["conf"].ransac) or real(*a, **k))
    for ransac in ("pycolmap", "poselib"):
        metrics, _ = train.main([trainable], tmp_path / ransac, val, quick_conf(epochs=1, val_ransac=ransac), seed=0,
                                progress=False)  # fmt: skip
        assert seen[-1] == ransac and 0 <= metrics[0]["val_recall"]["mean"] <= 1
    with pytest.raises(InputError, match="val_ransac"):
        train.main([trainable], tmp_path / "bad", val, quick_conf(val_ransac="opencv"), seed=0, progress=False)
    assert not (tmp_path / "bad").exists() or not any((tmp_path / "bad").iterdir())


def test_covisible_steps_visit_every_image_once_with_its_most_covisible(trainable):
    data = train.SliceData.load(trainable)
    cov = data.covisibility.toarray()
    n = cov.shape[0]
    order = np.random.default_rng(0).permutation(n)
    groups = train.covisible_groups(data.covisibility, order, 8)
    assert sorted(np.concatenate(groups).tolist()) == list(range(n)) and max(map(len, groups)) == 8
    visited = np.zeros(n, bool)
    for group in groups:
        seed, rest = group[0], group[1:]
        assert seed == order[~visited[order]][0]  # the next unvisited image of the order
        free = np.flatnonzero(~visited & (np.arange(n) != seed))
        shared = cov[seed, free]
        # no unvisited image left out shares more points with the seed than one taken
        left_out = np.setdiff1d(free, rest)
        assert len(rest) == 0 or cov[seed, left_out].max(initial=0) <= cov[seed, rest].min()
        assert (cov[seed, rest] > 0).all() and (len(rest) == 7 or (shared > 0).sum() == len(rest))
        visited[group] = True
    # seeded: the same epoch gives the same steps, another epoch others, random steps unchanged
    a = train.epoch_batches([data, data], 3, 0, 8, "covisible")
    b = train.epoch_batches([data, data], 3, 0, 8, "covisible")
    assert all(x[0] == y[0] and np.array_equal(x[1], y[1]) and x[2] == y[2] for x, y in zip(a, b))
    assert sum(len(x[1]) for x in a) == 2 * n
    c = train.epoch_batches([data, data], 4, 0, 8, "covisible")
    assert any(not np.array_equal(x[1], y[1]) for x, y in zip(a, c))
    r = train.epoch_batches([data], 3, 0, 8)
    rng = np.random.default_rng([0, 3])
    order = rng.permutation(n)
    assert sorted(map(tuple, (x[1] for x in r))) == sorted(tuple(order[i : i + 8]) for i in range(0, n, 8))

    # a covisible step of B images touches fewer points than B images of the random order
    def points_touched(batches):
        return np.mean([len(np.unique(data.images_points[x[1]].indices)) for x in batches])

    assert points_touched(a[:5]) < points_touched(r[:5])
    with pytest.raises(InputError, match="step_images"):
        train.main([trainable], "unused", None, quick_conf(step_images="nearby"), progress=False)
