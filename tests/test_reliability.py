"""Reliability (issue 13): a killed training resumes to the same weights, two runs on one folder
are refused, one seed gives one result, and files made for another map or model are refused."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import QUICK_TRAINING

from dglmapsparse import cli, graph, io_utils, score, sparsify, train

ENV = {**os.environ, "DGLBACKEND": "pytorch"}
TIMING_KEYS = {"seconds", "build_seconds", "solve_seconds", "train_seconds", "val_seconds", "total_seconds"}


def dglmapsparse(*args):
    return [sys.executable, "-m", "dglmapsparse", *map(str, args)]


def train_args(trainable, synth_tiny, conf_file, out, *extra):
    s = synth_tiny / "slice0"
    return ["train", "--graph", trainable, "--val-graph", trainable, "--val-map", s / "map", "--val-query",
            s / "query", "--val-pairs", s / "pairs_query_map.txt", "--val-sensors", "cam0", "--config", conf_file,
            "--seed", 1, "--out", out, *extra]  # fmt: skip


@pytest.fixture(scope="module")
def conf_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("conf") / "train.json"
    path.write_text(json.dumps({**QUICK_TRAINING, "epochs": 3}))
    return path


@pytest.fixture(scope="module")
def uninterrupted(trainable, synth_tiny, conf_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "reference"
    done = subprocess.run(dglmapsparse(*train_args(trainable, synth_tiny, conf_file, out)), capture_output=True,
                          text=True, env=ENV, timeout=900)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    return out


def checkpoint_state(path):
    """What a checkpoint holds but its timings: weights, optimizer state, metrics, best epoch."""
    doc = torch.load(path, map_location="cpu")
    metrics = [{k: v for k, v in m.items() if k not in TIMING_KEYS} for m in doc["metrics"]]
    return doc["model"], doc["optimizer"]["state"], metrics, doc["best"], doc["epoch"]


def same_state(a, b):
    (wa, oa, ma, ba, ea), (wb, ob, mb, bb, eb) = a, b
    same_opt = oa.keys() == ob.keys() and all(
        torch.equal(oa[k][n], ob[k][n]) if torch.is_tensor(oa[k][n]) else oa[k][n] == ob[k][n]
        for k in oa
        for n in oa[k]
    )
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa) and same_opt and (ma, ba, ea) == (
        mb, bb, eb)  # fmt: skip


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_training_killed_mid_epoch_resumes_to_the_same_weights(sig, trainable, synth_tiny, conf_file, uninterrupted,
                                                               tmp_path):  # fmt: skip
    out = tmp_path / "run"
    cmd = dglmapsparse(*train_args(trainable, synth_tiny, conf_file, out))
    # SIGINT at its default in the child, so that Python raises KeyboardInterrupt on it: a suite started
    # in the background by a shell without job control (``cmd &``) inherits SIGINT ignored
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    seen = []
    for line in proc.stdout:
        seen.append(line)
        if line.startswith("epoch 1/3:"):
            break
    # the line follows epoch 0's checkpoint; the second epoch's steps take about 0.3 s on an idle
    # machine here, so the signal goes at once (a 0.5 s wait let the run finish)
    time.sleep(0.02)
    proc.send_signal(sig)
    rest, err = proc.communicate(timeout=300)
    seen.append(rest)
    assert proc.returncode == 128 + sig, err[-3000:]
    assert "epoch 1/3:" in "".join(seen) and "epoch 2/3:" not in "".join(seen), "the signal missed the second epoch"
    name = "SIGINT" if sig == signal.SIGINT else "SIGTERM"
    assert err.strip().splitlines()[-1].startswith(f"dglmapsparse train: interrupted by {name}; the finished epochs")
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["epoch_000.pt"]
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name], "a temporary file was left behind"

    refused = subprocess.run(cmd, capture_output=True, text=True, env=ENV)
    assert refused.returncode == 2 and "pass --resume" in refused.stderr
    resumed = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, env=ENV, timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resuming after epoch 0" in resumed.stdout
    for ckpt in ("checkpoints/epoch_001.pt", "checkpoints/epoch_002.pt", "best.pt"):
        assert same_state(checkpoint_state(out / ckpt), checkpoint_state(uninterrupted / ckpt)), ckpt


def test_a_second_run_on_a_locked_folder_is_refused(trainable, synth_tiny, conf_file, tmp_path, capsys):
    out = tmp_path / "run"
    with io_utils.run_lock(out, "training folder"):
        code = cli.main([str(a) for a in train_args(trainable, synth_tiny, conf_file, out)])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and "another run is using this training folder" in err[0], err
        assert f"(pid {os.getpid()})" in err[0]
    assert not (out / "checkpoints").exists()
    # the lock dies with its holder: a killed process leaves no stale lock
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from dglmapsparse import io_utils\n"
                               f"with io_utils.run_lock({str(out)!r}):\n print('locked', flush=True); time.sleep(60)"],
                              stdout=subprocess.PIPE, text=True, env=ENV)  # fmt: skip
    assert holder.stdout.readline().strip() == "locked"
    with pytest.raises(io_utils.InputError, match="another run"):
        with io_utils.run_lock(out):
            pass
    holder.kill()
    holder.wait()
    with io_utils.run_lock(out):
        pass


def normalized(doc, root):
    """``doc`` without timings, with paths under ``root`` made relative: what two runs share."""
    if isinstance(doc, dict):
        return {k: normalized(v, root) for k, v in doc.items() if k not in TIMING_KEYS}
    if isinstance(doc, list):
        return [normalized(v, root) for v in doc]
    if isinstance(doc, str):
        return doc.replace(str(root), "ROOT")
    return doc


def digest(path, root):
    """A hash of one output file's content, timings and run-folder paths excluded."""
    path = Path(path)
    h = hashlib.sha256()
    if path.suffix == ".json":
        h.update(json.dumps(normalized(json.loads(path.read_text()), root), sort_keys=True).encode())
    elif path.suffix == ".npz":
        with np.load(path) as z:
            for key in sorted(z.files):
                value = z[key]
                if key == "info":  # the scores file's provenance
                    value = json.dumps(normalized(json.loads(str(value)), root), sort_keys=True)
                h.update(key.encode() + np.asarray(value).tobytes())
    elif path.suffix == ".pt":
        weights, opt, metrics, best, epoch = checkpoint_state(path)
        for k in sorted(weights):
            h.update(k.encode() + weights[k].numpy().tobytes())
        for k in sorted(opt):
            for n in sorted(opt[k]):
                h.update(torch.as_tensor(opt[k][n]).numpy().tobytes())
        h.update(json.dumps(normalized([metrics, best, epoch], root), sort_keys=True).encode())
    elif path.name == graph.GRAPH_FILE:  # DGL's header (its first 4 kB) differs between two saves
        import dgl

        g = dgl.load_graphs(str(path))[0][0]
        for et in g.canonical_etypes:
            for t in g.edges(etype=et, order="eid"):
                h.update(str(et).encode() + t.numpy().tobytes())
        for nt in g.ntypes:
            for k in sorted(g.nodes[nt].data):
                h.update(f"{nt}.{k}".encode() + g.nodes[nt].data[k].numpy().tobytes())
    else:  # kapture text and feature files, .npy
        h.update(path.read_bytes())
    return h.hexdigest()


def run_pipeline(root, synth_tiny, trainable_conf):
    """Every stage once, by the CLI, into ``root``; {relative path: digest} of what it wrote."""
    s = synth_tiny / "slice0"
    steps = [
        ["localize", "--map", s / "map", "--query", s / "query", "--pairs", s / "pairs_query_map.txt",
         "--query-sensors", "cam0", "--out", root / "train"],
        ["localize", "--map", s / "map", "--query", s / "query", "--pairs", s / "pairs_query_map.txt",
         "--query-sensors", "cam1", "--out", root / "test"],
        ["graph", "--map", s / "map", "--queries", f"train={root / 'train'}", "--queries", f"test={root / 'test'}",
         "--split", "cam0=train", "--split", "cam1=test", "--out", root / "graph"],
        ["label", "--graph", root / "graph", "--n-desired", 150],
        ["train", "--graph", root / "graph", "--val-graph", root / "graph", "--val-query", s / "query",
         "--val-pairs", s / "pairs_query_map.txt", "--val-sensors", "cam0", "--config", trainable_conf,
         "--epochs", 1, "--seed", 3, "--out", root / "train_run"],
        ["score", "--graph", root / "graph", "--checkpoint", root / "train_run" / "best.pt", "--out",
         root / "scores.npz"],
        ["select", "--method", "gnn", "--graph", root / "graph", "--scores", root / "scores.npz", "--n-desired", 150,
         "--seed", 3, "--out", root / "gnn.json"],
        ["select", "--method", "random", "--graph", root / "graph", "--n-desired", 150, "--seed", 3, "--out",
         root / "random.json"],
        ["select", "--method", "ilp-map", "--graph", root / "graph", "--n-desired", 150, "--out", root / "ilp.json"],
        ["sparsify", "--map", s / "map", "--select", root / "gnn.json", "--out", root / "sparse"],
        ["evaluate", "--map", root / "sparse", "--query", s / "query", "--pairs", s / "pairs_query_map.txt",
         "--query-sensors", "cam1", "--out", root / "eval"],
    ]  # fmt: skip
    for args in steps:
        done = subprocess.run(dglmapsparse(*args), capture_output=True, text=True, env=ENV, timeout=900)
        assert done.returncode == 0, (args[0], done.stderr[-3000:])
    return {
        str(p.relative_to(root)): digest(p, root)
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name not in (".lock", io_utils.MARKER) and p.suffix != ".png"  # figures: timings
    }


def test_one_seed_gives_one_result(synth_tiny, tmp_path, conf_file):
    """Two runs of every stage with one seed: identical localizations, graphs, labels,
    checkpoints, scores, selections, sparsified maps and results (timings excluded)."""
    first = run_pipeline(tmp_path / "a", synth_tiny, conf_file)
    second = run_pipeline(tmp_path / "b", synth_tiny, conf_file)
    assert first.keys() == second.keys()
    for part in ("graph/graph.bin", "graph/keypoint_desc.npy", "graph/labels_train.npz", "train_run/best.pt",
                 "scores.npz", "gnn.json", "ilp.json", "random.json", "sparse/reconstruction/points3d.txt",
                 "eval/results.json", "train/sensors/trajectories.txt"):  # fmt: skip
        assert part in first, part
    differ = sorted(k for k in first if first[k] != second[k])
    assert not differ, differ


def test_a_selection_of_unobserved_points_is_refused(synth_tiny, tmp_path, capsys):
    """Defect: sparsify crashed (ValueError from max() of an empty array) on points with no observation."""
    import shutil

    src = synth_tiny / "slice0" / "map"
    m = tmp_path / "map"
    shutil.copytree(src, m)
    points = m / "reconstruction" / "points3d.txt"
    n = sum(1 for line in points.read_text().splitlines() if line and not line.startswith("#"))
    with open(points, "a") as f:
        f.write("1.0, 2.0, 3.0, 128, 128, 128\n2.0, 3.0, 4.0, 128, 128, 128\n")  # two points nobody sees
    sel = sparsify.write_selection(tmp_path / "sel.json", sparsify.Selection(np.array([n, n + 1]), "random", 2))
    code = cli.main(["sparsify", "--map", str(m), "--select", str(sel), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and str(sel) in err[0] and "none of its 2 points is observed" in err[0], err
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out*"))


def test_selection_and_label_files_are_strict_json(tmp_path):
    """Defect: an infinite gap or a -inf bound was written as Infinity, which is not JSON."""
    info = dict(bound=-np.inf, gap=np.inf, objective=np.float64(3.5), n=np.int64(4), nan=np.nan)
    path = sparsify.write_selection(tmp_path / "sel.json", sparsify.Selection(np.arange(3), "ilp-map", 3, info=info))

    def strict(text):
        return json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in {path}"))

    doc = strict(path.read_text())
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask, "an output only its writer can read"
    assert doc["info"] == dict(bound=None, gap=None, objective=3.5, n=4, nan=None)
    assert sparsify.read_selection(path).info["gap"] is None
    with pytest.raises(ValueError):  # what io_utils.to_json guards against
        json.dumps({"x": float("inf")}, allow_nan=False)


def test_checkpoints_of_another_model_are_refused(uninterrupted, trainable, tmp_path, capsys):
    best = uninterrupted / "best.pt"
    doc = torch.load(best, map_location="cpu")
    # weights of the GAT under a config that says SAGE
    doc["config"]["model"]["g2"] = "sage"
    torch.save(doc, tmp_path / "sage.pt")
    code = cli.main(["score", "--graph", str(trainable), "--checkpoint", str(tmp_path / "sage.pt"), "--out",
                     str(tmp_path / "s.npz")])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "sage.pt: its weights do not fit its model config" in err[0], err
    # a model of 64-D descriptors on a map of 128-D ones
    doc = torch.load(best, map_location="cpu")
    net = train.build(64, train.ModelConfig(), 0)
    doc.update(in_width=64, model=net.state_dict())
    torch.save(doc, tmp_path / "d64.pt")
    code = cli.main(["score", "--graph", str(trainable), "--checkpoint", str(tmp_path / "d64.pt"), "--out",
                     str(tmp_path / "s.npz")])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "d64.pt: a model of 64-D inputs (desc); this map's are 128-D" in err[0], err
    # not a checkpoint at all
    (tmp_path / "junk.pt").write_bytes(b"\x00" * 100)
    code = cli.main(["score", "--graph", str(trainable), "--checkpoint", str(tmp_path / "junk.pt"), "--out",
                     str(tmp_path / "s.npz")])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "junk.pt: not a checkpoint" in err[0], err
    assert not (tmp_path / "s.npz").exists() and not list(tmp_path.glob(".s.npz*"))


def test_training_validated_on_another_map_is_refused(trainable, synth_tiny, conf_file, tmp_path, capsys):
    import shutil

    other = tmp_path / "other"
    shutil.copytree(synth_tiny / "slice0" / "map", other)
    points = other / "reconstruction" / "points3d.txt"
    lines = points.read_text().splitlines()
    lines[2] = "99.0" + lines[2][lines[2].index(",") :]  # one point moved
    points.write_text("\n".join(lines) + "\n")
    args = train_args(trainable, synth_tiny, conf_file, tmp_path / "run")
    args[args.index("--val-map") + 1] = other
    code = cli.main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and f"{other}: is not the map of the validation graph" in err[0], err
    assert not (tmp_path / "run").exists()


def test_files_made_for_another_map_or_model_are_refused(trainable, synth_tiny, tmp_path, capsys):
    """Selections, scores and labels carry the map's fingerprint; checkpoints their model config."""
    meta = graph.load_meta(trainable)
    n = meta["n_points"]
    s = synth_tiny / "slice0"

    def fails(args, names, problem):
        code = cli.main([str(a) for a in args])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1, err
        assert str(names) in err[0] and problem in err[0], err[0]

    # a selection of a map of the same size but other points
    other = sparsify.Selection(np.arange(10), "random", 10, 0, n, {}, "0123456789abcdef")
    sel = sparsify.write_selection(tmp_path / "other.json", other)
    fails(["sparsify", "--map", s / "map", "--select", sel, "--out", tmp_path / "x"], sel, "for another map")
    assert not (tmp_path / "x").exists()
    # ... and of this map: accepted
    mine = sparsify.Selection(np.arange(10), "random", 10, 0, n, {}, meta["map_fingerprint"])
    sparsify.main(s / "map", sparsify.write_selection(tmp_path / "mine.json", mine), tmp_path / "y")
    # scores of another map of the same size
    scores = tmp_path / "scores.npz"
    score.write_scores(scores, np.full(n, 0.5), dict(map="/elsewhere/map", map_fingerprint="fedcba9876543210"))
    fails(["select", "--method", "gnn", "--graph", trainable, "--scores", scores, "--n-desired", 10, "--out",
           tmp_path / "s.json"], scores, "scores the map /elsewhere/map")  # fmt: skip
    assert not (tmp_path / "s.json").exists()
    # labels of another map
    bad = tmp_path / "graph"
    import shutil

    shutil.copytree(trainable, bad)
    np.savez(bad / "labels_train.npz", label=np.zeros(n, np.uint8), map_fingerprint=np.array("fedcba9876543210"))
    with pytest.raises(io_utils.InputError, match="another map's points"):
        train.SliceData.load(bad)
    np.savez(bad / "labels_train.npz", label=np.zeros(n - 1, np.uint8))
    with pytest.raises(io_utils.InputError, match=f"but the graph has {n}"):
        train.SliceData.load(bad)


def _truncate(path, keep=0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _npy(name, change):
    def mutate(g):
        a = np.load(g / name)
        np.save(g / name, change(a))

    return mutate


def _meta(change):
    def mutate(g):
        meta = json.loads((g / graph.META_FILE).read_text())
        change(meta)
        (g / graph.META_FILE).write_text(json.dumps(meta))

    return mutate


def _labels_of_another_map(g):
    n = json.loads((g / graph.META_FILE).read_text())["n_points"]
    np.savez(g / "labels_train.npz", label=np.ones(n, np.uint8), map_fingerprint=np.array("0" * 16))


def _nan_desc(a):
    a = a.copy()
    a[5, 3] = np.nan
    return a


# (id, mutation of a copy of a labelled graph folder, file named, problem, commands it reaches)
GRAPH_CASES = [
    ("no-meta", lambda g: (g / graph.META_FILE).unlink(), "", "not a graph folder", "label select score train sample"),
    ("meta-not-json", lambda g: (g / graph.META_FILE).write_text("{"), graph.META_FILE, "not JSON",
     "label select score train sample"),
    ("meta-old-format", _meta(lambda m: m.update(format="dglmapsparse-graph/2")), "", "rebuild it",
     "label select score train sample"),
    ("graph-bin-truncated", lambda g: _truncate(g / graph.GRAPH_FILE), graph.GRAPH_FILE, "unreadable",
     "label select train sample"),
    ("graph-bin-of-another-size", _meta(lambda m: m.update(n_points=m["n_points"] + 1)), graph.GRAPH_FILE,
     "point nodes, but meta.json says", "label select train sample"),
    ("desc-truncated", lambda g: _truncate(g / graph.DESC_FILE), graph.DESC_FILE, "unreadable",
     "label select train sample"),
    ("desc-rows", _npy(graph.DESC_FILE, lambda a: a[:-1]), graph.DESC_FILE, "descriptors, expected",
     "label select train sample"),
    ("desc-nan", _npy(graph.DESC_FILE, _nan_desc), graph.DESC_FILE, "NaN or infinite", "label select train sample"),
    ("desc-sum-rows", _npy("point_desc_sum.npy", lambda a: a[:-1]), "point_desc_sum.npy", "points, expected",
     "score train"),
    ("desc-sum-truncated", lambda g: _truncate(g / "point_desc_sum.npy"), "point_desc_sum.npy", "unreadable",
     "score train"),
    ("knn-out-of-range", _npy("point_knn.npy", lambda a: a + 1), "point_knn.npy", "not a kNN table", "score train"),
    ("queries-truncated", lambda g: _truncate(g / "queries_train.npz"), "queries_train.npz", "unreadable",
     "label select-ilp-query"),
    ("labels-truncated", lambda g: _truncate(g / "labels_train.npz"), "labels_train.npz", "not a labels file",
     "train"),
    ("labels-of-another-map", _labels_of_another_map, "labels_train.npz", "another map's points", "train"),
    ("budget-0", lambda g: None, None, "--n-desired: 0 is not in 1..", "label-0 select-0"),
    ("budget-above-points", lambda g: None, None, "--n-desired: 1000000 is not in 1..", "label-big select-big"),
]  # fmt: skip


def graph_command(name, g, out, synth_tiny, conf_file, checkpoint):
    s = synth_tiny / "slice0"
    base = name.split("-")[0]
    n = {"0": 0, "big": 1000000}.get(name.split("-")[-1], 50)
    return {
        "label": ["label", "--graph", g, "--n-desired", n],
        "select": ["select", "--method", "random", "--graph", g, "--n-desired", n, "--out", out / "s.json"],
        "select-ilp-query": ["select", "--method", "ilp-query", "--queries", "train", "--graph", g, "--n-desired", 50,
                             "--out", out / "s.json"],
        "score": ["score", "--graph", g, "--checkpoint", checkpoint, "--out", out / "s.npz"],
        "train": ["train", "--graph", g, "--val-graph", g, "--val-map", s / "map", "--val-query", s / "query",
                  "--val-pairs", s / "pairs_query_map.txt", "--val-sensors", "cam0", "--config", conf_file,
                  "--epochs", 1, "--out", out / "train"],
        "sample": ["sample", "--graph", g, "--image", 0],
    }[name if name == "select-ilp-query" else base]  # fmt: skip


@pytest.mark.parametrize(
    "case,command",
    [(c[0], cmd) for c in GRAPH_CASES for cmd in c[4].split()],
    ids=[f"{c[0]}-{cmd}" for c in GRAPH_CASES for cmd in c[4].split()],
)
def test_bad_graph_folder_inputs(case, command, trainable, synth_tiny, conf_file, uninterrupted, tmp_path, capsys):
    """Every command reading a graph folder: one line naming the file and the problem, exit 2,
    no output written, the folder untouched."""
    import shutil

    from conftest import snapshot

    _, mutate, named, problem, _ = next(c for c in GRAPH_CASES if c[0] == case)
    g = tmp_path / "graph"
    shutil.copytree(trainable, g)
    mutate(g)
    before = snapshot(g)
    out = tmp_path / "out"
    out.mkdir()
    args = graph_command(command, g, out, synth_tiny, conf_file, uninterrupted / "best.pt")
    code = cli.main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, (code, err)
    assert (named is None or str(g / named) in err[0]) and problem in err[0], err[0]  # None: an option
    assert not any(out.iterdir()), list(out.iterdir())
    assert snapshot(g) == before, "the graph folder was modified"
