"""The map graph against what the kapture files say, read independently (tests/kapture_text.py)."""

import kapture_text as kt
import numpy as np
import pytest
import torch

from dglmapsparse import graph as G
from dglmapsparse import kapture_io


@pytest.fixture(scope="module", params=["maupertuis", "vg_map"])
def built(request, tmp_path_factory):
    map_dir = request.getfixturevalue(request.param)
    out = tmp_path_factory.mktemp("graph") / request.param
    G.main(map_dir, out, conf=G.GraphConfig(descriptor_dtype="float32"))
    g, meta = G.load_graph(out)
    return map_dir, g, meta


def feature_dir(map_dir, kind, meta):
    ftype = meta["keypoints_type"] if kind == "keypoints" else meta["descriptors_type"]
    return map_dir / "reconstruction" / kind / ftype


def test_node_and_edge_counts_match_the_files(built):
    map_dir, g, meta = built
    obs = kt.observations(map_dir)
    names = kt.images(map_dir)
    assert g.num_nodes("point") == kt.n_points3d(map_dir)
    assert g.num_nodes("image") == len(names)
    assert g.num_nodes("keypoint") == len(obs)
    for et in (G.VISIBILITY, G.REV_VISIBILITY, G.CONTAINING, G.REV_CONTAINING):
        assert g.num_edges(et) == len(obs)
    # keypoints per image: containing out-degree equals that image's observation count
    per_image = {n: 0 for n in names}
    for _, _, image, _ in obs:
        per_image[image] += 1
    degrees = g.out_degrees(etype=G.CONTAINING).numpy()
    assert {meta["image_names"][i]: int(d) for i, d in enumerate(degrees)} == per_image
    # and every image's keypoint file row count is recorded
    kdir = feature_dir(map_dir, "keypoints", meta)
    n_file = [len(kt.feature_array(kdir, "keypoints", n)) for n in meta["image_names"]]
    assert g.nodes["image"].data["n_kpts_file"].tolist() == n_file


def test_visibility_edges_join_the_observed_keypoint_and_point(built):
    map_dir, g, meta = built
    expected = sorted((meta["image_names"].index(img), kp, p) for p, _, img, kp in kt.observations(map_dir))
    src, dst = g.edges(etype=G.VISIBILITY)
    image = g.nodes["keypoint"].data["image"][src].numpy()
    kp = g.nodes["keypoint"].data["kp_index"][src].numpy()
    got = sorted(zip(image.tolist(), kp.tolist(), dst.numpy().tolist()))
    assert got == expected
    # containing agrees with the keypoint's image
    c_src, c_dst = g.edges(etype=G.CONTAINING)
    assert torch.equal(g.nodes["keypoint"].data["image"][c_dst], c_src)
    # descriptors and positions are those rows of the feature files
    ddir, kdir = feature_dir(map_dir, "descriptors", meta), feature_dir(map_dir, "keypoints", meta)
    desc, xy = g.nodes["keypoint"].data["desc"].numpy(), g.nodes["keypoint"].data["xy"].numpy()
    for i, name in enumerate(meta["image_names"]):
        rows = np.flatnonzero(g.nodes["keypoint"].data["image"].numpy() == i)
        kps = g.nodes["keypoint"].data["kp_index"].numpy()[rows]
        np.testing.assert_array_equal(desc[rows], kt.feature_array(ddir, "descriptors", name)[kps].astype(np.float32))
        np.testing.assert_array_equal(xy[rows], kt.feature_array(kdir, "keypoints", name)[kps, :2])


def test_point_attributes(built):
    map_dir, g, _ = built
    np.testing.assert_allclose(g.nodes["point"].data["xyz"].numpy(), kt.points3d(map_dir))
    counts = np.bincount([p for p, *_ in kt.observations(map_dir)], minlength=g.num_nodes("point"))
    assert g.nodes["point"].data["n_obs"].tolist() == counts.tolist()


def check_knn(g, xyz, k):
    n = len(xyz)
    src, dst = g.edges(etype=G.KNN)
    src, dst = src.numpy(), dst.numpy()
    is_self = src == dst
    assert sorted(src[is_self].tolist()) == list(range(n)), "one self-loop per point"
    dist = np.linalg.norm(xyz[:, None, :] - xyz[None, :, :], axis=2)  # brute force
    np.fill_diagonal(dist, np.inf)
    k_eff = min(k, n - 1)
    for p in range(n):
        nbrs = src[(dst == p) & ~is_self]
        assert len(nbrs) == k_eff and len(set(nbrs.tolist())) == k_eff
        assert p not in nbrs
        # the neighbours' distances are the k smallest (ties may pick either point)
        np.testing.assert_allclose(np.sort(dist[p, nbrs]), np.sort(dist[p])[:k_eff], rtol=0, atol=1e-12)


def test_knn_are_true_nearest_neighbours(built):
    _, g, meta = built
    check_knn(g, g.nodes["point"].data["xyz"].numpy(), meta["k"])


@pytest.mark.parametrize("n", [1, 2, 5, 10, 40])
def test_knn_on_small_maps_with_duplicates(n):
    rng = np.random.default_rng(n)
    xyz = rng.normal(size=(n, 3))
    if n > 4:
        xyz[3] = xyz[1]  # duplicated position: the self-loop must still be found and dropped
    src, dst = G.knn_edges(xyz, 9)
    import dgl

    loops = np.arange(n)
    g = dgl.heterograph(
        {G.KNN: (torch.from_numpy(np.r_[src, loops]), torch.from_numpy(np.r_[dst, loops]))}, num_nodes_dict={"point": n}
    )
    check_knn(g, xyz, 9)


def test_save_load_round_trip_keeps_everything(built, tmp_path):
    _, g, meta = built
    G.save_graph(tmp_path / "copy", g, meta)
    g2, meta2 = G.load_graph(tmp_path / "copy")
    assert meta2 == meta
    for nt in g.ntypes:
        for key, value in g.nodes[nt].data.items():
            assert torch.equal(g2.nodes[nt].data[key], value), (nt, key)
    for et in g.canonical_etypes:
        assert all(torch.equal(a, b) for a, b in zip(g.edges(etype=et), g2.edges(etype=et)))


def test_descriptor_dtype_option(maupertuis):
    kmap = kapture_io.load_map(maupertuis, descriptor_dtype="float16")
    assert kmap.obs.desc.dtype == np.float16 and kmap.descriptor_source_dtype == "uint8"


def test_splits_by_camera(vg_map, tmp_path):
    G.main(vg_map, tmp_path / "g", splits=["training_camera_0=train", "training_camera_1=test"])
    g, meta = G.load_graph(tmp_path / "g")
    split = g.nodes["image"].data["split"].numpy()
    cam1 = np.array(["camera_1" in n for n in meta["image_names"]])
    assert (split[cam1] == G.SPLITS.index("test")).all() and (split[~cam1] == 0).all()


def test_interrupted_save_leaves_no_output(built, tmp_path, monkeypatch):
    import dgl

    _, g, meta = built

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(dgl, "save_graphs", boom)
    with pytest.raises(KeyboardInterrupt):
        G.save_graph(tmp_path / "g", g, meta)
    assert list(tmp_path.iterdir()) == []
