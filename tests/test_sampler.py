"""The four-hop per-image subgraph: exactly image <- keypoints <- points <- kNN <- their keypoints."""

import kapture_text as kt
import numpy as np
import pytest
import torch

from dglmapsparse import graph as G
from dglmapsparse import sampler as S
from dglmapsparse.select_points import query_visibility


@pytest.fixture(scope="module")
def vg_graph(vg_map, vg_queries, tmp_path_factory):
    out = tmp_path_factory.mktemp("graph") / "vg"
    G.main(vg_map, out, queries={"test": vg_queries})
    return (*G.load_graph(out), out)


def keypoint_node_ids(g, meta, pairs):
    """Node ids of (image name, keypoint id) observations, looked up in the graph's data."""
    index = {
        (int(i), int(k)): n
        for n, (i, k) in enumerate(
            zip(g.nodes["keypoint"].data["image"].tolist(), g.nodes["keypoint"].data["kp_index"].tolist())
        )
    }
    return {index[(meta["image_names"].index(img), kp)] for img, kp in pairs}


def test_image_subgraph_is_exactly_the_four_hop_neighbourhood(vg_map, vg_graph):
    g, meta, _ = vg_graph
    obs = kt.observations(vg_map)
    knn_src, knn_dst = (e.numpy() for e in g.edges(etype=G.KNN))  # validated in test_graph
    sampler = S.image_sampler(g)
    for image, name in enumerate(meta["image_names"]):
        seen = {p for p, _, img, _ in obs if img == name}
        hood = seen | set(knn_src[np.isin(knn_dst, list(seen))].tolist())
        feeding = keypoint_node_ids(g, meta, [(img, kp) for p, _, img, kp in obs if p in hood])
        sub = S.sample_image(g, image, sampler)
        assert set(sub.points.tolist()) == seen, name
        assert set(sub.knn_points.tolist()) == hood, name
        assert set(sub.keypoints.tolist()) == feeding, name  # equality: nothing else, no query keypoint
        # g1's and g2's blocks carry only their own relation
        assert sub.blocks[0].num_edges(G.VISIBILITY) == len(feeding)
        assert sub.blocks[1].num_edges(G.KNN) == sum(np.isin(knn_dst, list(seen)))
        assert sum(b.num_edges(et) for b in sub.blocks[:2] for et in b.canonical_etypes) == sub.blocks[0].num_edges(
            G.VISIBILITY
        ) + sub.blocks[1].num_edges(G.KNN)
        # descriptors reach g1's input through the block
        nid = sub.blocks[0].srcnodes["keypoint"].data["_ID"]
        assert torch.equal(sub.blocks[0].srcnodes["keypoint"].data["desc"], g.nodes["keypoint"].data["desc"][nid])


def test_query_set_stays_outside_the_graph(vg_map, vg_queries, vg_graph):
    g, meta, graph_dir = vg_graph
    map_obs, query_obs = kt.observations(vg_map), kt.observations(vg_queries)
    assert len(query_obs) > 0 and meta["queries"]["test"]["n_matches"] == len(query_obs)
    assert set(g.ntypes) == {"point", "keypoint", "image"}
    assert g.num_nodes("keypoint") == len(map_obs) and g.num_nodes("image") == len(kt.images(vg_map))
    query_images = set(kt.images(vg_queries))
    assert not query_images & set(meta["image_names"])
    # the per-point query visibility (a label source) counts distinct query images
    expected = np.zeros(g.num_nodes("point"), dtype=np.int64)
    for p, img in {(p, img) for p, _, img, _ in query_obs}:
        expected[p] += 1
    counts = np.asarray(query_visibility(graph_dir, "test", g.num_nodes("point")).sum(axis=0)).ravel()
    assert counts.astype(np.int64).tolist() == expected.tolist()
    # nothing query-derived on any node: DGL copies node fields into every sampled block
    assert {k for nt in g.ntypes for k in g.nodes[nt].data} == {
        "desc", "xy", "image", "kp_index", "xyz", "n_obs", "sensor", "timestamp", "session", "split", "center",
        "n_kpts_file",
    }  # fmt: skip
    arrays = G.load_query_arrays(graph_dir, "test")
    assert sorted(zip(arrays["point"].tolist(), arrays["image_names"][arrays["image"]].tolist())) == sorted(
        (p, img) for p, _, img, _ in query_obs
    )


def test_fanouts_limit_each_hop(vg_graph):
    g, _, _ = vg_graph
    conf = S.SamplerConfig({"visibility": 2, "knn": 3, "rev_visibility": -1, "rev_containing": -1})
    sub = S.sample_image(g, 0, S.image_sampler(g, conf))
    assert sub.blocks[1].in_degrees(etype=G.KNN).max() <= 3
    assert sub.blocks[0].in_degrees(etype=G.VISIBILITY).max() <= 2
    full = S.sample_image(g, 0)
    assert set(sub.points.tolist()) == set(full.points.tolist())


def test_loader_yields_the_same_subgraphs(vg_graph):
    g, _, _ = vg_graph
    for _, out_nodes, blocks in S.image_loader(g, [2, 5], shuffle=False):
        image = int(out_nodes["image"][0])
        ref = S.sample_image(g, image)
        got = set(blocks[1].dstnodes["point"].data["_ID"].tolist())
        assert got == set(ref.points.tolist())


def test_full_graph_blocks_cover_the_map(vg_graph):
    g, _, _ = vg_graph
    b0, b1 = S.full_blocks(g)
    n_p = g.num_nodes("point")
    assert b1.num_dst_nodes("point") == n_p and b0.num_dst_nodes("point") == n_p
    assert b0.num_edges(G.VISIBILITY) == g.num_edges(G.VISIBILITY)
    assert b1.num_edges(G.KNN) == g.num_edges(G.KNN)
    assert torch.equal(b1.dstnodes["point"].data["_ID"], torch.arange(n_p))
