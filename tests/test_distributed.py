"""Training across processes (torch.distributed, torchrun, gloo): a rank's loss is its part of the
step's, two ranks reach one process's weights, deterministically, and resume the same way."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import QUICK_TRAINING
from test_gnn import quick_conf, weights

from dglmapsparse import distributed, model, train
from dglmapsparse.io_utils import InputError


def gradients(net):
    return {n: p.grad.clone() for n, p in net.named_parameters()}


@pytest.mark.parametrize("changes", [{}, {"point_sums": True}, {"loss": {"terms": "kc-only"}}])
@pytest.mark.parametrize("ranks", [2, 3])
def test_the_ranks_parts_sum_to_the_step_loss_and_gradient(trainable, changes, ranks):
    data = train.SliceData.load(trainable)
    conf = quick_conf(**changes)
    images = np.random.default_rng(0).choice(data.g.num_nodes("image"), 8, replace=False)
    net = model.build(128, conf.model, seed=4)
    whole = train.step_loss(net, data, images, conf)
    whole[0].backward()
    expected = gradients(net)
    net.zero_grad()
    step_model, parts = distributed.StepModule(net), np.zeros(3)
    for rank in range(ranks):
        part = train.step_loss(step_model, data, images, conf, part=(rank, ranks))
        part[0].backward()  # the gradients accumulate: their sum over the ranks
        parts += [float(x) for x in part]
    np.testing.assert_allclose(parts, [float(x) for x in whole], rtol=1e-5)
    for name, grad in gradients(net).items():
        torch.testing.assert_close(grad, expected[name], rtol=1e-4, atol=1e-6, msg=name)
    # the ranks' shares overlap in points: counting them once per rank would give another loss
    shares = [distributed.share(images, r, ranks) for r in range(ranks)]
    points = [np.unique(data.images_points[s].indices) for s in shares]
    assert distributed.multiplicity(points, data.images_points.shape[1]).max() > 1


def test_a_rank_without_images_in_a_step_still_takes_part(trainable):
    data = train.SliceData.load(trainable)
    conf = quick_conf()
    net = model.build(128, conf.model, seed=0)
    loss, _, _ = train.step_loss(distributed.StepModule(net), data, np.array([5]), conf, part=(1, 2))
    loss.backward()
    assert float(loss) == 0 and all(p.grad is not None and not p.grad.any() for p in net.parameters())


def torchrun(ranks, trainable, val, out, *extra):
    args = [
        "--graph", trainable, "--val-graph", val.graph, "--val-map", val.map, "--val-query", val.query,
        "--val-pairs", val.pairs, "--val-sensors", ",".join(val.sensors), "--out", out, *extra,
    ]  # fmt: skip
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(ranks)]
    return subprocess.run(
        [*cmd, "-m", "dglmapsparse", "train", *map(str, args)], capture_output=True, text=True, timeout=900,
        env={**os.environ, "DGLBACKEND": "pytorch", "OMP_NUM_THREADS": "1"},
    )  # fmt: skip


def test_two_ranks_reach_the_weights_of_one_process(trainable, val, tmp_path):
    config = tmp_path / "config.json"
    config.write_text(json.dumps(QUICK_TRAINING))
    train.main([trainable], tmp_path / "one", val, quick_conf(), seed=1, progress=False)
    runs = {}
    for name in ("two", "again"):
        r = torchrun(2, trainable, val, tmp_path / name, "--config", config, "--seed", "1")
        assert r.returncode == 0, r.stderr[-3000:]
        runs[name] = r
    # rank 0 alone reports and writes
    assert runs["two"].stdout.count("epoch 2/2:") == 1
    assert json.loads((tmp_path / "two" / "config.json").read_text())["ranks"] == 2
    for epoch in ("epoch_000.pt", "epoch_001.pt"):
        one, two = weights(tmp_path / "one" / "checkpoints" / epoch), weights(tmp_path / "two" / "checkpoints" / epoch)
        assert one.keys() == two.keys()
        for k in one:
            torch.testing.assert_close(two[k], one[k], rtol=1e-4, atol=1e-5, msg=k)
        # as deterministic as one process: the same run twice gives the same bits
        again = weights(tmp_path / "again" / "checkpoints" / epoch)
        assert all(torch.equal(two[k], again[k]) for k in two)
    m1 = json.loads((tmp_path / "one" / "metrics.json").read_text())["epochs"]
    m2 = json.loads((tmp_path / "two" / "metrics.json").read_text())["epochs"]
    np.testing.assert_allclose([m["loss"] for m in m2], [m["loss"] for m in m1], rtol=1e-4)

    # stopped after one epoch, resumed with two ranks: the uninterrupted run's weights
    r = torchrun(2, trainable, val, tmp_path / "resumed", "--config", config, "--seed", "1", "--epochs", "1")
    assert r.returncode == 0, r.stderr[-3000:]
    r = torchrun(2, trainable, val, tmp_path / "resumed", "--config", config, "--seed", "1", "--resume")
    assert r.returncode == 0 and "resuming after epoch 0" in r.stdout, r.stderr[-3000:]
    two, resumed = weights(tmp_path / "two" / "best.pt"), weights(tmp_path / "resumed" / "best.pt")
    assert all(torch.equal(two[k], resumed[k]) for k in two)
    # a second training into the same folder is refused on every rank, and nothing is written
    before = sorted(p.name for p in (tmp_path / "two").rglob("*"))
    r = torchrun(2, trainable, val, tmp_path / "two", "--config", config, "--seed", "1")
    assert r.returncode != 0 and "pass --resume" in r.stderr
    assert sorted(p.name for p in (tmp_path / "two").rglob("*")) == before


def test_fewer_images_per_step_than_ranks_is_refused(trainable, val, tmp_path, monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    with pytest.raises(InputError, match="images_per_step 1: 2 ranks share each step's images"):
        train.main([trainable], tmp_path / "x", val, quick_conf(images_per_step=1), progress=False)
    assert not (tmp_path / "x").exists()
