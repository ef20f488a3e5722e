"""The fast localizer's 2D-3D correspondences: exact mutual nearest neighbours of the query and
map keypoints over every retrieved image pair (``mnn``), deduplicated as kapture-localization's
default strategy does (``first_unique``). ``reference_mutual_matches`` is the batched float32
matcher the fast localizer used before ``mnn``, kept as the yardstick that tests and
experiments/benchmark.py hold ``mnn`` to.

May import: devices, localize.inputs, localize.mnn.
"""

import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..devices import resolve_device, torch_threads
from .inputs import LocalizeConfig, MapIndex, Queries, _read_map_features, _read_query_features
from .mnn import MatchStats, mutual_matches


def _stack(counts):
    start = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(counts, out=start[1:])
    return start


def reference_mutual_matches(q_desc, q_start, m_desc, m_start, pair_q, pair_m, max_scores=2**25):
    """Mutual nearest neighbours (dot product) for every (query, map image) pair, batched in float32
    (pairs with keypoints on both sides only); torch's first index on ties of the rounded values.

    Returns (pair index, query keypoint, map row) of every mutual match. Pairs are sorted by size
    so that each padded batch wastes little; a batch holds at most ``max_scores`` similarities, and
    at most as many gathered descriptor entries: with the few keypoints per image of a sparse map,
    the query descriptors gathered for a batch outgrow its similarities (2.4 GB for a paper-size
    slice sparsified to 2 %, when only similarities were bounded).
    """
    import torch

    dim = q_desc.shape[1]
    q_desc, m_desc = torch.from_numpy(q_desc), torch.from_numpy(m_desc)
    nq, nm = q_start[pair_q + 1] - q_start[pair_q], m_start[pair_m + 1] - m_start[pair_m]
    order = np.lexsort((nq, nm))
    out = []
    lo = 0
    while lo < len(order):
        hi, max_q = lo + 1, nq[order[lo]]
        while hi < len(order):
            lq, lm = max(max_q, nq[order[hi]]), nm[order[hi]]
            if (hi + 1 - lo) * max(lq * lm, (lq + lm) * dim) > max_scores:
                break
            max_q = lq
            hi += 1
        batch = order[lo:hi]
        lq, lm = int(nq[batch].max()), int(nm[batch].max())
        iq, im = torch.arange(lq), torch.arange(lm)
        valid_q = iq[None] < torch.from_numpy(nq[batch])[:, None]
        valid_m = im[None] < torch.from_numpy(nm[batch])[:, None]
        rows_q = torch.from_numpy(q_start[pair_q[batch]])[:, None] + iq[None]
        rows_m = torch.from_numpy(m_start[pair_m[batch]])[:, None] + im[None]
        dq = q_desc[torch.where(valid_q, rows_q, 0)]
        dm = m_desc[torch.where(valid_m, rows_m, 0)]
        sim = torch.bmm(dq, dm.transpose(1, 2))
        sim.masked_fill_(~valid_m[:, None, :], -torch.inf)
        sim.masked_fill_(~valid_q[:, :, None], -torch.inf)
        nn_qm = sim.max(dim=2)[1]
        nn_mq = sim.max(dim=1)[1]
        mutual = valid_q & (torch.gather(nn_mq, 1, nn_qm) == iq[None])
        b, k = torch.nonzero(mutual, as_tuple=True)
        out.append(np.stack([batch[b.numpy()], k.numpy(), rows_m[b, nn_qm[b, k]].numpy()], axis=1))
        lo = hi
    return np.concatenate(out) if out else np.zeros((0, 3), dtype=np.int64)


def first_unique(*keys):
    """Mask of the items kept by a greedy pass that accepts an item unless an accepted earlier item
    shares one of its keys (kapture-localization's ``ignore`` strategy), without a Python loop:
    an item first among the remaining ones for every key is accepted; items sharing a key with it
    are rejected; repeat."""
    n = len(keys[0])
    accepted = np.zeros(n, dtype=bool)
    alive = np.ones(n, dtype=bool)
    while alive.any():
        idx = np.flatnonzero(alive)
        first = np.ones(len(idx), dtype=bool)
        for key in keys:
            _, pos = np.unique(key[idx], return_index=True)
            is_first = np.zeros(len(idx), dtype=bool)
            is_first[pos] = True
            first &= is_first
        accepted[idx[first]] = True
        alive[idx[first]] = False
        for key in keys:
            alive &= ~np.isin(key, key[idx[first]])
    return accepted


@dataclass
class Correspondences:
    """The fast localizer's deduplicated 2D-3D correspondences, sorted by query: query ``i``'s are
    rows ``bounds[i]:bounds[i + 1]`` (its keypoint index ``keypoint`` into ``xy[i]``, map point
    ``point``)."""

    query: np.ndarray
    keypoint: np.ndarray
    point: np.ndarray
    bounds: np.ndarray
    xy: list  # per query, its keypoints' pixel coordinates
    stats: Optional[MatchStats] = None  # the matching's precision and times


@dataclass
class MatchingInputs:
    """What matching reads: every paired image's descriptors stacked (image i's rows
    ``start[i]:start[i + 1]``), the point each map keypoint observes (-1: none), the query
    keypoints' pixels (both sides), and the pairs (query, map image among the paired ones, rank in the pairs file)."""

    q_desc: np.ndarray
    q_start: np.ndarray
    q_xy: list
    m_desc: np.ndarray
    m_start: np.ndarray
    m_point: np.ndarray
    m_xy: np.ndarray  # the map keypoints' pixels, rows as m_desc's
    pair_q: np.ndarray
    pair_m: np.ndarray  # index into the map's images
    pair_m_local: np.ndarray  # index into the paired images (m_start)
    rank: np.ndarray


def matching_inputs(m: MapIndex, q: Queries, pairs) -> MatchingInputs:
    map_index = {n: i for i, n in enumerate(m.names)}
    pair_q, pair_m, rank = [], [], []
    for qi, name in enumerate(q.names):
        for r, other in enumerate(pairs.get(name, [])):
            pair_q.append(qi), pair_m.append(map_index[other]), rank.append(r)
    pair_q, pair_m, rank = (np.asarray(a, dtype=np.int64) for a in (pair_q, pair_m, rank))
    # only the map images some query is paired with are read; pair_m_local indexes them
    paired, pair_m_local = np.unique(pair_m, return_inverse=True)
    m_desc, m_point, m_xy = _read_map_features(m, paired)
    m_start = _stack([len(d) for d in m_desc])
    q_xy, q_desc = _read_query_features(q)
    q_start = _stack([len(d) for d in q_desc])
    has_data = (m_start[pair_m_local + 1] > m_start[pair_m_local]) & (q_start[pair_q + 1] > q_start[pair_q])
    # rebinding drops the per-image arrays: a paper-size slice's 700 query images hold 1.3 GB of
    # descriptors, which would otherwise be held twice
    q_desc, m_desc, m_point = np.concatenate(q_desc), np.concatenate(m_desc), np.concatenate(m_point)
    keep = (pair_q[has_data], pair_m[has_data], pair_m_local[has_data], rank[has_data])
    return MatchingInputs(q_desc, q_start, q_xy, m_desc, m_start, m_point, np.concatenate(m_xy), *keep)


def pair_matches(x: MatchingInputs, conf: LocalizeConfig):
    """Every pair's mutual nearest neighbours as (pair index, query keypoint, map row of ``x.m_desc``)
    arrays, and the matching's MatchStats."""
    stats = MatchStats()
    with torch_threads(conf.workers):
        if conf.matcher == "reference":  # the yardstick: pairs with keypoints on both sides already
            t = time.perf_counter()
            matches = reference_mutual_matches(x.q_desc, x.q_start, x.m_desc, x.m_start, x.pair_q,
                                               x.pair_m_local)  # fmt: skip
            stats.seconds += time.perf_counter() - t
        else:
            matches = mutual_matches(
                x.q_desc, x.q_start, x.m_desc, x.m_start, x.pair_q, x.pair_m_local, conf.precision,
                resolve_device(conf.device), stats,
            )  # fmt: skip
    return matches[:, 0], matches[:, 1], matches[:, 2], stats


def deduplicate(x: MatchingInputs, m: MapIndex, q: Queries, pair, kp, row, stats=None) -> Correspondences:
    """The 2D-3D correspondences of the matches (``pair_matches``'s arrays, or a subset of them),
    deduplicated as kapture-localization's get_correspondences does."""
    point = x.m_point[row]
    seen = point >= 0  # a match to a keypoint observing no point gives no 2D-3D correspondence
    pair, kp, row, point = pair[seen], kp[seen], row[seen], point[seen]
    query = x.pair_q[pair]
    # kapture lists a pair's matches by keypoint of the image whose name sorts first
    map_first = np.array([m.names[j] < q.names[i] for i, j in zip(x.pair_q, x.pair_m)], dtype=bool)
    within = np.where(map_first[pair], row - x.m_start[x.pair_m_local[pair]], kp)
    order = np.lexsort((within, x.rank[pair], query))
    query, kp, point = query[order], kp[order], point[order]
    base = np.int64(max(len(m.points_xyz), int(x.q_start[-1])) + 1)
    keep = first_unique(query * base + kp, query * base + point)
    query, kp, point = query[keep], kp[keep], point[keep]
    bounds = np.searchsorted(query, np.arange(len(q.names) + 1))
    return Correspondences(query, kp, point, bounds, x.q_xy, stats)


def correspondences(m: MapIndex, q: Queries, pairs, conf: LocalizeConfig) -> Correspondences:
    """Every query's deduplicated 2D-3D correspondences."""
    x = matching_inputs(m, q, pairs)
    pair, kp, row, stats = pair_matches(x, conf)
    return deduplicate(x, m, q, pair, kp, row, stats)
