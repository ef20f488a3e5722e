"""The heterogeneous GNN of the paper's Sec. 3.2 (Fig. 2): a score s ∈ [0, 1] per map point.

    f_desc = LeakyReLU(g1(visibility block, keypoint descriptors))   GraphConv, sum over a point's keypoints
    f_knn  = g2(kNN block, f_desc)                                   over each point's 9 neighbours + itself
    s      = sigmoid(g3(f_knn))                                      3-layer MLP

``forward(blocks, x)`` takes the first two blocks of a sampled four-hop subgraph
(``sampler.ImageSubgraph.blocks[:2]``, or DataLoader blocks), or ``sampler.full_blocks``, or the
whole graph twice (``score_map``: every point at once), and ``x``, the descriptors of blocks[0]'s
source keypoints: the same code scores one image's points during training and every point of the
map at scoring time.

What the model sees is ``INPUTS`` and nothing else: ``input_features`` is the only path from the
graph to the network, and the graph holds no query-side field (see ``graph``). Both, and
``scoring_inputs``, live in ``schema`` (importable from here too), so that ``graph`` can save the
scoring inputs without importing the network.

May import: schema.
"""

from dataclasses import dataclass
from typing import Tuple

import torch
from torch import nn

from .schema import (
    DEFAULT_INPUTS,
    INPUTS,
    KNN,
    VISIBILITY,
    check_input_names,
    input_features,
    knn_table,
    point_inputs,
    scoring_inputs,
)

G2_KINDS = ("gat-sum", "gat-mean", "graphconv", "sage")


@dataclass
class ModelConfig:
    g2: str = "gat-sum"
    # g1 keeps the descriptor's width (128 for R2D2 and the synthetic world): a sum of a
    # point's descriptors projected without squeezing, as Fig. 2(d) draws g1 as wide as its input.
    desc_width: int = 128
    # g2: 64 per head; 4 heads summed (the paper's choice) keep f_knn at 64.
    knn_width: int = 64
    heads: int = 4
    # g3: 64 -> 64 -> 32 -> 1, halving towards the scalar score.
    mlp_widths: Tuple[int, ...] = (64, 32)
    negative_slope: float = 0.1  # LeakyReLU(0.1), the paper's
    # the keypoints' named features (schema.INPUTS) g1 reads, side by side: the paper's descriptors,
    # or ("desc", "season") for the map images' day of the year as well (beyond the paper)
    inputs: Tuple[str, ...] = DEFAULT_INPUTS


class MapSparsifier(nn.Module):
    def __init__(self, in_width: int, conf: ModelConfig = None):
        super().__init__()
        import dgl.nn as dglnn

        conf = conf or ModelConfig()
        if conf.g2 not in G2_KINDS:
            raise ValueError(f"g2 must be one of {G2_KINDS}, got {conf.g2!r}")
        check_input_names(conf.inputs, "model.inputs")
        self.conf, self.in_width = conf, in_width
        self.act = nn.LeakyReLU(conf.negative_slope)
        # norm="none": a plain sum over the point's keypoints (the paper's sum aggregation)
        self.g1 = dglnn.GraphConv(in_width, conf.desc_width, norm="none", allow_zero_in_degree=True)
        if conf.g2.startswith("gat"):
            self.g2 = dglnn.GATConv(conf.desc_width, conf.knn_width, conf.heads, allow_zero_in_degree=True)
        elif conf.g2 == "graphconv":
            self.g2 = dglnn.GraphConv(conf.desc_width, conf.knn_width, norm="right", allow_zero_in_degree=True)
        else:
            self.g2 = dglnn.SAGEConv(conf.desc_width, conf.knn_width, "mean")
        widths = (conf.knn_width, *conf.mlp_widths)
        layers = []
        for a, b in zip(widths[:-1], widths[1:]):
            layers += [nn.Linear(a, b), nn.LeakyReLU(conf.negative_slope)]
        self.g3 = nn.Sequential(*layers, nn.Linear(widths[-1], 1))

    def knn_features(self, block, f_desc):
        f = self.g2(block, f_desc)
        if self.conf.g2 == "gat-sum":
            return f.sum(dim=1)  # heads merged by sum (paper Sec. 3.2), no extra non-linearity
        if self.conf.g2 == "gat-mean":
            return nn.functional.elu(f.mean(dim=1))  # the original GAT's output layer
        return self.act(f)

    def forward(self, blocks, x):
        """Scores of blocks[1]'s destination points; ``x``: blocks[0]'s source keypoints' descriptors."""
        f_desc = self.act(self.g1(blocks[0][VISIBILITY], x))
        return self.point_scores(blocks[1][KNN], f_desc)

    def point_scores(self, knn_block, f_desc):
        """s = sigmoid(g3(g2(kNN block, f_desc))): the scores of the block's destination points."""
        f_knn = self.knn_features(knn_block, f_desc)
        return torch.sigmoid(self.g3(f_knn)).squeeze(-1)

    def forward_sums(self, knn_block, desc_sum):
        """``forward`` from the kNN block alone, ``desc_sum``: its source points' sums of keypoint
        descriptors (``scoring_inputs``). g1 sums its inputs and then applies one linear map, so
        (Σ_k x_k) W + b is its output: the keypoints need not be sampled, gathered and summed again
        at every step (``train``'s ``point_sums``), as ``score_points`` does for the whole map."""
        f_desc = self.act(torch.addmm(self.g1.bias, desc_sum, self.g1.weight))
        return self.point_scores(knn_block[KNN], f_desc)

    def forward_table(self, desc_sum, nbr, dst):
        """``forward_sums`` with the kNN block as a table: ``desc_sum`` (n_src, D) of the source
        points, ``nbr`` (n, k+1) and ``dst`` (n,) rows into it of each scored point's kNN
        in-neighbours and of the point itself. g2 is linear up to its aggregation, so W Σ_j a_ij f_j
        stands for Σ_j a_ij W f_j: the projection runs on the n scored points, not on the n_src
        sources (3.6x more on `dense`), and the whole step is dense tensor algebra instead of DGL's
        per-block kernels (``experiments/bench_training.py``: 1.9x quicker one-image steps than DGL's kNN
        block)."""
        f = self.act(torch.addmm(self.g1.bias, desc_sum, self.g1.weight))
        g2, gather, n = self.g2, nn.functional.embedding, len(dst)
        if self.conf.g2.startswith("gat"):
            heads, width = g2._num_heads, g2._out_feats
            w, w_attn = _attention_weights(g2)
            el, er = (f @ w_attn.T).split(heads, dim=1)
            e = nn.functional.leaky_relu(gather(nbr, el) + gather(dst, er)[:, None, :], g2.leaky_relu.negative_slope)
            a = torch.softmax(e, dim=1)  # (n, k+1, H): edge softmax over each point's neighbours
            agg = torch.bmm(a.transpose(1, 2), gather(nbr, f))  # (n, H, D): Σ_j a_ijh f_j
            # Σ_h (W_h agg_h + b_h): one product against the heads' weights side by side
            summed = torch.addmm(
                g2.bias.view(heads, width).sum(0), agg.reshape(n, -1), w.transpose(1, 2).reshape(-1, width)
            )
            f_knn = summed if self.conf.g2 == "gat-sum" else nn.functional.elu(summed / heads)
        else:
            mean = gather(nbr, f).mean(dim=1)  # both take the in-neighbours' mean
            if self.conf.g2 == "graphconv":
                f_knn = self.act(torch.addmm(g2.bias, mean, g2.weight))
            else:
                f_knn = self.act(g2.fc_self(gather(dst, f)) + g2.fc_neigh(mean))
        return torch.sigmoid(self.g3(f_knn)).squeeze(-1)


def _attention_weights(gat):
    """GATConv's W_h as (H, F, D) and its attention vectors folded into them, (2H, D): a_l·(W_h f) =
    (a_l W_h)·f, so both attention terms come from one narrow product with f, not from W_h f."""
    heads, width = gat._num_heads, gat._out_feats
    w = gat.fc.weight.view(heads, width, -1)
    return w, torch.cat([(w * gat.attn_l.view(heads, width, 1)).sum(1), (w * gat.attn_r.view(heads, width, 1)).sum(1)])


def knn_rows(knn, points):
    """``forward_table``'s indices for scoring ``points`` (sorted ids): the source points (their kNN
    in-neighbours, sorted), each point's neighbour rows and its own row among the sources."""
    sources, nbr = torch.unique(knn[points], return_inverse=True)
    return sources, nbr, torch.searchsorted(sources, torch.as_tensor(points))


def blocks_input(g, blocks, names=DEFAULT_INPUTS):
    """``input_features`` of blocks[0]'s source keypoints, the only input ``forward`` takes."""
    import dgl

    return input_features(g, blocks[0].srcnodes["keypoint"].data[dgl.NID], names)


def scored_points(blocks):
    """Global ids of the points ``forward`` scores (blocks[1]'s destinations), in its output order."""
    import dgl

    return blocks[1].dstnodes["point"].data[dgl.NID]


def build(in_width, conf=None, seed=0):
    """A freshly initialised model; the same seed gives the same weights."""
    torch.manual_seed(seed)
    return MapSparsifier(in_width, conf)


@torch.no_grad()
def score_map_dgl(model, g):
    """Every point's score in one pass through ``forward`` (numpy float32, in point order): the
    reference ``score_points`` is tested against.

    The whole graph's own ``visibility`` and ``knn`` relations stand in for the two blocks: they
    are the edges ``sampler.full_blocks`` would sample, in the graph's fixed order, without the
    cost of sampling them (0.8 s at the paper's slice size)."""
    model.eval()
    return model([g, g], input_features(g, slice(None), model.conf.inputs)).numpy()


def _neighbour_matrix(knn, values, heads=1):
    """Sparse CSR (N_p, N_p * heads): row i holds ``values[i]`` ((heads, k+1), or (k+1,)) at the
    columns j * heads + h of its neighbours j, so that one SpMM with features laid out as
    (N_p * heads, F) (a (N_p, heads, F) tensor, viewed) sums over neighbours and heads at once."""
    n, k = knn.shape
    cols = (knn[:, None, :] * heads + torch.arange(heads, device=knn.device)[None, :, None]).reshape(-1)
    crow = torch.arange(0, n * k * heads + 1, k * heads, device=knn.device)
    return torch.sparse_csr_tensor(crow, cols, values.reshape(-1).contiguous(), size=(n, n * heads))


@torch.no_grad()
def score_points(model, desc_sum, knn, device="cpu"):
    """Every point's score from ``scoring_inputs``: the same equations as ``forward`` over the whole
    map, with g2's neighbourhood a fixed (N_p, k+1) table, so its aggregation is one sparse matrix
    product (MKL's SpMM, cuSPARSE's on ``device="cuda"``) instead of DGL's edge-wise kernels:
    4-5x quicker at the paper's size. Returns the scores on the CPU; the model stays where it was."""
    if device is not None and torch.device(device).type != "cpu":
        import copy

        on = copy.deepcopy(model).to(device)
        return score_points(on, desc_sum.to(device), knn.to(device), device=None)
    import warnings

    model.eval()
    conf, g1, g2 = model.conf, model.g1, model.g2
    n = len(desc_sum)
    f_desc = torch.nn.functional.leaky_relu_(torch.addmm(g1.bias, desc_sum, g1.weight), model.act.negative_slope)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        if conf.g2.startswith("gat"):
            heads, width = g2._num_heads, g2._out_feats
            z = g2.fc(f_desc)  # (N_p, H * F): W_h f_j
            _, w_attn = _attention_weights(g2)
            el, er = (f_desc @ w_attn.T).split(heads, dim=1)  # (N_p, H) each
            e = (el[knn] + er[:, None, :]).transpose(1, 2).contiguous()  # (N_p, H, k+1): softmax along rows
            a = torch.nn.functional.leaky_relu_(e, g2.leaky_relu.negative_slope)
            # edge_softmax over each point's k+1 neighbours, by hand: torch's kernel is slow on rows this short
            a = a.sub_(a.amax(dim=-1, keepdim=True)).exp_()
            a = a.div_(a.sum(dim=-1, keepdim=True))
            bias = g2.bias.view(heads, width).sum(0)
            # Σ_h (Σ_j a_ijh W_h f_j + b_h): the heads' sum (gat-sum), or their mean after / H
            summed = torch.addmm(bias, _neighbour_matrix(knn, a, heads), z.view(n * heads, width))
            f_knn = summed if conf.g2 == "gat-sum" else torch.nn.functional.elu(summed / heads)
        else:
            mean = _neighbour_matrix(knn, torch.full(knn.shape, 1.0 / knn.shape[1], device=knn.device))
            if conf.g2 == "graphconv":  # norm="right": the in-neighbours' mean, weight first (in > out)
                f = mean @ (f_desc @ g2.weight) + g2.bias
            else:  # SAGEConv("mean"): fc_self(h_i) + fc_neigh(mean of h_j)
                f = g2.fc_self(f_desc) + mean @ g2.fc_neigh(f_desc)
            f_knn = model.act(f)
    for layer in model.g3:  # forward's g3, its activations in place
        f_knn = (
            layer(f_knn)
            if isinstance(layer, nn.Linear)
            else torch.nn.functional.leaky_relu_(f_knn, layer.negative_slope)
        )
    return torch.sigmoid_(f_knn).squeeze(-1).cpu().numpy()


def score_map(model, g):
    """Every point's score in one pass (numpy float32, in point order), through ``score_points``
    (``forward`` when the kNN relation has no fixed in-degree). A graph folder keeps the inputs:
    ``graph.load_scoring_inputs`` and ``score.score_inputs`` skip building them again."""
    inputs = scoring_inputs(g)
    if inputs["knn"] is None:
        return score_map_dgl(model, g)
    return score_points(model, point_inputs(inputs, model.conf.inputs), inputs["knn"])


__all__ = [
    "INPUTS", "G2_KINDS", "ModelConfig", "MapSparsifier", "build", "input_features", "knn_rows", "knn_table",
    "point_inputs", "score_map", "score_points", "scoring_inputs",
]  # fmt: skip
