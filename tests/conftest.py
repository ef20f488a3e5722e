import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = Path(os.environ.get("DGLMAPSPARSE_SAMPLES", ROOT.parent / "shared" / "data" / "kapture-samples"))
IN_CI = os.environ.get("CI", "").lower() == "true"
PAPER = Path(os.environ.get("DGLMAPSPARSE_PAPER", ROOT.parent / "shared" / "paper"))


def _require(ok, what):
    # In CI nothing the mission needs may skip: a missing sample or COLMAP is a failure there.
    if not ok:
        if IN_CI:
            pytest.fail(f"{what} is missing in CI")
        pytest.skip(f"{what} is missing")


@pytest.fixture(scope="session")
def maupertuis():
    path = SAMPLES / "maupertuis"
    _require((path / "sensors").is_dir(), f"kapture sample {path}")
    return path


@pytest.fixture(scope="session")
def virtual_gallery():
    path = SAMPLES / "virtual_gallery"
    _require((path / "mapping").is_dir(), f"kapture sample {path}")
    return path


@pytest.fixture(scope="session")
def paper_numbers():
    """The paper's numbers as the shared folder holds them (../shared/paper/paper-numbers.json)."""
    path = PAPER / "paper-numbers.json"
    _require(path.is_file(), f"the paper's numbers {path}")
    return json.loads(path.read_text())


@pytest.fixture(scope="session")
def colmap():
    _require(shutil.which("colmap") is not None, "the colmap binary")
    return shutil.which("colmap")


@pytest.fixture(scope="session")
def vg_features(virtual_gallery):
    lf = virtual_gallery / "local_features" / "r2d2_500"
    return dict(
        keypoints=lf / "keypoints",
        descriptors=lf / "descriptors",
        global_features=virtual_gallery / "global_features" / "AP-GeM-LM18" / "global_features",
    )


@pytest.fixture(scope="session")
def vg_map(tmp_path_factory, virtual_gallery, vg_features, colmap):
    """virtual_gallery's mapping images triangulated by kapture-localization's pipeline."""
    from dglmapsparse import triangulate

    out = tmp_path_factory.mktemp("vg") / "map"
    before = snapshot(virtual_gallery)
    triangulate.main(virtual_gallery / "mapping", out, **vg_features)
    assert snapshot(virtual_gallery) == before, "the input kapture was modified"
    return out


@pytest.fixture(scope="session")
def vg_queries(tmp_path_factory, virtual_gallery, vg_features, vg_map):
    """virtual_gallery's 4 queries localized on vg_map by kapture-localization's pipeline."""
    from dglmapsparse import localize_reference

    out = tmp_path_factory.mktemp("vg") / "queries"
    before = snapshot(virtual_gallery), snapshot(vg_map)
    localize_reference.main(vg_map, virtual_gallery / "query", out, **vg_features)
    assert (snapshot(virtual_gallery), snapshot(vg_map)) == before, "an input kapture was modified"
    return out


@pytest.fixture(scope="session")
def synth_tiny(tmp_path_factory):
    """The tiny synthetic world (one slice, 72 map and 72 query images)."""
    from dglmapsparse import synth

    out = tmp_path_factory.mktemp("synth") / "tiny"
    synth.main("tiny", 0, out)
    return out


@pytest.fixture(scope="session")
def synth_street(tmp_path_factory):
    """A tiny world with a street twice as long: 144 query images, for localizer agreement."""
    from dglmapsparse import synth

    out = tmp_path_factory.mktemp("synth") / "street"
    synth.main("tiny", 0, out, overrides={"street_length": 48.0})
    return out


@pytest.fixture(scope="session")
def synth_small(tmp_path_factory):
    """The small preset at its own density (about 120 keypoints per image), a shorter street."""
    from dglmapsparse import synth

    out = tmp_path_factory.mktemp("synth") / "small"
    synth.main("small", 0, out, overrides={"street_length": 40.0})
    return out


@pytest.fixture(scope="session")
def small_graph(synth_small, tmp_path_factory):
    """synth_small's slice0 as a graph (no query sets): ILP(map) at 400 points stops at a node limit."""
    from dglmapsparse import graph

    out = tmp_path_factory.mktemp("small_graph") / "graph"
    graph.main(synth_small / "slice0" / "map", out)
    return out


@pytest.fixture(scope="session")
def tiny_graph(synth_tiny, tmp_path_factory):
    """The tiny slice's graph with training (cam0) and test (cam1) queries localized on the full map."""
    from dglmapsparse import graph, localize

    slice0 = synth_tiny / "slice0"
    root = tmp_path_factory.mktemp("tiny_graph")
    sets = {}
    for name, cam in (("train", "cam0"), ("test", "cam1")):
        localize.main(slice0 / "map", slice0 / "query", slice0 / "pairs_query_map.txt", root / name, sensors=[cam])
        sets[name] = root / name
    graph.main(slice0 / "map", root / "graph", sets, splits=["cam0=train", "cam1=test"])
    return root / "graph"


@pytest.fixture(scope="session")
def trainable(tiny_graph, tmp_path_factory):
    """A copy of the tiny graph with K-Cover labels from its training queries."""
    from dglmapsparse import labels

    out = tmp_path_factory.mktemp("gnn") / "graph"
    shutil.copytree(tiny_graph, out)
    labels.main(out, "train", 150)
    return out


@pytest.fixture(scope="session")
def val(trainable, synth_tiny):
    # tiny has one slice: the smoke validation localizes its training camera (never its test one)
    from dglmapsparse import train

    s = synth_tiny / "slice0"
    return train.Validation(str(trainable), str(s / "map"), str(s / "query"), str(s / "pairs_query_map.txt"), ["cam0"])


QUICK_TRAINING = {"epochs": 2, "images_per_step": 8, "val_budget": 150}  # 9 steps per epoch on tiny


def snapshot(folder):
    """Every file below ``folder`` with its size and mtime: to check inputs are left alone."""
    return sorted((str(p.relative_to(folder)), p.stat().st_size, p.stat().st_mtime_ns) for p in Path(folder).rglob("*"))


def run_cli(*args):
    """Run the installed command as a user would; returns the CompletedProcess."""
    return subprocess.run(
        [sys.executable, "-m", "dglmapsparse", *map(str, args)],
        capture_output=True,
        text=True,
        env={**os.environ, "DGLBACKEND": "pytorch"},
    )
