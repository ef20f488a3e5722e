"""The training losses of the paper's Sec. 3.3: L = L_BCE + L_KC.

L_BCE: binary cross-entropy between the scores s and the K-Cover labels L_gt, over the points
of the training area only (points observed by training-split map images: the labels come from
the training queries, which see that area).

L_KC = Σ_l |K − Σ_{i∈φ_l} s_i| + λ‖S‖₁ over map images l — of the training *and* test areas,
since it needs no labels (transductive) — with φ_l the points image l's keypoints observe; K = 30,
λ = 0.01. A training step on B images uses the mean of their terms, so its scale is that of the
paper's one-image step whatever B is. A rank of a distributed step (``distributed``) computes its
part of that step's loss: BCE terms weighted by ``point_weight`` and image terms divided by the
step's ``n_images``, so that the parts sum to the one-process loss.

May import: nothing of the package.
"""

from dataclasses import dataclass

import numpy as np
import torch

ABLATIONS = {"both": (True, True), "bce-only": (True, False), "kc-only": (False, True)}


@dataclass
class LossConfig:
    k: int = 30  # K, the points each image should keep (paper: 30)
    l1: float = 0.01  # λ on ‖S‖₁ (paper: 0.01)
    terms: str = "both"  # "bce-only" / "kc-only": the paper's ablations
    kc_weight: float = 1.0  # L = L_BCE + w·L_KC; the paper: 1


def to_torch_sparse(m):
    """A scipy sparse matrix as a torch sparse COO float32 tensor (for ``kcover_loss``)."""
    m = m.tocoo()
    idx = torch.from_numpy(np.stack([m.row, m.col]).astype(np.int64))
    return torch.sparse_coo_tensor(idx, torch.from_numpy(m.data.astype(np.float32)), m.shape)


def training_area(visibility, image_split, split_id=0):
    """Bool mask of the points observed by images of the training split; ``visibility`` is the
    map's binary (images × points) matrix (``select_points.map_visibility``), φ_l per row."""
    return torch.from_numpy(visibility[np.asarray(image_split) == split_id].getnnz(axis=0) > 0)


def bce_loss(s, label, mask, point_weight=None):
    """Mean BCE over the masked points (0 when none is masked); with ``point_weight``, the sum of
    the masked points' BCE times their weights instead."""
    if not bool(mask.any()):
        return s.sum() * 0.0
    if point_weight is not None:
        bce = torch.nn.functional.binary_cross_entropy(s[mask], label[mask].float(), reduction="none")
        return (bce * point_weight[mask]).sum()
    return torch.nn.functional.binary_cross_entropy(s[mask], label[mask].float())


def kcover_loss(s, phi, k=30, l1=0.01, n_images=None):
    """Mean over the rows l of ``phi`` (images × scored points, sparse 0/1) of
    |K − Σ_{i∈φ_l} s_i| + λ Σ_{i∈φ_l} s_i (with ``n_images``: their sum over ``n_images``). With
    one image it is the paper's L_KC term for that image, ‖S‖₁ taken over the points it scores."""
    covered = torch.sparse.mm(phi, s.unsqueeze(1)).squeeze(1)
    terms = (k - covered).abs() + l1 * covered
    return terms.mean() if n_images is None else terms.sum() / n_images


def total_loss(s, label, mask, phi, conf: LossConfig, point_weight=None, n_images=None):
    """(L, L_BCE, L_KC) for one step; a switched-off term is computed (and logged) but not added.
    ``point_weight`` and ``n_images``: a rank's part of a distributed step (see the docstring)."""
    use_bce, use_kc = ABLATIONS[conf.terms]
    l_bce = bce_loss(s, label, mask, point_weight)
    l_kc = kcover_loss(s, phi, conf.k, conf.l1, n_images)
    return (l_bce if use_bce else 0.0) + (conf.kc_weight * l_kc if use_kc else 0.0), l_bce, l_kc
