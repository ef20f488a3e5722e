"""The map graph's schema: its node and relation names, the splits, the graph folder's file names,
and what of a graph the network may read.

``graph`` builds and saves graphs of this schema, ``model`` reads them; neither imports the
other. The network's input is the whitelist ``INPUTS``, read through ``input_features`` and
nothing else; ``scoring_inputs`` derives from it what whole-map scoring needs (saved once per map
with the graph, so ``score`` reads no keypoint). Both live here, below graph and model, so that
the graph folder can hold the model's inputs without the graph builder importing the network.

May import: nothing of the package.
"""

VISIBILITY = ("keypoint", "visibility", "point")
REV_VISIBILITY = ("point", "rev_visibility", "keypoint")
KNN = ("point", "knn", "point")
CONTAINING = ("image", "containing", "keypoint")
REV_CONTAINING = ("keypoint", "rev_containing", "image")
SPLITS = ("train", "val", "test")
UNASSIGNED = -1
GRAPH_FILE, META_FILE = "graph.bin", "meta.json"
# DGL's serializer takes 3 s for the paper slice's float16 descriptors that np.save writes in 0.4 s
DESC_FILE = "keypoint_desc.npy"
SCORING_FILES = {"desc_sum": "point_desc_sum.npy", "knn": "point_knn.npy"}  # scoring_inputs, once per map
# 2: no query-derived field on the points, unassigned split -1; 3: descriptors and scoring inputs beside graph.bin
GRAPH_FORMAT = "dglmapsparse-graph/3"

# The whitelist of node features the network reads: (node type, field). Nothing else — no
# observation counts, positions, image ids, labels or query data — goes in.
INPUTS = (("keypoint", "desc"),)


def input_features(g, keypoint_ids):
    """The network's input for the given keypoint nodes: their descriptors, as float32."""
    return g.nodes["keypoint"].data["desc"][keypoint_ids].float()


def scoring_inputs(g):
    """The whole map's input to ``score_points``: ``desc_sum`` (N_p, D) float32, each point's sum of
    its keypoints' descriptors (what g1 aggregates: it is linear, so the sum can be taken once per
    map, not once per scoring), and ``knn`` (N_p, k+1) int64, each point's kNN in-neighbours
    (itself included). Built from ``input_features`` only, like every input of the model."""
    import warnings

    import torch

    n_p = g.num_nodes("point")
    kp, point = g.edges(etype=VISIBILITY)
    # the sum as a sparse (points x keypoints) product: MKL's SpMM is 2x quicker than index_add_
    counts = torch.bincount(point, minlength=n_p)
    crow = torch.cat([torch.zeros(1, dtype=torch.int64), counts.cumsum(0)])
    with warnings.catch_warnings(), torch.no_grad():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        by_point = torch.sparse_csr_tensor(crow, kp[torch.argsort(point)], torch.ones(len(kp)), size=(n_p, len(kp)))
        desc_sum = by_point @ input_features(g, slice(None))
    return {"desc_sum": desc_sum, "knn": knn_table(g)}


def knn_table(g):
    """(N_p, k+1) in-neighbours of each point over the kNN relation (itself among them), or None
    when points have different in-degrees (a graph not built by ``graph``: forward is used then)."""
    import torch

    n_p = g.num_nodes("point")
    src, dst = g.edges(etype=KNN)
    if n_p == 0 or len(dst) % n_p:
        return None
    k = len(dst) // n_p - 1
    points = torch.arange(n_p)
    # graph.build_graph's order: k neighbours per point, point by point, then one self-loop per point
    if torch.equal(dst[: n_p * k], points.repeat_interleave(k)) and torch.equal(dst[n_p * k :], points):
        return torch.cat([src[: n_p * k].view(n_p, k), src[n_p * k :, None]], dim=1)
    order = torch.argsort(dst, stable=True)
    if not torch.equal(dst[order].view(n_p, -1), points[:, None].expand(n_p, k + 1)):
        return None
    return src[order].view(n_p, -1)
